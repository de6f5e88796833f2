"""Stage performance: our schedule against the paper-faithful one, side by side, on synthetic maps.

    python bench/stage_perf.py                       # room + scaling series, 3 runs each
    python bench/stage_perf.py --house --mapper      # also the 10-room house and the in-mapper share
    python bench/stage_perf.py --quick               # 1 run, room only (a smoke check)
    python bench/stage_perf.py --quick --runs 3 --schedules ours,ours-2w   # workers, warm medians

Workloads (`conceptgraphs_refobj.synth.workload`, built once under bench/.cache/):
room = 80 objects + floor/walls (10 references x 2 instances, 2 same-label distractors,
clutter; ~0.55 M points); scaling = 20 / 80 / 320 objects (1x, 4x, 16x); house = 10 rooms.

Schedules, each run in a fresh process (peak RSS is that process's):
  paper    the paper's procedure done naively: FPFH at 0.02 and 0.10 m, three tries each,
           first fitness >= 0.7 wins, no feature caching, one ICP at full resolution
  ours     the default config (extent-relative voxels, best-of with early exit, cached
           features, coarse-to-fine ICP) in one process (`workers=1`; both schedules); disk
           cache cold on the first run, warm after
  ours-N   the same with `workers=N` processes (the default `workers: auto` on N cores)

The paper-faithful schedule runs `--paper-runs` times (default 1: it is slow); ours `--runs`.
Reported per schedule (median over runs): stage wall time (matching + registration +
verification, the embedder already loaded), time per candidate pair, registrations
attempted, placements, peak RSS, gIoU / mIoU after refinement (before: the input map).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CACHE = HERE / ".cache"

SCHEDULES = {
    "paper": ["strategy=paper", "acceptance=threshold", "registrar.voxel_size=[0.02,0.1]", "registrar.cache=false",
              "registrar.icp_mode=full", "workers=1"],
    "ours": ["workers=1"],        # one process: the default (`workers: auto`) is the ours-<N>w row on N cores
}
WORKLOADS = {  # name: (rooms, objects per room)
    "scale-1x": (1, 20), "room": (1, 80), "scale-16x": (4, 80), "house": (10, 80),
}


def workload(name: str) -> Path:
    from conceptgraphs_refobj.synth.workload import build_workload

    rooms, per_room = WORKLOADS[name]
    out = CACHE / "workloads" / f"{name}-r{rooms}-o{per_room}"
    if not (out / "map.pkl.gz").exists():
        print(f"building workload {name} ({rooms} room(s) x {per_room} objects) in {out}", flush=True)
        CACHE.mkdir(parents=True, exist_ok=True)        # a fresh checkout has no bench/.cache yet
        tmp = Path(tempfile.mkdtemp(dir=CACHE))
        build_workload(tmp, rooms=rooms, objects_per_room=per_room, seed=0)
        if out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.rename(out)
    return out


def child(work: Path, overrides: list[str]) -> dict:
    """One measured stage run (this process only); prints one JSON line."""
    import open3d as o3d
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.config import load_stage_library
    from conceptgraphs_refobj.eval.maps import evaluate_map
    from conceptgraphs_refobj.io.mapfile import load_map, save_map
    from conceptgraphs_refobj.session import RefineSession

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        cfg = compose(config_name="refine_app", overrides=["map=m", "refs=r", "out=o", "progress=false", *overrides])
    mapfile = load_map(work / "map.pkl.gz")
    t0 = time.perf_counter()
    library = load_stage_library(cfg, work / "refs")
    t_lib = time.perf_counter() - t0
    session = RefineSession.from_config(cfg, library=library)
    session.stage.embedder.embed_texts(["warm-up"])      # model load is not the stage's cost
    objects = mapfile.scene_objects()
    t0 = time.perf_counter()
    refined, report = session.refine_map(mapfile)
    t_stage = time.perf_counter() - t0
    peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
               resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024.0  # workers are children
    with tempfile.TemporaryDirectory() as tmp:
        out = save_map(refined, Path(tmp) / "refined.pkl.gz")
        after = evaluate_map(out, work / "gt.npz")
    # every placement against the workload's true poses (a wrong one is a bug, not a cost)
    import yaml

    from conceptgraphs_refobj.eval.placements import check

    truth = yaml.safe_load((work / "truth.yaml").read_text())["placements"]
    rows = check(refined.data["refobj"], truth, {r.id: r.points for r in library})
    wrong = sum(r["wrong"] for r in rows)
    pairs = len([d for d in report.decisions if d.attempts])
    return {"stage_s": t_stage, "library_s": t_lib, "pairs": pairs, "attempts": report.n_attempts,
            "placed": len(report.placements), "wrong": wrong, "peak_rss_mb": peak, "giou": after["giou"],
            "miou": after["miou"],
            "objects": len(objects), "points": int(sum(len(o.points) for o in objects))}


def run_child(work: Path, overrides: list[str]) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(work), "--", *overrides]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"child failed ({' '.join(overrides)}):\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def baseline(work: Path) -> dict:
    from conceptgraphs_refobj.eval.maps import evaluate_map

    m = evaluate_map(work / "map.pkl.gz", work / "gt.npz")
    return {"giou": m["giou"], "miou": m["miou"]}


def measure(name: str, schedules: dict, runs: int, table: list, paper_runs: int = 1) -> None:
    from tqdm import tqdm

    work = workload(name)
    base = baseline(work)
    disk = CACHE / "features" / name
    shutil.rmtree(disk, ignore_errors=True)            # the first 'ours' run starts cold
    rows = {}
    for sched, overrides in schedules.items():
        extra = [f"cache_dir={disk}"] if sched.startswith("ours") else []
        n = paper_runs if sched == "paper" else runs
        results = [run_child(work, [*overrides, *extra]) for _ in tqdm(range(n), desc=f"{name}/{sched}", leave=False)]
        med = {k: statistics.median(r[k] for r in results) for k in results[0]}
        med["cold_stage_s"] = results[0]["stage_s"]
        med["runs"] = n
        rows[sched] = med
    for sched, med in rows.items():
        ratio = rows["paper"]["stage_s"] / med["stage_s"] if "paper" in rows else float("nan")
        table.append({"workload": name, "schedule": sched, **med, "giou_before": base["giou"],
                      "miou_before": base["miou"], "speedup_vs_paper": ratio})


def mapper_share(runs: int) -> dict:
    """Stage share of the embedded mapper's total time on the default room (render cached)."""
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.pipeline import ensure_dataset, run_pipeline

    root = CACHE / "data"
    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        cfg = compose(config_name="embedded_mapping",
                      overrides=[f"dataset_root={root}", "+refine=on", "progress=false", "refine.progress=false",
                                 "exp_suffix=bench"])
    ensure_dataset(cfg)
    shares = []
    for _ in range(runs):
        run = run_pipeline(cfg)
        shares.append((run.timings["mapping_s"], run.timings["refine_s"]))
    m = statistics.median(s[0] for s in shares)
    r = statistics.median(s[1] for s in shares)
    return {"mapping_s": m, "refine_s": r, "share": r / (m + r), "runs": runs}


