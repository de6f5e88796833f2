"""The real-data cases built from ScanNet scans (`synth.scannet`): deterministic, true poses that
put each reference onto its instance, a realistic segmentation that really splits, fuses, bleeds
and renames, labels that are never the NYU40 name. Skips without `../shared/data/scannet_scenes`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from support import library_part

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "scannet_scenes"
CASE = "0005-real"          # map scene0005_01, references from scene0005_00 (another scan), realistic

pytestmark = pytest.mark.skipif(not (DATA / "nyu40.json").exists(),
                                reason=f"{DATA} not found (the shared ScanNet scans are not part of a user's checkout)")


# the scans' alignment and instance fits, computed by the first build and shared by the others
# (`build_case(shared_fits=)`; the ICP they come from is bit-for-bit deterministic: tests/test_real_maps.py)
FITS: dict = {}


def _build(out: Path, seed: int = 0, fits: dict | None = FITS) -> dict:
    from conceptgraphs_refobj.synth.scannet import CASES, build_case

    scan_map, scan_ref, seg = CASES[CASE]
    return build_case(DATA / f"{scan_map}.npz", DATA / f"{scan_ref}.npz", out, seg, seed, cache=False, shared_fits=fits)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    out = tmp_path_factory.mktemp("scannet") / CASE
    return out, _build(out)


def _scan_lookup(scan):
    """Exact scan point -> its instance (the map's points are the scan's points)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(scan.points)

    def instances(points):
        d, idx = tree.query(points, k=1)
        assert np.all(d < 1e-6), "a map point is not a point of the scan"
        return scan.instance[idx]
    return instances


def test_the_held_out_cases_share_no_room_with_the_tuned_ones():
    """`HELD_OUT_CASES` are rooms no rule was set on: none of their scans is a scan of a room
    the tuned cases use, and every case names shared scans that exist."""
    from conceptgraphs_refobj.synth.scannet import CASES, HELD_OUT_CASES, TUNED_CASES

    assert set(HELD_OUT_CASES) | set(TUNED_CASES) == set(CASES) and not set(HELD_OUT_CASES) & set(TUNED_CASES)

    def rooms(cases):
        return {scan.split("_")[0] for c in cases for scan in CASES[c][:2] if scan}

    assert rooms(HELD_OUT_CASES) and not rooms(HELD_OUT_CASES) & rooms(TUNED_CASES)
    for name, (scan_map, scan_ref, seg) in CASES.items():
        assert seg in ("clean", "realistic"), name
        assert all((DATA / f"{s}.npz").exists() for s in (scan_map, scan_ref) if s), name


def test_same_seed_same_case(case, tmp_path):
    """Two builds of one seed write the same case; the second reads the scans' fits the first
    computed (`FITS`), as the bench's builds of one run do, and the truth is the same too."""
    from conceptgraphs_refobj.io.mapfile import load_map

    out, info = case
    assert FITS, "the first build keeps its fits"
    again = tmp_path / "again"
    info2 = _build(again)
    assert info2 == json.loads(json.dumps(info))
    a, b = load_map(out / "map.pkl.gz").objects, load_map(again / "map.pkl.gz").objects
    assert len(a) == len(b) > 10
    for oa, ob in zip(a, b):
        assert oa["class_name"] == ob["class_name"] and oa["id"] == ob["id"]
        assert oa["is_background"] == ob["is_background"]
        for key in ("pcd_np", "pcd_color_np", "bbox_np"):
            np.testing.assert_array_equal(oa[key], ob[key])
        assert (oa["clip_ft"] is None) == (ob["clip_ft"] is None)
        if oa["clip_ft"] is not None:
            np.testing.assert_array_equal(oa["clip_ft"], ob["clip_ft"])
    ta = yaml.safe_load((out / "truth.yaml").read_text())["placements"]
    tb = yaml.safe_load((again / "truth.yaml").read_text())["placements"]
    assert len(ta) == len(tb) >= 6
    for ea, eb in zip(ta, tb):
        assert {k: v for k, v in ea.items() if k != "T_map_ref"} == {k: v for k, v in eb.items() if k != "T_map_ref"}
        np.testing.assert_allclose(ea["T_map_ref"], eb["T_map_ref"], atol=1e-7)
    assert (out / "refs" / "refs.yaml").read_text() == (again / "refs" / "refs.yaml").read_text()
    for r in info["references"]:
        assert (out / "refs" / "models" / f"{r['id']}.ply").read_bytes() == \
            (again / "refs" / "models" / f"{r['id']}.ply").read_bytes()


