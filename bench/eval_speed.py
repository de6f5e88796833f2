"""What the evaluation costs: the symmetry search of every reference model (`eval.poses.
shape_symmetries`, run once per placed reference by every placement check) and the ground truth
of a Replica-layout scene (`io.gt.load_gt`, with and without its walls and floor).

    python bench/eval_speed.py [--refs DIR ...] [--scene DIR]

Without `--refs` it builds the example's library and reads the shared Scan2CAD library and the
cached ScanNet and workload libraries under bench/.cache that exist. It prints each model's
time, the totals, the peak memory, and a digest of every result: the same digest from two
versions of the code (e.g. `git worktree add ../old <commit>`, then `PYTHONPATH=../old python
bench/eval_speed.py`) means they evaluate alike, and their totals are the speed ratio.
"""

from __future__ import annotations

import argparse
import hashlib
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def default_libraries(tmp: Path) -> list[Path]:
    from conceptgraphs_refobj.synth.example import build_example

    found = [build_example(tmp / "example", seed=0) / "refs"]
    shared = ROOT.parent / "shared" / "data" / "scan2cad_scene0470_00" / "refs"
    if shared.is_dir():
        found.append(shared)
    cache = ROOT / "bench" / ".cache"
    for name in ("scannet/0005-real-s0", "scannet/0001-clean-s0", "workloads/room-r1-o80"):
        if (cache / name / "refs" / "refs.yaml").exists():
            found.append(cache / name / "refs")
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--refs", nargs="*", type=Path, help="reference library folders (default: see above)")
    ap.add_argument("--scene", type=Path, help="a Replica-layout scene folder for the GT load "
                                               "(default: the synthetic room, rendered small)")
    args = ap.parse_args()

    from conceptgraphs_refobj.eval.poses import shape_symmetries
    from conceptgraphs_refobj.io.gt import load_gt
    from conceptgraphs_refobj.io.references import load_library
    from conceptgraphs_refobj.vocab import STRUCTURAL_CLASSES

    digest = hashlib.sha256()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        libraries = args.refs or default_libraries(tmp)
        total, rows = 0.0, []
        for lib in libraries:
            for ref in load_library(lib, seed=0):
                pts = np.asarray(ref.points)
                t0 = time.perf_counter()
                syms = shape_symmetries(pts)
                dt = time.perf_counter() - t0
                total += dt
                for R in syms:
                    digest.update(np.ascontiguousarray(R).tobytes())
                rows.append((f"{lib.parent.name}/{ref.id}", len(pts), len(syms) - 1, dt))
        print(f"{'model':36s} {'points':>8s} {'symmetries':>10s} {'s':>7s}")
        for name, n, k, dt in rows:
            print(f"{name:36s} {n:8d} {k:10d} {dt:7.2f}")
        print(f"symmetry search: {len(rows)} models in {total:.1f} s")

        scene = args.scene
        gt_times = []
        if scene is None:
            import subprocess

            scene = tmp / "room"
            subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.synth", f"out={scene}", "scene=room0_like",
                            "seed=0", "frames=20", "scale=0.3"], check=True, capture_output=True)
        for exclude in (None, STRUCTURAL_CLASSES):
            t0 = time.perf_counter()
            gt = load_gt(scene, exclude=exclude)
            gt_times.append(time.perf_counter() - t0)
            digest.update(np.ascontiguousarray(gt.points).tobytes())
            digest.update(np.ascontiguousarray(gt.instance).tobytes())
        print(f"ground truth of {scene.name}: {gt_times[0]:.1f} s with its walls and floor, {gt_times[1]:.1f} s without")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak:.0f} MB; digest of every result {digest.hexdigest()[:16]}")


if __name__ == "__main__":
    main()
