"""PREDATOR (shipped small model) against FPFH + RANSAC + ICP on the same object-to-partial pairs.

    python bench/predator_vs_fpfh.py [--seeds 4] [--weights PATH] [--skip-forward]
                                     [--new-weights PATH] [--real-only | --no-real]

Pairs (`synth.trials.make_trial`): a reference sampled from the model and an
independent partial view (a plane cut keeping `keep` of the surface, Gaussian
noise, 1 cm map voxel) in a random pose, for chair, table, sofa, desk, bed.
  normal: keep 30-90 %, noise 0-10 mm;   low: keep 10-30 %, noise 5 mm.
Success: rotation < 5 deg and centroid translation < 5 cm. Each registrar runs
in its own child process so that its peak RSS (getrusage) is its own; the
reported time is wall time per pair (including PREDATOR's network).
Also times one forward pass of the indoor preset on 5k + 5k points (random
weights) and of the small preset on 1k + 1k points, one torch thread.

**Real low-overlap pairs** (when `../shared/data/scannet_scenes` is there): one physical object
in two real scans of a room *held out of training* (`training.pairs.HELD_OUT_ROOMS`: scene0005,
scene0010), each side as a short camera sweep of its own scan sees it, the true relative pose
from the tight ICP fit of the full instances (`training.pairs.real_pairs`, seed 0, cached in
`bench/.cache/`); the reference side moved to a frame of its own (random yaw and offset, z up,
as the ScanNet cases' references), the map side in its scan's frame. Binned by overlap (20-40 %,
40-60 %, > 60 %); success = rotation < 10 deg and centroid translation < 10 cm (the objects'
symmetries are not discounted: a table turned 180 degrees counts as a failure). Registrars: FPFH
6-DoF and 4-DoF (`gravity: on`, both up axes +z), the shipped PREDATOR 6-DoF and 4-DoF, and,
with `--new-weights`, a newly trained model (6-DoF and 4-DoF).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

KINDS = ("chair", "table", "sofa", "desk", "bed")
NORMAL_KEEP, NORMAL_NOISE = (0.3, 0.5, 0.7, 0.9), (0.0, 0.005, 0.01)
LOW_KEEP = (0.1, 0.2, 0.3)


def pairs(seeds: int):
    out = []
    for kind in KINDS:
        for s in range(seeds):
            out.append(("normal", kind, 3000 + s, NORMAL_KEEP[s % 4], NORMAL_NOISE[(s + KINDS.index(kind)) % 3]))
            out.append(("low", kind, 4000 + s, LOW_KEEP[s % 3], 0.005))
    return out


ROOT = Path(__file__).resolve().parents[1]
SCANS = ROOT.parent / "shared" / "data" / "scannet_scenes"
REAL_CACHE = ROOT / "bench" / ".cache" / "real_pairs_held_out_s0.npz"
BINS = ((0.2, 0.4, "20-40 %"), (0.4, 0.6, "40-60 %"), (0.6, 1.01, "> 60 %"))
Z = np.array([0.0, 0.0, 1.0])


def registrar(method: str, weights: str | None):
    """`fpfh`, `predator` (`weights`: None = shipped), `-4dof` suffixed: gravity on."""
    base, _, dof = method.partition("-")
    gravity = "on" if dof == "4dof" else "off"
    if base in ("predator", "new"):
        import torch

        torch.set_num_threads(1)
        from conceptgraphs_refobj.registration.predator.registrar import PredatorRegistrar

        return PredatorRegistrar(voxel_size=0.025, weights=weights, gravity=gravity)
    from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar

    return FPFHRegistrar(voxel_size=0.04, gravity=gravity)   # the first voxel of conf/registrar/fpfh.yaml


def real_pairs() -> list:
    """The held-out rooms' real pairs, the reference side posed in a frame of its own (seeded)."""
    from conceptgraphs_refobj.training.pairs import (HELD_OUT_ROOMS, in_own_frame, load_real_pairs,
                                                     real_pairs as build, save_real_pairs)

    if not REAL_CACHE.exists():
        REAL_CACHE.parent.mkdir(parents=True, exist_ok=True)
        save_real_pairs(build(SCANS, rooms=HELD_OUT_ROOMS, seed=0), REAL_CACHE)
    rng = np.random.default_rng(0)
    out = []
    for p in load_real_pairs(REAL_CACHE):
        reference, T_map_ref = in_own_frame(p, rng)
        out.append({"reference": reference, "observed": p["target"], "T_map_ref": T_map_ref, "overlap": p["overlap"],
                    "nyu40": p["nyu40"], "room": p["room"]})
    return out


