"""The stage on a real scan: ScanNet scene0470_00 with Scan2CAD's CAD models and poses.

Skips with a message in a checkout without the shared test data (`../shared/data`)."""

from __future__ import annotations

import json

import pytest

from support import SHARED_DATA, compose_app

CASE = SHARED_DATA / "scan2cad_scene0470_00"


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    if not (CASE / "truth.json").exists():
        pytest.skip(f"shared real-scan case not present: {CASE}")
    from conceptgraphs_refobj.eval.scan2cad import score_case
    from conceptgraphs_refobj.refine import run

    out = tmp_path_factory.mktemp("real") / "refined.pkl.gz"
    cfg = compose_app([f"map={CASE / 'map.pkl.gz'}", f"refs={CASE / 'refs'}", f"out={out}", "progress=false"])
    record = run(cfg)
    return record, score_case(CASE, record, out)


def test_no_placement_in_a_wrong_pose(scored):
    """Every placement lies within Scan2CAD's 20 deg / 20 cm of the CAD pose annotated for the
    object it sits on (its own CAD, or the look-alike CAD Scan2CAD chose for that chair)."""
    _, res = scored
    assert res["wrong_pose"] == 0
    for row in res["rows"]:
        if row["rot"] is not None:
            assert row["rot"] <= 20 and row["trans"] <= 0.2, row
        for other in row.get("other_poses", []):
            assert other is not None, f"{row['ref']} placed on an object Scan2CAD aligned nothing to"
            assert other["rot"] <= 20 and other["trans"] <= 0.2, (row["ref"], other)


def test_fragments_and_unannotated_objects_stay_free(scored):
    """The scan splits three chairs into seat-and-back and legs segments; a placement on the
    upper part completes the chair, so the legs segment is a duplicate, not a second chair."""
    record, _ = scored
    truth = json.loads((CASE / "truth.json").read_text())
    annotated = {t["object_index"] for t in truth.values()}
    placed = [p["object_index"] for p in record["placements"]]
    assert set(placed) <= annotated, placed
    assert len(placed) == len(set(placed)), "an object got two references"


def test_one_mesh_at_two_sizes_goes_where_its_height_fits(scored):
    """chair_2 and chair_3 are one CAD mesh at two Scan2CAD scales (1.07 m and 0.94 m tall):
    neither is placed on the other's chair (the matching alone swapped them: rule 12's twins)."""
    record, res = scored
    truth = json.loads((CASE / "truth.json").read_text())
    placed = {p["ref_id"]: p["object_index"] for p in record["placements"]}
    for ref, other in (("chair_2", "chair_3"), ("chair_3", "chair_2")):
        assert placed.get(ref) != truth[other]["object_index"], (ref, placed)
    assert res["wrong_object"] == 0


def test_most_references_are_placed(scored):
    """Measured: 5 of 7 placed, all on their own objects (docs/RESULTS.md): chair_2's pose on
    its own chair is ambiguous in yaw, the trash can is not explained."""
    record, res = scored
    assert len(record["placements"]) >= 5
    assert res["within_20"] >= 5
    assert res["after"]["giou"] > res["before"]["giou"] + 0.05


def test_what_a_look_alike_leaves_of_its_own_object_is_no_rest(scored):
    """An approximate CAD model leaves 10-37 % of its real chair unexplained, all along the
    part it explains (a wide contact, 17-54 % of it); that is the chair's own, not a neighbour
    in its mask, so no unplaced reference is tried there (rule 8's contact bar, as for splits):
    every decision on a rest is on a rest a split cut off."""
    record, _ = scored
    split = {s["object_index"] for s in record.get("splits", []) if s.get("new_index") is not None}
    on_rests = [(r["ref_id"], r["rest_of"]) for r in record["placements"] + record["rejected"]
                if r.get("rest_of") is not None]
    assert all(src in split for _, src in on_rests), (on_rests, split)
    assert not any(s.get("unexplained") for s in record.get("splits", []))


def test_a_pose_just_under_the_bar_makes_a_look_alike_ambiguous(tmp_path):
    """Rule 9's rivals include a pose just under the quality bar that every other rule finds
    plausible: the look-alike trash-can CAD (seed 1) fits the scan's bin at 0.51 in a pose
    turned about 80 deg from one at 0.49; placing the 0.51 one put it 88 deg off Scan2CAD's
    pose. It is refused as ambiguous instead (a miss, not a wrong pose)."""
    if not (CASE / "truth.json").exists():
        pytest.skip(f"shared real-scan case not present: {CASE}")
    from conceptgraphs_refobj.eval.scan2cad import score_case
    from conceptgraphs_refobj.refine import run
    from support import library_part

    refs = library_part(CASE / "refs", tmp_path / "refs", ("trash_can_0",))
    out = tmp_path / "refined.pkl.gz"
    record = run(compose_app([f"map={CASE / 'map.pkl.gz'}", f"refs={refs}", f"out={out}", "progress=false",
                              "seed=1"]))
    res = score_case(CASE, record, out)
    assert res["wrong_pose"] == 0 and res["wrong_object"] == 0, res["rows"]
    truth = json.loads((CASE / "truth.json").read_text())
    own = [r for r in record["rejected"] if r["ref_id"] == "trash_can_0"
           and r["object_index"] == truth["trash_can_0"]["object_index"]]
    assert not record["placements"] and own, record["placements"]
    assert own[0]["reason"].startswith("ambiguous pose") and "0.49 vs 0.51" in own[0]["reason"], own[0]["reason"]
