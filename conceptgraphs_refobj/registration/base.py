"""The registrar interface, its result type and the one scorer every registrar is judged by.

Frames: a registrar aligns the *reference* cloud (the model, in its own frame) to the
*observed* cloud (the map object, in the map frame) and returns ``T_map_ref``:
``p_map = T[:3,:3] @ p_ref + T[:3,3]``. Every function here takes the reference first.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Protocol, runtime_checkable

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import point_spacing, points_digest


@dataclass(frozen=True)
class RegistrationResult:
    """Outcome of one registration attempt (mirrors Open3D's RegistrationResult).

    transformation: T_map_ref, 4x4.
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
    """Registration without global state: it reads only the weights path it is given (a learned
    registrar) and writes nothing itself (an injected `store` may persist reference
    preprocessing); `seed` fixes every random step. Reference first."""

    name: str
    voxel_size: float

    def register(self, reference: np.ndarray, observed: np.ndarray, *, init: np.ndarray | None = None,
                 seed: int = 0, up_map: np.ndarray | None = None,
                 up_ref: np.ndarray | None = None) -> RegistrationResult: ...

    def with_voxel_size(self, voxel_size: float) -> "Registrar": ...


class Tolerances(NamedTuple):
    """The distances (m) one pair is scored at."""

    fit: float        # an observed point within this of the model surface is an inlier (fitness)
    coverage: float   # a model point within this of an observed point is covered (coverage)
    loose: float      # quality kernel width: how far an approximate model may sit from the real surface


@dataclass(frozen=True)
class Score:
    """Shared-scale quality of a placement (every field: higher is better, except the distances).

    fitness: fraction of *observed* points within `Tolerances.fit` of the placed
        reference's surface, in [0, 1] ("the observed part is explained by the model").
    coverage: fraction of the placed reference within `Tolerances.coverage` of an
        observed point (how much of the model the observation supports).
    inlier_rmse: RMS distance of the observed inliers, metres.
    quality: mean over observed points of max(0, 1 - (e / loose)^2), e the distance to the
        model surface, in [0, 1]: graded, so a catalogue look-alike a few cm off the real
        surface still scores well while a wrong pose, which leaves parts unexplained, does not.
    median: median distance of the observed points to the model surface, metres.
    """

    fitness: float
    inlier_rmse: float
    coverage: float
    threshold: float
    quality: float = 0.0
    median: float = float("inf")


def estimate_normals(points: np.ndarray, spacing: float) -> np.ndarray:
    """Unit normals (sign arbitrary) from local PCA over ~4 spacings (Open3D)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(search_param=o3d.geometry.KDTreeSearchParamHybrid(radius=max(4 * spacing, 1e-3), max_nn=30))
    return np.asarray(pcd.normals)


class Scorer:
    """One scale for every registrar: distances from observed points to the placed model *surface*.

    The model is a sampled point set; its surface near a sample q is approximated by
    q's tangent plane. An observed point p whose nearest model sample is q lies

        dist(p) = sqrt( (n_q . (p - q))^2 + max(0, |tangential offset| - spacing_ref)^2 )

    from the surface, so a sparse model sampling does not lower the fitness of a
    perfect fit. p is an inlier when dist(p) <= d_fit with

        d_fit = clip(distance_factor * spacing_obs / 2, min_distance, max_distance)

    (half the observed voxel is how far a voxel centroid may sit off the surface;
    `min_distance` is the allowance for sensor noise and map misalignment).
    Coverage (model -> observation) uses plain nearest-neighbour distances with
    d_cov = clip(distance_factor * max(spacing_ref, spacing_obs), min_distance, max_distance).
    """

    def __init__(self, distance_factor: float = 2.0, min_distance: float = 0.015,
                 max_distance: float = 0.1, coverage_points: int = 8000, store=None,
                 loose_fraction: float = 0.05, loose_max: float = 0.15):
        if not 0 < min_distance <= max_distance:
            raise ValueError("scorer needs 0 < min_distance <= max_distance")
        if loose_fraction < 0 or loose_max <= 0:
            raise ValueError("scorer needs loose_fraction >= 0 and loose_max > 0")
        self.store = store           # where the reference's normals persist (injected; None: memory only)
        self.distance_factor = float(distance_factor)
        self.min_distance = float(min_distance)
        self.max_distance = float(max_distance)
        self.coverage_points = int(coverage_points)
        self.loose_fraction = float(loose_fraction)
        self.loose_max = float(loose_max)
        self._model_cache: dict[str, _Model] = {}

    def __getstate__(self):
        """Pickled (for worker processes) without the per-reference cache."""
        return {**self.__dict__, "_model_cache": {}}

    def _clip(self, value: float) -> float:
        return float(np.clip(value, self.min_distance, self.max_distance))

    def _model(self, reference: np.ndarray) -> "_Model":
        key = points_digest(reference)
        if key not in self._model_cache:
            from .cache import cached

            spacing = point_spacing(reference)

            def normals() -> np.ndarray:      # only a score needs them (not a pair's tolerances or bound)
                def compute():
                    return {"spacing": np.array(spacing), "normals": estimate_normals(reference, spacing)}

                return cached(self.store, reference, "scorer", {"normals_radius": "4 spacing", "max_nn": 30}, compute,
                              required=("spacing", "normals"))["normals"]

            rng = np.random.default_rng(0)
            sub = reference if len(reference) <= self.coverage_points else \
                reference[np.sort(rng.choice(len(reference), self.coverage_points, replace=False))]
            from ..geometry import pca_extents

            self._model_cache[key] = _Model(spacing, cKDTree(reference), sub, float(pca_extents(reference)[0]),
                                            cKDTree(sub), normals)
        return self._model_cache[key]

    def model_tree(self, reference: np.ndarray) -> cKDTree:
        """The KD-tree over the reference's points (its own frame), built once per reference."""
        return self._model(reference).tree

    def model_sample_tree(self, reference: np.ndarray) -> cKDTree:
        """The KD-tree over `model_sample(reference)`, built once per reference."""
        return self._model(reference).sample_tree

    def model_sample(self, reference: np.ndarray) -> np.ndarray:
        """The fixed subset of at most `coverage_points` model points (coverage, context checks)."""
        return self._model(reference).coverage_sample

    def model_extent(self, reference: np.ndarray) -> float:
        """The reference's largest principal extent, metres."""
        return self._model(reference).extent

    def threshold(self, reference: np.ndarray, observed: np.ndarray) -> Tolerances:
        """The distances this pair is scored at: fitness and coverage from the point spacings,
        the loose tolerance from the reference's size (`loose_fraction` of its largest extent,
        between the fitness distance and `loose_max`)."""
        model = self._model(reference)
        s_obs, s_ref = point_spacing(observed), model.spacing
        fit = self._clip(self.distance_factor * 0.5 * s_obs)
        loose = float(np.clip(self.loose_fraction * model.extent, fit, max(fit, self.loose_max)))
        return Tolerances(fit, self._clip(self.distance_factor * max(s_ref, s_obs)), loose)

    def score(self, reference: np.ndarray, observed: np.ndarray, T_map_ref: np.ndarray,
              threshold: Tolerances | None = None) -> Score:
        """Computed in the reference's frame (the observation is moved, not the model), so the
        model's KD-tree and normals are built once per reference. Coverage is estimated on a
        fixed random subset of `coverage_points` model points."""
        tol = self.threshold(reference, observed) if threshold is None else Tolerances(*threshold)
        d_fit, d_cov, loose = tol
        model = self._model(reference)
        s_ref = model.spacing
        T = np.asarray(T_map_ref, dtype=np.float64)
        obs_ref = (observed - T[:3, 3]) @ T[:3, :3]          # R^T (p - t): observed in the model frame
        reach = max(d_fit, loose) + 2.0 * s_ref
        d_nn, idx = model.tree.query(obs_ref, k=1, distance_upper_bound=reach)
        near = np.isfinite(d_nn)
        dist = np.full(len(observed), np.inf)
        if near.any():
            q = idx[near]
            delta = obs_ref[near] - reference[q]
            normal_off = np.abs(np.einsum("ij,ij->i", delta, model.normals[q]))
            tangential = np.sqrt(np.maximum(d_nn[near] ** 2 - normal_off ** 2, 0.0))
            dist[near] = np.sqrt(normal_off ** 2 + np.maximum(tangential - s_ref, 0.0) ** 2)
        inl = dist <= d_fit
        fitness = float(inl.mean()) if len(observed) else 0.0
        rmse = float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float("inf")
        quality = float(np.mean(np.maximum(0.0, 1.0 - (dist / loose) ** 2))) if len(observed) and loose > 0 else 0.0
        median = float(np.median(dist)) if len(observed) else float("inf")
        if len(observed):
            d_ref, _ = cKDTree(obs_ref).query(model.coverage_sample, k=1, distance_upper_bound=d_cov)
            coverage = float(np.isfinite(d_ref).mean())
        else:
            coverage = 0.0
        return Score(fitness, rmse, coverage, d_fit, quality, median)


@dataclass
class _Model:
    """What the scorer knows of one reference; its normals are estimated on first use."""
    spacing: float
    tree: cKDTree
    coverage_sample: np.ndarray
    extent: float
    sample_tree: cKDTree            # over coverage_sample
    _normals: "Callable[[], np.ndarray] | np.ndarray"

    @property
    def normals(self) -> np.ndarray:
        if callable(self._normals):
            self._normals = self._normals()
        return self._normals
