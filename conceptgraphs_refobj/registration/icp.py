"""Coarse-to-fine point-to-plane ICP (Open3D): the observation is moved onto the reference."""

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
               stages: list[tuple[float, float]] | None = None, store=None):
    """Align `observed` onto `reference` from `init` (T_ref_obs); returns (T_ref_obs, o3d result).

    `reference_cache`: a dict keeping the reference's downsampled clouds between calls;
    `store`: where they persist (`cache.DiskCache`). `stages`: explicit (voxel, max distance)
    pairs instead of the coarse-to-fine schedule; voxel 0 means the full-resolution cloud."""
    T = np.asarray(init, dtype=np.float64).copy()
    result = None
    for vox, dist in (stages if stages is not None else icp_schedule(voxel_size, fine_voxel)):
        key = ("icp", round(vox, 6))
        if reference_cache is not None and key in reference_cache:
            ref_pcd = reference_cache[key]
        else:
            ref_pcd = reference_cloud(reference, vox, 2.5 * max(vox, dist / 2.0), store=store)
            if reference_cache is not None:
                reference_cache[key] = ref_pcd
        obs_pcd = make_cloud(observed, vox)
        if len(obs_pcd.points) < 3 or len(ref_pcd.points) < 3:
            continue
        result = reg.registration_icp(
            source=obs_pcd, target=ref_pcd, max_correspondence_distance=dist, init=T,
            estimation_method=reg.TransformationEstimationPointToPlane(),
            criteria=reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6,
                                                max_iteration=max_iteration),
        )
        T = np.asarray(result.transformation)
    return T, result
