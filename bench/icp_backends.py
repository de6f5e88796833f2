"""ICP backends side by side: our deterministic point-to-plane ICP against small_gicp, on the same pairs.

    OMP_NUM_THREADS=1 python bench/icp_backends.py [--seeds 4] [--real-rooms 2] [--real-objects 3]
                                                  [--deg 5] [--cm 4] [--voxel 0.04] [--fine-voxel 0.015]

Pairs (all seeded, built from data already in the project): the pose benchmark's trials
(`synth.trials.make_trial`: a reference model and an independent half view, 5 mm noise, 1 cm
map voxel), one per shape of `ASYMMETRIC` and seed; and, when `../shared/data/scannet_scenes`
exists, real cross-scan object pairs: the reference is an instance of one scan of a room, the
observation what a short camera sweep of the other scan sees of the same object
(`training.pairs.sweep_view`), the truth their tight fit (`training.pairs.object_fits`; note that
fit is itself our `point_to_plane_icp` on the full-resolution clouds, which favours our backend
a little). Each ICP starts from the truth perturbed by `--deg` degrees about a random axis
through the model's centroid and `--cm` centimetres (each drawn in [0.5, 1] of the value).

Backends, all on `registration.icp.icp_schedule(voxel, fine_voxel)` (the fpfh registrar's
0.04 / 0.015 m: stages (0.04, 0.08), (0.02, 0.04), (0.015, 0.03)) with the same Open3D voxel
downsampling of both clouds per stage and the same iteration cap (30):

- `ours`: `registration.icp.refine_icp` (numpy/cKDTree Gauss-Newton, Open3D normals, radius
  2.5 voxels, max 30 neighbours; no reference cache, so each pair pays its reference's preparation);
- `sg-plane`: small_gicp PLANE_ICP (its normals: 20 nearest neighbours; small_gicp has no
  way to take given normals), max correspondence distance as ours per stage;
- `sg-gicp`: small_gicp GICP (covariances of 20 neighbours on both sides), same distances.

small_gicp runs with 1 and 2 threads (`num_threads`; its OpenMP clause overrides
OMP_NUM_THREADS) and stops on a step under `--sg-rot-eps` rad and `--sg-trans-eps` m (tighter
than its defaults, 1.7e-3 rad / 1e-3 m, to be comparable with our stop rule). Every backend
runs the whole pair list twice; seconds are the faster pass (preparation included: downsampling,
normals / covariances, KD-trees, solve), "bit-identical" says whether both passes gave the same
transforms to the last bit on every pair. Correct: within 2 deg / 2 cm of the truth (rotation
angle, and the model centroid's displacement, as `synth.trials.pose_error`). Peak RSS for the
process.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from conceptgraphs_refobj.geometry import axis_angle, rigid, transform_points
from conceptgraphs_refobj.registration.icp import icp_schedule, make_cloud, refine_icp
from conceptgraphs_refobj.synth.trials import ASYMMETRIC, make_trial, pose_error

ROOT = Path(__file__).resolve().parents[1]
SCANNET = ROOT.parent / "shared" / "data" / "scannet_scenes"
SG_NEIGHBOURS = 20


@dataclass
class Pair:
    name: str
    reference: np.ndarray      # model frame
    observed: np.ndarray       # map frame
    T_map_ref: np.ndarray      # the truth
    init: np.ndarray           # T_ref_obs the ICP starts from (the truth, perturbed)


def perturb(T_map_ref: np.ndarray, reference: np.ndarray, rng: np.random.Generator, deg: float, cm: float) -> np.ndarray:
    """`T_map_ref` turned by deg * U(0.5, 1) degrees about a random axis through the model's
    centroid and shifted by cm * U(0.5, 1) centimetres in a random direction."""
    axis = rng.normal(size=3)
    shift = rng.normal(size=3)
    angle = np.radians(deg * rng.uniform(0.5, 1.0))
    offset = shift / np.linalg.norm(shift) * cm / 100.0 * rng.uniform(0.5, 1.0)
    c = transform_points(T_map_ref, reference.mean(axis=0)[None])[0]
    R = axis_angle(axis / np.linalg.norm(axis), angle) @ T_map_ref[:3, :3]
    return rigid(R, c + offset - R @ reference.mean(axis=0))


def synthetic_pairs(seeds: int, deg: float, cm: float, kinds=ASYMMETRIC) -> list[Pair]:
    out = []
    for s in range(seeds):
        for kind in kinds:
            trial = make_trial(kind, s)
            rng = np.random.default_rng(7_000 + 31 * s + kinds.index(kind))
            init = np.linalg.inv(perturb(trial.T_map_ref, trial.reference, rng, deg, cm))
            out.append(Pair(f"synth {kind} {s}", trial.reference, trial.observed, trial.T_map_ref, init))
    return out


def scannet_pairs(folder: Path, rooms: int, objects: int, deg: float, cm: float, seed: int = 0) -> list[Pair]:
    """Real pairs of the first `rooms` rooms scanned twice: for the first two scans of each, up to
    `objects` tight object fits; the reference is the instance in the first scan (its frame),
    the observation a sweep view of the instance in the second."""
    from conceptgraphs_refobj.synth.scannet import load_scan
    from conceptgraphs_refobj.training.pairs import object_fits, prepare_sweep, room_scans, sweep_view

    rng = np.random.default_rng(seed)
    out = []
    for room, paths in list(room_scans(folder).items())[:rooms]:
        a, b = load_scan(paths[0]), load_scan(paths[1])
        prepared = prepare_sweep(b)
        for fit in object_fits(a, b, objects):
            reference = a.points[a.of(fit["a"])]
            observed = b.points[sweep_view(b, fit["b"], rng, prepared=prepared)]
            if len(observed) < 100:
                continue
            T = np.asarray(fit["T"], np.float64)        # scan b <- scan a: T_map_ref
            init = np.linalg.inv(perturb(T, reference, rng, deg, cm))
            out.append(Pair(f"{room} {fit['nyu40']} {fit['a']}", reference, observed, T, init))
    return out


def build_pairs(seeds: int = 4, real_rooms: int = 2, real_objects: int = 3, deg: float = 5.0, cm: float = 4.0,
                scannet: Path | None = SCANNET) -> list[Pair]:
    """The bench's pairs: synthetic ones, then real ones when `scannet` exists (and real_rooms > 0)."""
    pairs = synthetic_pairs(seeds, deg, cm)
    if scannet is not None and Path(scannet).is_dir() and real_rooms > 0:
        pairs += scannet_pairs(Path(scannet), real_rooms, real_objects, deg, cm)
    return pairs


