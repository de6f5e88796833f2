"""The main job end to end on real files: `run(cfg)` in-process and the CLI contract by subprocess."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import yaml
from omegaconf import DictConfig

from conceptgraphs_refobj.io.mapfile import load_map
from conceptgraphs_refobj.synth.trials import pose_error
from support import TABLE, library_part, refine_job, write_map

RECORD_FIELDS = {"object_index", "object_id", "ref_id", "ref_label", "T_map_ref", "fitness", "inlier_rmse",
                 "registrar", "voxel_size", "attempts"}


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_places_the_references_where_they_belong(refined_example):
    record, out, ex = refined_example.record, refined_example.out, refined_example.dir
    assert refined_example.input_sha == refined_example.source_sha, "the input map was modified"
    truth = {t["object_index"]: t for t in yaml.safe_load((ex / "truth.yaml").read_text())["placements"]}
    placed = {p["object_index"]: p for p in record["placements"]}
    assert set(placed) == set(truth), f"placed {sorted(placed)}, expected {sorted(truth)}"
    for idx, p in placed.items():
        assert RECORD_FIELDS <= set(p)
        assert p["ref_id"] == truth[idx]["ref_id"]
        T = np.asarray(p["T_map_ref"])
        assert T.shape == (4, 4)
        ref_pts = np.asarray(load_map(out).objects[idx]["pcd_np"])
        rot, trans = pose_error(T, np.asarray(truth[idx]["T_map_ref"]), ref_pts)
        assert rot < 2.0 and trans < 0.02, (idx, rot, trans)
    rejected = {r["object_index"]: r for r in record["rejected"]}
    assert 2 in rejected and "a different object" in rejected[2]["reason"], "the distractor chair must be rejected"
    assert RECORD_FIELDS | {"reason"} <= set(rejected[2])


def test_output_map_layout_and_untouched_objects(refined_example):
    out = refined_example.out
    src, dst = load_map(refined_example.dir / "map.pkl.gz"), load_map(out)
    assert dst.layout == src.layout == "ali-dev"
    assert set(dst.data) == set(src.data) | {"refobj"}
    placed = {p["object_index"] for p in dst.data["refobj"]["placements"]}
    for i, (a, b) in enumerate(zip(src.objects, dst.objects)):
        assert list(a) == list(b), f"object {i}: keys changed (upstream merge refuses new keys)"
        if i in placed:
            assert len(b["pcd_np"]) > len(a["pcd_np"]), "the complete model has more points than the partial view"
            assert b["n_points"] == len(b["pcd_np"]) and b["bbox_np"].shape == (8, 3)
            assert np.array_equal(a["clip_ft"], b["clip_ft"]) and a["class_name"] == b["class_name"]
            assert a["num_detections"] == b["num_detections"] and a["id"] == b["id"]
            assert b["pcd_color_np"].shape == b["pcd_np"].shape and 0 <= b["pcd_color_np"].min()
        else:
            for k in a:
                assert np.array_equal(np.asarray(a[k], dtype=object), np.asarray(b[k], dtype=object)), (i, k)
    assert dst.data["edges"] == src.data["edges"]


def test_same_config_same_map(refined_example, example_copy):
    """A second run of the same config, in another folder and later in the same process, writes
    the same bytes (the shared run also wrote an obj_json, which does not touch the map)."""
    _, again = refine_job(example_copy, "again.pkl.gz")
    assert sha(again) == sha(refined_example.out)


def test_main_layout_survives_the_job(tmp_path, example_dir, table_refs, main_map_data):
    ex = load_map(example_dir / "map.pkl.gz")
    main_map_data["objects"] = ex.objects
    path = write_map(tmp_path / "map.pkl.gz", main_map_data)
    before = sha(path)
    record, out = refine_job(tmp_path, refs=table_refs)
    dst = load_map(out)
    assert dst.layout == "main" and isinstance(dst.data["cfg"], DictConfig)
    assert set(dst.data["bg_objects"]) == {"wall", "floor"}
    assert record["placements"]
    assert sha(path) == before


def test_nan_object_is_skipped_and_the_rest_refined(tmp_path, example_dir):
    data = load_map(example_dir / "map.pkl.gz").data
    data["objects"][0]["pcd_np"][3, 0] = np.nan
    write_map(tmp_path / "map.pkl.gz", data)
    (tmp_path / "refs").symlink_to(example_dir / "refs")
    record, out = refine_job(tmp_path)
    placed = {p["object_index"] for p in record["placements"]}
    assert 0 not in placed and {1, 3, 4} <= placed
    assert np.isnan(load_map(out).objects[0]["pcd_np"]).any(), "a skipped object is written back untouched"


def test_empty_map_and_refine_off(tmp_path, example_dir, example_copy):
    write_map(tmp_path / "map.pkl.gz", {"objects": [], "cfg": {}, "class_names": [], "class_colors": {}, "edges": None})
    (tmp_path / "refs").symlink_to(example_dir / "refs")
    record, out = refine_job(tmp_path)
    assert record["placements"] == [] and load_map(out).objects == []
    record, out = refine_job(example_copy, out_name="off.pkl.gz", extra=["enabled=false"])
    assert record == {} and "refobj" not in load_map(out).data
    assert load_map(out).objects[0]["pcd_np"].shape == load_map(example_copy / "map.pkl.gz").objects[0]["pcd_np"].shape


# ----------------------------------------------------------------------------- CLI contract
def cli(*args, cwd=None):
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.refine", *args], cwd=cwd,
                          capture_output=True, text=True, env=env, timeout=600)


def test_cli_relative_paths_multirun_sweep_and_table(example_copy, tmp_path):
    """One subprocess, the CLI contract: paths relative to where the command runs (also `out`),
    a Hydra multirun over the voxel (one job folder each, with its .hydra config), the table."""
    library_part(example_copy / "refs", example_copy / "table", TABLE)    # one pair per job
    sweep = tmp_path / "sweep"
    p = cli("-m", "map=map.pkl.gz", "refs=table", "out=refined_${registrar.voxel_size}.pkl.gz",
            "registrar.voxel_size=0.03,0.05", "strategy.voxel_mode=fixed", f"hydra.sweep.dir={sweep}",
            "progress=false", cwd=example_copy)
    assert p.returncode == 0, p.stderr
    assert "Reference refinement" in p.stdout and "placed on obj 3" in p.stdout
    assert "dining_table" in p.stdout and "quality" in p.stdout
    outs = sorted(example_copy.glob("refined_*.pkl.gz"))
    assert [o.name for o in outs] == ["refined_0.03.pkl.gz", "refined_0.05.pkl.gz"]
    assert {p["voxel_size"] for o in outs for p in load_map(o).data["refobj"]["placements"]} == {0.03, 0.05}
    assert len(list(sweep.glob("*/.hydra/config.yaml"))) == 2


@pytest.mark.parametrize("case", ["missing_ref_file", "out_is_map", "malicious", "missing_arg"])
def test_cli_bad_input_exits_nonzero_naming_the_file(example_copy, tmp_path, case):
    args = [f"map={example_copy / 'map.pkl.gz'}", f"refs={example_copy / 'refs'}", f"out={tmp_path / 'o.pkl.gz'}",
            f"hydra.run.dir={tmp_path / 'run'}"]
    expect = ""
    if case == "missing_ref_file":
        (example_copy / "refs" / "models" / "sofa_blue.glb").unlink()
        expect = "sofa_blue.glb"
    elif case == "out_is_map":
        args[2] = f"out={example_copy / 'map.pkl.gz'}"
        expect = "overwrite=true"
    elif case == "malicious":
        class Evil:
            def __reduce__(self):
                return (os.system, ("echo pwned",))
        write_map(tmp_path / "evil.pkl.gz", {"objects": [], "x": Evil()})
        args[0] = f"map={tmp_path / 'evil.pkl.gz'}"
        expect = "evil.pkl.gz"
    else:
        args = args[1:]
        expect = "map=..."
    before = sha(example_copy / "map.pkl.gz")
    p = cli(*args)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert expect in p.stderr and "pwned" not in p.stdout
    assert sha(example_copy / "map.pkl.gz") == before


def test_truth_report_of_the_example(refined_example):
    """Every placement on the example is checked against its true pose: all right, none wrong,
    and the wrong-placement check itself fails on a turned pose."""
    from conceptgraphs_refobj.eval.placements import check
    from conceptgraphs_refobj.io.references import load_library

    record, ex = refined_example.record, refined_example.dir
    truth = yaml.safe_load((ex / "truth.yaml").read_text())["placements"]
    refs = {r.id: r.points for r in load_library(ex / "refs", seed=0)}
    rows = check(record, truth, refs)
    assert len(rows) == 4 and not any(r["wrong"] for r in rows)
    assert all(r["rot_deg"] < 2 and r["trans_m"] < 0.02 for r in rows)
    turned = {"placements": [dict(record["placements"][0])]}
    T = np.asarray(turned["placements"][0]["T_map_ref"])
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])               # 90 deg about the map's z
    c = T[:3, 3].copy()
    T[:3, :3], T[:3, 3] = Rz @ T[:3, :3], Rz @ (T[:3, 3] - c) + c
    turned["placements"][0]["T_map_ref"] = T.tolist()
    [row] = check(turned, truth, refs)
    assert row["wrong"] and row["rot_deg"] > 80
    other = {"placements": [dict(record["placements"][0], object_index=5)]}   # the cabinet: no instance of it
    [row] = check(other, truth, refs)
    assert row["wrong"] and "no instance" in row["note"]


def test_obj_json_carries_reference_metadata(refined_example):
    import json

    out = refined_example.out
    graph = json.loads(refined_example.obj_json.read_text())
    assert len(graph) == len(load_map(out).objects)
    chair = graph["object_1"]
    assert {"id", "object_tag", "object_caption", "bbox_extent", "bbox_center", "bbox_volume"} <= set(chair)
    assert chair["reference"]["id"] == "chair_oak" and chair["reference"]["affordances"] == ["sit"]
    assert "reference" not in graph["object_3"]                  # the rejected distractor
    assert 0.3 < max(chair["bbox_extent"]) < 1.2 and chair["bbox_volume"] > 0


def test_obj_json_uses_upstream_layout_for_oriented_boxes():
    """Field by field what upstream's save_obj_json computes from an OrientedBoundingBox:
    id = curr_obj_num, extent and centre from `.extent` / `.center` rounded to 2 decimals, in
    the box's own axis order, volume from the rounded extents."""
    from conceptgraphs_refobj.geometry import random_rotation
    from conceptgraphs_refobj.io.objjson import scene_graph_entries

    box = o3d.geometry.OrientedBoundingBox(np.array([1.234, -0.567, 0.891]),
                                           random_rotation(np.random.default_rng(3)), np.array([0.517, 1.238, 0.804]))
    obj = {"curr_obj_num": 7, "class_name": "chair", "consolidated_caption": "a chair",
           "bbox_np": np.asarray(box.get_box_points())}
    [entry] = scene_graph_entries([obj]).values()
    extent = [round(v, 2) for v in box.extent]
    assert entry["id"] == 7 and isinstance(entry["id"], int)
    assert entry["bbox_extent"] == extent
    assert entry["bbox_center"] == [round(v, 2) for v in box.center]
    assert entry["bbox_volume"] == round(extent[0] * extent[1] * extent[2], 2)
    assert entry["object_caption"] == "a chair"