def print_table(rows: list[dict]) -> None:
    cols = [("workload", "{}"), ("schedule", "{}"), ("objects", "{:.0f}"), ("points", "{:.0f}"), ("pairs", "{:.0f}"),
            ("attempts", "{:.0f}"), ("placed", "{:.0f}"), ("wrong", "{:.0f}"), ("stage_s", "{:.2f}"), ("cold_stage_s", "{:.2f}"),
            ("s_per_pair", "{:.3f}"), ("peak_rss_mb", "{:.0f}"), ("giou_before", "{:.3f}"), ("giou", "{:.3f}"),
            ("miou", "{:.3f}"), ("speedup_vs_paper", "{:.1f}x"), ("runs", "{:.0f}")]
    for r in rows:
        r["s_per_pair"] = r["stage_s"] / max(r["pairs"], 1)
    print("| " + " | ".join(c for c, _ in cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f.format(r[c]) for c, f in cols) + " |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--child", type=Path)
    ap.add_argument("--runs", type=int, default=None, help="runs per cell (default 3; 1 with --quick)")
    ap.add_argument("--quick", action="store_true", help="one run, room only")
    ap.add_argument("--house", action="store_true", help="also the 10-room house (slow)")
    ap.add_argument("--mapper", action="store_true", help="also the stage's share of embedded mapping time")
    ap.add_argument("--workers", type=int, default=2, help="also run ours with this many workers (0: skip)")
    ap.add_argument("--paper-runs", type=int, default=1, help="runs of the (slow) paper-faithful schedule")
    ap.add_argument("--json", type=Path, default=None, help="write all rows here")
    ap.add_argument("--schedules", default=None,
                    help="comma-separated subset of the schedules (paper, ours, ours-<N>w); default: all")
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.overrides)))
        return 0
    CACHE.mkdir(exist_ok=True)
    runs = args.runs or (1 if args.quick else 3)
    schedules = dict(SCHEDULES)
    if args.workers > 1:
        schedules[f"ours-{args.workers}w"] = [f"workers={args.workers}"]
    if args.schedules:
        keep = args.schedules.split(",")
        unknown = sorted(set(keep) - set(schedules))
        if unknown:
            ap.error(f"unknown schedule(s) {unknown}; choose from {sorted(schedules)}")
        schedules = {k: v for k, v in schedules.items() if k in keep}
    names = ["room"] if args.quick else ["scale-1x", "room", "scale-16x"]
    rows: list[dict] = []
    print(f"machine: {os.cpu_count()} cores; python {sys.version.split()[0]}; {runs} run(s) per cell, medians")
    for name in names:
        measure(name, schedules, runs, rows, args.paper_runs)
    if args.house:
        measure("house", schedules, 1, rows, 1)
    print_table(rows)
    if args.mapper:
        share = mapper_share(1 if args.quick else 3)
        print(f"\nembedded mapper, room0_like (400 frames, stride 4): mapping {share['mapping_s']:.1f} s, "
              f"refine {share['refine_s']:.1f} s -> stage share {share['share']:.1%} (median of {share['runs']})")
        rows.append({"mapper_share": share})
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
