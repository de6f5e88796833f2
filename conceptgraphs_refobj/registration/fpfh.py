"""FPFH features (Open3D) + RANSAC global registration (`ransac.py`: Open3D's recipe, but
deterministic for a seed) + coarse-to-fine ICP (Open3D).

Internally the *observed* cloud is aligned onto the *reference*: every observed
point has a true counterpart on a complete model, while most of the model has
none in a partial observation. The result is inverted so that the interface
returns T_target_source = T_map_ref like every registrar.
"""

from __future__ import annotations

import time

import numpy as np
import open3d as o3d

from ..geometry import points_digest
from .base import RegistrationResult
from .icp import refine_icp
from .ransac import Target
from .ransac import ransac as run_ransac

reg = o3d.pipelines.registration


class FPFHRegistrar:
    """FPFH + RANSAC + ICP at one voxel size.

    Parameters are scale factors of `voxel_size` (Open3D's global-registration recipe):
    normals within `normal_radius_factor * voxel`, FPFH within `feature_radius_factor * voxel`,
    RANSAC inlier distance `ransac_distance_factor * voxel`.
    """

    name = "fpfh"

    def __init__(self, voxel_size: float = 0.02, normal_radius_factor: float = 2.0,
                 feature_radius_factor: float = 5.0, max_nn_normal: int = 30,
                 max_nn_feature: int = 100, ransac_distance_factor: float = 1.5,
                 ransac_max_iteration: int = 30000, ransac_confidence: float = 0.999,
                 edge_length_threshold: float = 0.9, mutual_filter: bool = False,
                 icp_fine_voxel: float = 0.01, icp_max_iteration: int = 30,
                 min_points: int = 20, cache: bool = True, cache_dir: str | None = None,
                 icp_mode: str = "coarse_to_fine"):
        if isinstance(voxel_size, (list, tuple)):
            raise TypeError("FPFHRegistrar takes one voxel_size; build one registrar per voxel size")
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        if not 0 < ransac_confidence < 1:
            raise ValueError("ransac_confidence must be in (0, 1): 1.0 disables RANSAC's early stop")
        self.voxel_size = float(voxel_size)
        self.normal_radius_factor = normal_radius_factor
        self.feature_radius_factor = feature_radius_factor
        self.max_nn_normal = max_nn_normal
        self.max_nn_feature = max_nn_feature
        self.ransac_distance_factor = ransac_distance_factor
        self.ransac_max_iteration = int(ransac_max_iteration)
        self.ransac_confidence = float(ransac_confidence)
        self.edge_length_threshold = edge_length_threshold
        self.mutual_filter = bool(mutual_filter)
        self.icp_fine_voxel = min(float(icp_fine_voxel), self.voxel_size)
        self.icp_max_iteration = int(icp_max_iteration)
        self.min_points = int(min_points)
        if icp_mode not in ("coarse_to_fine", "full"):
            raise ValueError(f"icp_mode must be 'coarse_to_fine' or 'full', got '{icp_mode}'")
        self.icp_mode = icp_mode
        self.cache = bool(cache)
        self.cache_dir = cache_dir
        self._disk = None
        self._cache: dict[str, dict] = {}
        self._observed: dict = {}

    def with_voxel_size(self, voxel_size: float) -> "FPFHRegistrar":
        clone = object.__new__(FPFHRegistrar)
        clone.__dict__.update(self.__dict__)
        clone.voxel_size = float(voxel_size)
        clone.icp_fine_voxel = min(self.icp_fine_voxel, float(voxel_size))
        clone._cache = self._cache  # features are keyed by voxel, sharing is safe
        clone._observed = self._observed
        return clone

    def __getstate__(self):
        """Pickled (for worker processes) without the in-memory caches."""
        state = dict(self.__dict__)
        state["_cache"], state["_observed"], state["_disk"] = {}, {}, None
        return state

    def _params(self) -> dict:
        return {"voxel": round(self.voxel_size, 6), "normal_radius_factor": self.normal_radius_factor,
                "feature_radius_factor": self.feature_radius_factor, "max_nn_normal": self.max_nn_normal,
                "max_nn_feature": self.max_nn_feature}

    def __repr__(self) -> str:
        return f"FPFHRegistrar(voxel_size={self.voxel_size})"

    # -- features -----------------------------------------------------------------
    def _features(self, points: np.ndarray):
        v = self.voxel_size
        pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_size=v)
        pcd.estimate_normals(search_param=o3d.geometry.KDTreeSearchParamHybrid(
            radius=self.normal_radius_factor * v, max_nn=self.max_nn_normal))
        fpfh = reg.compute_fpfh_feature(input=pcd, search_param=o3d.geometry.KDTreeSearchParamHybrid(
            radius=self.feature_radius_factor * v, max_nn=self.max_nn_feature))
        return pcd, fpfh

    def _disk_cache(self):
        if self.cache_dir and self._disk is None:
            from .cache import DiskCache

            self._disk = DiskCache(self.cache_dir)
        return self._disk

    def _reference_features(self, points: np.ndarray):
        """FPFH of the reference at this voxel: from disk when cached there, else computed (and stored)."""
        disk = self._disk_cache() if self.cache else None
        if disk is None:
            return self._features(points)
        from .cache import cache_key

        key = cache_key(points, "fpfh", self._params())
        hit = disk.get(key, "fpfh", ("points", "normals", "features"))
        if hit is not None:
            pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(hit["points"]))
            pcd.normals = o3d.utility.Vector3dVector(hit["normals"])
            feat = reg.Feature()
            feat.data = hit["features"]
            return pcd, feat
        pcd, feat = self._features(points)
        disk.put(key, "fpfh", {"points": np.asarray(pcd.points), "normals": np.asarray(pcd.normals),
                               "features": np.asarray(feat.data)})
        return pcd, feat

    def _reference_entry(self, points: np.ndarray) -> dict:
        """Per-reference cache: FPFH at this voxel and ICP clouds, computed once
        (with `cache: false`, as in a naive implementation, recomputed on every attempt)."""
        fkey = ("fpfh", round(self.voxel_size, 6), self.normal_radius_factor, self.feature_radius_factor)
        if not self.cache:
            return {fkey: self._features(points)}, fkey
        entry = self._cache.setdefault(points_digest(points), {})
        if fkey not in entry:
            entry[fkey] = self._reference_features(points)
        return entry, fkey

    def _observed_features(self, points: np.ndarray):
        """The observation's FPFH, reused by the retries at one voxel (the last few kept)."""
        if not self.cache:
            return self._features(points)
        key = (points_digest(points), round(self.voxel_size, 6))
        if key not in self._observed:
            if len(self._observed) >= 8:
                self._observed.pop(next(iter(self._observed)))
            self._observed[key] = self._features(points)
        return self._observed[key]

    @staticmethod
    def _ransac_target(entry: dict, fkey, ref_pcd, ref_fpfh, dist: float) -> Target:
        """The reference's RANSAC side (KD-trees, distance field), built once per voxel."""
        key = ("ransac", fkey, round(dist, 9))
        if key not in entry:
            entry[key] = Target(np.asarray(ref_pcd.points), dist, np.asarray(ref_fpfh.data).T)
        return entry[key]

    # -- registration ---------------------------------------------------------------
    def register(self, source: np.ndarray, target: np.ndarray, *, init: np.ndarray | None = None,
                 seed: int = 0) -> RegistrationResult:
        """Align `source` (reference) to `target` (observed); returns T_target_source."""
        t0 = time.perf_counter()
        v = self.voxel_size
        entry, fkey = self._reference_entry(source)
        ref_pcd, ref_fpfh = entry[fkey]
        if init is None:
            obs_pcd, obs_fpfh = self._observed_features(target)
            if len(obs_pcd.points) < self.min_points or len(ref_pcd.points) < self.min_points:
                return RegistrationResult(np.eye(4), 0.0, float("inf"), False, time.perf_counter() - t0,
                                          self.name, v, {"reason": f"fewer than {self.min_points} points at voxel {v:g} m"})
            dist = self.ransac_distance_factor * v
            prepared = self._ransac_target(entry, fkey, ref_pcd, ref_fpfh, dist)
            corr = prepared.correspondences(np.asarray(obs_fpfh.data).T, mutual=self.mutual_filter)
            ransac = run_ransac(np.asarray(obs_pcd.points), prepared, corr, dist, seed,
                                max_iteration=self.ransac_max_iteration, confidence=self.ransac_confidence,
                                edge_similarity=self.edge_length_threshold)
            T_ref_obs = np.asarray(ransac.transformation)
            ransac_fitness = float(ransac.fitness)
        else:
            T_ref_obs = np.linalg.inv(np.asarray(init, dtype=np.float64))
            ransac_fitness = float("nan")
        if self.icp_mode == "full":   # one ICP on the full-resolution clouds (the naive recipe)
            T_ref_obs, icp = refine_icp(target, source, T_ref_obs, v, 0.0, self.icp_max_iteration,
                                        fixed_cache=None, stages=[(0.0, self.ransac_distance_factor * v)])
        else:
            T_ref_obs, icp = refine_icp(target, source, T_ref_obs, v, self.icp_fine_voxel,
                                        self.icp_max_iteration, fixed_cache=entry if self.cache else None,
                                        disk=self._disk_cache() if self.cache else None)
        fitness = float(icp.fitness) if icp is not None else 0.0
        rmse = float(icp.inlier_rmse) if icp is not None else float("inf")
        # Open3D's OpenMP reductions differ run to run in the last bit (~1e-16); rounding
        # to 1e-10 makes reruns of one config bit-identical without any loss that matters.
        T_target_source = np.round(np.linalg.inv(T_ref_obs), 10)
        return RegistrationResult(T_target_source, fitness, rmse, icp is not None and fitness > 0,
                                  time.perf_counter() - t0, self.name, v,
                                  {"ransac_fitness": ransac_fitness})
