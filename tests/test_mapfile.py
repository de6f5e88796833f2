"""Map file: restricted unpickling, both layouts round-trip, bad files give clear errors."""

from __future__ import annotations

import gzip
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from omegaconf import DictConfig

from conceptgraphs_refobj.errors import InputError, UnsafeMapError
from conceptgraphs_refobj.io.mapfile import load_map, save_map
from support import write_map

pytestmark = pytest.mark.quick


def assert_same(a, b, where="root"):
    assert type(a) is type(b), f"{where}: {type(a)} != {type(b)}"
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} != {list(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, DictConfig):
        assert a == b, where
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


@pytest.mark.parametrize("layout", ["ali-dev", "main"])
def test_round_trip_keeps_every_field(tmp_path, alidev_map_data, main_map_data, layout):
    data = alidev_map_data if layout == "ali-dev" else main_map_data
    src = write_map(tmp_path / "in.pkl.gz", data)
    m = load_map(src)
    assert m.layout == layout
    out = save_map(m, tmp_path / "out.pkl.gz")
    again = load_map(out)
    assert again.layout == layout
    assert_same(data, again.data)
    if layout == "main":
        assert isinstance(again.data["cfg"], DictConfig)
        assert again.voxel_size(0.5) == 0.025


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    path = write_map(tmp_path / "evil.pkl.gz", {"objects": [], "payload": _Evil(marker)})
    with pytest.raises(UnsafeMapError) as err:
        load_map(path)
    assert str(path) in str(err.value) and "system" in str(err.value)
    assert not marker.exists()


def test_torch_tensor_gets_a_hint(tmp_path):
    torch = pytest.importorskip("torch")
    path = write_map(tmp_path / "t.pkl.gz", {"objects": [{"pcd_np": np.zeros((3, 3)), "clip_ft": torch.zeros(4)}]})
    with pytest.raises(UnsafeMapError, match="numpy arrays"):
        load_map(path)


def test_truncated_gzip(tmp_path, alidev_map_data):
    path = write_map(tmp_path / "m.pkl.gz", alidev_map_data)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="truncated or corrupt gzip") as err:
        load_map(path)
    assert str(path) in str(err.value)


def test_corrupt_pickle_and_wrong_content(tmp_path):
    bad = tmp_path / "bad.pkl.gz"
    bad.write_bytes(gzip.compress(b"this is not a pickle"))
    with pytest.raises(InputError, match="corrupt or truncated pickle"):
        load_map(bad)
    notmap = write_map(tmp_path / "list.pkl.gz", [1, 2, 3])
    with pytest.raises(InputError, match="expected a dict"):
        load_map(notmap)
    nokey = write_map(tmp_path / "nokey.pkl.gz", {"foo": 1})
    with pytest.raises(InputError, match="no 'objects' key"):
        load_map(nokey)
    plain = tmp_path / "plain.pkl.gz"
    plain.write_bytes(pickle.dumps({"objects": []}))
    with pytest.raises(InputError, match="not gzip"):
        load_map(plain)
    with pytest.raises(InputError, match="does not exist"):
        load_map(tmp_path / "missing.pkl.gz")


def test_empty_object_list_is_a_logged_skip(tmp_path, caplog):
    path = write_map(tmp_path / "empty.pkl.gz", {"objects": [], "cfg": {}})
    m = load_map(path)
    assert m.objects == [] and "no objects" in m.warnings[0]
    assert "no objects" in caplog.text


def test_nan_points_skip_the_object(tmp_path, alidev_map_data, caplog):
    alidev_map_data["objects"][0]["pcd_np"][5, 1] = np.nan
    m = load_map(write_map(tmp_path / "nan.pkl.gz", alidev_map_data))
    objs = m.scene_objects()
    assert not objs[0].usable and "NaN" in objs[0].skip_reason
    assert objs[1].usable
    assert "object 0 (chair) is left as it is: pcd_np holds 1 NaN/inf point(s)" in caplog.text
    assert m.faults == {0: "pcd_np holds 1 NaN/inf point(s)"}