def test_obj_json_on_a_map_with_oriented_boxes(example_copy, table_refs):
    """Upstream saves oriented boxes; refine ... obj_json= used to crash on them (exit 1)."""
    from conceptgraphs_refobj.io.mapfile import save_map

    mf = load_map(example_copy / "map.pkl.gz")
    rng = np.random.default_rng(0)
    for o in mf.objects:
        box = o3d.geometry.OrientedBoundingBox.create_from_points(o3d.utility.Vector3dVector(o["pcd_np"]))
        o["bbox_np"] = np.asarray(box.get_box_points())
        o["curr_obj_num"] = int(rng.integers(1, 100))
    save_map(mf, example_copy / "map.pkl.gz")
    _, out = refine_job(example_copy, extra=[f"obj_json={example_copy / 'obj.json'}"], refs=table_refs)
    import json

    graph = json.loads((example_copy / "obj.json").read_text())
    assert [e["id"] for e in graph.values()] == [o["curr_obj_num"] for o in mf.objects]
    assert all(len(e["bbox_extent"]) == 3 for e in graph.values())


def test_a_placed_object_gains_no_key(example_dir, table_refs, tmp_path):
    """A placement rewrites the object's points, and its colours and box where it has them, but
    adds no key (upstream's merge refuses unknown keys): a table saved without `pcd_color_np`
    and `bbox_np` is placed and still has neither."""
    import gzip
    import pickle

    with gzip.open(example_dir / "map.pkl.gz", "rb") as fh:
        data = pickle.load(fh)
    for key in ("pcd_color_np", "bbox_np"):
        del data["objects"][3][key]
    ex = tmp_path / "ex"
    ex.mkdir()
    write_map(ex / "map.pkl.gz", data)
    record, out = refine_job(ex, refs=table_refs)
    assert [p["object_index"] for p in record["placements"]] == [3]
    placed = load_map(out).objects[3]
    assert list(placed) == list(data["objects"][3])
    assert len(placed["pcd_np"]) != len(data["objects"][3]["pcd_np"])            # the model's points


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_a_placement_writes_colours_in_the_objects_own_convention(example_dir, table_refs, tmp_path, dtype):
    """A map saved with colours on a 0-255 scale (uint8, or floats above 1) keeps that scale
    and dtype in a placed object: the stage reads them as [0, 1] and writes them back, so the
    placed table is not saturated to white nor a float among uint8 objects."""
    import gzip
    import pickle

    with gzip.open(example_dir / "map.pkl.gz", "rb") as fh:
        data = pickle.load(fh)
    unit = [np.asarray(o["pcd_color_np"], dtype=np.float64) for o in data["objects"]]
    for o, c in zip(data["objects"], unit):
        o["pcd_color_np"] = (np.rint(c * 255) if dtype == np.uint8 else c * 255).astype(dtype)
    ex = tmp_path / "ex"
    ex.mkdir()
    write_map(ex / "map.pkl.gz", data)
    record, out = refine_job(ex, refs=table_refs)
    assert [p["object_index"] for p in record["placements"]] == [3]
    placed = load_map(out).objects[3]["pcd_color_np"]
    assert placed.dtype == dtype
    # the reference's wood, on the map's scale: well inside (1, 255), not clipped to [0, 1]
    assert 60 < float(np.mean(placed)) < 200, np.mean(placed, axis=0)
    assert float(np.max(placed)) <= 255


