"""The evaluate command on real files: npz and Replica-layout ground truth, bad inputs."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys

import numpy as np
import pytest

from conceptgraphs_refobj.errors import InputError
from conceptgraphs_refobj.evaluate import evaluate_map
from conceptgraphs_refobj.io.gt import load_gt


def test_refinement_raises_the_papers_metrics(refined_example):
    ex = refined_example.dir
    base = evaluate_map(ex / "map.pkl.gz", ex / "gt.npz")
    ref = evaluate_map(refined_example.out, ex / "gt.npz")
    assert {"miou", "giou", "unmatched", "orphans", "per_object"} <= set(ref)
    assert ref["giou"] > base["giou"] + 0.1 and ref["miou"] > base["miou"] + 0.1
    rows = {r["gt_instance"]: r for r in ref["per_object"]}
    assert rows[0]["reference"] and rows[0]["iou"] > 0.6        # a refined chair
    assert not rows[2]["reference"]                             # the rejected distractor
    assert base["n_gt"] == 9 and base["n_pred"] == 9            # the floor is excluded on both sides


def _quad_room(tmp_path, binary: bool):
    """A floor quad (object 0, 'floor') and a unit cube's top face quad (object 1, 'chair')."""
    hab = tmp_path / "habitat"
    hab.mkdir()
    verts = np.array([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0],
                      [1, 1, 1], [2, 1, 1], [2, 2, 1], [1, 2, 1]], np.float32)
    faces = [([0, 1, 2, 3], 0), ([4, 5, 6, 7], 1)]
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", "element vertex 8",
            "property float x", "property float y", "property float z", "element face 2",
            "property list uchar int vertex_indices", "property int object_id", "end_header"]
    path = hab / "mesh_semantic.ply"
    if binary:
        body = b"".join(struct.pack("<3f", *v) for v in verts)
        body += b"".join(struct.pack("<B4ii", 4, *f, oid) for f, oid in faces)
        path.write_bytes(("\n".join(head) + "\n").encode() + body)
    else:
        lines = head + [" ".join(map(str, v)) for v in verts] + [f"4 {' '.join(map(str, f))} {oid}" for f, oid in faces]
        path.write_text("\n".join(lines) + "\n")
    (hab / "info_semantic.json").write_text(json.dumps({
        "classes": [{"id": 10, "name": "floor"}, {"id": 20, "name": "chair"}],
        "objects": [{"id": 0, "class_id": 10}, {"id": 1, "class_id": 20, "class_name": "chair"}]}))
    return tmp_path


@pytest.mark.parametrize("binary", [False, True])
def test_replica_layout_gt(tmp_path, binary):
    gt = load_gt(_quad_room(tmp_path, binary), voxel_size=0.05)
    groups, ids, names = gt.groups(exclude=("floor", "wall"))
    assert ids == [1] and names == ["chair"]
    pts = groups[0]
    # the voxels the unit square at z = 1 passes through, one centre each: 20 x 20 of them, and
    # the row beyond an edge that falls on a voxel boundary (1 / 0.05 is 19.999...)
    assert np.all(np.abs(pts[:, 2] - 1.0) <= 0.025 + 1e-9)
    assert pts[:, :2].min() >= 1.0 - 0.025 - 1e-9 and pts[:, :2].max() <= 2.0 + 0.025 + 1e-9
    assert 400 <= len(pts) <= 441 and len(np.unique(np.floor(pts / 0.05), axis=0)) == len(pts)


def test_bad_and_mismatched_inputs(example_copy, tmp_path):
    np.savez(tmp_path / "empty.npz", points=np.zeros((0, 3)), instance=np.zeros(0, int))
    with pytest.raises(InputError, match="no points"):
        evaluate_map(example_copy / "map.pkl.gz", tmp_path / "empty.npz")
    (tmp_path / "gt.txt").write_text("x")
    with pytest.raises(InputError, match="unknown GT type"):
        evaluate_map(example_copy / "map.pkl.gz", tmp_path / "gt.txt")
    with np.load(example_copy / "gt.npz") as z:
        np.savez(tmp_path / "far.npz", points=z["points"] + 100.0, instance=z["instance"], labels=z["labels"])
    with pytest.raises(InputError, match="same frame"):
        evaluate_map(example_copy / "map.pkl.gz", tmp_path / "far.npz")
    with np.load(example_copy / "gt.npz") as z:
        np.savez(tmp_path / "walls.npz", points=z["points"][:10], instance=np.zeros(10, int), labels=np.array(["wall"] * 10))
    with pytest.raises(InputError, match="no GT objects are left"):
        evaluate_map(example_copy / "map.pkl.gz", tmp_path / "walls.npz")


