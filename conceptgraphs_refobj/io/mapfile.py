"""The host's saved map (`pcd_<suffix>.pkl.gz`), read and written in the layout it came in.

This is the only module that knows upstream ConceptGraphs' pickle layout:

* ``ali-dev`` (realtime pipeline): a dict with ``objects`` (list of serialised
  objects), ``cfg`` (plain dict), ``class_names``, ``class_colors``, ``edges``.
* ``main`` (batch pipeline): the same plus ``bg_objects``; ``cfg`` is a DictConfig.

A serialised object is a plain dict: ``pcd_np`` (N,3), ``pcd_color_np`` (N,3),
``bbox_np`` (8,3 corners), ``clip_ft`` (numpy), plus bookkeeping keys
(``class_name``, ``num_detections``, ``id`` ...). Every key is kept as loaded;
only the geometry keys of refined objects change.
"""

from __future__ import annotations

import copy
import gzip
import logging
import pickle
import uuid
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..domain import SceneObject
from ..errors import InputError
from ..vocab import BACKGROUND_CLASSES
from .atomic import atomic_write
from .safe_pickle import safe_load

log = logging.getLogger(__name__)

PICKLE_PROTOCOL = 4


@dataclass
class MapFile:
    """A loaded map: the raw dict, its layout and where it came from."""

    data: dict
    layout: str
    path: Path | None = None
    warnings: list[str] = field(default_factory=list)
    faults: dict[int, str] = field(default_factory=dict)   # object index -> why it is left as it is

    @property
    def objects(self) -> list[dict]:
        return self.data["objects"]

    def voxel_size(self, default: float) -> float:
        """The map's downsampling voxel (cfg.downsample_voxel_size) or `default`.

        Read without resolving anything: a map's config is data, so an interpolation such as
        `${oc.env:SECRET}` is refused, never evaluated; the value must be a positive, finite number."""
        value = plain_cfg(self.data.get("cfg")).get("downsample_voxel_size")
        if value is None:
            return float(default)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            shown = value if isinstance(value, str) and len(value) < 80 and "${" not in value else type(value).__name__
            raise InputError(self.path, f"cfg.downsample_voxel_size must be a number, found {shown!r}"
                                        + (" (an interpolation: a map's config is never resolved)"
                                           if isinstance(value, str) and "${" in value else ""))
        if not np.isfinite(value) or value <= 0:
            raise InputError(self.path, f"cfg.downsample_voxel_size must be a positive, finite number, found {value}")
        return float(value)

    def copy(self) -> "MapFile":
        return MapFile(copy.deepcopy(self.data), self.layout, self.path, list(self.warnings), dict(self.faults))

    def scene_objects(self) -> list[SceneObject]:
        return [scene_object(i, o, self.path, self.faults.get(i)) for i, o in enumerate(self.objects)]


def plain_cfg(cfg) -> dict:
    """A map's `cfg` as plain containers, interpolations left as their strings (never resolved:
    a map must not read the environment or run resolvers)."""
    if cfg is None:
        return {}
    if type(cfg).__name__ in ("DictConfig", "ListConfig"):
        from omegaconf import OmegaConf

        out = OmegaConf.to_container(cfg, resolve=False)
        return out if isinstance(out, dict) else {}
    return cfg if isinstance(cfg, dict) else {}


def _text(value: str) -> str:
    """A string any encoder accepts: lone surrogates (which a pickle can carry, and which every
    tokenizer refuses) become '?'."""
    return value.encode("utf-8", "replace").decode("utf-8")


def _as_text_list(value) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [_text(value)]
    if isinstance(value, dict):
        value = list(value.values())
    out = []
    for v in value if isinstance(value, (list, tuple)) else [value]:
        if isinstance(v, str) and v.strip():
            out.append(_text(v.strip()))
        elif isinstance(v, dict):
            out.extend(s for s in _as_text_list(v) if s)
    return out


def class_name_of(value) -> str:
    """An object's class name: a string (ali-dev), or the most frequent of the per-detection
    names (main's list), first seen first on ties; "" when there is none."""
    if isinstance(value, str):
        return _text(value)
    if isinstance(value, (list, tuple)):
        names = [_text(v) for v in value if isinstance(v, str) and v.strip()]
        if names:
            from collections import Counter

            counts = Counter(names)
            return max(names, key=lambda n: (counts[n], -names.index(n)))
    return ""


