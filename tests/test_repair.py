"""Map repair: fragments and duplicates of a completed object are absorbed into it, the map's
indices and edges are remapped, every other object stays byte-identical and in order."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from conceptgraphs_refobj.io.mapfile import load_map
from conceptgraphs_refobj.domain import Reference
from conceptgraphs_refobj.synth.trials import make_trial
from support import (chair_with_floor_and_blob, compose_app, floor_grid, make_object, split_chair, write_chair_refs,
                     write_map)

pytestmark = pytest.mark.quick


def _run(tmp_path, data, *extra):
    from conceptgraphs_refobj.refine import run

    m = write_map(tmp_path / "map.pkl.gz", data)
    out = tmp_path / "out.pkl.gz"
    rec = run(compose_app([f"map={m}", f"refs={tmp_path / 'refs'}", f"out={out}", "progress=false",
                           "matcher.feature=none", *extra]))
    return rec, load_map(out)


@pytest.fixture()
def split_map(tmp_path):
    t, upper, legs = split_chair()
    write_chair_refs(tmp_path, t.reference)
    rng = np.random.default_rng(5)
    lamp = rng.uniform(0, 0.3, (300, 3)) + t.observed.mean(axis=0) + np.array([3.0, 0.0, 0.0])
    objs = [make_object(lamp, "lamp", rng), make_object(upper, "chair", rng), make_object(legs, "chair", rng),
            make_object(lamp + np.array([0.0, 3.0, 0.0]), "lamp", rng),
            make_object(floor_grid(rng), "floor", rng, is_background=True)]
    edges = [{"obj1_index": 2, "obj2_index": 0, "rel_type": "next to", "num_detections": 2},
             {"obj1_index": 1, "obj2_index": 0, "rel_type": "next to", "num_detections": 3},
             {"obj1_index": 3, "obj2_index": 0, "rel_type": "next to", "num_detections": 1},
             {"obj1_index": 1, "obj2_index": 2, "rel_type": "on", "num_detections": 1},
             {"obj1_index": 0, "obj2_index": 1, "rel_type": "near", "num_detections": 2},
             {"obj1_index": 0, "obj2_index": 2, "rel_type": "beside", "num_detections": 1}]
    data = {"objects": objs, "cfg": {"downsample_voxel_size": 0.01}, "class_names": ["chair", "lamp"],
            "class_colors": {}, "edges": edges}
    return t, data


def test_a_chair_split_in_two_becomes_one_complete_object(tmp_path, split_map):
    t, data = split_map
    before = [pickle.dumps(o, protocol=4) for o in data["objects"]]
    rec, out = _run(tmp_path, data)
    assert [p["object_index"] for p in rec["placements"]] == [1]
    assert rec["absorbed"] == [{"object_index": 2, "into": 1, "object_id": str(data["objects"][2]["id"]),
                                "n_points": len(data["objects"][2]["pcd_np"]), "into_output_index": 1}]
    assert rec["index_map"] == [0, 1, None, 2, 3]
    assert rec["placements"][0]["output_index"] == 1
    assert len(out.objects) == 4
    # untouched objects: same order, byte-identical
    assert pickle.dumps(out.objects[0], protocol=4) == before[0]
    assert pickle.dumps(out.objects[2], protocol=4) == before[3]
    # the completed chair covers the legs too
    from scipy.spatial import cKDTree

    d, _ = cKDTree(out.objects[1]["pcd_np"]).query(data["objects"][2]["pcd_np"])
    assert np.mean(d < 0.03) > 0.9
    # edges: the legs' edge to the lamp now joins the chair (and adds its detections), the
    # chair-legs edge became a loop and is gone, the last lamp's edge follows its new index; the
    # lamp's edges to the chair and to its legs meet in one (the first's relation, as upstream's
    # MapEdgeMapping keeps one edge per ordered pair)
    got = sorted((e["obj1_index"], e["obj2_index"], e["rel_type"], e["num_detections"]) for e in out.data["edges"])
    assert got == [(0, 1, "near", 3), (1, 0, "next to", 5), (2, 0, "next to", 1)]


def test_absorb_off_keeps_every_object(tmp_path, split_map):
    _, data = split_map
    rec, out = _run(tmp_path, data, "absorb=false")
    assert "absorbed" not in rec and "index_map" not in rec
    assert len(out.objects) == 5 and len(out.data["edges"]) == 6


def test_a_duplicated_table_is_one_object(tmp_path):
    t = make_trial("table", 1)
    write_chair_refs(tmp_path, t.reference)
    rng = np.random.default_rng(2)
    twin = t.observed + rng.normal(scale=0.003, size=t.observed.shape)
    objs = [make_object(t.observed, "table", rng), make_object(twin, "table", rng)]
    data = {"objects": objs, "cfg": {"downsample_voxel_size": 0.01}, "class_names": ["table"], "class_colors": {},
            "edges": None}
    rec, out = _run(tmp_path, data)
    assert len(rec["placements"]) == 1 and len(out.objects) == 1
    assert [a["object_index"] for a in rec["absorbed"]] == [1 - rec["placements"][0]["object_index"]]
    assert out.data["edges"] is None


def test_alidev_edge_mapping_and_its_copy_of_the_objects(tmp_path, split_map):
    """ali-dev saves `MapEdgeMapping.to_serializable()`: its edges and its own copy of the
    objects. Both follow the repair: loading the edges gives back the refined objects."""
    _, data = split_map
    data["edges"] = {"edges": data["edges"], "objects": [dict(o) for o in data["objects"]]}
    rec, out = _run(tmp_path, data)
    e = out.data["edges"]
    assert len(e["objects"]) == len(out.objects) == 4
    for a, b in zip(e["objects"], out.objects):
        assert np.array_equal(a["pcd_np"], b["pcd_np"])
    assert sorted((x["obj1_index"], x["obj2_index"]) for x in e["edges"]) == [(0, 1), (1, 0), (2, 0)]


def test_edges_of_an_unknown_layout_stop_the_removal(tmp_path, split_map):
    _, data = split_map
    data["edges"] = {"something": "else"}
    rec, out = _run(tmp_path, data)
    assert rec["absorb_skipped"] and len(out.objects) == 5 and "index_map" not in rec


def test_the_stage_reports_absorbed_fragments_in_memory(embedder):
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.domain import SceneObject

    t, upper, legs = split_chair(1)
    stage = build_stage(compose_app(["progress=false", "matcher.feature=none"]), embedder=embedder)
    floor = SceneObject(2, "f", "floor", [], floor_grid(np.random.default_rng(0)), None, None, is_background=True)
    objs = [SceneObject(0, "a", "chair", [], upper, None, None), SceneObject(1, "b", "", [], legs, None, None), floor]
    report = stage.run(objs, [Reference("c", "chair", None, t.reference)], map_voxel=0.01)
    assert [d.object_index for d in report.placements] == [0] and report.absorbed == [(1, 0)]
    [legs_decision] = [d for d in report.decisions if d.object_index == 1]
    # the two pieces are one group here: the legs go with the group's placement
    assert "absorbed into the group placement" in legs_decision.reason or \
        "absorbed into the placement" in legs_decision.reason


def test_a_nameless_thing_on_the_seat_is_not_absorbed_but_the_nameless_legs_are(embedder):
    """Absorption of a generically named object needs its points on the placed model's
    surface (twice the fitness distance), not within a tenth of the model's size: an 8 cm box
    left on the chair's seat, named "object", stays an object of its own, while the chair's
    legs, named "", go into the completed chair."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.domain import SceneObject
    from conceptgraphs_refobj.geometry import transform_points

    t, upper, legs = split_chair(1)
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, (600, 3)) * np.array([0.1, 0.1, 0.04])
    face = rng.integers(0, 3, len(u))
    u[face == 0, 2] = 0.04                                   # the top and two sides of the box
    u[face == 1, 0] = 0.1
    u[face == 2, 1] = -0.1
    seat_centre = transform_points(t.T_map_ref, np.array([[0.0, 0.0, 0.45 + 0.04]]))[0]
    box = u + seat_centre
    stage = build_stage(compose_app(["progress=false", "matcher.feature=none"]), embedder=embedder)
    floor = SceneObject(3, "f", "floor", [], floor_grid(np.random.default_rng(0)), None, None, is_background=True)
    objs = [SceneObject(0, "a", "chair", [], upper, None, None), SceneObject(1, "b", "", [], legs, None, None),
            SceneObject(2, "c", "object", [], box, None, None), floor]
    report = stage.run(objs, [Reference("c", "chair", None, t.reference)], map_voxel=0.01)
    assert [d.object_index for d in report.placements] == [0], [(d.object_index, d.reason) for d in report.decisions]
    assert report.absorbed == [(1, 0)]
    # the old rule (a tenth of the model's size, ~9 cm) would have taken the box as well
    from scipy.spatial import cKDTree

    [chair] = report.placements
    d, _ = cKDTree(chair.points).query(box)
    assert np.mean(d <= 0.1 * stage.scorer.model_extent(t.reference)) >= stage.absorb_min