def real_child(method: str, weights: str | None) -> None:
    import open3d as o3d

    from conceptgraphs_refobj.synth.trials import pose_error

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    reg = registrar(method, weights)
    rows = []
    for k, p in enumerate(real_pairs()):
        t0 = time.perf_counter()
        res = reg.register(p["reference"], p["observed"], seed=k, up_map=Z, up_ref=Z)
        dt = time.perf_counter() - t0
        rot, trans = pose_error(res.transformation, p["T_map_ref"], p["reference"])
        rows.append({"overlap": p["overlap"], "nyu40": p["nyu40"], "room": p["room"], "rot": rot, "trans": trans,
                     "time": dt})
    print(json.dumps({"rows": rows}))


def real_table(a) -> int:
    methods = ["fpfh", "fpfh-4dof", "predator", "predator-4dof"]
    if a.new_weights:
        methods += ["new", "new-4dof"]
    results = {}
    for method in methods:
        cmd = [sys.executable, __file__, "--real-child", method]
        if method.startswith("new"):
            cmd += ["--weights", a.new_weights]
        elif a.weights and method.startswith("predator"):
            cmd += ["--weights", a.weights]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode:
            print(p.stderr, file=sys.stderr)
            return 1
        results[method] = json.loads(p.stdout.strip().splitlines()[-1])["rows"]
    rows = results["fpfh"]
    rooms = sorted({r["room"] for r in rows})
    counts = [sum(lo <= r["overlap"] < hi for r in rows) for lo, hi, _ in BINS]
    print(f"\nreal cross-scan object pairs, rooms held out of training ({', '.join(rooms)}): {len(rows)} pairs "
          f"({', '.join(f'{name} {n}' for (_, _, name), n in zip(BINS, counts))}); success = rot < 10 deg and "
          f"centroid < 10 cm; s = median seconds per pair")
    print(f"{'registrar':16s}" + "".join(f"{name:>18s}" for _, _, name in BINS) + f"{'all':>14s}{'s/pair':>8s}")
    names = {"fpfh": "FPFH 6-DoF", "fpfh-4dof": "FPFH 4-DoF", "predator": "PREDATOR shipped",
             "predator-4dof": "PREDATOR shp 4DoF", "new": "PREDATOR new", "new-4dof": "PREDATOR new 4DoF"}
    for method in methods:
        rs = results[method]
        ok = lambda r: r["rot"] < 10 and r["trans"] < 0.10  # noqa: E731
        cells = []
        for lo, hi, _ in BINS:
            sel = [r for r in rs if lo <= r["overlap"] < hi]
            cells.append(f"{sum(map(ok, sel))}/{len(sel)}")
        print(f"{names[method]:16s}" + "".join(f"{c:>18s}" for c in cells)
              + f"{sum(map(ok, rs)):>10d}/{len(rs):<3d}{statistics.median(r['time'] for r in rs):8.2f}")
    if not a.new_weights:
        print("PREDATOR new: no model given (--new-weights PATH; the training run on these pairs has not been made)")
    return 0


def child(method: str, seeds: int, weights: str | None) -> None:
    import open3d as o3d

    from conceptgraphs_refobj.synth.trials import make_trial, pose_error

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    reg = registrar(method, weights)
    rows = []
    for group, kind, seed, keep, noise in pairs(seeds):
        trial = make_trial(kind, seed, keep_fraction=keep, noise=noise)
        t0 = time.perf_counter()
        res = reg.register(trial.reference, trial.observed, seed=seed)
        dt = time.perf_counter() - t0
        rot, trans = pose_error(res.transformation, trial.T_map_ref, trial.reference)
        rows.append({"group": group, "kind": kind, "keep": keep, "noise": noise, "rot": rot, "trans": trans, "time": dt})
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({"rows": rows, "peak_mb": peak_mb}))


