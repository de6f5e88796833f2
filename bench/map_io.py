"""Saving and loading a map file: the gzip level `save_map` uses against the others, side by side.

    python bench/map_io.py [--rooms 2]

Builds the stage benchmark's synthetic workload (`synth.workload`, 27 objects per room), then
writes its map at gzip levels 1, 6 and 9 (the chosen one is `io.mapfile.GZIP_LEVEL`) and reads
each back. Prints time, size and the ratio to the chosen level, and the peak RSS.
"""

from __future__ import annotations

import argparse
import gzip
import resource
import tempfile
import time
from pathlib import Path

from conceptgraphs_refobj.io import mapfile
from conceptgraphs_refobj.synth.workload import build_workload


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = build_workload(Path(tmp) / "w", rooms=args.rooms, objects_per_room=24, seed=0)
        m = mapfile.load_map(out / "map.pkl.gz")
        raw = len(gzip.open(out / "map.pkl.gz").read())
        rows = []
        chosen = mapfile.GZIP_LEVEL
        for level in (1, 6, 9):
            path = Path(tmp) / f"level{level}.pkl.gz"
            t0 = time.perf_counter()
            mapfile.save_map(m, path, compresslevel=level)
            t_save = time.perf_counter() - t0
            t0 = time.perf_counter()
            mapfile.load_map(path)
            t_load = time.perf_counter() - t0
            rows.append((level, t_save, t_load, path.stat().st_size))
    base = {r[0]: r for r in rows}[chosen]
    print(f"map of {len(m.objects)} objects, {raw / 1e6:.1f} MB pickled")
    print(f"{'level':>5} {'save s':>7} {'x chosen':>8} {'load s':>7} {'MB':>7} {'size x chosen':>13}")
    for level, ts, tl, size in rows:
        mark = " (chosen)" if level == chosen else ""
        print(f"{level:>5} {ts:7.2f} {ts / base[1]:8.2f} {tl:7.2f} {size / 1e6:7.2f} {size / base[3]:13.3f}{mark}")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
