"""Evaluation: the paper's segmentation metrics on a common voxel support."""
