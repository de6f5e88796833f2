"""Pose accuracy, acceptance and cost of registration strategies, side by side in one run.

    python bench/pose_accuracy.py [--seeds 8] [--strategies default,paper] [--upright] [overrides ...]

For each strategy (composed from conf/ with real Hydra), every trial of
`synth.trials` (reference and an independent half view with 5 mm noise, random
pose, no map around it) is registered and judged by the configured acceptance rules; a
trial is correct within 2 deg / 2 cm, and "accepted" means the rules would place it (for the
adaptive rules: plausible and not ambiguous). The distractor set measures false placements:
the reference's own instance and a look-alike chair (arms, lower back, higher seat) seen
side by side in one map, the exact reference given, geometry-only matching; the look-alike
must stay free. Times are per candidate pair on this machine (median); peak RSS for the process.

`--upright`: the trials stand as furniture does (a random yaw about z instead of a uniformly
random rotation; `make_trial(upright=True)`), and both up axes are known (+z: the model's
up, and the map's, as a floor would give it), so the judge knows the vertical and a registrar
with `registrar.gravity=auto` registers with 4 degrees of freedom; compare with and without
that override. The distractor maps have no floor: their references have no up (6-DoF either way).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time

import open3d as o3d

from conceptgraphs_refobj.config import build_registrars, build_scorer, build_stage, build_strategy, build_verifier
from conceptgraphs_refobj.synth.trials import ASYMMETRIC, distractor_scene, make_trial, pose_error

LOOKALIKE = dict(arms=True, back_h=0.25, seat_h=0.5, seat=0.5)
EXTRA: list[str] = []
PROCEDURES = {"paper": ["strategy=paper", "acceptance=threshold"]}   # the paper's schedule with its rule
UPRIGHT = {"on": False}
Z = (0.0, 0.0, 1.0)


def compose(strategy: str):
    from hydra import compose as hcompose
    from hydra import initialize_config_module

    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        return hcompose(config_name="refine_app", overrides=[*PROCEDURES.get(strategy, [f"strategy={strategy}"]),
                                                             "matcher.feature=none", *EXTRA, "progress=false"])


def evaluate(strategy: str, seeds: int) -> dict:
    cfg = compose(strategy)
    regs, strat, scorer = build_registrars(cfg), build_strategy(cfg), build_scorer(cfg)
    verifier = build_verifier(cfg)
    correct = accepted = wrong_accepted = attempts = 0
    times = []
    n = 0
    for kind in ASYMMETRIC:
        for s in range(seeds):
            up = Z if UPRIGHT["on"] else None
            trial = make_trial(kind, s, upright=UPRIGHT["on"])
            t0 = time.perf_counter()
            judge = verifier.judge(scorer, trial.reference, trial.observed, up=up, map_up=up)
            out = strat.run(regs, trial.reference, trial.observed, judge, 0, (0, s))
            times.append(time.perf_counter() - t0)
            rot, trans = pose_error(out.chosen.result.transformation, trial.T_map_ref, trial.reference)
            ok = rot < 2 and trans < 0.02
            placed = out.accepted and not (verifier.policy.ambiguity and verifier.ambiguous(
                out.chosen.evidence, out.rival.evidence if out.rival else None))
            correct += ok
            accepted += placed
            wrong_accepted += placed and not ok
            attempts += len(out.attempts)
            n += 1
    distractor_placed = 0
    stage = build_stage(cfg)
    for s in range(seeds):
        objs, ref, lookalike = distractor_scene("chair", s, LOOKALIKE)
        report = stage.run(objs, [ref], map_voxel=0.01)
        distractor_placed += any(d.object_index == lookalike for d in report.placements)
    return {"strategy": strategy, "trials": n, "correct": correct / n, "accepted": accepted / n,
            "wrong_accepted": wrong_accepted / n, "distractor_placed": distractor_placed / seeds,
            "attempts": attempts / n, "median_s": statistics.median(times), "total_s": sum(times)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--strategies", default="default,paper")
    ap.add_argument("--upright", action="store_true", help="upright trials, both up axes known (+z)")
    ap.add_argument("overrides", nargs="*", help="stage overrides applied to every strategy, e.g. strategy.stop_quality=0.95")
    args = ap.parse_args()
    EXTRA.extend(args.overrides)
    UPRIGHT["on"] = args.upright
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    rows = [evaluate(s, args.seeds) for s in args.strategies.split(",")]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"cores: {os.cpu_count()}  shapes: {', '.join(ASYMMETRIC)}  seeds: {args.seeds}  "
          f"peak RSS: {peak_mb:.0f} MB  trials: {'upright, up known' if args.upright else 'any rotation'}  "
          f"overrides: {' '.join(args.overrides) or '-'}")
    head = f"{'strategy':10s} {'trials':>6s} {'<2deg/2cm':>10s} {'accepted':>9s} {'wrong acc.':>10s} " \
           f"{'distractor placed':>18s} {'attempts':>9s} {'median s/pair':>14s} {'time ratio':>11s}"
    print(head)
    base = rows[0]["median_s"]
    for r in rows:
        print(f"{r['strategy']:10s} {r['trials']:6d} {r['correct']:10.1%} {r['accepted']:9.1%} "
              f"{r['wrong_accepted']:10.1%} {r['distractor_placed']:18.1%} {r['attempts']:9.2f} "
              f"{r['median_s']:14.2f} {r['median_s'] / base:10.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