def test_alidev_edge_mapping_copy_shows_the_refined_objects_without_absorption(tmp_path, split_map):
    """Even with nothing removed, the edge mapping's copy of the objects is the refined list
    (loading the edges used to give back the old, partial geometry)."""
    _, data = split_map
    data["edges"] = {"edges": data["edges"], "objects": [dict(o) for o in data["objects"]]}
    rec, out = _run(tmp_path, data, "absorb=false")
    assert rec["placements"]
    copy_objs = out.data["edges"]["objects"]
    assert len(copy_objs) == len(out.objects) == 5
    for a, b in zip(copy_objs, out.objects):
        assert np.array_equal(a["pcd_np"], b["pcd_np"])


# -- under-segmentation: a segment larger than its reference -----------------------------------
def test_a_chair_segment_with_a_floor_patch_is_placed_on_the_chair_and_the_rest_split_off(tmp_path):
    t, patch, blob = chair_with_floor_and_blob()
    write_chair_refs(tmp_path, t.reference)
    rng = np.random.default_rng(4)
    segment = np.concatenate([t.observed, patch, blob])
    lamp = rng.uniform(0, 0.3, (300, 3)) + np.array([4.0, 0.0, 0.0])
    objs = [make_object(lamp, "lamp", rng), make_object(segment, "chair", rng),
            make_object(floor_grid(rng), "floor", rng, is_background=True)]
    data = {"objects": objs, "cfg": {"downsample_voxel_size": 0.01}, "class_names": ["chair", "lamp"],
            "class_colors": {}, "edges": [{"obj1_index": 1, "obj2_index": 0, "rel_type": "next to",
                                           "num_detections": 2}]}
    before = [pickle.dumps(o, protocol=4) for o in objs]
    rec, out = _run(tmp_path, data)
    [p] = rec["placements"]
    assert p["object_index"] == 1 and p["split"]["claimed_points"] >= len(t.observed)
    # the pose is the true one
    from conceptgraphs_refobj.geometry import rotation_angle_deg

    T = np.asarray(p["T_map_ref"])
    assert rotation_angle_deg(T[:3, :3], t.T_map_ref[:3, :3]) < 3.0
    assert np.linalg.norm(T[:3, 3] - t.T_map_ref[:3, 3]) < 0.03
    [s] = rec["splits"]
    assert s["object_index"] == 1 and s["new_index"] == 3
    # the floor patch outside the chair's box is held by the floor object (under the chair it is
    # inside the box and replaced by the model, whose base stands there)
    assert 0.3 * len(patch) < s["elsewhere_points"] <= len(patch)
    assert s["new_object_points"] == len(blob)                    # the separate cluster: a new object
    assert s["claimed_points"] + s["elsewhere_points"] + s["new_object_points"] + s["dropped_points"] == len(segment)
    assert rec["index_map"] == [0, 1, 2] and p["output_index"] == 1
    assert len(out.objects) == 4
    assert np.array_equal(np.sort(out.objects[3]["pcd_np"], axis=0), np.sort(blob, axis=0))
    assert out.objects[3]["id"] != objs[1]["id"] and out.objects[3]["n_points"] == len(blob)
    assert pickle.dumps(out.objects[0], protocol=4) == before[0]
    assert pickle.dumps(out.objects[2], protocol=4) == before[2]
    assert [(e["obj1_index"], e["obj2_index"]) for e in out.data["edges"]] == [(1, 0)]


