"""Synthetic data: parametric furniture meshes and example maps with partial objects."""
