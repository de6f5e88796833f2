"""Every placement of a refined synthetic map checked against the scene's true poses.

    python -m conceptgraphs_refobj.eval.placements refined=REFINED.pkl.gz truth=truth.yaml \
        [map=INPUT.pkl.gz gt=GT]

`truth.yaml` lists `placements` with `instance_id` (a ground-truth instance), `ref_id` and
`T_map_ref` (`synth.direct.TRUTH_KEYS`), plus `object_index` when the map's objects are the
scene's (the example and the workloads). Without `object_index` (the rendered scenes) `map`
and `gt` tell which map object observed which instance, by majority of its points; truth files
written before the schema was one name the instance `object_id`, which is read too. Errors are symmetry-aware (`eval.poses.shape_symmetries`); a placement is **wrong**
beyond 5 degrees or 5 cm, or when it puts a reference on an object that is not an instance of
it. Exit status 0; the table says how many placements are wrong.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import yaml

from ..errors import InputError


def object_instances(map_path: Path, gt_path: Path) -> dict[int, int]:
    """Map object index -> the ground-truth instance most of its points lie on."""
    from scipy.spatial import cKDTree

    from ..io.gt import load_gt
    from ..io.mapfile import load_map

    gt = load_gt(gt_path)
    tree = cKDTree(gt.points)
    out = {}
    for o in load_map(map_path).scene_objects():
        if not o.usable or not len(o.points):
            continue
        _, idx = tree.query(o.points, k=1)
        ids, counts = np.unique(gt.instance[idx], return_counts=True)
        out[o.index] = int(ids[np.argmax(counts)])
    return out


def check(record: dict, truth: list[dict], refs: dict, instances: dict[int, int] | None = None,
          rot_tol: float = 5.0, trans_tol: float = 0.05) -> list[dict]:
    """One row per placement: its truth (if the object is an instance of a reference), errors,
    `wrong`. `refs`: reference id -> model points (reference frame)."""
    from .poses import placement_error, shape_symmetries

    by_object: dict[int, list[dict]] = {}
    for t in truth:
        if "object_index" in t:
            by_object.setdefault(int(t["object_index"]), []).append(t)
        elif instances is not None:
            for oi, inst in instances.items():
                if inst == int(t["instance_id"] if "instance_id" in t else t["object_id"]):
                    by_object.setdefault(oi, []).append(t)
        else:
            raise ValueError("truth lists instance_id entries without object_index: give the input map and the "
                             "ground truth")
    syms: dict[str, list] = {}
    rows = []
    for p in record.get("placements", []):
        oi, rid = int(p["object_index"]), p["ref_id"]
        row = {"object": oi, "reference": rid, "truth": None, "rot_deg": None, "trans_m": None, "wrong": True}
        # on what a split left of an object no input object is its own: the pose must be a true one
        pool = truth if p.get("rest_of") is not None else by_object.get(oi, [])
        options = [t for t in pool if t["ref_id"] == rid]
        if not options:
            others = sorted({t["ref_id"] for t in by_object.get(oi, [])})
            row["note"] = f"object {oi} is an instance of {', '.join(others)}" if others else \
                f"object {oi} is no instance of any reference"
            rows.append(row)
            continue
        pts = refs[rid]
        if rid not in syms:
            syms[rid] = shape_symmetries(pts)
        best = min((placement_error(p["T_map_ref"], t["T_map_ref"], pts, syms[rid], rot_tol, trans_tol)
                    for t in options), key=lambda e: (e["wrong"], e["rot_deg"] + 100 * e["trans_m"]))
        row.update(truth=rid, rot_deg=best["rot_deg"], trans_m=best["trans_m"], wrong=best["wrong"], note="")
        rows.append(row)
    return rows


def print_rows(rows: list[dict], missed: list[str] = ()) -> None:
    print(f"{'object':>6s}  {'reference':14s} {'rot err':>8s} {'trans err':>10s}  verdict")
    for r in rows:
        if r["rot_deg"] is None:
            print(f"{r['object']:6d}  {r['reference']:14s} {'':8s} {'':10s}  WRONG: {r['note']}")
        else:
            verdict = "WRONG (beyond 5 deg / 5 cm)" if r["wrong"] else "right"
            print(f"{r['object']:6d}  {r['reference']:14s} {r['rot_deg']:7.2f}° {r['trans_m'] * 100:7.2f} cm  {verdict}")
    wrong = sum(r["wrong"] for r in rows)
    print(f"{len(rows)} placement(s), {wrong} wrong" + (f"; instances not placed: {', '.join(missed)}" if missed else ""))
    if wrong:
        print(f"{wrong} WRONG placement(s): a wrong placement is a bug, please report it with this map")


def main(argv: list[str] | None = None) -> int:
    from ..io.mapfile import load_map
    from ..io.references import load_library

    from ..cli import UsageError, parse_kv

    usage = ("python -m conceptgraphs_refobj.eval.placements refined=REFINED.pkl.gz truth=truth.yaml "
             "[map=INPUT.pkl.gz gt=GT] [refs=DIR]")
    try:
        opts = parse_kv(argv, {"refined": None, "truth": None, "map": None, "gt": None, "refs": None},
                        required=("refined", "truth"))
    except UsageError as exc:
        print(f"placements: error: {exc}\nusage: {usage}", file=sys.stderr)
        return 2
    try:
        truth_path = Path(opts["truth"])
        if not truth_path.exists():
            raise InputError(truth_path, "truth file does not exist")
        truth = (yaml.safe_load(truth_path.read_text()) or {}).get("placements", [])
        refs_dir = Path(opts.get("refs", truth_path.parent if (truth_path.parent / "refs.yaml").exists()
                                 else truth_path.parent / "refs"))
        refs = {r.id: r.points for r in load_library(refs_dir, seed=0)}
        record = load_map(opts["refined"]).data.get("refobj", {})
        instances = object_instances(Path(opts["map"]), Path(opts["gt"])) if "map" in opts and "gt" in opts else None
        rows = check(record, truth, refs, instances)
    except (InputError, ValueError) as exc:
        print(f"placements: error: {exc}", file=sys.stderr)
        return 2
    placed = {(r["object"], r["reference"]) for r in rows}
    missed = []
    for t in truth:
        if "object_index" in t and (int(t["object_index"]), t["ref_id"]) not in placed:
            missed.append(f"{t['ref_id']} on {t['object_index']}")
    print_rows(rows, missed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
