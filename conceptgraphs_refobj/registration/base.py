"""The registrar interface, its result type and the one scorer every registrar is judged by.

Frames: a registrar aligns a *source* cloud (the reference model, in its own
frame) to a *target* cloud (the observed map object, in the map frame) and
returns ``T_target_source`` (= ``T_map_ref``): ``p_map = T[:3,:3] @ p_ref + T[:3,3]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import point_spacing, transform_points


@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of one registration attempt (mirrors Open3D's RegistrationResult).

    transformation: T_target_source, 4x4.
    fitness: in [0, 1], higher is better; as reported by the registrar itself
        (the stage re-scores every result with `Scorer` before deciding).
    inlier_rmse: metres, over inlier correspondences; lower is better.
    """

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    converged: bool
    runtime_s: float
    registrar: str = ""
    voxel_size: float = 0.0
    info: dict = field(default_factory=dict)


@runtime_checkable
class Registrar(Protocol):
    """Pure registration: no file I/O, no global state; `seed` fixes every random step."""

    name: str
    voxel_size: float

    def register(self, source: np.ndarray, target: np.ndarray, *, init: np.ndarray | None = None,
                 seed: int = 0) -> RegistrationResult: ...

    def with_voxel_size(self, voxel_size: float) -> "Registrar": ...


@dataclass(frozen=True)
class Score:
    """Shared-scale quality of a placement.

    fitness: fraction of *observed* points that lie within `threshold` of the
        placed reference, in [0, 1], higher is better ("the observed part is
        explained by the model").
    coverage: fraction of the placed reference lying within `threshold` of an
        observed point (how much of the model the observation supports).
    inlier_rmse: RMS distance of the observed inliers, metres.
    """

    fitness: float
    inlier_rmse: float
    coverage: float
    threshold: float


class Scorer:
    """One scale for every registrar: distance threshold scaled to both clouds' point spacing.

    threshold = max(distance_factor * max(spacing_observed, spacing_reference), min_distance)
    """

    def __init__(self, distance_factor: float = 2.0, min_distance: float = 0.01,
                 max_distance: float = 0.1):
        self.distance_factor = float(distance_factor)
        self.min_distance = float(min_distance)
        self.max_distance = float(max_distance)

    def threshold(self, observed: np.ndarray, reference: np.ndarray) -> float:
        spacing = max(point_spacing(observed), point_spacing(reference))
        return float(np.clip(self.distance_factor * spacing, self.min_distance, self.max_distance))

    def score(self, observed: np.ndarray, reference: np.ndarray, T_map_ref: np.ndarray,
              threshold: float | None = None, placed: np.ndarray | None = None) -> Score:
        placed = transform_points(T_map_ref, reference) if placed is None else placed
        thr = self.threshold(observed, reference) if threshold is None else float(threshold)
        d_obs, _ = cKDTree(placed).query(observed, k=1, distance_upper_bound=thr)
        inl = np.isfinite(d_obs)
        fitness = float(inl.mean()) if len(observed) else 0.0
        rmse = float(np.sqrt(np.mean(d_obs[inl] ** 2))) if inl.any() else float("inf")
        d_ref, _ = cKDTree(observed).query(placed, k=1, distance_upper_bound=thr)
        coverage = float(np.isfinite(d_ref).mean()) if len(placed) else 0.0
        return Score(fitness, rmse, coverage, thr)
