"""Property-based fuzzing of every input a user hands the tool: map objects, refs.yaml and
meshes, ground-truth files and command-line values.

Each property: the call either succeeds or raises one of our errors (`RefobjError`: the CLI turns
it into exit 2 and one line) whose message names the file or the key; nothing else escapes, and
the input files are byte-identical afterwards. A value in one object never refuses the map: a
malformed object is written back exactly as it was. `make test` runs a bounded, derandomised number
of examples (REFOBJ_FUZZ_EXAMPLES, default 20); `make fuzz` runs many more with fresh randomness.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import pickle
import uuid
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from conceptgraphs_refobj.errors import RefobjError
from support import make_object

pytestmark = pytest.mark.quick

EXAMPLES = int(os.environ.get("REFOBJ_FUZZ_EXAMPLES", "20"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=os.environ.get("REFOBJ_FUZZ_RANDOM") != "1",
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])
SLOW = settings(FUZZ, max_examples=max(3, EXAMPLES // 5))


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _expect_clean(fn, *names: str):
    """Run fn; it returns normally or raises a RefobjError naming one of `names`."""
    try:
        return fn()
    except RefobjError as exc:
        msg = str(exc)
        assert any(n in msg for n in names), f"error names neither {names}: {msg}"
        assert "\n" not in msg.strip(), f"error is more than one line: {msg!r}"
        return exc


# -- values a careless or hostile file may hold ------------------------------------------------
_dtypes = st.sampled_from([np.float64, np.float32, np.float16, np.int64, np.uint8, np.bool_, np.complex64,
                           np.dtype("U3"), np.dtype("S2"), np.longdouble])
_arrays = hnp.arrays(_dtypes, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6),
                     elements=None)
_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                     st.binary(max_size=20), st.uuids())
JUNK = st.recursive(st.one_of(_scalars, _arrays),
                    lambda inner: st.one_of(st.lists(inner, max_size=4), st.tuples(inner, inner),
                                            st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                    max_leaves=12)
OBJECT_KEYS = ["pcd_np", "pcd_color_np", "bbox_np", "clip_ft", "text_ft", "class_name", "captions",
               "consolidated_caption", "n_points", "id", "is_background", "num_detections"]
TOP_KEYS = ["cfg", "edges", "refobj", "class_names", "objects"]


def _valid_map() -> dict:
    rng = np.random.default_rng(0)
    objs = [make_object(rng.uniform(0, 1, (60, 3)), "chair", rng), make_object(rng.uniform(2, 3, (50, 3)), "table", rng)]
    return {"objects": objs, "cfg": {"downsample_voxel_size": 0.02}, "class_names": ["chair", "table"],
            "class_colors": {}, "edges": [{"obj1_index": 0, "obj2_index": 1, "rel_type": "next to",
                                           "num_detections": 1}]}


def _read_map_fully(path: Path, out: Path):
    """Everything the stage and the writers do with a map short of registration: load, the
    stage's view of every object, the voxel, geometric matching, apply an empty report, save."""
    from conceptgraphs_refobj.io.mapfile import apply_report, load_map, save_map
    from conceptgraphs_refobj.match import Matcher
    from conceptgraphs_refobj.stage import RefineReport

    mf = load_map(path)
    objs = mf.scene_objects()
    mf.voxel_size(0.01)
    Matcher(feature="none").match(objs, [], None)
    save_map(apply_report(mf, RefineReport(rule="none")), out)