@pytest.mark.parametrize("label", ["chair", "table"])
def test_split_off_refuses_the_oversize_segment(tmp_path, label):
    """`split=false` keeps the size gate: the chair's segment with a floor patch and a blob is
    no candidate, named as the chair or (the chair reference's `reserve`, tried when nothing
    else explains it) as a table; the reserve pair was once split all the same."""
    t, patch, blob = chair_with_floor_and_blob()
    write_chair_refs(tmp_path, t.reference)
    rng = np.random.default_rng(4)
    objs = [make_object(np.concatenate([t.observed, patch, blob]), label, rng, captions=[f"a wooden {label}"]),
            make_object(floor_grid(rng), "floor", rng, is_background=True)]
    data = {"objects": objs, "cfg": {"downsample_voxel_size": 0.01}, "class_names": [label], "class_colors": {},
            "edges": None}
    words = ["matcher.feature=auto"] if label == "table" else []    # the words make the table a reserve pair
    if label == "table":        # with the split, the reserve reaches it: the case is the reserve's
        rec, _ = _run(tmp_path, data, *words)
        assert [(p["object_index"], p["prior"]) for p in rec["placements"]] == [(0, "reserve")] and rec["splits"]
    rec, out = _run(tmp_path, data, "split=false", *words)
    assert rec["placements"] == [] and "splits" not in rec and len(out.objects) == 2