def test_truth_puts_each_reference_on_its_instance(case):
    """Every truth pose maps the reference's points onto its instance in the map scan: median
    distance to the instance's surface under 2 cm (point to point under 2.5 cm: the scans'
    spacing), and the same pose 17 cm off (10 cm on each axis) is far off (the check can fail)."""
    from scipy.spatial import cKDTree

    from conceptgraphs_refobj.geometry import transform_points
    from conceptgraphs_refobj.io.references import load_library
    from conceptgraphs_refobj.synth.scannet import CASES, load_scan, surface_distance

    out, info = case
    scan = load_scan(DATA / f"{CASES[CASE][0]}.npz")
    refs = {r.id: r for r in load_library(out / "refs", seed=0)}
    truth = yaml.safe_load((out / "truth.yaml").read_text())["placements"]
    assert {t["ref_id"] for t in truth} == set(refs)
    for r in refs.values():
        assert np.allclose(r.up, [0, 0, 1])          # z kept up, declared
    checked = set()
    for t in truth:
        key = (t["ref_id"], t["instance_id"])
        if key in checked:
            continue
        checked.add(key)
        inst = scan.points[scan.instance == t["instance_id"]]
        T = np.asarray(t["T_map_ref"])
        placed = transform_points(T, refs[t["ref_id"]].points)
        med = float(np.median(surface_distance(placed, inst)))
        nn = float(np.median(cKDTree(inst).query(placed, k=1)[0]))
        assert med < 0.02 and nn < 0.025, f"{key}: median surface distance {med * 100:.1f} cm, point {nn * 100:.1f} cm"
        off = T.copy()
        off[:3, 3] += [0.1, 0.1, 0.1]
        worse = float(np.median(cKDTree(inst).query(transform_points(off, refs[t["ref_id"]].points), k=1)[0]))
        assert worse > 0.04 > nn, f"{key}: 17 cm off is only {worse * 100:.1f} cm from the instance"
    # the references of a cross-scan case come from the other scan where it fits
    assert any(r["source"] == CASES[CASE][1] for r in info["references"])


def test_realistic_segmentation_splits_fuses_bleeds_renames(case):
    from conceptgraphs_refobj.io.mapfile import load_map
    from conceptgraphs_refobj.synth.scannet import CASES, DETECTOR_NAMES, load_scan

    out, info = case
    scan = load_scan(DATA / f"{CASES[CASE][0]}.npz")
    inst_of = _scan_lookup(scan)
    objs = load_map(out / "map.pkl.gz").objects
    floor_ids = [i for i, c in scan.classes.items() if c == "floor"]
    pieces: dict[int, int] = {}
    fused, bled, renamed, generic, things, no_clip = 0, 0, 0, 0, 0, 0
    for o in objs:
        ids, counts = np.unique(inst_of(o["pcd_np"]), return_counts=True)
        held = [int(i) for i, c in zip(ids, counts) if c >= 10 and i > 0 and i not in floor_ids]
        if o["is_background"]:
            assert o["class_name"] in ("floor", "wall", "ceiling", "door", "window"), o["class_name"]
            continue
        things += 1
        no_clip += o["clip_ft"] is None
        for i in held:
            pieces[i] = pieces.get(i, 0) + 1
        fused += len(held) >= 2
        bled += int(counts[np.isin(ids, floor_ids)].sum()) >= 100
        main = scan.classes[int(ids[np.argmax(counts)])]
        renamed += o["class_name"] != main
        generic += o["class_name"] in ("furniture", "object") and main not in ("otherfurniture", "otherprop",
                                                                              "otherstructure")
        assert o["class_name"] in set(DETECTOR_NAMES.get(main, [main])) | {"furniture", "object"} or len(held) >= 2
    split = sum(n >= 2 for n in pieces.values())
    n_inst = len(pieces)
    assert split == len(info["edits"]["split"]) and 0.2 * n_inst <= split <= 0.45 * n_inst, (split, n_inst)
    assert all(n <= 3 for n in pieces.values())
    assert fused == len(info["edits"]["fused"]) >= 1
    assert bled == 1 and info["edits"]["bled"]["floor_points"] >= 100
    assert renamed >= 3 and 1 <= generic <= 0.45 * things
    assert no_clip == len(info["edits"]["no_clip"]) >= 1
    # the truth names every piece: each reference's own instance has an entry on every object holding it
    truth = yaml.safe_load((out / "truth.yaml").read_text())["placements"]
    for r in info["references"]:
        on = {t["object_index"] for t in truth if t["ref_id"] == r["id"] and t["instance_id"] == r["instance"]}
        holding = {k for k, o in enumerate(objs) if not o["is_background"]
                   and np.count_nonzero(inst_of(o["pcd_np"]) == r["instance"]) >= 10}
        assert on == holding, r["id"]


