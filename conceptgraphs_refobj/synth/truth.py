"""Compare a refined example map with its ground truth: `python -m conceptgraphs_refobj.synth.truth DIR`.

Reads DIR/map_refined.pkl.gz (or the file given as `refined=`) and DIR/truth.yaml
and prints, per reference instance, whether it was placed and the pose error.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import yaml

from ..geometry import rotation_angle_deg, transform_points
from ..io.mapfile import load_map


def compare(refined: Path, truth: Path) -> list[dict]:
    rec = load_map(refined).data.get("refobj", {"placements": [], "rejected": []})
    placed = {p["object_index"]: p for p in rec["placements"]}
    rows = []
    for t in yaml.safe_load(truth.read_text())["placements"]:
        p = placed.get(t["object_index"])
        row = {"object": t["object_index"], "reference": t["ref_id"], "placed": p is not None}
        if p is not None:
            T, G = np.asarray(p["T_map_ref"]), np.asarray(t["T_map_ref"])
            row["rot_deg"] = rotation_angle_deg(T[:3, :3], G[:3, :3])
            origin = np.zeros((1, 3))
            row["trans_cm"] = 100 * float(np.linalg.norm(transform_points(T, origin) - transform_points(G, origin)))
            row["right_reference"] = p["ref_id"] == t["ref_id"]
        rows.append(row)
    truth_idx = {t["object_index"] for t in yaml.safe_load(truth.read_text())["placements"]}
    for idx, p in placed.items():
        if idx not in truth_idx:
            rows.append({"object": idx, "reference": p["ref_id"], "placed": True, "false_placement": True})
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    folder = Path(next((a for a in argv if "=" not in a), "demo_out"))
    opts = dict(a.split("=", 1) for a in argv if "=" in a)
    refined = Path(opts.get("refined", folder / "map_refined.pkl.gz"))
    rows = compare(refined, folder / "truth.yaml")
    print(f"{'object':>6s}  {'reference':14s} {'placed':7s} {'rot err':>8s} {'trans err':>10s}")
    for r in rows:
        if r.get("false_placement"):
            print(f"{r['object']:6d}  {r['reference']:14s} FALSE PLACEMENT (no reference belongs here)")
        elif r["placed"]:
            print(f"{r['object']:6d}  {r['reference']:14s} {'yes':7s} {r['rot_deg']:7.2f}° {r['trans_cm']:8.2f} cm")
        else:
            print(f"{r['object']:6d}  {r['reference']:14s} {'no':7s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
