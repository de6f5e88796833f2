"""A plain FPFH pipeline, the anchor row of `bench/scannet_scenes.py`: what Open3D's textbook
recipe does on the same cases, with none of the stage's rules.

For each reference: the candidates are the map's objects whose class name is the reference's
label or its class; for each candidate, three voxel sizes relative to the reference's size and
three seeds each: FPFH features, `registration_ransac_based_on_feature_matching`, then
point-to-plane ICP. The hypothesis with the best fitness (the share of the observed points
within 1.5 x the smallest voxel of the placed model, so that fitnesses at different voxels
compare) over all candidates is placed. No rejection rule, no assignment: two references may
land on one object.

Deterministic: Open3D's random generator is seeded before every RANSAC and Open3D runs on
one thread meanwhile (its threads share one generator), so two runs place the same poses.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import open3d as o3d

REG = o3d.pipelines.registration
VOXEL_FRACTIONS = (0.02, 0.035, 0.05)     # of the reference's largest bounding-box side
SEEDS = (0, 1, 2)


@contextmanager
def one_open3d_thread():
    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)


def _cloud(points: np.ndarray, voxel: float):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    pcd = pcd.voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    fpfh = REG.compute_fpfh_feature(pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return pcd, fpfh


def register(reference: np.ndarray, observed: np.ndarray, voxel: float, seed: int):
    """FPFH + RANSAC, then point-to-plane ICP of the reference onto the observation: T_map_ref."""
    src, fs = _cloud(reference, voxel)
    dst, fd = _cloud(observed, voxel)
    if len(src.points) < 3 or len(dst.points) < 3:
        return None
    o3d.utility.random.seed(seed)
    coarse = REG.registration_ransac_based_on_feature_matching(
        src, dst, fs, fd, True, 1.5 * voxel, REG.TransformationEstimationPointToPoint(False), 3,
        [REG.CorrespondenceCheckerBasedOnEdgeLength(0.9), REG.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        REG.RANSACConvergenceCriteria(100000, 0.999))
    fine = REG.registration_icp(src, dst, 1.5 * voxel, coarse.transformation, REG.TransformationEstimationPointToPlane())
    return np.asarray(fine.transformation)


def fitness(reference: np.ndarray, observed: np.ndarray, T_map_ref: np.ndarray, distance: float) -> float:
    """The share of the observed points within `distance` of the placed reference."""
    model = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reference @ T_map_ref[:3, :3].T + T_map_ref[:3, 3]))
    obs = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(observed, float)))
    return float((np.asarray(obs.compute_point_cloud_distance(model)) <= distance).mean())


def place(objects, references, classes: dict[str, str]) -> dict:
    """A refine-like record (`placements`; `rejected` empty: nothing is refused) for the map's `objects` (SceneObjects) and
    `references`; `classes`: reference id -> its class name."""
    placements = []
    with one_open3d_thread():
        for ref in references:
            names = {ref.label.strip().lower(), classes.get(ref.id, "").strip().lower()} - {""}
            cands = [o for o in objects if not o.is_background and o.usable and len(o.points) >= 3
                     and o.class_name.strip().lower() in names]
            size = float(np.max(ref.points.max(0) - ref.points.min(0)))
            voxels = [f * size for f in VOXEL_FRACTIONS]
            best = None
            for obj in cands:
                for voxel in voxels:
                    for seed in SEEDS:
                        T = register(ref.points, obj.points, voxel, seed)
                        if T is None:
                            continue
                        fit = fitness(ref.points, obj.points, T, 1.5 * voxels[0])
                        if best is None or fit > best[0]:
                            best = (fit, obj.index, T, voxel, seed)
            if best is None:
                continue                       # missed: no object of its class
            fit, index, T, voxel, seed = best
            placements.append({"ref_id": ref.id, "object_index": int(index), "T_map_ref": np.round(T, 9).tolist(),
                               "fitness": fit, "voxel_size": voxel, "seed": seed,
                               "attempts": len(cands) * len(voxels) * len(SEEDS)})
    return {"placements": placements, "rejected": []}


def place_case(folder) -> dict:
    """`place` on a bench case folder (`map.pkl.gz`, `refs/`, `case.json` for the classes)."""
    import json
    from pathlib import Path

    from conceptgraphs_refobj.io.mapfile import load_map
    from conceptgraphs_refobj.io.references import load_library

    folder = Path(folder)
    info = json.loads((folder / "case.json").read_text())
    classes = {r["id"]: r["nyu40"] for r in info["references"]}
    return place(load_map(folder / "map.pkl.gz").scene_objects(), load_library(folder / "refs", seed=0), classes)
