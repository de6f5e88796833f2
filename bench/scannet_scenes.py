"""The stage on real ScanNet scans: maps from one scan, references cut from another scan of the room.

    python bench/scannet_scenes.py [--cases 0001-real,0005-clean | all | tuned | held_out] [--quick] [--seeds 0,1]
                                   [--rot-tol 10] [--trans-tol 0.10] [--no-anchor] [--views]
                                   [--unknown-words A|B] [overrides ...]

Each case (`synth.scannet.CASES`: 13 cases, 9 rooms; `--quick`: 3 of them) is built once by
`synth.scannet.build_case` and cached in `bench/.cache/scannet/<case>-s<seed>/`. `--cases tuned`:
the 9 cases of 7 rooms every rule was set on (`all` before 2026-12-21); `--cases held_out`: the 4
cases of the two rooms added after (scene0009, scanned three times, and scene0007), on which no
rule was tuned: a change is judged on them, never fitted to them.

* the map: one scan as a short camera sweep sees it (hidden-point removal from 4 viewpoints at
  1.5 m), one object per visible instance (`clean`) or a detector's segmentation (`realistic`:
  a third of the instances in 2-3 pieces, two fused pairs, one object bled into the floor,
  detector class names, "furniture" / "object" for one object in five, some objects without
  `clip_ft`); no real CLIP features (a random vector per class: text comes from class names);
* the references: the furniture instances of *another* scan of the room (true poses by ICP,
  kept only when tight both ways; furniture that moved is re-found by its own ICP or dropped),
  or of the same scan for rooms scanned once; each in a frame of its own (random yaw and
  offset, `up: [0, 0, 1]`), labelled as a person types it ("settee", "loo", "bedside table");
* the views: the sweep's frames (five depth images from each of its camera positions, drawn from
  the scan's points), which a ConceptGraphs run always has beside its map.

With `--unknown-words A` (or `B`) every reference is relabelled, on a copy of the case, with a
word the word table (`vocab.CONCEPTS`) does not know (`UNKNOWN_WORDS`: regional and trade words,
"carver" for a chair, "lounge" for a sofa, "lavabo" for a sink), as a user may type them.

With `--views` the refine job gets them too (`dataset=<case>/views`: every pose is checked
against the space the cameras saw empty); without (the default, as every result in
docs/RESULTS.md before 2026-12-21 was measured) it gets the map alone. The views are drawn from a
reconstruction, not taken by a camera: where the map's scan holds no surface (a thin part the
reconstruction lost, or one that moved between the scans: the top of a chair's back), they see
the wall behind it (docs/RESULTS.md).

Runs the refine job with the default config (composed by Hydra like the command line; extra
arguments are overrides, e.g. `registrar=predator`), then checks every placement against
`truth.yaml` (`eval.placements.check`): a reference placed on an object that holds no piece of
its instance (nor of an identical copy of it the reference fits as tightly), or beyond
`--rot-tol` / `--trans-tol` (10 deg / 10 cm: the scans' own registration noise is 1-2 cm, a
reference cut from another scan is that scan's reconstruction), is WRONG. Prints per case the
references right / wrong / missed (with the refine record's rejection reasons, or "no
candidate"), gIoU and mIoU before and after (`eval.maps.evaluate_map`, at 2 cm voxels and at
5 cm: see `metrics`), gIoU with the map's pieces folded back (objects merged by their majority
ground-truth instance, so that splitting is not rewarded), the time (the refine job's own table
goes to the case folder's `refine.log`); then a summary over the cases. Writes the results to
`bench/.cache/scannet/results.json`. Exits 0; skips with a message when the scans are absent.

The anchor (on unless `--no-anchor`): a plain FPFH pipeline (`bench/naive_fpfh.py`: candidates by
class name, three voxels x three seeds of FPFH + RANSAC + point-to-plane ICP, the best fitness
placed, no rejection rule) run in the same process on the same cases, judged by the same check
(`score`), with its time: a row under each case in the summary.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "scannet_scenes"
CACHE = ROOT / "bench" / ".cache" / "scannet"


FITS: dict = {}      # the scans' alignments and instance fits, shared by the builds of one run


#: per NYU40 class, a word for it that names no concept of `vocab.CONCEPTS` (two sets): the
#: labels a user may type that the word table lacks (`--unknown-words`)
UNKNOWN_WORDS = {
    "A": {"chair": "carver", "sofa": "lounge", "table": "trestle", "desk": "workbench", "cabinet": "hutch",
          "bookshelf": "etagere", "shelves": "whatnot", "bed": "mattress", "dresser": "lowboy",
          "night stand": "bedside locker", "toilet": "potty", "sink": "vanity", "bathtub": "jacuzzi",
          "refrigerator": "cooler", "television": "goggle box"},
    "B": {"chair": "bentwood", "sofa": "chaise", "table": "dinette", "desk": "secretary", "cabinet": "pantry",
          "bookshelf": "whatnot", "shelves": "etagere", "bed": "berth", "dresser": "tansu",
          "night stand": "bedside unit", "toilet": "dunny", "sink": "lavabo", "bathtub": "soaker",
          "refrigerator": "chiller", "television": "telescreen"},
}


def relabelled(folder: Path, info: dict, words: dict, tmp: Path) -> tuple[Path, dict]:
    """A copy of the case whose references carry `words[their NYU40 class]` as their label, and
    its summary with those labels."""
    import copy
    import shutil

    out = tmp / folder.name
    shutil.copytree(folder, out, ignore=shutil.ignore_patterns("refined*", "views", "refine.log"))
    manifest = yaml.safe_load((out / "refs" / "refs.yaml").read_text())
    nyu = {r["id"]: r["nyu40"] for r in info["references"]}
    for r in manifest["references"]:
        r["label"] = words[nyu[r["id"]]]
    (out / "refs" / "refs.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    info = copy.deepcopy(info)
    for r in info["references"]:
        r["label"] = words[r["nyu40"]]
    return out, info


def build(case: str, seed: int, data: Path) -> tuple[Path, dict]:
    from conceptgraphs_refobj.synth.scannet import CASES, build_case

    scan_map, scan_ref, seg = CASES[case]
    out = CACHE / f"{case}-s{seed}"
    info = build_case(data / f"{scan_map}.npz", data / f"{scan_ref}.npz" if scan_ref else None, out, seg, seed,
                      progress=True, shared_fits=FITS)
    return out, info


def run_case(folder: Path, overrides: list[str], out: Path) -> tuple[dict, float]:
    """The refine job on the case, composed like the command line (`real_scan.run_case`: a case
    folder holds `map.pkl.gz` and `refs/`); (refobj record, seconds)."""
    from real_scan import run_case as run_folder     # bench/ is this script's folder on sys.path

    return run_folder(folder, overrides, out)


def folded(map_path: Path, gt_path: Path, out: Path) -> Path:
    """The map with its objects merged by their majority ground-truth instance (nearest GT point
    within 5 cm), background objects and objects on no instance kept as they are."""
    from scipy.spatial import cKDTree

    from conceptgraphs_refobj.geometry import box_corners
    from conceptgraphs_refobj.io.gt import load_gt
    from conceptgraphs_refobj.io.mapfile import MapFile, load_map, save_map

    mf = load_map(map_path)
    gt = load_gt(gt_path)
    tree = cKDTree(gt.points)
    groups: dict[int, int] = {}
    objs = []
    for view, obj in zip(mf.scene_objects(), mf.objects):
        if view.is_background or not view.usable or not len(view.points):
            objs.append(dict(obj))
            continue
        d, idx = tree.query(view.points, k=1)
        near = d < 0.05
        if not near.any():
            objs.append(dict(obj))
            continue
        ids, counts = np.unique(gt.instance[idx[near]], return_counts=True)
        inst = int(ids[np.argmax(counts)])
        if inst not in groups:
            groups[inst] = len(objs)
            objs.append(dict(obj))
            continue
        host = objs[groups[inst]]
        host["pcd_np"] = np.concatenate([np.asarray(host["pcd_np"]), np.asarray(obj["pcd_np"])])
        cols = [host.get("pcd_color_np"), obj.get("pcd_color_np")]
        host["pcd_color_np"] = None if any(c is None for c in cols) else np.concatenate([np.asarray(c) for c in cols])
        host["bbox_np"] = box_corners(host["pcd_np"], axis_aligned=True)
    data = {k: v for k, v in mf.data.items() if k != "refobj"}     # its object indices no longer hold
    data["objects"] = objs
    save_map(MapFile(data, mf.layout), out)
    return out


VOXELS = (0.02, 0.05)    # eval.maps' default, and one coarser than the scans' point spacing (see below)


def metrics(map_path: Path, gt_path: Path, tmp: Path) -> dict:
    """mIoU / gIoU (and gIoU folded) at 2 cm (`evaluate_map`'s default) and at 5 cm. The GT is
    the map scan's own points, so a segment (a subset of them) is voxel-exact at 2 cm while a
    placed reference cut from another scan samples the same surface elsewhere (1.7 cm spacing):
    at 2 cm even a perfect placement shares only part of its voxels with the GT; at 5 cm the
    two samplings occupy nearly the same voxels."""
    from conceptgraphs_refobj.eval.maps import evaluate_map

    fold = folded(map_path, gt_path, tmp / f"folded_{map_path.name}")
    out = {}
    for v in VOXELS:
        m, f = evaluate_map(map_path, gt_path, voxel_size=v), evaluate_map(fold, gt_path, voxel_size=v)
        tag = "" if v == VOXELS[0] else f"@{v * 100:.0f}cm"
        out.update({f"miou{tag}": m["miou"], f"giou{tag}": m["giou"], f"giou_folded{tag}": f["giou"],
                    f"miou_folded{tag}": f["miou"]})
        out["n_pred"], out["n_gt"] = m["n_pred"], m["n_gt"]
    return out


def instance_of(folder: Path):
    """map object index -> (majority GT instance, its class) of the case's input map."""
    from conceptgraphs_refobj.eval.placements import object_instances
    from conceptgraphs_refobj.io.gt import load_gt

    inst = object_instances(folder / "map.pkl.gz", folder / "gt.npz")
    gt = load_gt(folder / "gt.npz")
    names = {int(i): str(gt.labels[np.flatnonzero(gt.instance == i)[0]]) for i in set(inst.values())}
    return {k: (v, names[v]) for k, v in inst.items()}, gt


def score(folder: Path, info: dict, rec: dict, rot_tol: float, trans_tol: float) -> dict:
    """Per reference: right / WRONG / missed, the placements' errors, a miss's reasons."""
    from conceptgraphs_refobj.eval.placements import check
    from conceptgraphs_refobj.io.references import load_library

    truth = (yaml.safe_load((folder / "truth.yaml").read_text()) or {}).get("placements", [])
    refs = {r.id: r.points for r in load_library(folder / "refs", seed=0)}
    from conceptgraphs_refobj.synth.scannet import fit_stats

    rows = check(rec, truth, refs, rot_tol=rot_tol, trans_tol=trans_tol)
    objects, gt = instance_of(folder)
    copy_only = {(int(t["object_index"]), t["ref_id"]) for t in truth if t.get("copy")} - {
        (int(t["object_index"]), t["ref_id"]) for t in truth if not t.get("copy")}
    out = []
    for r in info["references"]:
        rid = r["id"]
        mine = [row for row in rows if row["reference"] == rid]
        for row in mine:
            row["on_copy"] = (row["object"], rid) in copy_only
        for row in mine:
            if row["wrong"] and row["object"] in objects:
                inst, cls = objects[row["object"]]
                pts = gt.points[gt.instance == inst]
                T = next(p["T_map_ref"] for p in rec["placements"]
                         if p["ref_id"] == rid and int(p["object_index"]) == row["object"])
                st = fit_stats(refs[rid], pts, np.asarray(T))
                row["on"] = {"instance": int(inst), "class": cls, "same_class": cls == r["nyu40"],
                             "fitness": st["fitness"], "median_m": st["median"]}
        right = [row for row in mine if not row["wrong"]]
        wrong = [row for row in mine if row["wrong"]]
        status = "WRONG" if wrong else ("right" if right else "missed")
        if status == "right" and all(row["on_copy"] for row in right):
            status = "right (copy)"
        reasons = []
        if not mine:
            rej = [p for p in rec.get("rejected", []) if p.get("ref_id") == rid]
            own = set(r["objects"])
            rej.sort(key=lambda p: (p.get("object_index") not in own, p.get("object_index", -1)))
            reasons = [f"obj {p.get('object_index')}{'' if p.get('object_index') in own else ' (not its own)'}: "
                       f"{p.get('reason', '?')}" for p in rej] or ["no candidate"]
        out.append({**r, "status": status, "placements": mine, "reasons": reasons})
    return {"references": out, "n": len(out),
            "right": sum(x["status"].startswith("right") for x in out),
            "wrong": sum(len([p for p in x["placements"] if p["wrong"]]) for x in out),
            "wrong_refs": sum(x["status"] == "WRONG" for x in out),
            "wrong_same_class": sum(1 for x in out for p in x["placements"] if p["wrong"] and p.get("on", {}).get("same_class")),
            "missed": sum(x["status"] == "missed" for x in out),
            "placements": len(rows)}


def reference_row(r: dict) -> str:
    """One reference's line: its own objects (+ copies), where it was placed, the errors, the status."""
    on = ",".join(str(p["object"]) for p in r["placements"]) or "-"
    rot = ",".join("" if p["rot_deg"] is None else f"{p['rot_deg']:.1f}" for p in r["placements"])
    tr = ",".join("" if p["trans_m"] is None else f"{p['trans_m'] * 100:.1f}" for p in r["placements"])
    own = ",".join(map(str, r["objects"])) + (f" +{len(r['copies'])}c" if r["copies"] else "")
    return f"  {r['id']:16s} {r['label'][:16]:16s} {own:12s} {on:10s} {rot:>6s} {tr:>7s}  {r['status']}"


def print_anchor(res: dict, seconds: float) -> None:
    print(f"anchor, a plain FPFH pipeline (bench/naive_fpfh.py): right {res['right']}/{res['n']}   wrong placements "
          f"{res['wrong']}   missed {res['missed']}   {seconds:.1f} s")
    for r in res["references"]:
        print(reference_row(r))


def print_case(name: str, info: dict, res: dict, before: dict, after: dict, seconds: float, build_s: float) -> None:
    e = info["edits"]
    print(f"\n== {name}: map {info['key']['map_scan']}, references from {info['key']['ref_scan'] or 'the same scan'}, "
          f"{info['key']['segmentation']} segmentation, seed {info['key']['seed']} ==")
    fits = f"tight fits in the other scan {info['matched']}" if info["key"]["ref_scan"] else "cut from the map's scan"
    print(f"map: {info['n_objects']} objects ({info['n_background']} background); references {res['n']} "
          f"(furniture instances seen {info['eligible']}, {fits})"
          + (f"; split {len(e['split'])}, fused {len(e['fused'])}, bled {1 if e['bled'] else 0}, renamed "
             f"{e['renamed']}, generic {e['generic']}, no clip_ft {len(e['no_clip'])}" if e["split"] or e["fused"] else ""))
    print(f"  {'reference':16s} {'label':16s} {'own objects':12s} {'placed on':10s} {'rot':>6s} {'trans':>7s}  status")
    for r in res["references"]:
        print(reference_row(r))
        for p in r["placements"]:
            if p["wrong"] and p.get("note"):
                on = p.get("on")
                extra = (f" [GT instance {on['instance']} ({on['class']}): the placed model fits it {on['fitness']:.2f} both "
                         f"ways, median {on['median_m'] * 100:.1f} cm]") if on else ""
                print(f"  {'':16s} WRONG: {p['note']}{extra}")
        for why in r["reasons"][:3]:
            print(f"  {'':16s} missed: {why[:130]}")
        if len(r["reasons"]) > 3:
            print(f"  {'':16s} ... {len(r['reasons']) - 3} more rejection(s)")
    print(f"right {res['right']}/{res['n']}   wrong placements {res['wrong']}   missed {res['missed']}   "
          f"placements {res['placements']}")
    print(f"  {'':8s}{'mIoU':>8s}{'gIoU':>8s}{'gIoU folded':>13s}{'mIoU@5cm':>10s}{'gIoU@5cm':>10s}{'folded@5cm':>12s}"
          f"  objects")
    for label, m in (("before", before), ("after", after)):
        print(f"  {label:8s}{m['miou']:8.3f}{m['giou']:8.3f}{m['giou_folded']:13.3f}{m['miou@5cm']:10.3f}"
              f"{m['giou@5cm']:10.3f}{m['giou_folded@5cm']:12.3f}  {m['n_pred']} (GT {m['n_gt']})")
    print(f"refine {seconds:.1f} s (build {build_s:.1f} s; the refine job's own table: {name}-s{info['key']['seed']}/refine.log)")


def main() -> int:
    from conceptgraphs_refobj.synth.scannet import CASES, HELD_OUT_CASES, QUICK_CASES, TUNED_CASES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--cases", default="all", help=f"comma-separated, or 'all', 'tuned', 'held_out' ({', '.join(CASES)})")
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK_CASES)}")
    ap.add_argument("--seeds", default="0", help="comma-separated seeds (the case's draws and the stage's seed=)")
    ap.add_argument("--rot-tol", type=float, default=10.0, help="degrees")
    ap.add_argument("--trans-tol", type=float, default=0.10, help="metres")
    ap.add_argument("--json", type=Path, default=CACHE / "results.json")
    ap.add_argument("--anchor", action=argparse.BooleanOptionalAction, default=True,
                    help="also run the plain FPFH pipeline (bench/naive_fpfh.py) on every case")
    ap.add_argument("--views", action=argparse.BooleanOptionalAction, default=False,
                    help="hand the refine job the sweep's frames (dataset=<case>/views)")
    ap.add_argument("--unknown-words", choices=sorted(UNKNOWN_WORDS), default=None,
                    help="relabel every reference with a word the word table lacks (a copy of each case)")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    if args.unknown_words and args.views:
        ap.error("--unknown-words and --views: the relabelled copy holds no views")
    if not (args.data / "nyu40.json").exists():
        print(f"skipped: {args.data} not found (the shared ScanNet scans are not part of a user's checkout)")
        return 0
    sets = {"all": list(CASES), "tuned": list(TUNED_CASES), "held_out": list(HELD_OUT_CASES)}
    names = list(QUICK_CASES) if args.quick else sets.get(args.cases, args.cases.split(","))
    unknown = [n for n in names if n not in CASES]
    if unknown:
        print(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(CASES)}", file=sys.stderr)
        return 2
    import open3d as o3d
    from tqdm import tqdm

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    CACHE.mkdir(parents=True, exist_ok=True)
    results, t_all = [], time.perf_counter()
    jobs = [(n, int(s)) for n in names for s in args.seeds.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        for name, seed in tqdm(jobs, desc="scannet cases", unit="case", leave=False):
            t0 = time.perf_counter()
            folder, info = build(name, seed, args.data)
            build_s = time.perf_counter() - t0
            if args.unknown_words:
                folder, info = relabelled(folder, info, UNKNOWN_WORDS[args.unknown_words], Path(tmp) / f"w{len(results)}")
            refined = folder / "refined.pkl.gz"
            with open(folder / "refine.log", "w") as log, contextlib.redirect_stdout(log):
                views = [f"dataset={folder / 'views'}"] if args.views else []
                rec, seconds = run_case(folder, [f"seed={seed}", *views, *args.overrides], refined)
            res = score(folder, info, rec, args.rot_tol, args.trans_tol)
            before = metrics(folder / "map.pkl.gz", folder / "gt.npz", Path(tmp))
            after = metrics(refined, folder / "gt.npz", Path(tmp))
            print_case(name, info, res, before, after, seconds, build_s)
            n_attempts = sum(int(p.get("attempts", 0)) for p in rec.get("placements", []) + rec.get("rejected", []))
            results.append({"case": name, "seed": seed, "key": info["key"], "edits": info["edits"], "views": args.views,
                            **{k: v for k, v in res.items()}, "before": before, "after": after,
                            "seconds": seconds, "build_seconds": build_s, "attempts": n_attempts})
            if args.anchor:
                from naive_fpfh import place_case      # bench/ is this script's folder on sys.path

                t0 = time.perf_counter()
                anchor_rec = place_case(folder)
                anchor_s = time.perf_counter() - t0
                anchor = score(folder, info, anchor_rec, args.rot_tol, args.trans_tol)
                print_anchor(anchor, anchor_s)
                results[-1]["anchor"] = {**anchor, "seconds": anchor_s,
                                         "attempts": sum(p["attempts"] for p in anchor_rec["placements"])}
    condition = "with the sweep's views" if args.views else "the map alone, no views"
    print(f"\nsummary (right: placed within {args.rot_tol:g} deg / {args.trans_tol * 100:g} cm on a piece of its "
          f"instance or of an identical copy; wrong: placements; the metrics before -> after; {condition})")
    print(f"{'case':11s} {'seed':>4s} {'seg':9s} {'refs':>4s} {'right':>5s} {'wrong':>5s} {'(same cls)':>10s} "
          f"{'missed':>6s} {'gIoU':>13s} {'gIoU folded':>13s} {'mIoU':>13s} {'gIoU@5cm':>13s} {'folded@5cm':>13s} "
          f"{'s':>5s} {'attempts':>8s}")
    ba = lambda r, k: f" {r['before'][k]:5.3f}->{r['after'][k]:5.3f}"  # noqa: E731   (before -> after)
    for r in results:
        print(f"{r['case']:11s} {r['seed']:4d} {r['key']['segmentation']:9s} {r['n']:4d} {r['right']:5d} "
              f"{r['wrong']:5d} {r['wrong_same_class']:10d} {r['missed']:6d} {ba(r, 'giou')} {ba(r, 'giou_folded')} "
              f"{ba(r, 'miou')} {ba(r, 'giou@5cm')} {ba(r, 'giou_folded@5cm')} {r['seconds']:5.1f} {r['attempts']:8d}")
        if "anchor" in r:
            a = r["anchor"]
            print(f"{'  anchor':11s} {'':4s} {'':9s} {a['n']:4d} {a['right']:5d} {a['wrong']:5d} {a['wrong_same_class']:10d} "
                  f"{a['missed']:6d} {'-':>13s} {'-':>13s} {'-':>13s} {'-':>13s} {'-':>13s} {a['seconds']:5.1f} "
                  f"{a['attempts']:8d}")
    keys = ("n", "right", "wrong", "wrong_same_class", "missed", "attempts")
    groups = {"tuned": [r for r in results if r["case"] not in HELD_OUT_CASES],
              "held out": [r for r in results if r["case"] in HELD_OUT_CASES]}
    if all(groups.values()):       # a run over both sets: each on its own line (the held-out rooms tune nothing)
        for label, rows in groups.items():
            sub = {k: sum(r[k] for r in rows) for k in keys}
            print(f"{'  ' + label:11s} {'':4s} {'':9s} {sub['n']:4d} {sub['right']:5d} {sub['wrong']:5d} "
                  f"{sub['wrong_same_class']:10d} {sub['missed']:6d}   attempts {sub['attempts']}")
    tot = {k: sum(r[k] for r in results) for k in keys}
    print(f"{'total':11s} {'':4s} {'':9s} {tot['n']:4d} {tot['right']:5d} {tot['wrong']:5d} {tot['wrong_same_class']:10d} "
          f"{tot['missed']:6d}   attempts {tot['attempts']}, refine {sum(r['seconds'] for r in results):.0f} s "
          f"({time.perf_counter() - t_all:.0f} s in all)")
    anchors = [r["anchor"] for r in results if "anchor" in r]
    if anchors:
        at = {k: sum(a[k] for a in anchors) for k in ("n", "right", "wrong", "wrong_same_class", "missed", "attempts")}
        print(f"{'  anchor':11s} {'':4s} {'':9s} {at['n']:4d} {at['right']:5d} {at['wrong']:5d} {at['wrong_same_class']:10d} "
              f"{at['missed']:6d}   attempts {at['attempts']}, plain FPFH {sum(a['seconds'] for a in anchors):.0f} s")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1, default=float))
    print(f"results: {args.json.relative_to(ROOT) if args.json.is_relative_to(ROOT) else args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