@FUZZ
@given(where=st.sampled_from(["object", "top"]), index=st.integers(0, 1), key_i=st.integers(0, 100), value=JUNK)
def test_fuzz_map_values(tmp_path, where, index, key_i, value):
    data = _valid_map()
    if where == "object":
        data["objects"][index][OBJECT_KEYS[key_i % len(OBJECT_KEYS)]] = value
    else:
        data[TOP_KEYS[key_i % len(TOP_KEYS)]] = value
    path = tmp_path / "fuzz_map.pkl.gz"
    with gzip.open(path, "wb") as fh:
        pickle.dump(data, fh, protocol=4)
    digest = _digest(path)
    out = tmp_path / "fuzz_out.pkl.gz"
    out.unlink(missing_ok=True)
    res = _expect_clean(lambda: _read_map_fully(path, out), str(path), "fuzz_map")
    assert _digest(path) == digest
    if isinstance(res, RefobjError):
        assert not out.exists()
    if where == "object":
        # one malformed object never refuses the map: it is left exactly as it was, the rest read
        assert not isinstance(res, RefobjError), f"an object's value refused the whole map: {res}"
        from conceptgraphs_refobj.io.mapfile import load_map, object_fault

        with gzip.open(path, "rb") as fh:
            original = pickle.load(fh)["objects"][index]
        saved = load_map(out).objects[index]
        if object_fault(original):
            assert pickle.dumps(saved, protocol=4) == pickle.dumps(original, protocol=4)


@FUZZ
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=6))
def test_fuzz_map_bytes(tmp_path, cut, flips):
    """A valid map truncated and with bytes changed (in the gzip stream or in the pickle)."""
    raw = pickle.dumps(_valid_map(), protocol=4)
    for layer in ("pickle", "gzip"):
        blob = bytearray(raw if layer == "pickle" else gzip.compress(raw, mtime=0))
        for pos, byte in flips:
            blob[int(pos * (len(blob) - 1))] = byte
        blob = bytes(blob[: max(1, int(cut * len(blob)))]) if cut < 1 else bytes(blob)
        path = tmp_path / ("m.pkl" if layer == "pickle" else "m.pkl.gz")
        path.write_bytes(blob)
        out = tmp_path / "o.pkl.gz"
        out.unlink(missing_ok=True)
        _expect_clean(lambda: _read_map_fully(path, out), str(path))
        assert path.read_bytes() == blob


# -- refs.yaml and meshes ------------------------------------------------------------------------
_REF_KEYS = ["id", "label", "file", "scale", "up", "description", "affordances", "supported", "extra"]


def _refs_dir(tmp_path: Path) -> Path:
    import open3d as o3d

    d = tmp_path / "refs"
    d.mkdir(exist_ok=True)
    mesh = o3d.geometry.TriangleMesh.create_box(0.4, 0.3, 0.5)
    o3d.io.write_triangle_mesh(str(d / "box.ply"), mesh, write_ascii=True)
    return d


@FUZZ
@given(entries=st.lists(st.dictionaries(st.sampled_from(_REF_KEYS), JUNK, max_size=5), max_size=3),
       base=st.booleans())
def test_fuzz_refs_yaml(tmp_path, entries, base):
    from conceptgraphs_refobj.io.references import load_library

    d = _refs_dir(tmp_path)
    refs = []
    for e in entries:
        ref = {"id": "box", "label": "box", "file": "box.ply"} if base else {}
        ref.update({k: _yamlable(v) for k, v in e.items()})
        refs.append(ref)
    (d / "refs.yaml").write_text(yaml.safe_dump({"references": refs}, allow_unicode=True))
    before = {p.name: _digest(p) for p in d.iterdir()}
    _expect_clean(lambda: load_library(d, n_points=500), str(d), "refs.yaml", "box.ply")
    assert {p.name: _digest(p) for p in d.iterdir()} == before


