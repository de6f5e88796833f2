"""Where a run with worker processes spends its time: one worker against N, side by side.

    OMP_NUM_THREADS=1 python bench/pool_timeline.py [--workload room] [--workers 2]
    OMP_NUM_THREADS=1 python bench/pool_timeline.py --case ../shared/data/scan2cad_scene0470_00

Runs the stage in this process on a map and its references (the bench room of
`bench/stage_perf.py` by default, or any folder holding `map.pkl.gz` and `refs/`), once with
`workers=1` and once with `workers=N`, and prints from each run's `RefineReport.pair_times`
(per pair task: process, start, end): the stage time, the time until the first pair started
(preparing the pairs; with N workers also their processes starting), the pair time per process,
the same pairs' time in the one-process run (how much slower a pair is beside others), the idle
tail (the last process's end against the first's), how many times references were prepared
(once per reference in each process that ran one of its pairs), and the speed-up. Peak RSS is
this process's.
"""

from __future__ import annotations

import argparse
import resource
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def run_once(case: Path, workers: int):
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.io.mapfile import load_map
    from conceptgraphs_refobj.session import RefineSession

    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        cfg = compose(config_name="refine_app", overrides=["map=m", "refs=r", "out=o", "progress=false",
                                                           f"workers={workers}"])
    session = RefineSession.from_config(cfg, case / "refs")
    _, report = session.refine_map(load_map(case / "map.pkl.gz"))
    return report


def summary(report, alone: dict | None) -> dict:
    times = report.pair_times
    per: dict[int, list] = {}
    for key, pid, start, end in times:
        per.setdefault(pid, []).append((key, start, end))
    busy = {pid: sum(e - s for _, s, e in rows) for pid, rows in per.items()}
    ends = [max(e for _, _, e in rows) for rows in per.values()]
    out = {"stage_s": report.runtime_s, "processes": len(per),
           "first_pair_s": min(s for _, _, s, _ in times) - report.started_at if times else 0.0,
           "pairs_s": sum(busy.values()), "busiest_s": max(busy.values(), default=0.0),
           "tail_s": max(ends) - min(ends) if ends else 0.0, "placed": len(report.placements),
           # a reference is prepared (features, trees, normals, ICP clouds) once in each process that runs one of its pairs
           "preparations": len({(pid, key[0]) for key, pid, _, _ in times})}
    if alone is not None:
        out["same_pairs_alone_s"] = sum(alone[key] for key, _, _, _ in times)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workload", default="room", help="a workload of bench/stage_perf.py (built once, cached)")
    ap.add_argument("--case", type=Path, default=None, help="a folder with map.pkl.gz and refs/ instead")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.case is not None:
        case = args.case
    else:
        from stage_perf import workload

        case = workload(args.workload)
    one = run_once(case, 1)
    alone = {key: end - start for key, _, start, end in one.pair_times}
    many = run_once(case, args.workers)
    a, b = summary(one, None), summary(many, alone)
    print(f"{case}: {len(one.pair_times)} pair tasks; placements {a['placed']} and {b['placed']}")
    rows = [("stage s", "stage_s"), ("until the first pair s", "first_pair_s"), ("pair time, all processes s", "pairs_s"),
            ("the busiest process s", "busiest_s"), ("idle tail s", "tail_s"),
            ("references prepared", "preparations")]
    print(f"{'':30s} {'1 worker':>10s} {f'{args.workers} workers':>10s}")
    for label, k in rows:
        fmt = "10d" if isinstance(a[k], int) else "10.2f"
        print(f"{label:30s} {a[k]:{fmt}} {b[k]:{fmt}}")
    print(f"{'the same pairs alone s':30s} {'':>10s} {b['same_pairs_alone_s']:10.2f}   "
          f"(a pair beside others takes {b['pairs_s'] / max(b['same_pairs_alone_s'], 1e-9):.2f}x)")
    print(f"speed-up: {a['stage_s'] / b['stage_s']:.2f}x   (ideal {args.workers}x; the pairs alone split evenly: "
          f"{a['stage_s'] / (a['stage_s'] - a['pairs_s'] + a['pairs_s'] / args.workers):.2f}x)")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB (this process)")


if __name__ == "__main__":
    main()
