"""The one registrar skeleton: what FPFH and PREDATOR share.

A registrar here only *finds correspondences* between the reference and the observation
(`_correspondences`); the skeleton does the rest the same way for every one of them:
validation of the shared settings, the RANSAC check of the correspondences (`ransac.py`),
the failure results, and the tail: coarse-to-fine ICP of the observation onto the reference,
inversion to `T_map_ref`, rounding.

Direction: internally the *observed* cloud is aligned onto the *reference* (every observed
point has a true counterpart on a complete model, while most of the model has none in a
partial observation); the result is inverted, so `register(reference, observed)` returns
`T_map_ref` like every registrar. Arguments are always reference first.

Gravity (`gravity`: off | auto | on): with the map's up (`up_map`, from its floor) and the
reference's up (`up_ref`, declared in refs.yaml) both known, `auto` registers with 4 degrees of
freedom: the 2-point RANSAC of `gravity.py` and an upright ICP (`geometry.point_to_plane_icp`
with `up`: yaw and translation only), so the placed model's up is exactly the map's; a pose
given as `init` is first stood upright. Then a final free (6-DoF) ICP from the upright pose is
kept when it leaves the model within `gravity_max_tilt` degrees of upright (0: never; the pose
stays exactly upright): two scans' verticals, and a fitted floor, differ by a degree or two, and
the free ICP takes up that difference once the 4-DoF search has found the placement. `auto`
without both axes, and `off` always, is the 6-DoF path. `on` refuses a pair without both axes (ValueError naming the missing one).

Storage: a registrar never opens a file. Its reference preprocessing may be kept in a
`store` (`cache.DiskCache`, or anything with `get`/`put`) that the caller injects
(`config.build_registrars` makes one from `cache_dir`); without one it is kept in memory only.
"""

from __future__ import annotations

import time
from functools import partial
from dataclasses import dataclass, field

import numpy as np

from ..geometry import points_digest, unit_vector
from .base import RegistrationResult
from .gravity import make_upright, ransac_upright
from .icp import refine_icp
from .ransac import ransac as run_ransac

GRAVITY_MODES = ("off", "auto", "on")


def gravity_mode(value) -> str:
    """A `gravity` setting as one of `GRAVITY_MODES` (YAML reads a bare off / on as a boolean)."""
    if isinstance(value, bool):
        value = "on" if value else "off"
    if value not in GRAVITY_MODES:
        raise ValueError(f"gravity must be one of {', '.join(GRAVITY_MODES)}, got {value!r}")
    return value


@dataclass
class Correspondences:
    """What a registrar's matching step hands to RANSAC."""

    observed: np.ndarray       # (N, 3) observed points the pairs index
    reference: object          # (M, 3) reference points, or a prepared `ransac.Target`
    pairs: np.ndarray          # (K, 2) [observed index, reference index]
    max_iteration: int         # RANSAC iterations for this set
    info: dict = field(default_factory=dict)