def test_a_pose_shifted_off_the_object_leaves_its_other_half_attached():
    """The separability rule: a model placed on half of a larger segment, whose other half
    continues it (not floor, not another object), is refused."""
    from conceptgraphs_refobj.context import SceneContext
    from conceptgraphs_refobj.domain import SceneObject
    from conceptgraphs_refobj.registration.base import Scorer
    from conceptgraphs_refobj.verify import Verifier

    t, patch, _ = chair_with_floor_and_blob(1)
    rng = np.random.default_rng(0)
    segment = np.concatenate([t.observed, patch])
    objs = [SceneObject(0, "c", "chair", [], segment, None, None),
            SceneObject(1, "f", "floor", [], floor_grid(rng), None, None, is_background=True)]
    ctx = SceneContext(objs, 0.01)
    judge = Verifier().judge(Scorer(), t.reference, segment, ctx, 0, split=True)
    right = judge(t.T_map_ref)
    assert right.passed and right.evidence.attached < 0.05 and right.evidence.claimed > 0.5
    shifted = t.T_map_ref.copy()
    shifted[:3, 3] += t.T_map_ref[:3, 0] * 0.25                  # half a chair along its own x axis
    wrong = judge(shifted)
    assert not wrong.passed
    assert wrong.evidence.attached > 0.1 or wrong.evidence.score.quality < 0.5


def _fused_chairs(overlap=0.02, yaw=0.5):
    """A chair and a second one turned by `yaw` beside it, the two touching (`overlap` metres
    into each other along x) and fused into one segment, as a detector's mask fuses two chairs
    side by side."""
    t, _, _ = split_chair(1)
    c = t.T_map_ref[:3, 3]
    ca, sa = np.cos(yaw), np.sin(yaw)
    other = (t.observed - c) @ np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]]).T + c
    other[:, 0] += t.observed[:, 0].max() - other[:, 0].min() - overlap
    return t, other