def test_save_is_atomic_and_leaves_no_temp_on_failure(tmp_path, alidev_map_data):
    m = load_map(write_map(tmp_path / "in.pkl.gz", alidev_map_data))
    target = tmp_path / "out.pkl.gz"
    target.write_bytes(b"previous")
    m.data["objects"].append({"pcd_np": np.zeros((1, 3)), "bad": lambda: 0})  # unpicklable
    with pytest.raises(Exception):
        save_map(m, target)
    assert target.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.pkl.gz", "out.pkl.gz"]


def test_an_atomic_write_gets_the_permissions_open_gives_and_leaves_the_umask(tmp_path, monkeypatch):
    """A new file gets 0666 less the umask, as open() gives; an existing one keeps its mode; the
    process's umask is never set (setting and restoring it would hand another thread's files a
    cleared umask in between)."""
    import stat

    from conceptgraphs_refobj.io.atomic import atomic_write

    old = os.umask(0o027)
    try:
        calls = []
        monkeypatch.setattr(os, "umask", lambda m: calls.append(m) or 0)
        with atomic_write(tmp_path / "new.bin") as fh:
            fh.write(b"x")
        existing = tmp_path / "old.bin"
        existing.write_bytes(b"y")
        existing.chmod(0o604)
        with atomic_write(existing) as fh:
            fh.write(b"z")
        monkeypatch.undo()
    finally:
        os.umask(old)
    assert calls == []
    assert stat.S_IMODE((tmp_path / "new.bin").stat().st_mode) == 0o640
    assert stat.S_IMODE(existing.stat().st_mode) == 0o604 and existing.read_bytes() == b"z"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.bin", "old.bin"]


def test_saved_maps_load_under_numpy_1_module_names(tmp_path, alidev_map_data, main_map_data):
    """Upstream pins numpy 1.24, which has no `numpy._core`: a map written here must name only
    modules numpy 1.x has. Unpickled with `numpy._core` missing, as numpy 1.24 would."""
    import io

    from conceptgraphs_refobj.io.mapfile import MapFile, save_map

    class Numpy124(pickle.Unpickler):
        def find_class(self, module, name):
            if module == "numpy._core" or module.startswith("numpy._core."):
                raise ModuleNotFoundError("No module named 'numpy._core'")
            return super().find_class(module, name)

    for layout, data in (("ali-dev", alidev_map_data), ("main", main_map_data)):
        data = dict(data, extra_scalar=np.float32(2.5), extra_int=np.int64(7))
        out = save_map(MapFile(data, layout, None), tmp_path / f"{layout}.pkl.gz")
        raw = gzip.decompress(out.read_bytes())
        back = Numpy124(io.BytesIO(raw)).load()
        assert back["extra_scalar"] == np.float32(2.5) and isinstance(back["extra_int"], np.int64)
        for a, b in zip(back["objects"], data["objects"]):
            assert np.array_equal(a["pcd_np"], b["pcd_np"]) and a["pcd_np"].dtype == b["pcd_np"].dtype
        assert b"numpy._core" not in raw
        # and the plain numpy-2 reader still reads it
        assert len(pickle.loads(raw)["objects"]) == len(data["objects"])


def test_compare_maps_tool_finds_a_changed_point_and_ignores_wall_clock(tmp_path, alidev_map_data):
    """bench/compare_maps.py, the check behind "behaviour unchanged" in docs/RESULTS.md."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("compare_maps", Path(__file__).parents[1] / "bench" / "compare_maps.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    a = write_map(tmp_path / "a.pkl.gz", alidev_map_data)
    alidev_map_data["cfg"]["mapping_time_s"] = 12.5                  # wall clock only: the same map
    b = write_map(tmp_path / "b.pkl.gz", alidev_map_data)
    assert tool.main([str(a), str(b)]) == 0
    alidev_map_data["objects"][1]["pcd_np"][5, 2] += 1e-9
    c = write_map(tmp_path / "c.pkl.gz", alidev_map_data)
    assert tool.main([str(a), str(c)]) == 1
