"""Shipped data files: the official SemanticKITTI class maps (MIT, see SEMANTIC-KITTI-LICENSE)."""