def test_wordings_never_the_nyu40_name(case):
    from conceptgraphs_refobj.synth.scannet import REFERENCE_CLASSES, WORDINGS, nyu40_names

    names = set(nyu40_names(DATA))
    norm = lambda s: s.lower().replace("_", " ").replace("-", " ").strip()  # noqa: E731
    assert set(REFERENCE_CLASSES) <= names and set(WORDINGS) == set(REFERENCE_CLASSES)
    for cls, words in WORDINGS.items():
        assert len(words) >= 3 and len(set(words)) == len(words), cls
        assert all(norm(w) != norm(cls) for w in words), cls
    out, info = case
    manifest = yaml.safe_load((out / "refs" / "refs.yaml").read_text())["references"]
    assert len(manifest) >= 6
    for entry, r in zip(manifest, info["references"]):
        assert entry["label"] in WORDINGS[r["nyu40"]] and norm(entry["label"]) != norm(r["nyu40"])
        assert entry["up"] == [0, 0, 1]


def _strip_timing(x):
    timing = {"mapping_time_s", "runtime_s", "stage_s", "elapsed_s", "time_s", "refine_s"}
    if isinstance(x, dict):
        return {k: _strip_timing(v) for k, v in x.items() if k not in timing}
    if isinstance(x, list):
        return [_strip_timing(v) for v in x]
    return x


SAME_EVERY_TIME = ("chair_04", "chair_05", "chair_17", "table_10")   # a part of the library (test time)


@pytest.fixture(scope="module")
def same_every_time(case, tmp_path_factory):
    """Three refine sessions of the realistic case with `SAME_EVERY_TIME`, one after the other
    in the test runner's own process: (the job's arguments, their three records, a scratch folder)."""
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.refine import run

    out_dir, _ = case
    tmp = tmp_path_factory.mktemp("same")
    refs = library_part(out_dir / "refs", tmp / "refs", SAME_EVERY_TIME)
    args = [f"map={out_dir / 'map.pkl.gz'}", f"refs={refs}", "progress=false", "overwrite=true"]
    records = []
    for k in range(3):
        with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
            cfg = compose(config_name="refine_app", overrides=[*args, f"out={tmp / f'here{k}.pkl.gz'}",
                                                               f"hydra.run.dir={tmp}"])
        records.append(_strip_timing(json.loads(json.dumps(run(cfg)))))
    return args, records, tmp


