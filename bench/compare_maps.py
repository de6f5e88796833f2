"""Are two saved maps the same map? Every object array and every record entry compared exactly;
only wall-clock fields (`mapping_time_s`, `runtime_s`, ...) are left out.

    python bench/compare_maps.py A.pkl.gz B.pkl.gz

The check behind "behaviour unchanged" in docs/RESULTS.md: the same command run with two
versions of the code (e.g. `git worktree add ../old <commit>`) must write the same map.
Exit 0 when identical, 1 with the first differences otherwise.
"""

from __future__ import annotations

import sys

import numpy as np

from conceptgraphs_refobj.io.mapfile import load_map

TIMING = {"mapping_time_s", "runtime_s", "stage_s", "elapsed_s", "time_s", "refine_s"}


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in TIMING}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def differences(a, b, path="", out=None, limit=20) -> list[str]:
    out = [] if out is None else out
    if len(out) >= limit:
        return out
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            out.append(f"{path}: keys differ ({sorted(map(str, set(a) ^ set(b)))})")
        for k in a.keys() & b.keys():
            differences(a[k], b[k], f"{path}.{k}", out, limit)
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            out.append(f"{path}: {len(a)} vs {len(b)} entries")
        for i, (x, y) in enumerate(zip(a, b)):
            differences(x, y, f"{path}[{i}]", out, limit)
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and np.array_equal(a, b)):
            out.append(f"{path}: arrays differ")
    elif type(a) is not type(b) or a != b:
        out.append(f"{path}: {str(a)[:60]!r} vs {str(b)[:60]!r}")
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    a, b = (_strip(load_map(p).data) for p in argv)
    diff = differences(a, b)
    if diff:
        print("DIFFERENT:\n  " + "\n  ".join(diff))
        return 1
    print(f"identical: {argv[0]} and {argv[1]} ({len(a['objects'])} objects, wall-clock fields left out)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