def n_points_value(old, n: int):
    """A refined object's `n_points` in the type it had: an int (ali-dev) or a one-entry list
    (main keeps one count per merged detection; upstream's merge concatenates the lists)."""
    if isinstance(old, (list, tuple)):
        return [int(n)]
    return int(n)


def _label(index: int, obj) -> str:
    """An object's name in messages: its class name, else its id, else its position."""
    if isinstance(obj, dict):
        name = class_name_of(obj.get("class_name"))
        if name.strip():
            return name
        oid = obj.get("id")
        if isinstance(oid, (str, int, uuid.UUID)) and not isinstance(oid, bool):
            return str(oid)
    return f"object_{index}"


def colour_scale(colors) -> float:
    """255 for colours saved as 0-255 (an integer array, or floats above 1), else 1: the stage
    works on colours in [0, 1] and writes a placement's back in the object's own convention."""
    arr = np.asarray(colors)
    if arr.dtype.kind in "uib":
        return 1.0 if arr.dtype.kind == "b" else 255.0
    return 255.0 if arr.size and float(np.nanmax(arr)) > 1.0 else 1.0


def scene_object(index: int, obj: dict, path: Path | None, fault: str | None = None) -> SceneObject:
    """The stage's view of one object dict (serialised keys). A malformed object (`fault`, or
    `object_fault(obj)` when not given) is an unusable view with no points: the stage skips it
    and the writers leave it as it is."""
    fault = object_fault(obj) if fault is None else fault
    if fault:
        is_dict = isinstance(obj, dict)
        oid = str(obj.get("id", f"object_{index}")) if is_dict else f"object_{index}"
        name = class_name_of(obj.get("class_name")) if is_dict else ""
        return SceneObject(index, oid, name, [], np.zeros((0, 3)), None, None, False, False,
                           f"left as it is: {fault}")
    oid = str(obj.get("id", f"object_{index}"))
    name = class_name_of(obj.get("class_name"))
    captions = _as_text_list(obj.get("captions")) + _as_text_list(obj.get("consolidated_caption"))
    clip = obj.get("clip_ft")
    clip = None if clip is None else np.asarray(clip, dtype=np.float32).reshape(-1)
    pts = np.asarray(obj["pcd_np"], dtype=np.float64).reshape(-1, 3)
    cols = obj.get("pcd_color_np")
    cols = None if cols is None else np.asarray(cols, dtype=np.float64) / colour_scale(cols)
    if cols is not None and cols.shape != pts.shape:
        cols = None
    usable, reason = True, ""
    if len(pts) == 0:
        usable, reason = False, "object has no points"
        log.warning("%s: object %d (%s) skipped: %s", path, index, name or oid, reason)
    background = _flag(obj.get("is_background")) or name.strip().lower() in BACKGROUND_CLASSES
    return SceneObject(index, oid, name, captions, pts, cols, clip, background, usable, reason)


def _flag(value) -> bool:
    return False if value is None else bool(value)


def _validate(data, path: Path) -> str:
    """The map as a whole: a dict with an `objects` list. What is wrong with one object is
    `object_fault`'s business (that object is left as it is, the rest refined)."""
    if not isinstance(data, dict):
        raise InputError(path, f"expected a dict at the top of the pickle, found {type(data).__name__}")
    if "objects" not in data:
        raise InputError(path, f"no 'objects' key: not a ConceptGraphs map (keys: {sorted(map(str, data))})")
    objs = data["objects"]
    if not isinstance(objs, list):
        raise InputError(path, f"'objects' must be a list, found {type(objs).__name__}")
    is_main = "bg_objects" in data or type(data.get("cfg")).__name__ == "DictConfig"
    return "main" if is_main else "ali-dev"


# per-object arrays the stage reads: key -> (allowed trailing shape, may be None)
_ARRAYS = {"pcd_np": ((3,), False), "pcd_color_np": ((3,), True), "bbox_np": ((3,), True),
           "clip_ft": (None, True), "text_ft": (None, True)}


def _numeric(value, key: str) -> tuple[np.ndarray | None, str]:
    """`value` as a real-number array, or the problem with it."""
    if isinstance(value, (str, bytes, bytearray, dict, set, frozenset)) or value is None:
        return None, f"{key} is a {type(value).__name__}, expected a numeric array"
    try:
        arr = np.asarray(value)
    except Exception as exc:  # noqa: BLE001 - ragged lists and odd objects
        return None, f"{key} cannot be read as an array ({type(exc).__name__}: {exc})"
    if arr.dtype.kind not in "fiub":
        return None, f"{key} holds {arr.dtype} values, expected numbers"
    if arr.dtype.kind == "f" and arr.dtype.itemsize > 8:
        return None, f"{key} is {arr.dtype}, expected float32 or float64"
    return arr, ""


