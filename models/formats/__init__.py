"""Readers and writers for the formats LiDAR teams have: SemanticKITTI, PCD, PLY, KITTI boxes."""