def test_a_neighbour_fused_into_the_segment_touches_it_at_a_contact_and_is_separable():
    """Rule 8's contact: the other chair is attached to the claimed chair (connected, on
    neither the floor nor another object) but meets it along a narrow contact (a few per cent of
    the claimed points), so the true pose passes; the pose shifted half a chair along the first
    one leaves that chair's own other half attached along its whole cross-section and is
    refused. With `split_contact_max=0` (attachment alone decides) the true pose is refused."""
    from conceptgraphs_refobj.context import SceneContext
    from conceptgraphs_refobj.domain import SceneObject
    from conceptgraphs_refobj.registration.base import Scorer
    from conceptgraphs_refobj.verify import Verifier

    t, other = _fused_chairs()
    segment = np.concatenate([t.observed, other])
    objs = [SceneObject(0, "c", "chair", [], segment, None, None),
            SceneObject(1, "f", "floor", [], floor_grid(np.random.default_rng(0)), None, None, is_background=True)]
    ctx = SceneContext(objs, 0.01)
    judge = Verifier().judge(Scorer(), t.reference, segment, ctx, 0, split=True)
    right = judge(t.T_map_ref)
    assert right.passed, right.reason
    assert right.evidence.attached > 0.9 and 0 < right.evidence.contact < 0.03
    shifted = t.T_map_ref.copy()
    shifted[:3, 3] += t.T_map_ref[:3, 0] * 0.25
    wrong = judge(shifted)
    assert not wrong.passed and "not a separable part" in wrong.reason, wrong.reason
    assert wrong.evidence.contact > 2 * right.evidence.contact
    old = Verifier(split_contact_max=0.0).judge(Scorer(), t.reference, segment, ctx, 0, split=True)(t.T_map_ref)
    assert not old.passed and "not a separable part" in old.reason


def test_on_an_oversize_segment_a_rival_that_claims_less_leaves_the_rest_unexplained():
    """Rule 9 on a split segment: each pose's quality is measured on the part it claims, so a
    rival slid along a desk that claims 70 % of the segment, where the best pose claims 90 %,
    explains what it claims nearly as well (0.68 against 0.78) but leaves the part the best pose
    explains unclaimed: it counts as explaining 0.68 x 0.7 / 0.9 of it, clearly worse, and the
    pose is not ambiguous. Without the split (nothing claimed), or when the rival claims as much,
    the qualities alone decide, as before."""
    from conceptgraphs_refobj.registration.base import Score
    from conceptgraphs_refobj.verify import Evidence, Verifier

    def ev(q, claimed=None):
        return Evidence(Score(0.5, 0.01, 0.5, 0.02, q, 0.01), claimed=claimed)

    v = Verifier()
    assert not v.ambiguous(ev(0.78, 0.9), ev(0.68, 0.7))
    assert v.ambiguous(ev(0.78), ev(0.68))
    assert v.ambiguous(ev(0.78, 0.9), ev(0.68, 0.9))
    assert v.ambiguous(ev(0.78, 0.7), ev(0.68, 0.9))          # a rival that claims more: qualities decide


def test_two_fused_chairs_the_reference_takes_one_and_the_other_becomes_its_own_object(tmp_path):
    """End to end: the fused segment gets the chair in its true pose, and the other chair,
    split off, is a new object of the refined map."""
    t, other = _fused_chairs()
    write_chair_refs(tmp_path, t.reference)
    rng = np.random.default_rng(4)
    objs = [make_object(np.concatenate([t.observed, other]), "chair", rng),
            make_object(floor_grid(rng), "floor", rng, is_background=True)]
    data = {"objects": objs, "cfg": {"downsample_voxel_size": 0.01}, "class_names": ["chair"], "class_colors": {},
            "edges": None}
    rec, out = _run(tmp_path, data)
    [p] = rec["placements"]
    from conceptgraphs_refobj.geometry import rotation_angle_deg

    T = np.asarray(p["T_map_ref"])
    assert rotation_angle_deg(T[:3, :3], t.T_map_ref[:3, :3]) < 3.0
    assert np.linalg.norm(T[:3, 3] - t.T_map_ref[:3, 3]) < 0.03
    [s] = rec["splits"]
    assert s["new_index"] == 2 and len(out.objects) == 3
    new = out.objects[2]["pcd_np"]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(other).query(new)
    assert np.all(d < 1e-9)                                   # the new object is made of the other chair ...
    assert len(new) > 0.8 * len(other)                        # ... and holds most of it