# -- backends: each (reference, observed, init T_ref_obs, stages, max_iteration) -> T_ref_obs ----------
def run_ours(reference, observed, init, stages, max_iteration, **_):
    return refine_icp(reference, observed, init, stages[0][0], stages[-1][0], max_iteration, stages=stages)[0]


def run_small_gicp(reference, observed, init, stages, max_iteration, kind="PLANE_ICP", threads=1,
                   rot_eps=1e-4, trans_eps=1e-5):
    import small_gicp

    T = np.asarray(init, np.float64).copy()
    for vox, dist in stages:
        ref = np.asarray(make_cloud(reference, vox).points)
        obs = np.asarray(make_cloud(observed, vox).points)
        if len(obs) < 3 or len(ref) < 3:
            continue
        target, source = small_gicp.PointCloud(ref), small_gicp.PointCloud(obs)
        tree = small_gicp.KdTree(target, num_threads=threads)
        if kind == "GICP":
            small_gicp.estimate_covariances(target, tree, num_neighbors=SG_NEIGHBOURS, num_threads=threads)
            small_gicp.estimate_covariances(source, num_neighbors=SG_NEIGHBOURS, num_threads=threads)
        else:
            small_gicp.estimate_normals(target, tree, num_neighbors=SG_NEIGHBOURS, num_threads=threads)
        res = small_gicp.align(target, source, tree, init_T_target_source=T, registration_type=kind,
                               max_correspondence_distance=dist, num_threads=threads,
                               max_iterations=max_iteration, rotation_epsilon=rot_eps, translation_epsilon=trans_eps)
        T = np.asarray(res.T_target_source, np.float64)
    return T


def backends(with_small_gicp: bool, rot_eps: float, trans_eps: float) -> list[tuple[str, callable, dict]]:
    rows = [("ours", run_ours, {})]
    if with_small_gicp:
        for kind, label in (("PLANE_ICP", "sg-plane"), ("GICP", "sg-gicp")):
            for threads in (1, 2):
                rows.append((f"{label} t{threads}", run_small_gicp,
                             {"kind": kind, "threads": threads, "rot_eps": rot_eps, "trans_eps": trans_eps}))
    return rows