def object_fault(obj) -> str:
    """What makes one serialised object unusable ('' when nothing does): not a dict, no
    `pcd_np`, an array the stage reads that is not numeric, has the wrong shape or dtype,
    rows that disagree with the points, NaN or inf in points, a box or a feature; an
    `is_background` that is not a flag. Such an object is left exactly as it is."""
    if not isinstance(obj, dict):
        return f"a {type(obj).__name__}, expected a dict"
    if "pcd_np" not in obj:
        return "no 'pcd_np': not a serialised map object"
    arrays = {}
    for key, (tail, optional) in _ARRAYS.items():
        if key not in obj or (optional and obj[key] is None):
            continue
        arr, problem = _numeric(obj[key], key)
        if problem:
            return problem
        arrays[key] = arr
        if tail is None:
            if arr.size and arr.squeeze().ndim > 1:
                return f"{key} has shape {arr.shape}, expected a feature vector"
            if arr.size and not np.isfinite(arr.astype(np.float64)).all():
                return f"{key} holds NaN or inf"
            continue
        if arr.size == 0:
            continue
        if arr.ndim != 2 or arr.shape[1:] != tail:
            return f"{key} has shape {arr.shape}, expected (N, 3)"
    pts = arrays["pcd_np"]
    if pts.size and not np.isfinite(pts.astype(np.float64)).all():
        bad = int((~np.isfinite(pts.astype(np.float64))).any(axis=1).sum())
        return f"pcd_np holds {bad} NaN/inf point(s)"
    cols = arrays.get("pcd_color_np")
    if cols is not None and cols.size and len(cols) != len(pts):
        return f"pcd_color_np has {len(cols)} rows for {len(pts)} points"
    bbox = arrays.get("bbox_np")
    if bbox is not None and bbox.size and not np.isfinite(bbox.astype(np.float64)).all():
        return "bbox_np holds NaN or inf"
    flag = obj.get("is_background")
    if flag is not None and not isinstance(flag, (bool, np.bool_, int, np.integer)):
        return f"is_background is a {type(flag).__name__}, expected true or false"
    return ""


DEFAULT_MAX_MAP_BYTES = 4 * 1024**3


def _gib(n: int) -> str:
    return f"{n / 1024**3:g} GiB"


class _CappedReader:
    """A binary file's bytes (gunzipped when it is gzip) handed to the unpickler as it asks for
    them, never more than `max_bytes` in all: the map is read in one pass, with no copy of the
    decompressed bytes beside the objects they become (a small gzip bomb stops at the limit)."""

    def __init__(self, fh, path: Path, max_bytes: int, gz: bool):
        self._path, self._max, self.total = path, max_bytes, 0
        self._gz = gz
        self._src = gzip.GzipFile(fileobj=fh, mode="rb") if gz else fh

    @property
    def remaining(self) -> int:
        return self._max - self.total

    def _too_large(self) -> InputError:
        if self._gz:
            return InputError(self._path, f"decompresses to more than {_gib(self._max)}; if the map is really "
                                          "that large, raise the limit (max_map_bytes=...)")
        return InputError(self._path, f"larger than {_gib(self._max)}; raise the limit (max_map_bytes=...)")

    def _call(self, fn, *args):
        try:
            return fn(*args)
        except (EOFError, OSError, zlib.error) as exc:
            if self._gz:
                raise InputError(self._path, f"truncated or corrupt gzip data ({exc})") from exc
            raise InputError(self._path, f"cannot read the map ({exc})") from exc

    def _count(self, data: bytes) -> bytes:
        self.total += len(data)
        if self.total > self._max:
            raise self._too_large()
        return data

    def read(self, n: int = -1) -> bytes:
        n = self.remaining + 1 if n is None or n < 0 else min(n, self.remaining + 1)
        return self._count(self._call(self._src.read, n))

    def readline(self, limit: int = -1) -> bytes:
        cap = self.remaining + 1
        return self._count(self._call(self._src.readline, cap if limit is None or limit < 0 else min(limit, cap)))

    def drain(self) -> None:
        """Read to the end (what follows the pickle counts against the limit; a gzip stream's
        checksum and length are verified there)."""
        while self._count(self._call(self._src.read, min(1 << 20, self.remaining + 1))):
            pass