def forward_timing() -> list[str]:
    import torch

    from conceptgraphs_refobj.registration.predator.model import Predator, count_parameters, preset
    from conceptgraphs_refobj.registration.predator.neighbors import build_pyramid, grid_subsample, to_torch_batch
    from conceptgraphs_refobj.synth import shapes
    from conceptgraphs_refobj.synth.partial import sample_mesh

    torch.set_num_threads(1)
    lines = []
    for name, n in (("indoor", 5000), ("small", 1000)):
        torch.manual_seed(0)
        cfg = preset(name)
        model = Predator(cfg).eval()
        clouds = []
        for i, kind in enumerate(("sofa", "bed")):
            mesh = shapes.build(kind)
            mesh.apply_scale(1.0 if n <= 1000 else 2.0)
            pts, _ = sample_mesh(mesh, 200_000, seed=i, with_color=False)
            sub = grid_subsample(pts, cfg.first_subsampling_dl)
            clouds.append(sub[np.random.default_rng(i).choice(len(sub), n, replace=False)])
        t0 = time.perf_counter()
        pyr = build_pyramid(clouds[0], clouds[1], cfg.num_layers, cfg.first_subsampling_dl, cfg.conv_radius,
                            cfg.neighbor_limits)
        t_pyr = time.perf_counter() - t0
        batch = to_torch_batch(pyr)
        with torch.no_grad():
            model(batch)  # warm-up
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                model(batch)
                times.append(time.perf_counter() - t0)
        lines.append(f"{name:7s} {n}+{n} points, {count_parameters(model) / 1e6:.2f} M params: neighbour pyramid "
                     f"{t_pyr:.2f} s, forward {statistics.median(times):.2f} s (median of 3, 1 torch thread)")
    return lines


def summarise(rows, group):
    sel = [r for r in rows if r["group"] == group]
    ok = [r["rot"] < 5 and r["trans"] < 0.05 for r in sel]
    return (f"{np.mean(ok):5.0%} ({sum(ok)}/{len(ok)})", f"{statistics.median(r['rot'] for r in sel):7.2f}",
            f"{100 * statistics.median(r['trans'] for r in sel):7.2f}", f"{statistics.median(r['time'] for r in sel):6.2f}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--skip-forward", action="store_true")
    ap.add_argument("--new-weights", default=None, help="a newly trained model, for the real pairs' table")
    ap.add_argument("--real-only", action="store_true", help="only the real cross-scan pairs")
    ap.add_argument("--no-real", action="store_true", help="only the synthetic pairs")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--real-child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.child, a.seeds, a.weights)
        return 0
    if a.real_child:
        real_child(a.real_child, a.weights)
        return 0
    if a.real_only:
        if not (SCANS / "nyu40.json").exists():
            print(f"skipped: {SCANS} not found (the shared ScanNet scans are not part of a user's checkout)")
            return 0
        return real_table(a)
    results = {}
    for method in ("fpfh", "predator"):
        cmd = [sys.executable, __file__, "--child", method, "--seeds", str(a.seeds)]
        if a.weights:
            cmd += ["--weights", a.weights]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode:
            print(p.stderr, file=sys.stderr)
            return 1
        results[method] = json.loads(p.stdout.strip().splitlines()[-1])
    n = len(results["fpfh"]["rows"]) // 2
    print(f"cores: {os.cpu_count()} (torch threads 1); {n} normal pairs (keep 30-90 %, noise 0-10 mm), "
          f"{n} low-overlap pairs (keep 10-30 %, noise 5 mm); success = rot < 5 deg and trans < 5 cm")
    print(f"{'':10s}{'group':8s}{'success':>14s}{'med rot°':>9s}{'med cm':>8s}{'s/pair':>8s}{'peak RSS MB':>13s}")
    for method in ("fpfh", "predator"):
        for group in ("normal", "low"):
            s = summarise(results[method]["rows"], group)
            print(f"{method:10s}{group:8s}{s[0]:>14s}{s[1]:>9s}{s[2]:>8s}{s[3]:>8s}{results[method]['peak_mb']:13.0f}")
    for group in ("normal", "low"):
        for kind in KINDS:
            cells = []
            for method in ("fpfh", "predator"):
                sel = [r for r in results[method]["rows"] if r["group"] == group and r["kind"] == kind]
                cells.append(f"{method} {sum(r['rot'] < 5 and r['trans'] < 0.05 for r in sel)}/{len(sel)}")
            print(f"  {group:7s}{kind:7s}" + "   ".join(cells))
    if not a.skip_forward:
        for line in forward_timing():
            print(line)
    if not a.no_real and (SCANS / "nyu40.json").exists():
        return real_table(a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