def test_a_real_case_refines_the_same_every_time(same_every_time):
    """Three refine sessions in the test runner's own process (whatever the tests before it
    left: a trainer's torch thread setting once changed the text similarities in the 7th
    digit) and two fresh processes, each with a random hash seed (one with the command's pool of
    workers, one registering in its own process), give the same placements and the same
    rejections, to the last digit. A realistic real map (pieces, generic names) and four
    of its references: three office and dining chairs of similar shape and a desk, each with
    several candidates, copies, groups and look-alikes among them (Open3D's parallel ICP once
    made this differ)."""
    import os
    import subprocess
    import sys

    from conceptgraphs_refobj.io.mapfile import load_map

    args, records, tmp_path = same_every_time
    records = list(records)
    env = {**os.environ, "PYTHONHASHSEED": "random"}
    for k, workers in enumerate(("auto", "1")):     # the command's default (a pool of the cores), one process
        out = tmp_path / f"sub{k}.pkl.gz"
        subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.refine", *args, f"out={out}", f"workers={workers}",
                        f"hydra.run.dir={tmp_path / 'run'}", "hydra.output_subdir=null"],
                       check=True, env=env, cwd=tmp_path, capture_output=True)
        records.append(_strip_timing(json.loads(json.dumps(load_map(out).data["refobj"]))))
    assert len(records) == 5
    first = records[0]
    assert len({p["ref_id"] for p in first["placements"]}) >= 2, "too few placements: the comparison would prove little"
    per_ref = [sum(r["ref_id"] == ref for r in first["rejected"]) for ref in SAME_EVERY_TIME]
    assert min(per_ref) >= 3, f"every reference has several candidates refused ({per_ref})"
    for k, rec in enumerate(records[1:], 1):
        for key in ("placements", "rejected"):
            for a, b in zip(rec[key], first[key]):
                diff = sorted(f for f in set(a) | set(b) if a.get(f) != b.get(f))
                assert not diff, f"run {k}: {key} of {a['ref_id']} on {a['object_index']} differ in {diff}: " \
                                 f"{[(a.get(f), b.get(f)) for f in diff if f != 'T_map_ref'][:3]}"
            assert rec[key] == first[key], f"run {k}: {key} differ"


def test_a_group_is_not_refused_for_its_own_piece(case, same_every_time):
    """Rule 10 does not measure a group against its own single pieces: chair_04's chair is split
    in two pieces (objects 10 and 11); the smaller piece alone is explained at 0.94, the
    two together at 0.81, and the group was refused as "a different object" for its own piece,
    so the reference sat nowhere and its identical twin's model took the chair. Now chair_04 is
    placed on its own chair, within 5 deg / 5 cm of its true pose, and every placement of the
    run lies on an object the truth lists for its reference."""
    from conceptgraphs_refobj.geometry import rotation_angle_deg

    out_dir, _ = case
    record = same_every_time[1][0]
    truth = yaml.safe_load((out_dir / "truth.yaml").read_text())["placements"]
    allowed = {(t["ref_id"], t["object_index"]) for t in truth}
    placed = [(p["ref_id"], p["object_index"]) for p in record["placements"]]
    assert set(placed) <= allowed, (placed, sorted(allowed))
    own = [t for t in truth if t["ref_id"] == "chair_04" and not t.get("copy")]
    mine = [p for p in record["placements"] if p["ref_id"] == "chair_04"]
    assert mine and mine[0]["object_index"] in {t["object_index"] for t in own}, \
        [r["reason"] for r in record["rejected"] if r["ref_id"] == "chair_04"]
    T, T_true = np.asarray(mine[0]["T_map_ref"]), np.asarray(own[0]["T_map_ref"])
    assert rotation_angle_deg(T[:3, :3], T_true[:3, :3]) < 5.0 and np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.05


def test_reasons_name_map_objects_and_a_group_by_its_pieces(case, same_every_time):
    """Every object a refusal's reason names is a map object; a group candidate is named by its
    pieces (`object 10+11 holds reference 'chair_04'`), never by its virtual index (which no
    map object has: `explains object 57` named nothing a user could find)."""
    import re

    from conceptgraphs_refobj.io.mapfile import load_map

    out_dir, _ = case
    n = len(load_map(out_dir / "map.pkl.gz").objects)
    reasons = [r["reason"] for r in same_every_time[1][0]["rejected"]]
    named = [int(x) for r in reasons for m in re.findall(r"\bobjects? (\d+(?:\+\d+)*)", r) for x in m.split("+")]
    assert named and max(named) < n, sorted(set(named))
    assert any(re.search(r"object \d+\+\d+ holds reference", r) for r in reasons), reasons


