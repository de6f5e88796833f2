"""Crash safety of the writers: a process killed with SIGKILL while it writes a map leaves the
previous file intact (or none), never a partial one; two processes writing the same `out=` at
once leave one valid file. The writer is the one `refine`, the pipelines and the experiment
grid use (`io.mapfile.save_map`, through `io.atomic.atomic_write`)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conceptgraphs_refobj.io.mapfile import load_map

pytestmark = pytest.mark.quick

ROOT = Path(__file__).resolve().parents[1]

# writes maps of ~5 MB to argv[1] in a loop, each tagged with its writer and a counter
WRITER = """
import sys, numpy as np
from conceptgraphs_refobj.io.mapfile import MapFile, save_map
tag, path = sys.argv[2], sys.argv[1]
rng = np.random.default_rng(int(sys.argv[3]))
pts = rng.normal(size=(200_000, 3))
i = 0
while True:
    data = {"objects": [{"pcd_np": pts, "class_name": "chair"}], "writer": tag, "count": i,
            "cfg": {"downsample_voxel_size": 0.02}}
    save_map(MapFile(data, "ali-dev", None), path)
    i += 1
    if len(sys.argv) > 4 and i >= int(sys.argv[4]):
        break
"""


def _start(path: Path, tag: str, seed: int, count: int | None = None) -> subprocess.Popen:
    args = [sys.executable, "-c", WRITER, str(path), tag, str(seed)] + ([str(count)] if count else [])
    return subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _check_complete(path: Path, tags: set[str]) -> dict:
    data = load_map(path).data               # a partial file would fail here (gzip or pickle)
    assert data["writer"] in tags
    assert np.asarray(data["objects"][0]["pcd_np"]).shape == (200_000, 3)
    return data


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")
def test_sigkill_while_writing_leaves_the_old_file_or_none(tmp_path):
    out = tmp_path / "refined.pkl.gz"
    seen_counts = []
    for k, delay in enumerate([0.05, 0.8, 1.3, 1.7, 2.2, 2.9]):
        proc = _start(out, "w", k)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
        if out.exists():
            seen_counts.append(_check_complete(out, {"w"})["count"])
    assert seen_counts, "no run got as far as one complete write: lengthen the delays"
    # the kills left at most temporary files beside it, never under the output's name
    leftovers = [p.name for p in tmp_path.iterdir() if p != out]
    assert all(n.startswith(".refined.pkl.gz.") and n.endswith(".tmp") for n in leftovers)


def test_two_concurrent_writers_leave_one_valid_file(tmp_path):
    out = tmp_path / "out.pkl.gz"
    procs = [_start(out, tag, seed, count=4) for tag, seed in (("a", 1), ("b", 2))]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()
    data = _check_complete(out, {"a", "b"})
    assert data["count"] == 3
    assert [p.name for p in tmp_path.iterdir()] == [out.name]      # no temporary file left behind