def test_evaluate_cli_writes_json(example_copy, tmp_path):
    out = tmp_path / "metrics.json"
    p = subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.evaluate", f"pred={example_copy / 'map.pkl.gz'}",
                        f"gt={example_copy / 'gt.npz'}", f"out={out}", f"hydra.run.dir={tmp_path / 'run'}"],
                       capture_output=True, text=True, env=dict(os.environ), timeout=300)
    assert p.returncode == 0, p.stderr
    assert "mIoU" in p.stdout and "per object" in p.stdout
    m = json.loads(out.read_text())
    assert 0 < m["miou"] < 1 and len(m["per_object"]) == m["n_gt"]
    bad = subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.evaluate", f"pred={example_copy / 'map.pkl.gz'}",
                          f"gt={tmp_path / 'nope.npz'}", f"hydra.run.dir={tmp_path / 'run2'}"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "nope.npz" in bad.stderr


def _sampled(mesh, seed=0):
    import trimesh

    from conceptgraphs_refobj.io.references import Sampling

    pts, _ = trimesh.sample.sample_surface(mesh, Sampling().count(mesh.area), seed=seed)
    return np.asarray(pts)


def test_symmetric_copies_are_found_at_the_librarys_sampling_and_judged_right():
    """A box sampled as the library samples meshes has its three half turns; a four-legged table
    its half turn about the vertical, and the table turned so about its centroid is judged right
    (rotation and centre error on the same symmetric copy); an asymmetric chair has none."""
    import trimesh

    from conceptgraphs_refobj.eval.poses import axis_rotation, placement_error, shape_symmetries
    from conceptgraphs_refobj.geometry import rigid, rotation_angle_deg
    from conceptgraphs_refobj.synth.trials import make_trial

    box = _sampled(trimesh.creation.box(extents=(0.5, 0.4, 0.45)))
    assert sorted(round(rotation_angle_deg(np.eye(3), s)) for s in shape_symmetries(box)) == [0, 180, 180, 180]
    top = trimesh.creation.box(extents=(1.6, 0.9, 0.04))
    top.apply_translation((0, 0, 0.73))
    legs = [trimesh.creation.box(extents=(0.05, 0.05, 0.71)).apply_translation((x, y, 0.355))
            for x, y in ((0.7, 0.4), (-0.7, 0.4), (0.7, -0.4), (-0.7, -0.4))]
    table = _sampled(trimesh.util.concatenate([top, *legs]))
    syms = shape_symmetries(table)
    assert len(syms) == 2
    c, R = table.mean(axis=0), axis_rotation((0, 0, 1), np.pi)
    err = placement_error(rigid(R, c - R @ c), np.eye(4), table, syms)
    assert not err["wrong"] and err["rot_deg"] < 1.0 and err["trans_m"] < 0.01, err
    assert placement_error(rigid(R, c - R @ c), np.eye(4), table, [np.eye(3)])["wrong"]      # without it
    chair = make_trial("chair", 0).reference
    assert len(shape_symmetries(chair)) == 1


def test_a_pose_with_nan_is_wrong():
    from conceptgraphs_refobj.eval.poses import placement_error

    T = np.eye(4)
    T[0, 3] = np.nan
    pts = np.random.default_rng(0).uniform(0, 1, (500, 3))
    assert placement_error(T, np.eye(4), pts, [np.eye(3)])["wrong"]


def test_a_replica_mesh_gt_holds_every_voxel_its_surface_crosses(tmp_path):
    """A turned box as a Replica semantic mesh: its GT voxels and the voxels of its exact surface
    (sampled densely) agree to IoU >= 0.95 at 2 cm (random samples at 4 per voxel face, before,
    gave 0.88: one surface voxel in eight had no sample, and every prediction paid for it)."""
    import trimesh

    from conceptgraphs_refobj.eval.metrics import evaluate_segments
    from conceptgraphs_refobj.synth.scene import write_semantic_ply

    hab = tmp_path / "habitat"
    hab.mkdir()
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.8))
    box.apply_transform(trimesh.transformations.rotation_matrix(0.5, [0, 0, 1]))
    box.apply_translation((0.3, 0.2, 0.4))
    write_semantic_ply(hab / "mesh_semantic.ply", np.asarray(box.vertices), np.asarray(box.faces),
                       np.full(len(box.faces), 1), np.full((len(box.vertices), 3), 128, np.uint8))
    (hab / "info_semantic.json").write_text(json.dumps({"classes": [{"id": 0, "name": "cabinet"}],
                                                        "objects": [{"id": 1, "class_id": 0}]}))
    groups, _, _ = load_gt(tmp_path, voxel_size=0.02).groups(())
    dense, _ = trimesh.sample.sample_surface(box, 1_000_000, seed=1)
    assert evaluate_segments(groups, [np.asarray(dense)], 0.02).miou >= 0.95
