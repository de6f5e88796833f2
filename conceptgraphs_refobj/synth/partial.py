"""Partial, noisy observations of a model: what a mapper sees of an object."""

from __future__ import annotations

import numpy as np
import trimesh

from ..geometry import voxel_downsample


def sample_mesh(mesh: trimesh.Trimesh, n_points: int | None, seed: int, with_color: bool = True,
                density: float | None = None):
    """Area-uniform surface samples (points, colours in [0,1] or None), seeded.

    Give `n_points`, or `density` (points per m²) instead."""
    if n_points is None:
        n_points = max(int(mesh.area * float(density)), 100)
    if with_color and mesh.visual.kind in ("vertex", "face"):
        pts, _, cols = trimesh.sample.sample_surface(mesh, n_points, sample_color=True, seed=seed)
        return np.asarray(pts, float), np.asarray(cols, float)[:, :3] / 255.0
    pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    return np.asarray(pts, float), None


def observe_partial(points: np.ndarray, colors: np.ndarray | None, rng: np.random.Generator,
                    keep_fraction: float = 0.5, noise: float = 0.005, voxel: float = 0.01,
                    direction: np.ndarray | None = None):
    """Keep the `keep_fraction` of points on one side of a plane, add Gaussian noise, downsample.

    The plane's normal is `direction` (random when None); the cut is placed at the
    quantile that keeps `keep_fraction` of the points, as if the far side had never
    been in view.
    """
    if direction is None:
        direction = rng.normal(size=3)
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    h = (points - points.mean(axis=0)) @ direction
    keep = h >= np.quantile(h, 1.0 - keep_fraction)
    pts = points[keep] + rng.normal(scale=noise, size=(int(keep.sum()), 3)) if noise > 0 else points[keep]
    cols = None if colors is None else colors[keep]
    return voxel_downsample(pts, voxel, cols)