def _load_capped(path: Path, max_bytes: int):
    """The map's objects, unpickled with the restricted unpickler straight from the file (gunzipped
    when it is gzip), refusing more than `max_bytes` of decompressed data."""
    with open(path, "rb") as fh:
        magic = fh.read(2)
        fh.seek(0)
        gz = magic == b"\x1f\x8b"
        if not gz and path.suffix == ".gz":
            raise InputError(path, "not gzip data although the name ends in .gz")
        reader = _CappedReader(fh, path, max_bytes, gz)
        try:
            data = safe_load(reader, path, budget=lambda: reader.remaining)
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a corrupt file
            if not gz and magic[:1] != b"\x80":          # pickles of protocol 2 and later start with 0x80
                raise InputError(path, f"not a map file: neither gzip data nor a pickle (it begins {magic!r}); "
                                       "a ConceptGraphs map is a gzip-compressed pickle, .pkl.gz") from exc
            raise InputError(path, f"corrupt or truncated pickle ({type(exc).__name__}: {exc})") from exc
        reader.drain()
    return data


def load_map(path: str | Path, max_bytes: int = DEFAULT_MAX_MAP_BYTES) -> MapFile:
    """Load a saved map with the restricted unpickler; raise InputError naming the problem.

    `max_bytes`: the most (decompressed) bytes a map may take. A fault of the map as a whole (not
    a pickle, an unsafe or half-built type, no `objects` list) raises; a fault of one object is
    recorded in `MapFile.faults` (and logged), and that object is left as it is."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "map file does not exist")
    if path.is_dir():
        raise InputError(path, "expected a .pkl.gz map file, got a directory")
    import stat

    if not stat.S_ISREG(path.stat().st_mode):      # a FIFO blocks, /dev/zero never ends
        raise InputError(path, "not a regular file (a pipe, device or socket): give a saved map file")
    data = _load_capped(path, max_bytes)
    layout = _validate(data, path)
    mf = MapFile(data, layout, path)
    for i, obj in enumerate(data["objects"]):
        problem = object_fault(obj)
        if problem:
            mf.faults[i] = problem
            msg = f"object {i} ({_label(i, obj)}) is left as it is: {problem}"
            mf.warnings.append(msg)
            log.warning("%s: %s", path, msg)
    if not data["objects"]:
        mf.warnings.append("the map holds no objects: nothing to refine")
        log.warning("%s: the map holds no objects: nothing to refine", path)
    return mf


class _Numpy1Pickler(pickle._Pickler):
    """Writes numpy's 1.x module names (`numpy.core.multiarray`), which numpy 2 still reads
    (as an alias of `numpy._core`), so a map written here loads in upstream's pinned
    environment (numpy 1.24, which has no `numpy._core`) as well as under numpy 2."""

    def save_global(self, obj, name=None):
        module = getattr(obj, "__module__", None)
        if isinstance(module, str) and (module == "numpy._core" or module.startswith("numpy._core.")):
            name = name or getattr(obj, "__qualname__", None) or obj.__name__
            self.save(module.replace("numpy._core", "numpy.core", 1))
            self.save(name)
            self.write(pickle.STACK_GLOBAL)
            self.memoize(obj)
            return
        super().save_global(obj, name)


GZIP_LEVEL = 6


def dumps_compatible(data) -> bytes:
    """`pickle.dumps(data, protocol=4)` with numpy's 1.x module names (see `_Numpy1Pickler`)."""
    import io

    buf = io.BytesIO()
    _Numpy1Pickler(buf, protocol=PICKLE_PROTOCOL).dump(data)
    return buf.getvalue()


def save_map(mapfile: MapFile, path: str | Path, compresslevel: int = GZIP_LEVEL) -> Path:
    """Write the map atomically as gzip pickle, in the layout it was loaded in, loadable under
    numpy 1.x and 2.x. `compresslevel`: zlib's default 6 (`GZIP_LEVEL`), not gzip's 9: on the bench
    workload's 48 MB map 9 takes 3.8 s for a file 0.2 % smaller than 6 gives in 1.2 s
    (`bench/map_io.py`)."""
    path = Path(path)
    payload = dumps_compatible(mapfile.data)
    with atomic_write(path, "wb") as fh:
        with gzip.GzipFile(filename="", fileobj=fh, mode="wb", mtime=0, compresslevel=compresslevel) as gz:
            gz.write(payload)
    return path


