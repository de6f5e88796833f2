#!/usr/bin/env bash
# Baseline vs refined metrics on the synthetic scenes: bash bench/scenes_table.sh [OUT_DIR] [FRAMES] [SCALE] [STRIDE]
set -euo pipefail
OUT=${1:-scenes_out}; FRAMES=${2:-400}; SCALE=${3:-0.5}; STRIDE=${4:-4}
PY=${PYTHON:-python3}
for scene in room0_like room2_like; do
  d="$OUT/$scene"
  [ -f "$d/scene-v2" ] || { rm -rf "$d"; $PY -m conceptgraphs_refobj.synth out="$d" scene=$scene frames=$FRAMES scale=$SCALE progress=false && touch "$d/scene-v2"; }
  $PY -m conceptgraphs_refobj.map dataset="$d" out="$d/map.pkl.gz" stride=$STRIDE progress=false
  $PY -m conceptgraphs_refobj.refine map="$d/map.pkl.gz" refs="$d/refs" dataset="$d" out="$d/refined.pkl.gz" progress=false hydra.run.dir="$d/run" > "$d/refine.log" 2>&1
  $PY -m conceptgraphs_refobj.eval.placements refined="$d/refined.pkl.gz" truth="$d/refs/truth.yaml" map="$d/map.pkl.gz" gt="$d" > "$d/placements.txt"
  cat "$d/placements.txt"
  $PY -m conceptgraphs_refobj.evaluate pred="$d/map.pkl.gz" gt="$d" out="$d/metrics_baseline.json" hydra.run.dir="$d/run" > /dev/null
  $PY -m conceptgraphs_refobj.evaluate pred="$d/refined.pkl.gz" gt="$d" out="$d/metrics_refined.json" hydra.run.dir="$d/run" > /dev/null
done
$PY - "$OUT" <<'PYEOF'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
print("| scene | map | mIoU | gIoU | unmatched | orphans | placements (wrong) |")
print("|---|---|---|---|---|---|---|")
for scene in ("room0_like", "room2_like"):
    for kind in ("baseline", "refined"):
        m = json.loads((out / scene / f"metrics_{kind}.json").read_text())
        placed = ""
        if kind == "refined":
            last = [l for l in (out / scene / "placements.txt").read_text().splitlines() if "placement(s)" in l][-1]
            placed = last.split(";")[0]
        print(f"| {scene} | {kind} | {m['miou']:.3f} | {m['giou']:.3f} | {m['unmatched']}/{m['n_gt']} | {m['orphans']}/{m['n_pred']} | {placed} |")
PYEOF
