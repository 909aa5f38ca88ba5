"""Readers and writers for the file formats LiDAR teams have (SemanticKITTI, PCD, PLY, KITTI boxes)."""