def apply_report(mapfile: MapFile, report) -> MapFile:
    """A new MapFile with every accepted placement applied; `mapfile` is left untouched.

    Per refined object: `pcd_np`, `pcd_color_np`, `bbox_np` (same box kind as
    before: AABB stays AABB) and, when present, `n_points` change; no key is added,
    so upstream's merge (which refuses unknown keys) keeps working. Absorbed fragments are
    removed (edges remapped), split rests appended (`edits.py` gives the order). The map-level
    record `refobj` lists placements and rejections.
    """
    from ..edits import append_rests, write_placements

    out = mapfile.copy()
    rests = write_placements(out.objects, report, _FILE_EDITOR)
    record = report.refobj_record()
    absorbed = {int(a["object_index"]): int(a["into"]) for a in record.get("absorbed", [])}
    if absorbed:
        edges = out.data.get("edges")
        if edges is not None and not _edges_layout(edges):
            log.warning("%s: edges in an unknown layout: fragments are not absorbed (the edges could not be "
                        "remapped)", mapfile.path)
            record["absorb_skipped"] = "edges in an unknown layout"
            absorbed = {}
        else:
            _remove_absorbed(out, absorbed, record)
    _record_rests(record, append_rests(out.data["objects"], rests), out, len(mapfile.objects))
    edges = out.data.get("edges")
    if report.placements and edges is not None and _edges_layout(edges) == "mapping":
        # ali-dev's edge mapping carries its own copy of the objects: it must show the refined ones
        out.data["edges"] = dict(edges, objects=copy.deepcopy(out.data["objects"]))
    if mapfile.faults:
        # malformed objects are left exactly as they were; the record says which and why
        record["left_as_is"] = [{"object_index": i, "problem": p} for i, p in sorted(mapfile.faults.items())]
    out.data["refobj"] = record
    return out


_GEOMETRY = ("pcd_np", "pcd_color_np", "bbox_np")


def _refit(obj: dict, points, add_box: bool = True) -> None:
    """`bbox_np` (the same kind of box as before: AABB stays AABB; without one before, an AABB
    only when `add_box`) and `n_points` (its own type) for the object's new `points`."""
    from ..geometry import bbox_is_axis_aligned, box_corners

    old = obj.get("bbox_np")
    if old is not None or add_box:
        axis_aligned = old is None or bbox_is_axis_aligned(np.asarray(old))
        obj["bbox_np"] = box_corners(np.asarray(points, dtype=np.float64), axis_aligned)
    if "n_points" in obj:
        obj["n_points"] = n_points_value(obj["n_points"], len(points))


def _colours_like(old, colors) -> np.ndarray:
    """`colors` (in [0, 1]) in the convention of the object's `old` colours: their dtype (float64
    where there were none) and their scale (0-255 for integer arrays or floats above 1)."""
    unit = np.clip(np.asarray(colors, dtype=np.float64), 0.0, 1.0)
    if old is None:
        return unit
    old = np.asarray(old)
    scale = colour_scale(old)
    if old.dtype.kind in "ui":
        return np.rint(unit * scale).astype(old.dtype)
    return (unit * scale).astype(old.dtype if old.dtype.kind == "f" else np.float64)


class _FileEditor:
    """How a serialised object's geometry is written (`edits.Editor`)."""

    @staticmethod
    def place(obj: dict, points, colors) -> None:
        pts_dtype = np.asarray(obj["pcd_np"]).dtype if np.asarray(obj["pcd_np"]).dtype.kind == "f" else np.float64
        obj["pcd_np"] = np.array(points, dtype=pts_dtype)     # a copy: the report keeps its own
        if "pcd_color_np" in obj:                     # no key is added (upstream's merge refuses them)
            obj["pcd_color_np"] = _colours_like(obj["pcd_color_np"], colors)
        _refit(obj, points, add_box=False)

    @staticmethod
    def cut(src: dict, index: np.ndarray) -> dict:
        """A copy of everything but the geometry, which is cut from the source (same key order)."""
        from ..edits import derived_id

        new = {k: (v if k in _GEOMETRY else copy.deepcopy(v)) for k, v in src.items()}
        pts = np.asarray(src["pcd_np"])[index]
        new["pcd_np"] = pts
        cols = src.get("pcd_color_np")
        if cols is not None:
            new["pcd_color_np"] = np.asarray(cols)[index]      # lengths agree: checked at load
        _refit(new, pts, add_box=False)
        if "id" in new:
            new["id"] = derived_id(src["id"], "rest")
        return new