class CorrespondenceRegistrar:
    """Base of the registrars: `_correspondences(reference, observed, seed)` returns a
    `Correspondences`, or a string saying why there are none (a failed result)."""

    name = ""

    def _init_shared(self, voxel_size, ransac_distance_factor, ransac_max_iteration, ransac_confidence,
                     edge_length_threshold, icp_fine_voxel, icp_max_iteration, min_points, store,
                     gravity="off", gravity_max_tilt=5.0) -> None:
        if isinstance(voxel_size, (list, tuple)):
            raise TypeError(f"{type(self).__name__} takes one voxel_size; build one registrar per voxel size")
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        if not float(icp_fine_voxel) > 0:
            raise ValueError(f"icp_fine_voxel must be > 0, got {icp_fine_voxel}")
        if not 0 < ransac_confidence < 1:
            raise ValueError("ransac_confidence must be in (0, 1): 1.0 disables RANSAC's early stop")
        self.voxel_size = float(voxel_size)
        self.ransac_distance_factor = float(ransac_distance_factor)
        self.ransac_max_iteration = int(ransac_max_iteration)
        self.ransac_confidence = float(ransac_confidence)
        self.edge_length_threshold = float(edge_length_threshold)
        self._icp_fine_configured = float(icp_fine_voxel)
        self.icp_fine_voxel = min(self._icp_fine_configured, self.voxel_size)
        self.icp_max_iteration = int(icp_max_iteration)
        self.min_points = int(min_points)
        self.store = store
        self.gravity = gravity_mode(gravity)
        if not 0 <= gravity_max_tilt < 90:
            raise ValueError(f"gravity_max_tilt must be in [0, 90) degrees, got {gravity_max_tilt}")
        self.gravity_max_tilt = float(gravity_max_tilt)
        self._cache: dict[str, dict] = {}

    def with_voxel_size(self, voxel_size: float):
        """The same registrar at another voxel; in-memory caches are shared (keyed by voxel)."""
        clone = object.__new__(type(self))
        clone.__dict__.update(self.__dict__)
        clone.voxel_size = float(voxel_size)
        clone.icp_fine_voxel = min(self._icp_fine_configured, float(voxel_size))   # as if built at it
        return clone

    def __getstate__(self):
        """Pickled (for worker processes) without the in-memory caches."""
        return {**self.__dict__, "_cache": {}}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(voxel_size={self.voxel_size})"

    # -- hooks ----------------------------------------------------------------------
    def _correspondences(self, reference: np.ndarray, observed: np.ndarray, seed: int) -> Correspondences | str:
        raise NotImplementedError

    def _entry(self, reference: np.ndarray) -> dict | None:
        """This reference's in-memory cache entry (None: nothing is cached)."""
        return self._cache.setdefault(points_digest(reference), {})

    def _icp(self, reference: np.ndarray, observed: np.ndarray, T_ref_obs: np.ndarray, up=None):
        """Coarse-to-fine ICP of the observation onto the reference: (T_ref_obs, ICP result);
        `up` (the reference's up axis): the upright ICP (yaw and translation only)."""
        return refine_icp(reference, observed, T_ref_obs, self.voxel_size, self.icp_fine_voxel,
                          self.icp_max_iteration, reference_cache=self._entry(reference), store=self.store, up=up)

    def axes(self, up_map=None, up_ref=None) -> tuple[np.ndarray, np.ndarray] | None:
        """(map up, reference up) as unit vectors when this registration is 4-DoF, else None."""
        if self.gravity == "off":
            return None
        missing = [what for what, v in (("up_map (the map's up axis: the map has no floor)", up_map),
                                        ("up_ref (the reference's up axis: declare `up` in refs.yaml)", up_ref))
                   if v is None]
        if missing:
            if self.gravity == "on":
                raise ValueError(f"{type(self).__name__} with gravity 'on' registers with 4 degrees of freedom "
                                 f"and needs both up axes: {' and '.join(missing)} missing")
            return None
        return unit_vector(up_map, "up_map"), unit_vector(up_ref, "up_ref")

    # -- the shared flow --------------------------------------------------------------
    def failure(self, reason: str, t0: float) -> RegistrationResult:
        return RegistrationResult(np.eye(4), 0.0, float("inf"), False, time.perf_counter() - t0,
                                  self.name, self.voxel_size, {"reason": reason})

    def too_few_points(self) -> str:
        return f"fewer than {self.min_points} points at voxel {self.voxel_size:g} m"

    def register(self, reference: np.ndarray, observed: np.ndarray, *, init: np.ndarray | None = None,
                 seed: int = 0, up_map=None, up_ref=None) -> RegistrationResult:
        """Align `reference` to `observed`; `.transformation` is T_map_ref. With `init`
        (a T_map_ref guess) only the ICP tail runs. `up_map` / `up_ref`: the map's and the
        reference's up axes, when known (4-DoF with `gravity` auto or on; see the module)."""
        t0 = time.perf_counter()
        if len(observed) < max(self.min_points, 3) or len(reference) < max(self.min_points, 3):
            return self.failure(self.too_few_points(), t0)      # nothing to align (with or without init)
        axes = self.axes(up_map, up_ref)
        if init is None:
            found = self._correspondences(reference, observed, seed)
            if isinstance(found, str):
                return self.failure(found, t0)
            solve = run_ransac if axes is None else partial(ransac_upright, up_source=axes[0], up_target=axes[1])
            ransac = solve(found.observed, found.reference, found.pairs, self.ransac_distance_factor * self.voxel_size,
                           seed, max_iteration=found.max_iteration, confidence=self.ransac_confidence,
                           edge_similarity=self.edge_length_threshold)
            T_ref_obs = np.asarray(ransac.transformation)
            info = {"ransac_fitness": float(ransac.fitness), **found.info}
        else:
            T_ref_obs = np.linalg.inv(np.asarray(init, dtype=np.float64))
            if axes is not None:          # stood upright about the observation's centre
                T_ref_obs = make_upright(T_ref_obs, axes[0], axes[1], about=np.asarray(observed).mean(axis=0))
            info = {"ransac_fitness": float("nan")}
        T_ref_obs, icp = self._icp(reference, observed, T_ref_obs, up=None if axes is None else axes[1])
        if axes is not None:
            info["dof"] = 4
            if self.gravity_max_tilt > 0 and icp is not None:
                T_free, free = self._icp(reference, observed, T_ref_obs)
                # the tilt between the observation's up carried into the model frame and the model's up
                tilt = float(np.degrees(np.arccos(np.clip((T_free[:3, :3] @ axes[0]) @ axes[1], -1.0, 1.0))))
                info["free_icp_tilt"] = round(tilt, 3)
                if free is not None and tilt <= self.gravity_max_tilt:
                    T_ref_obs, icp = T_free, free
        fitness = float(icp.fitness) if icp is not None else 0.0
        rmse = float(icp.inlier_rmse) if icp is not None else float("inf")
        # the ICP is deterministic (geometry.point_to_plane_icp); rounding to 1e-10 keeps the
        # saved poses short and free of last-bit noise from the matrix inverse
        T_map_ref = np.round(np.linalg.inv(T_ref_obs), 10)
        return RegistrationResult(T_map_ref, fitness, rmse, icp is not None and fitness > 0,
                                  time.perf_counter() - t0, self.name, self.voxel_size, info)