def test_text_embeddings_do_not_depend_on_the_thread_setting(case):
    """With the sentence-transformers backend: the real case's labels and class names, embedded
    in one padded batch with torch set to 1 and to 2 threads, give the same bits (they differed
    by 1.5e-7 before the embedder fixed its own thread count). The default numpy backend:
    `tests/test_embedder.py`."""
    pytest.importorskip("sentence_transformers")
    import torch

    from conceptgraphs_refobj.embed.sentence import SentenceEmbedder
    from conceptgraphs_refobj.io.mapfile import load_map

    out_dir, _ = case
    labels = [r["label"] for r in yaml.safe_load((out_dir / "refs" / "refs.yaml").read_text())["references"]]
    names = [t for o in load_map(out_dir / "map.pkl.gz").scene_objects() for t in [o.class_name, *o.captions[:5]] if t]
    texts = list(dict.fromkeys([*labels, *names]))
    previous = torch.get_num_threads()
    try:
        outs = []
        for n in (1, 2):
            torch.set_num_threads(n)
            outs.append(SentenceEmbedder(backend="sentence_transformers").embed_texts(texts))
        assert torch.get_num_threads() == 2, "the embedder restores the process's setting"
    finally:
        torch.set_num_threads(previous)
    assert np.array_equal(outs[0], outs[1])


def test_the_views_never_see_through_what_the_sweep_saw(case):
    """`views/` is a posed RGB-D sequence the refine command reads (`dataset=`): five frames per
    camera position of the sweep. Read the way the command reads it (4x pooled), no camera
    looks through the map's own points (a pose on them is never refuted by free space), but it
    does look through the space between a camera and the surfaces it saw."""
    from conceptgraphs_refobj.context import Views
    from conceptgraphs_refobj.io.mapfile import load_map
    from conceptgraphs_refobj.io.replica import load_replica_sequence

    out, info = case
    views = Views.from_sequence(load_replica_sequence(out / "views"))
    assert len(views) == 5 * len(info["cameras"])
    objs = [o for o in load_map(out / "map.pkl.gz").objects if not o["is_background"]]
    points = np.concatenate([o["pcd_np"] for o in objs])
    through, counted = views.seen_through(points, 0.05)
    assert counted > 0.5 * len(points) and through < 0.02, (through, counted, len(points))
    cams = np.asarray(info["cameras"])
    near = cams[np.argmin(np.linalg.norm(points[:, None] - cams[None], axis=2), axis=1)]
    halfway = near + 0.5 * (points - near)          # in front of what the nearest camera saw
    through, counted = views.seen_through(halfway, 0.05)
    assert counted > 0.3 * len(points) and through > 0.5, (through, counted)


def test_with_the_views_a_reference_refused_on_its_own_object_is_not_placed_on_another(tmp_path_factory):
    """Rule 10 counts a pose the cameras rule out as the reference's best: 0005-clean at seed 1
    with its sweep's views, an office chair's true pose on its own chair is refused (11 % of the
    model where the cameras saw empty space: the top of the back, which the map's scan lacks);
    it explains its twin's chair far worse (48 % unexplained against 11 %), and without this the
    global assignment placed it there, 8.5 cm off (a wrong placement). Every placement lies on an
    object the truth lists for its reference."""
    from conceptgraphs_refobj.refine import run
    from conceptgraphs_refobj.synth.scannet import CASES, build_case
    from support import compose_app

    out = tmp_path_factory.mktemp("scannet") / "0005-clean-s1"
    scan_map, scan_ref, seg = CASES["0005-clean"]
    build_case(DATA / f"{scan_map}.npz", DATA / f"{scan_ref}.npz", out, seg, 1, cache=False)
    refs = library_part(out / "refs", out.parent / "refs", ("chair_10", "chair_11"))
    record = run(compose_app([f"map={out / 'map.pkl.gz'}", f"refs={refs}", f"out={out / 'refined.pkl.gz'}",
                              f"dataset={out / 'views'}", "progress=false", "seed=1"]))
    truth = yaml.safe_load((out / "truth.yaml").read_text())["placements"]
    allowed = {(t["ref_id"], t["object_index"]) for t in truth}
    placed = [(p["ref_id"], p["object_index"]) for p in record["placements"]]
    assert set(placed) <= allowed, (placed, sorted(allowed))
    own = {t["object_index"] for t in truth if t["ref_id"] == "chair_10" and not t.get("copy")}
    refused_own = [r for r in record["rejected"] if r["ref_id"] == "chair_10" and r["object_index"] in own]
    assert refused_own and all("space the cameras saw empty" in r["reason"] for r in refused_own)
    other = [r for r in record["rejected"] if r["ref_id"] == "chair_10" and (r["ref_id"], r["object_index"]) not in allowed
             and "a different object" in r["reason"]]
    assert other and "the cameras saw that space empty" in other[0]["reason"], [r["reason"] for r in record["rejected"]]