_FILE_EDITOR = _FileEditor()


def _record_rests(record: dict, new_index: dict[int, int], out: "MapFile", n_source: int) -> None:
    """Every split entry gets its rest's `new_index` (None: no rest) and id; `index_map` is
    written (identity when nothing was absorbed) since objects were added."""
    splits = record.get("splits", [])
    if not splits:
        return
    for entry in splits:
        k = new_index.get(int(entry["object_index"]))
        entry["new_index"] = k
        if k is not None:
            entry["new_object_id"] = str(out.data["objects"][k].get("id", k))
    if "index_map" not in record:
        record["index_map"] = list(range(n_source))
        for p in record["placements"]:
            p["output_index"] = p["object_index"]
    for p in record["placements"]:
        if p.get("rest_of") is not None:            # a placement on a rest is the rest's object
            p["output_index"] = new_index[int(p["rest_of"])]


def placed_labels(record: dict, output: bool) -> dict[int, str]:
    """Object index -> reference label of every placement, in the input map's indices or (with
    `output`) in the refined map's (they differ when fragments were absorbed)."""
    key = "output_index" if output else "object_index"
    out = {}
    for p in (record or {}).get("placements", []):
        i = p.get(key, p["object_index"])
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise ValueError(f"a placement's {key} is {i!r}, not an integer")
        out[int(i)] = str(p["ref_label"])
    return out


def _edges_layout(edges) -> str:
    """'list' (edge dicts with obj1_index / obj2_index), 'mapping' (ali-dev's
    `MapEdgeMapping.to_serializable()`: {'edges': [...], 'objects': [...]}) or '' (unknown)."""
    def edge_list(v):
        return isinstance(v, list) and all(isinstance(e, dict) and "obj1_index" in e and "obj2_index" in e for e in v)

    if edge_list(edges):
        return "list"
    if isinstance(edges, dict) and edge_list(edges.get("edges", None)) and "objects" in edges:
        return "mapping"
    return ""


def _remap_edges(edges: list[dict], index_map: list, absorbed: dict[int, int]) -> list[dict]:
    """Edges in new indices: an edge of an absorbed object now joins the object it went into;
    loops are dropped; two edges that come to join the same ordered pair become one, the first's
    relation with both detections (upstream's `MapEdgeMapping` keys its edges by that pair alone:
    its `update_indices` merges them so, and its loader would keep only the last of two)."""
    out: dict[tuple, dict] = {}
    for e in edges:
        a, b = int(e["obj1_index"]), int(e["obj2_index"])
        a, b = absorbed.get(a, a), absorbed.get(b, b)
        if not (0 <= a < len(index_map) and 0 <= b < len(index_map)):
            continue
        na, nb = index_map[a], index_map[b]
        if na is None or nb is None or na == nb:
            continue
        key = (na, nb)
        if key in out:
            if "num_detections" in out[key] and "num_detections" in e:
                out[key]["num_detections"] += e["num_detections"]
            continue
        out[key] = dict(e, obj1_index=na, obj2_index=nb)
    return list(out.values())


def _remove_absorbed(out: "MapFile", absorbed: dict[int, int], record: dict) -> None:
    """Remove absorbed objects from `out`, keeping every other object (and its order); write
    `index_map` (old index -> new index, None for an absorbed one), each placement's
    `output_index` and each absorbed object's id and size into the record; remap the edges."""
    objs = out.data["objects"]
    index_map, kept, new = [], [], 0
    for i, o in enumerate(objs):
        if i in absorbed:
            index_map.append(None)
        else:
            index_map.append(new)
            kept.append(o)
            new += 1
    for a in record["absorbed"]:
        o = objs[a["object_index"]]
        a["object_id"] = str(o.get("id", a["object_index"]))
        a["n_points"] = int(len(np.asarray(o.get("pcd_np", np.zeros((0, 3))))))
        a["into_output_index"] = index_map[a["into"]]
    for p in record["placements"]:
        p["output_index"] = index_map[p["object_index"]]
    record["index_map"] = index_map
    out.data["objects"] = kept
    edges = out.data.get("edges")
    layout = _edges_layout(edges) if edges is not None else ""
    if layout == "list":
        out.data["edges"] = _remap_edges(edges, index_map, absorbed)
    elif layout == "mapping":
        out.data["edges"] = dict(edges, edges=_remap_edges(edges["edges"], index_map, absorbed),
                                 objects=copy.deepcopy(kept))