@FUZZ
@given(text=st.one_of(st.text(max_size=200), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
def test_fuzz_refs_yaml_text(tmp_path, text):
    from conceptgraphs_refobj.io.references import load_library

    d = _refs_dir(tmp_path)
    (d / "refs.yaml").write_bytes(text.encode("utf-8", "surrogatepass"))
    _expect_clean(lambda: load_library(d, n_points=500), str(d))


@FUZZ
@given(cut=st.floats(0.05, 1.0), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=4),
       binary=st.booleans())
def test_fuzz_mesh_bytes(tmp_path, cut, flips, binary):
    import open3d as o3d

    from conceptgraphs_refobj.io.references import load_library

    d = tmp_path / "refs"
    d.mkdir(exist_ok=True)
    good = d / "good.ply"
    o3d.io.write_triangle_mesh(str(good), o3d.geometry.TriangleMesh.create_box(0.4, 0.3, 0.5), write_ascii=not binary)
    blob = bytearray(good.read_bytes())
    for pos, byte in flips:
        blob[int(pos * (len(blob) - 1))] = byte
    (d / "box.ply").write_bytes(bytes(blob[: max(1, int(cut * len(blob)))]))
    good.unlink()
    (d / "refs.yaml").write_text(yaml.safe_dump({"references": [{"id": "b", "label": "box", "file": "box.ply"}]}))
    _expect_clean(lambda: load_library(d, n_points=500), str(d))


def _yamlable(v):
    """Hypothesis values as YAML can hold them (arrays as lists, bytes and UUIDs as text)."""
    if isinstance(v, np.generic):
        v = v.item()
        if isinstance(v, np.generic):          # longdouble stays a numpy scalar
            return str(v)
    if isinstance(v, np.ndarray):
        return _yamlable(v.tolist()) if v.dtype.kind in "fiub" else [str(x) for x in v.ravel()]
    if isinstance(v, (list, tuple)):
        return [_yamlable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _yamlable(x) for k, x in v.items()}
    if isinstance(v, (bytes, uuid.UUID, complex)):
        return str(v)
    if isinstance(v, str):
        return v.encode("utf-8", "replace").decode("utf-8")
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) > 2**63:
        return str(v)
    return v


# -- ground truth ---------------------------------------------------------------------------------
def _replica_gt(tmp_path: Path) -> Path:
    hab = tmp_path / "gt" / "habitat"
    hab.mkdir(parents=True, exist_ok=True)
    verts = "\n".join(f"{x} {y} {z}" for x, y, z in [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)])
    (hab / "mesh_semantic.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 1\nproperty list uchar int vertex_indices\nproperty int object_id\nend_header\n"
        f"{verts}\n4 0 1 2 3 7\n")
    (hab / "info_semantic.json").write_text(json.dumps({"classes": [{"id": 1, "name": "chair"}],
                                                        "objects": [{"id": 7, "class_id": 1}]}))
    return tmp_path / "gt"


@FUZZ
@given(info=JUNK.map(_yamlable), as_text=st.booleans())
def test_fuzz_gt_semantic_json(tmp_path, info, as_text):
    from conceptgraphs_refobj.io.gt import load_gt

    gt = _replica_gt(tmp_path)
    f = gt / "habitat" / "info_semantic.json"
    f.write_text(str(info) if as_text else json.dumps(info))
    _expect_clean(lambda: load_gt(gt, voxel_size=0.1), str(f), str(gt))


@FUZZ
@given(cut=st.floats(0.05, 1.0), flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=4),
       header=st.sampled_from(["", "float128", "double", "list uchar uint", "element face 99"]))
def test_fuzz_gt_mesh(tmp_path, cut, flips, header):
    from conceptgraphs_refobj.io.gt import load_gt

    gt = _replica_gt(tmp_path)
    f = gt / "habitat" / "mesh_semantic.ply"
    text = f.read_text()
    if header.startswith("element"):
        text = text.replace("element face 1", header)
    elif header.startswith("list"):
        text = text.replace("list uchar int", header)
    elif header:
        text = text.replace("property float x", f"property {header} x")
    blob = bytearray(text.encode())
    for pos, byte in flips:
        blob[int(pos * (len(blob) - 1))] = byte
    f.write_bytes(bytes(blob[: max(1, int(cut * len(blob)))]))
    _expect_clean(lambda: load_gt(gt, voxel_size=0.1), str(f), str(gt))


@FUZZ
@given(points=hnp.arrays(np.float64, st.tuples(st.integers(0, 5), st.integers(2, 4)),
                         elements=st.floats(allow_nan=True, allow_infinity=True, width=32)),
       labels=st.booleans())