def test_a_few_points_past_the_models_box_are_noise_not_a_part():
    """The separability rule counts attached points only when there are at least
    `verify.split_min_rest` of them: a strand of a few points past the model's box (a strap
    hanging off a chair's back) is noise at the box's edge, and the right pose passes; a long
    strand is a part the model does not explain: judged by attachment alone
    (`split_contact_max=0`) the pose is refused; by default the strand meets the chair at a
    narrow contact (its own width), so it is a separable thing of its own and the pose passes."""
    from conceptgraphs_refobj.context import SceneContext
    from conceptgraphs_refobj.domain import SceneObject
    from conceptgraphs_refobj.registration.base import Scorer
    from conceptgraphs_refobj.verify import Verifier

    t, _, _ = chair_with_floor_and_blob(1)
    rng = np.random.default_rng(0)
    top = t.observed[np.argmax(t.observed[:, 2])]
    from conceptgraphs_refobj.geometry import transform_points

    _, hi = Verifier().judge(Scorer(), t.reference, t.observed, None, 0, split=True)._box
    box_top = transform_points(t.T_map_ref, np.array([[0.0, 0.0, hi[2]]]))[0, 2]     # the chair stands upright

    def strand(length):
        xs = top[0] + 0.01 * np.arange(-2, 3)
        zs = np.arange(top[2], box_top + length, 0.01)
        gx, gz = np.meshgrid(xs, zs)
        return np.c_[gx.ravel(), np.full(gx.size, top[1]), gz.ravel()]

    verdicts = {}
    for length, min_rest, contact in ((0.03, 30, 0.0), (0.2, 30, 0.0), (0.03, 0, 0.0), (0.2, 30, 0.03)):
        extra = strand(length)
        segment = np.concatenate([t.observed, extra])
        objs = [SceneObject(0, "c", "chair", [], segment, None, None),
                SceneObject(1, "f", "floor", [], floor_grid(rng), None, None, is_background=True)]
        judge = Verifier(split_min_rest=min_rest, split_contact_max=contact).judge(
            Scorer(), t.reference, segment, SceneContext(objs, 0.01), 0, split=True)
        outside = int((~judge.claimed_mask(t.T_map_ref)).sum())
        verdicts[length, min_rest, contact] = (outside, judge(t.T_map_ref))
    few, many, counted = verdicts[0.03, 30, 0.0], verdicts[0.2, 30, 0.0], verdicts[0.03, 0, 0.0]
    assert 0 < few[0] < 30 and few[1].passed and few[1].evidence.attached == 0.0, (few[0], few[1].reason)
    assert many[0] >= 30 and not many[1].passed and "separable" in many[1].reason, (many[0], many[1].reason)
    assert not counted[1].passed and "separable" in counted[1].reason      # every point counted: refused
    _, apart = verdicts[0.2, 30, 0.03]
    assert apart.passed and apart.evidence.attached > 0.9 and apart.evidence.contact < 0.03, apart.reason


def test_the_summary_names_a_group_by_its_pieces(tmp_path, split_map, capsys):
    """The printed summary calls a group candidate by all its pieces (`obj 1+2`): the record's
    `object_index` alone would name the group's first piece and read like that object alone.
    `summary_refusals=1`: one refusal named, the other three counted (the record keeps all)."""
    _, data = split_map
    rec, _ = _run(tmp_path, data, "summary_refusals=1")
    assert rec["placements"][0].get("group") == [1, 2]
    printed = capsys.readouterr().out
    assert "placed on obj 1+2" in printed and "placed on obj 1;" not in printed
    assert printed.count(" rejected: ") == 1 and "3 more candidates refused" in printed, printed
    assert len(rec["rejected"]) == 4


def test_a_reason_never_prints_a_value_as_its_bar():
    """A share that whole percents would print as its bar gets a decimal: "spans only 59.8 %
    of the placed model (< 60 %)", not "60 % (< 60 %)" (a real chair's refusal read so)."""
    from conceptgraphs_refobj.verify import share

    assert share(0.598, 0.6) == "59.8%" and share(0.0302, 0.03) == "3.0%"
    assert share(0.3, 0.6) == "30%" and share(0.0, 0.1) == "0%"
