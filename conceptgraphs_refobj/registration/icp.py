"""Coarse-to-fine point-to-plane ICP: the observation is moved onto the reference.

Open3D prepares the clouds (voxel downsampling, normals); the ICP itself is
`geometry.point_to_plane_icp`, deterministic bit for bit (Open3D's `registration_icp` is not:
its parallel sums change order run to run, and one configuration gave different maps)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

reg = o3d.pipelines.registration


def make_cloud(points: np.ndarray, voxel: float, normals_radius: float | None = None,
               max_nn: int = 30) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(points))
    if voxel > 0:
        pcd = pcd.voxel_down_sample(voxel_size=voxel)
    if normals_radius:
        pcd.estimate_normals(search_param=o3d.geometry.KDTreeSearchParamHybrid(radius=normals_radius, max_nn=max_nn))
    return pcd


def icp_schedule(voxel_size: float, fine_voxel: float) -> list[tuple[float, float]]:
    """(downsample voxel, max correspondence distance) per stage, coarse to fine."""
    if not fine_voxel > 0 or not voxel_size > 0:
        raise ValueError(f"ICP voxels must be > 0, got {voxel_size} and a fine voxel of {fine_voxel}")
    stages = [(voxel_size, 2.0 * voxel_size)]
    v = voxel_size / 2.0
    while v > fine_voxel * 1.01:
        stages.append((v, 2.0 * v))
        v /= 2.0
    stages.append((fine_voxel, 2.0 * fine_voxel))
    return stages


def reference_cloud(points: np.ndarray, voxel: float, normals_radius: float, store=None) -> o3d.geometry.PointCloud:
    """The reference side of an ICP stage (downsampled, with normals), memoised in `store` when given."""
    from .cache import cached

    def compute():
        pcd = make_cloud(points, voxel, normals_radius=normals_radius)
        return {"points": np.asarray(pcd.points), "normals": np.asarray(pcd.normals)}

    arrays = cached(store, points, "icp", {"voxel": round(voxel, 6), "normals_radius": round(normals_radius, 6),
                                          "max_nn": 30}, compute, required=("points", "normals"))
    pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(arrays["points"]))
    pcd.normals = o3d.utility.Vector3dVector(arrays["normals"])
    return pcd


def refine_icp(reference: np.ndarray, observed: np.ndarray, init: np.ndarray, voxel_size: float,
               fine_voxel: float, max_iteration: int = 30, reference_cache: dict | None = None,
               stages: list[tuple[float, float]] | None = None, store=None, up=None):
    """Align `observed` onto `reference` from `init` (T_ref_obs); returns (T_ref_obs, o3d result).

    `reference_cache`: a dict keeping the reference's downsampled clouds between calls;
    `store`: where they persist (`cache.DiskCache`). `stages`: explicit (voxel, max distance)
    pairs instead of the coarse-to-fine schedule; voxel 0 means the full-resolution cloud.
    `up` (the reference's up axis; `init` must map the observation's up onto it): the upright
    ICP, yaw about `up` and translation only."""
    from scipy.spatial import cKDTree

    from ..geometry import point_to_plane_icp

    T = np.asarray(init, dtype=np.float64).copy()
    result = None
    for vox, dist in (stages if stages is not None else icp_schedule(voxel_size, fine_voxel)):
        key = ("icp", round(vox, 6))
        if reference_cache is not None and key in reference_cache:
            ref_pts, ref_nrm, tree = reference_cache[key]
        else:
            ref_pcd = reference_cloud(reference, vox, 2.5 * max(vox, dist / 2.0), store=store)
            ref_pts, ref_nrm = np.asarray(ref_pcd.points), np.asarray(ref_pcd.normals)
            tree = cKDTree(ref_pts)
            if reference_cache is not None:
                reference_cache[key] = (ref_pts, ref_nrm, tree)
        obs = np.asarray(make_cloud(observed, vox).points) if vox > 0 else np.asarray(observed, dtype=np.float64)
        if len(obs) < 3 or len(ref_pts) < 3:
            continue
        result = point_to_plane_icp(obs, ref_pts, ref_nrm, T, dist, max_iteration, tree=tree, up=up)
        T = result.transformation
    return T, result
