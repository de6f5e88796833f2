"""FPFH features (Open3D) + RANSAC global registration (`ransac.py`: Open3D's recipe, but
deterministic for a seed) + coarse-to-fine ICP (Open3D), on the shared skeleton
(`skeleton.py`: RANSAC check, ICP tail, failure results, reference-first arguments)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from ..geometry import points_digest
from .cache import cached
from .icp import refine_icp
from .ransac import Target
from .skeleton import CorrespondenceRegistrar, Correspondences

reg = o3d.pipelines.registration


class FPFHRegistrar(CorrespondenceRegistrar):
    """FPFH + RANSAC + ICP at one voxel size.

    Parameters are scale factors of `voxel_size` (Open3D's global-registration recipe):
    normals within `normal_radius_factor * voxel`, FPFH within `feature_radius_factor * voxel`,
    RANSAC inlier distance `ransac_distance_factor * voxel`. `cache: false` and
    `icp_mode: full` give the naive recipe (features recomputed on every attempt, one ICP on
    the full clouds). `store`: where reference features persist (injected; see `skeleton.py`).
    `gravity`: off | auto | on, 6-DoF or 4-DoF when both up axes are known, and
    `gravity_max_tilt`: the final free ICP's tilt bound (`skeleton.py`).
    """

    name = "fpfh"

    def __init__(self, voxel_size: float = 0.02, normal_radius_factor: float = 2.0,
                 feature_radius_factor: float = 5.0, max_nn_normal: int = 30,
                 max_nn_feature: int = 100, ransac_distance_factor: float = 1.5,
                 ransac_max_iteration: int = 30000, ransac_confidence: float = 0.999,
                 edge_length_threshold: float = 0.9, mutual_filter: bool = False,
                 icp_fine_voxel: float = 0.01, icp_max_iteration: int = 30,
                 min_points: int = 20, cache: bool = True, store=None,
                 icp_mode: str = "coarse_to_fine", gravity: str = "off", gravity_max_tilt: float = 5.0):
        self._init_shared(voxel_size, ransac_distance_factor, ransac_max_iteration, ransac_confidence,
                          edge_length_threshold, icp_fine_voxel, icp_max_iteration, min_points, store, gravity,
                          gravity_max_tilt)
        self.normal_radius_factor = normal_radius_factor
        self.feature_radius_factor = feature_radius_factor
        self.max_nn_normal = max_nn_normal
        self.max_nn_feature = max_nn_feature
        self.mutual_filter = bool(mutual_filter)
        if icp_mode not in ("coarse_to_fine", "full"):
            raise ValueError(f"icp_mode must be 'coarse_to_fine' or 'full', got '{icp_mode}'")
        self.icp_mode = icp_mode
        self.cache = bool(cache)
        if not self.cache:
            self.store = None           # the naive recipe keeps nothing, in memory or on disk
        self._observed: dict = {}

    def __getstate__(self):
        return {**super().__getstate__(), "_observed": {}}

    def _params(self) -> dict:
        return {"voxel": round(self.voxel_size, 6), "normal_radius_factor": self.normal_radius_factor,
                "feature_radius_factor": self.feature_radius_factor, "max_nn_normal": self.max_nn_normal,
                "max_nn_feature": self.max_nn_feature}

    # -- features -----------------------------------------------------------------
    def _features(self, points: np.ndarray):
        v = self.voxel_size
        pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_size=v)
        pcd.estimate_normals(search_param=o3d.geometry.KDTreeSearchParamHybrid(
            radius=self.normal_radius_factor * v, max_nn=self.max_nn_normal))
        fpfh = reg.compute_fpfh_feature(input=pcd, search_param=o3d.geometry.KDTreeSearchParamHybrid(
            radius=self.feature_radius_factor * v, max_nn=self.max_nn_feature))
        return pcd, fpfh

    def _reference_features(self, points: np.ndarray):
        """FPFH of the reference at this voxel: from the store when it holds them, else computed (and stored)."""
        def compute():
            pcd, feat = self._features(points)
            return {"points": np.asarray(pcd.points), "normals": np.asarray(pcd.normals),
                    "features": np.asarray(feat.data)}

        if self.store is None:
            return self._features(points)
        arrays = cached(self.store, points, "fpfh", self._params(), compute,
                        required=("points", "normals", "features"))
        pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(arrays["points"]))
        pcd.normals = o3d.utility.Vector3dVector(arrays["normals"])
        feat = reg.Feature()
        feat.data = arrays["features"]
        return pcd, feat

    def _entry(self, reference: np.ndarray) -> dict | None:
        return super()._entry(reference) if self.cache else None

    def _reference(self, points: np.ndarray):
        """(entry, key) of the reference's FPFH at this voxel, computed once (with `cache: false`,
        as in a naive implementation, recomputed on every attempt)."""
        fkey = ("fpfh", round(self.voxel_size, 6), self.normal_radius_factor, self.feature_radius_factor)
        entry = self._entry(points)
        if entry is None:
            return {fkey: self._features(points)}, fkey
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

    # -- the skeleton's hooks --------------------------------------------------------
    def _correspondences(self, reference, observed, seed):
        entry, fkey = self._reference(reference)
        ref_pcd, ref_fpfh = entry[fkey]
        obs_pcd, obs_fpfh = self._observed_features(observed)
        if len(obs_pcd.points) < self.min_points or len(ref_pcd.points) < self.min_points:
            return self.too_few_points()
        prepared = self._ransac_target(entry, fkey, ref_pcd, ref_fpfh, self.ransac_distance_factor * self.voxel_size)
        pairs = prepared.correspondences(np.asarray(obs_fpfh.data).T, mutual=self.mutual_filter)
        return Correspondences(np.asarray(obs_pcd.points), prepared, pairs, self.ransac_max_iteration)

    def _icp(self, reference, observed, T_ref_obs, up=None):
        if self.icp_mode == "full":   # one ICP on the full-resolution clouds (the naive recipe)
            return refine_icp(reference, observed, T_ref_obs, self.voxel_size, 0.0, self.icp_max_iteration,
                              stages=[(0.0, self.ransac_distance_factor * self.voxel_size)], up=up)
        return super()._icp(reference, observed, T_ref_obs, up=up)