def test_fuzz_gt_npz(tmp_path, points, labels):
    from conceptgraphs_refobj.io.gt import load_gt

    f = tmp_path / "gt.npz"
    arrays = {"points": points, "instance": np.arange(len(points))}
    if labels:
        arrays["labels"] = np.array(["chair"] * max(0, len(points) - 1))
    np.savez(f, **arrays)
    _expect_clean(lambda: load_gt(f), str(f))


# -- command-line values --------------------------------------------------------------------------
CLI_KEYS = ["seed", "reference_points", "workers", "output_voxel_size", "fallback_voxel_size", "duplicate_max",
            "absorb_min", "matcher.min_points", "matcher.window", "matcher.split_max_ratio", "verify.min_quality",
            "verify.max_tilt", "strategy.retries", "strategy.voxel_sizes", "registrar.voxel_size", "max_map_bytes",
            "summary_refusals"]
CLI_VALUES = st.one_of(st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True),
                       st.text(alphabet=st.characters(codec="ascii", exclude_characters="'\\"), max_size=12),
                       st.lists(st.floats(-1, 1, allow_nan=False), max_size=3))


@FUZZ
@given(key_i=st.integers(0, 100), value=CLI_VALUES)
def test_fuzz_command_line_values(tmp_path, key_i, value):
    from conceptgraphs_refobj.config import build_stage, load_stage_library
    from support import compose_app

    key = CLI_KEYS[key_i % len(CLI_KEYS)]
    text = f"'{value}'" if isinstance(value, str) else repr(value).replace("nan", "nan").replace("inf", "inf")
    if isinstance(value, float) and not np.isfinite(value):
        text = {"nan": "nan", "inf": "inf", "-inf": "-inf"}[repr(value)]
    d = _refs_dir(tmp_path)
    (d / "refs.yaml").write_text(yaml.safe_dump({"references": [{"id": "b", "label": "box", "file": "box.ply"}]}))
    cfg = compose_app([f"map={tmp_path / 'm.pkl.gz'}", f"refs={d}", f"out={tmp_path / 'o.pkl.gz'}",
                       f"{key}={text}", "progress=false"])

    def use():
        build_stage(cfg)
        load_stage_library(cfg, d)
        from conceptgraphs_refobj.refine import max_map_bytes
        from conceptgraphs_refobj.report import summary_refusals

        max_map_bytes(cfg)
        summary_refusals(cfg)

    _expect_clean(use, key.split(".")[-1], "config", str(d))


# -- the stage on odd but finite geometry ----------------------------------------------------------
@SLOW
@given(n=st.integers(1, 60), kind=st.sampled_from(["line", "point", "plane", "huge", "tiny", "random"]),
       seed=st.integers(0, 10**6))
def test_fuzz_stage_on_degenerate_geometry(tmp_path, embedder, n, kind, seed):
    """Degenerate segments (one point repeated, a line, a plane, kilometre or micrometre scale)
    never crash the stage: they are skipped, refused, or placed."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.domain import SceneObject
    from conceptgraphs_refobj.domain import Reference
    from support import compose_app

    rng = np.random.default_rng(seed)
    base = rng.uniform(0, 1, (n, 3))
    pts = {"line": np.outer(np.linspace(0, 1, n), [1.0, 0.5, 0.2]), "point": np.zeros((n, 3)),
           "plane": np.c_[base[:, :2], np.zeros(n)], "huge": base * 1e6, "tiny": base * 1e-6,
           "random": base}[kind]
    ref_pts = np.random.default_rng(1).uniform(0, 0.5, (800, 3))
    stage = build_stage(compose_app(["progress=false", "matcher.feature=none", "matcher.min_points=1"]),
                        embedder=embedder)
    objs = [SceneObject(0, "a", "box", [], pts, None, None)]
    report = _expect_clean(lambda: stage.run(objs, [Reference("r", "box", None, ref_pts)], map_voxel=0.02), "")
    if not isinstance(report, RefobjError):
        assert len(report.decisions) <= 1
