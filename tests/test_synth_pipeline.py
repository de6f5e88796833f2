"""Synthetic Replica-layout scenes, the renderer, reference extraction and the embedded mapper."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import open3d as o3d
import pytest
import yaml

from conceptgraphs_refobj.errors import InputError
from conceptgraphs_refobj.evaluate import evaluate_map
from conceptgraphs_refobj.io.gt import load_gt
from conceptgraphs_refobj.io.references import load_library
from conceptgraphs_refobj.io.replica import load_replica_sequence
from conceptgraphs_refobj.map import build_map
from conceptgraphs_refobj.domain import Camera
from conceptgraphs_refobj.synth.render import Renderer
from conceptgraphs_refobj.synth.replica import extract_references, write_sequence
from conceptgraphs_refobj.synth.scene import build_scene, semantic_mesh

FURNITURE = {"chair", "table", "sofa", "bed", "cabinet", "shelf", "stool", "lamp"}
CLUTTER = {"book", "cup", "plant", "box"}


@pytest.mark.parametrize("name", ["room0_like", "room2_like"])
def test_scene_content(name):
    sc = build_scene(name)
    classes = {i.class_name for i in sc.instances}
    assert FURNITURE <= classes and CLUTTER <= classes and {"wall", "floor", "ceiling", "door", "window"} <= classes
    chair_models = [i.model for i in sc.instances if i.class_name == "chair"]
    assert len(chair_models) > len(set(chair_models)) >= 2, "identical chairs and a different chair"


def test_replica_camera_and_render_geometry():
    cam = Camera()
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.depth_scale) == (1200, 680, 600, 600, 599.5, 339.5, 6553.5)
    sc = build_scene("room0_like")
    v, f, ids, c = semantic_mesh(sc)
    r = Renderer(v, f, ids, c)
    small = cam.scaled(0.2)
    pose = sc.trajectory(10)[3]
    depth, obj, rgb = r.render(small, pose)
    assert depth.shape == (small.height, small.width) and rgb.shape == (small.height, small.width, 3)
    vv, uu = np.nonzero(depth > 0)
    z = depth[vv, uu]
    pts = np.c_[(uu - small.cx) / small.fx * z, (vv - small.cy) / small.fy * z, z] @ pose[:3, :3].T + pose[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.int32))))
    dist = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.percentile(dist, 99) < 0.002, "back-projected depth must lie on the mesh"
    assert set(np.unique(obj)) - {-1} <= set(ids.tolist())


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene")
    sc = build_scene("room0_like")
    write_sequence(sc, out, frames=60, camera=Camera().scaled(0.35), progress=False)
    extract_references(sc, out / "refs", ["chair", "table", "sofa"], seed=0)
    return sc, out


def test_sequence_round_trip_and_gt(tiny_scene):
    sc, out = tiny_scene
    seq = load_replica_sequence(out)
    assert len(seq) == 60 and seq.camera.width == 420
    assert np.allclose(seq.poses, np.stack(sc.trajectory(60)), atol=1e-8)
    d = seq.depth(0)
    assert 0.3 < d[d > 0].min() and d.max() < 8.0
    gt = load_gt(out, voxel_size=0.02)
    groups, ids, names = gt.groups(exclude=("wall", "floor", "ceiling", "door", "window"))
    assert set(names) == FURNITURE | CLUTTER


def test_references_and_their_truth(tiny_scene):
    sc, out = tiny_scene
    lib = load_library(out / "refs")
    assert sorted(r.id for r in lib) == ["chair_a", "chair_b", "sofa", "table"]
    truth = yaml.safe_load((out / "refs" / "truth.yaml").read_text())["placements"]
    assert sum(t["ref_id"] == "chair_a" for t in truth) == 2
    by_id = {r.id: r for r in lib}
    for t in truth:
        inst = sc.instances[t["instance_id"]]
        T = np.asarray(t["T_map_ref"])
        placed = by_id[t["ref_id"]].points @ T[:3, :3].T + T[:3, 3]
        surface = o3d.t.geometry.RaycastingScene()
        surface.add_triangles(o3d.t.geometry.TriangleMesh(o3d.core.Tensor(np.asarray(inst.mesh.vertices, np.float32)),
                                                          o3d.core.Tensor(np.asarray(inst.mesh.faces, np.int32))))
        d = surface.compute_distance(o3d.core.Tensor(placed.astype(np.float32))).numpy()
        assert d.max() < 1e-3, (t["ref_id"], d.max())


def test_mapper_makes_partial_objects_that_refinement_completes(tiny_scene, tmp_path):
    _, out = tiny_scene
    data = build_map(out, tmp_path / "map.pkl.gz", progress=False, stride=3)
    names = [o["class_name"] for o in data["objects"]]
    assert names.count("chair") >= 2 and "table" in names
    assert data["cfg"]["feature_space"] == "sentence:all-MiniLM-L6-v2"
    assert all(o["clip_ft"].shape == (384,) and abs(np.linalg.norm(o["clip_ft"]) - 1) < 1e-4 for o in data["objects"])
    base = evaluate_map(tmp_path / "map.pkl.gz", out)
    assert 0.1 < base["miou"] < 0.8, "the mapped objects are partial"
    large = [r for r in base["per_object"] if r["gt_voxels"] > 500]
    assert sum(r["segment"] is not None for r in large) >= 0.8 * len(large), "most large GT objects get a segment"
    assert sum(r["iou"] < 0.9 for r in large) >= 0.8 * len(large), "and they are partial"
    from support import compose_app
    from conceptgraphs_refobj.refine import run

    cfg = compose_app([f"map={tmp_path / 'map.pkl.gz'}", f"refs={out / 'refs'}", f"out={tmp_path / 'ref.pkl.gz'}",
                       f"dataset={out}", "progress=false"])
    record = run(cfg)
    assert record["placements"]
    refined = evaluate_map(tmp_path / "ref.pkl.gz", out)
    assert refined["giou"] > base["giou"] and refined["miou"] > base["miou"]
    # every placement against the scene's true poses: none wrong (make demo runs the same check)
    from conceptgraphs_refobj.eval.placements import check, object_instances

    truth = yaml.safe_load((out / "refs" / "truth.yaml").read_text())["placements"]
    refs = {r.id: r.points for r in load_library(out / "refs")}
    rows = check(record, truth, refs, object_instances(tmp_path / "map.pkl.gz", out))
    assert rows and not [r for r in rows if r["wrong"]], rows


def test_map_command_bad_dataset(tmp_path):
    p = subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.map", f"dataset={tmp_path}", f"out={tmp_path / 'm.pkl.gz'}"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "traj.txt" in p.stderr


def test_simulated_detector_error_modes(tiny_scene):
    from conceptgraphs_refobj.mapping.mapper import Mapper, MapperConfig
    from conceptgraphs_refobj.synth.detector import SimulatedDetector

    _, out = tiny_scene
    seq = load_replica_sequence(out)
    quiet = dict(miss_probability=0.0, bleed_probability=0.0, split_probability=0.0, merge_probability=0.0,
                 wrong_class_rate=0.0)

    def masks(**errors):
        return SimulatedDetector(seq, MapperConfig(**{**quiet, **errors})).masks(inst, np.random.default_rng(0))

    detector = SimulatedDetector(seq, MapperConfig(**quiet))
    _, inst, _ = detector.renderer.render(seq.camera, seq.poses[5])
    n = len(masks())
    assert n > 3
    assert len(masks(split_probability=1.0)) == 2 * n
    assert len(masks(merge_probability=1.0)) < n
    assert len(masks(miss_probability=1.0)) == 0
    clean = Mapper(seq, MapperConfig(**quiet), segmenter=detector)
    wrong_cfg = MapperConfig(**{**quiet, "wrong_class_rate": 1.0})
    wrong = Mapper(seq, wrong_cfg, segmenter=SimulatedDetector(seq, wrong_cfg))
    right = clean.detections(5)
    names_wrong = [d.class_name for d in wrong.detections(5)]
    assert len(names_wrong) == len(right) and names_wrong != [d.class_name for d in right]


def test_a_frame_of_another_size_than_the_camera_is_named(tiny_scene, tmp_path):
    """A depth or colour image whose size is not the camera's was cropped silently (larger) or
    overran the image (smaller: a raw IndexError naming no file)."""
    import shutil

    import cv2

    _, out = tiny_scene
    copy = tmp_path / "seq"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("habitat", "refs"))
    seq = load_replica_sequence(copy)
    depth = cv2.imread(str(seq.depth_paths[0]), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(seq.depth_paths[0]), cv2.resize(depth, (depth.shape[1] // 2, depth.shape[0] // 2),
                                                    interpolation=cv2.INTER_NEAREST))
    with pytest.raises(InputError, match=r"depth image is \d+x\d+, the camera .* says 420x"):
        seq.depth(0)
    assert seq.color(0).shape[:2] == (seq.camera.height, seq.camera.width)    # the others are fine