def test_the_refined_map_shares_no_array_with_the_report(example_dir, table_refs, tmp_path):
    """`RefineSession.refine_map` gives a map and a report that do not share arrays: moving the
    refined map's placed object in place leaves the report's placement where it was."""
    from conceptgraphs_refobj.session import RefineSession
    from support import compose_app

    cfg = compose_app([f"map={example_dir / 'map.pkl.gz'}", f"refs={table_refs}",
                       f"out={tmp_path / 'out.pkl.gz'}", "progress=false"])
    session = RefineSession.from_config(cfg, cfg.refs)
    out, report = session.refine_map(load_map(example_dir / "map.pkl.gz"))
    placed = [d for d in report.decisions if d.accepted]
    assert [d.object_index for d in placed] == [3]
    before = placed[0].points.copy()
    out.data["objects"][3]["pcd_np"] += 1.0
    np.testing.assert_array_equal(placed[0].points, before)


def test_a_failed_picture_leaves_no_figure_open(tmp_path):
    """`render_before_after` into a folder fails, and closes its figure all the same (a host
    process that renders after every refine would gather them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from conceptgraphs_refobj.viz import render_before_after

    objs = [{"pcd_np": np.random.default_rng(0).uniform(0, 1, (50, 3)), "pcd_color_np": np.full((50, 3), 0.5)}]
    plt.close("all")
    for _ in range(2):
        with pytest.raises(OSError):
            render_before_after(objs, objs, {0: "chair"}, tmp_path)
    assert plt.get_fignums() == []
