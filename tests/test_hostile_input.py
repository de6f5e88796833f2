"""Hostile or careless input: every case a clear error naming the file or key, nothing run,
nothing written, the input untouched. (The crafted-pickle corpus of the restricted unpickler
is in test_mapfile.py.)"""

from __future__ import annotations

import gzip
import os
import pathlib
import pickle
import shutil
import subprocess
import sys

import numpy as np
import pytest
from omegaconf import OmegaConf

from conceptgraphs_refobj.errors import ConfigError, InputError, UnsafeMapError
from conceptgraphs_refobj.io.mapfile import load_map
from conceptgraphs_refobj.io.references import load_library
from conftest import write_map
from test_config import compose_app


def _job(tmp_path, map_path, refs, out=None, *extra):
    from conceptgraphs_refobj.refine import run

    out = out or tmp_path / "out.pkl.gz"
    return run(compose_app([f"map={map_path}", f"refs={refs}", f"out={out}", "progress=false", *extra]))


def test_a_map_cannot_set_state_on_a_class(tmp_path):
    """GLOBAL pathlib.PurePath, then BUILD on the class itself: would rewrite PurePath for the run."""
    payload = b"\\x80\\x04cpathlib\\nPurePath\\n}(X\\x08\\x00\\x00\\x00__repr__X\\x03\\x00\\x00\\x00boou" + b"b."
    path = tmp_path / "m.pkl"
    path.write_bytes(payload.decode("unicode_escape").encode("latin-1"))
    with pytest.raises(UnsafeMapError, match="refused to set state on type 'PurePath'"):
        load_map(path)
    assert "__repr__" not in vars(pathlib.PurePath) or vars(pathlib.PurePath)["__repr__"] != "boo"


def test_a_map_config_is_never_resolved(tmp_path, alidev_map_data, monkeypatch):
    monkeypatch.setenv("REFOBJ_TEST_SECRET", "0.05")
    data = dict(alidev_map_data, cfg=OmegaConf.create({"downsample_voxel_size": "${oc.env:REFOBJ_TEST_SECRET}"}))
    mf = load_map(write_map(tmp_path / "m.pkl.gz", data))
    with pytest.raises(InputError, match="an interpolation") as err:
        mf.voxel_size(0.01)
    assert "0.05" not in str(err.value)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -0.02, 0.0, "0.02", [0.02], True])
def test_bad_map_voxel_is_a_clear_error(tmp_path, alidev_map_data, value):
    data = dict(alidev_map_data, cfg={"downsample_voxel_size": value})
    mf = load_map(write_map(tmp_path / "m.pkl.gz", data))
    with pytest.raises(InputError, match="downsample_voxel_size"):
        mf.voxel_size(0.01)


def test_pipes_and_devices_are_refused_before_reading(tmp_path):
    fifo = tmp_path / "map.fifo"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="not a regular file"):
        load_map(fifo)                       # would block forever on open()
    with pytest.raises(InputError, match="not a regular file"):
        load_map("/dev/zero")               # would read until memory runs out


def test_a_gzip_bomb_stops_at_the_limit(tmp_path):
    path = tmp_path / "bomb.pkl.gz"
    with gzip.open(path, "wb") as fh:
        for _ in range(64):
            fh.write(b"\\0" * (1 << 20))     # 64 MiB of zeros, 64 kB on disk
    assert path.stat().st_size < 1 << 20
    with pytest.raises(InputError, match="decompresses to more than"):
        load_map(path, max_bytes=8 << 20)


def test_deeply_nested_containers_are_refused(tmp_path):
    deep: list = []
    cur = deep
    for _ in range(5000):
        cur.append([])
        cur = cur[0]
    path = tmp_path / "deep.pkl"
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 20000))
    path.write_bytes(pickle.dumps({"objects": [], "junk": deep}, protocol=4))
    with pytest.raises(InputError, match="nested more than"):
        load_map(path)


def _refs(tmp_path, body: str, model=True) -> pathlib.Path:
    d = tmp_path / "refs"
    d.mkdir(exist_ok=True)
    if model:
        import trimesh

        trimesh.creation.box(extents=(0.5, 0.4, 0.3)).export(d / "box.ply")
    (d / "refs.yaml").write_text(body)
    return d


def test_yaml_alias_bomb_is_refused(tmp_path):
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for k in "bcdefghi":
        prev = chr(ord(k) - 1)
        lines.append(f"{k}: &{k} [" + ",".join([f"*{prev}"] * 9) + "]")
    body = "\n".join(lines) + "\nreferences:\n  - {id: x, label: box, file: box.ply, description: *i}\n"
    assert len(body) < 1000
    with pytest.raises(InputError, match="aliases"):
        load_library(_refs(tmp_path, body))


@pytest.mark.parametrize("scale", [".nan", ".inf", "-1", "true"])
def test_bad_scale_is_refused(tmp_path, scale):
    with pytest.raises(InputError, match="'scale' must be a positive, finite number"):
        load_library(_refs(tmp_path, f"references:\n  - {{id: x, label: box, file: box.ply, scale: {scale}}}\n"))


def test_manifest_not_utf8_or_a_directory(tmp_path):
    d = _refs(tmp_path, "references: []\n")
    (d / "refs.yaml").write_bytes(b"references:\n  - {id: \xff\xfe, label: box, file: box.ply}\n")
    with pytest.raises(InputError, match="not UTF-8"):
        load_library(d)
    (d / "refs.yaml").unlink()
    (d / "refs.yaml").mkdir()
    with pytest.raises(InputError, match="not a file"):
        load_library(d)


def test_mesh_with_a_nan_vertex_is_refused(tmp_path):
    import trimesh

    d = _refs(tmp_path, "references:\n  - {id: x, label: box, file: box.ply}\n", model=False)
    m = trimesh.creation.box(extents=(0.5, 0.4, 0.3))
    m.vertices[0, 0] = np.nan
    m.export(d / "box.ply")
    with pytest.raises(InputError, match="NaN/inf vertex"):
        load_library(d)


def test_outputs_are_checked_before_the_stage_runs(tmp_path, example_dir):
    m, refs = example_dir / "map.pkl.gz", example_dir / "refs"
    with pytest.raises(InputError, match="does not exist"):
        _job(tmp_path, m, refs, tmp_path / "missing" / "o.pkl.gz")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(InputError, match="is a file, not a folder"):
        _job(tmp_path, m, refs, tmp_path / "afile" / "o.pkl.gz")
    with pytest.raises(InputError, match="obj_json: the folder"):
        _job(tmp_path, m, refs, None, f"obj_json={tmp_path / 'nope' / 'g.json'}")
    assert not (tmp_path / "out.pkl.gz").exists()


@pytest.mark.parametrize("override,match", [("seed=abc", "invalid stage config"),
                                            ("reference_points=-1", "reference_points must be")])
def test_bad_numbers_on_the_command_line(tmp_path, example_dir, override, match):
    with pytest.raises(ConfigError, match=match):
        _job(tmp_path, example_dir / "map.pkl.gz", example_dir / "refs", None, override)


def test_the_command_exits_2_with_one_line(tmp_path):
    os.mkfifo(tmp_path / "m.fifo")
    p = subprocess.run([sys.executable, "-m", "conceptgraphs_refobj.refine", f"map={tmp_path / 'm.fifo'}",
                        f"refs={tmp_path}", f"out={tmp_path / 'o.pkl.gz'}"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "not a regular file" in p.stderr and "Traceback" not in p.stderr