def measure(fn, kwargs, pairs: list[Pair], stages, max_iteration: int) -> dict:
    fn(pairs[0].reference, pairs[0].observed, pairs[0].init, stages, max_iteration, **kwargs)   # warm-up
    passes, secs = [], []
    for _ in range(2):
        t0 = time.perf_counter()
        passes.append([fn(p.reference, p.observed, p.init, stages, max_iteration, **kwargs) for p in pairs])
        secs.append(time.perf_counter() - t0)
    errs = [pose_error(np.linalg.inv(T), p.T_map_ref, p.reference) for T, p in zip(passes[0], pairs)]
    rot, trans = [e[0] for e in errs], [e[1] for e in errs]
    return {"seconds": min(secs), "correct": float(np.mean([r < 2 and t < 0.02 for r, t in errs])),
            "rot": statistics.median(rot), "trans": statistics.median(trans),
            "identical": all(np.array_equal(x, y) for x, y in zip(*passes)), "T": passes[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4, help="synthetic trials: seeds per shape")
    ap.add_argument("--real-rooms", type=int, default=2, help="ScanNet rooms (0: none)")
    ap.add_argument("--real-objects", type=int, default=3, help="tight object fits per room")
    ap.add_argument("--deg", type=float, default=5.0, help="initial rotation error (at most, degrees)")
    ap.add_argument("--cm", type=float, default=4.0, help="initial offset (at most, cm)")
    ap.add_argument("--voxel", type=float, default=0.04, help="icp_schedule's coarse voxel (m)")
    ap.add_argument("--fine-voxel", type=float, default=0.015, help="icp_schedule's fine voxel (m)")
    ap.add_argument("--max-iteration", type=int, default=30)
    ap.add_argument("--sg-rot-eps", type=float, default=1e-4, help="small_gicp's rotation stop (rad)")
    ap.add_argument("--sg-trans-eps", type=float, default=1e-5, help="small_gicp's translation stop (m)")
    args = ap.parse_args(argv)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    try:
        import small_gicp  # noqa: F401
        have_sg = True
    except ImportError:
        have_sg = False
        print("small_gicp is not installed (pip install small_gicp): only our ICP is measured")

    t0 = time.perf_counter()
    pairs = build_pairs(args.seeds, args.real_rooms, args.real_objects, args.deg, args.cm)
    build_s = time.perf_counter() - t0
    real = sum(not p.name.startswith("synth") for p in pairs)
    stages = icp_schedule(args.voxel, args.fine_voxel)
    rows = [(name, measure(fn, kw, pairs, stages, args.max_iteration))
            for name, fn, kw in backends(have_sg, args.sg_rot_eps, args.sg_trans_eps)]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"cores: {os.cpu_count()}  OMP_NUM_THREADS: {os.environ.get('OMP_NUM_THREADS', '-')}  "
          f"pairs: {len(pairs)} ({len(pairs) - real} synthetic, {real} ScanNet)  built in {build_s:.0f} s  "
          f"init error: <= {args.deg:g} deg, <= {args.cm:g} cm  stages: "
          f"{', '.join(f'({v:g}, {d:g})' for v, d in stages)}  max it: {args.max_iteration}  "
          f"small_gicp eps: {args.sg_rot_eps:g} rad, {args.sg_trans_eps:g} m  peak RSS: {peak_mb:.0f} MB")
    base = rows[0][1]
    print(f"{'backend':12s} {'seconds':>8s} {'ratio':>7s} {'<2deg/2cm':>10s} {'median deg':>11s} "
          f"{'median cm':>10s} {'max |dT| vs ours':>17s} {'bit-identical':>14s}")
    for name, r in rows:
        diff = max(float(np.abs(a - b).max()) for a, b in zip(r["T"], base["T"]))
        print(f"{name:12s} {r['seconds']:8.2f} {r['seconds'] / base['seconds']:6.2f}x {r['correct']:10.1%} "
              f"{r['rot']:11.3f} {100 * r['trans']:10.3f} {diff:17.2e} {'yes' if r['identical'] else 'NO':>14s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
