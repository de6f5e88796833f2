"""Ground truth for evaluation: a per-instance point set with class names.

Two sources:
* an ``.npz`` with ``points`` (N,3) float, ``instance`` (N,) int, optional ``labels`` (N,) str;
* a Replica-layout scene folder: ``habitat/mesh_semantic.ply`` (faces carry ``object_id``)
  plus ``habitat/info_semantic.json`` (objects with ``id`` and ``class_name``, or ``class_id``
  into ``classes``). The mesh is sampled area-uniformly (seeded) per face.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError


@dataclass
class GroundTruth:
    points: np.ndarray
    instance: np.ndarray
    labels: np.ndarray  # per point, str
    source: Path

    def groups(self, exclude=None) -> tuple[list[np.ndarray], list[int], list[str]]:
        """Per-instance point arrays, their ids and class names, structural classes removed."""
        from ..vocab import is_structural

        out, ids, names = [], [], []
        for inst in np.unique(self.instance):
            if inst < 0:
                continue
            mask = self.instance == inst
            name = str(self.labels[mask][0]) if len(self.labels) else ""
            if exclude is not None and is_structural(name, exclude):
                continue
            out.append(self.points[mask])
            ids.append(int(inst))
            names.append(name)
        return out, ids, names


def _load_npz(path: Path) -> GroundTruth:
    try:
        with np.load(path, allow_pickle=False) as z:
            if "points" not in z or "instance" not in z:
                raise InputError(path, f"GT .npz needs 'points' and 'instance' arrays (has {sorted(z.files)})")
            pts = np.asarray(z["points"], float)
            inst = np.asarray(z["instance"]).astype(np.int64)
            labels = np.asarray(z["labels"]).astype(str) if "labels" in z else np.array([""] * len(pts))
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise InputError(path, f"cannot read GT .npz ({type(exc).__name__}: {exc})") from exc
    if pts.ndim != 2 or pts.shape[1] != 3 or len(inst) != len(pts) or len(labels) != len(pts):
        raise InputError(path, f"GT arrays disagree: points {pts.shape}, instance {inst.shape}, labels {labels.shape}")
    if len(pts) == 0:
        raise InputError(path, "GT holds no points")
    if not np.isfinite(pts).all():
        raise InputError(path, "GT points hold NaN/inf")
    return GroundTruth(pts, inst, labels, path)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply_with_face_ids(path: Path) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Vertices (V,3), faces (list of index arrays) and per-face object ids of a PLY mesh;
    any malformed content (short data, unknown property types, indices out of range) is an
    InputError naming the file."""
    try:
        verts, faces, ids = _read_ply(path)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - truncated bodies, bad tokens, unknown types
        why = f"unknown PLY property type {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"
        raise InputError(path, f"malformed PLY mesh ({why})") from exc
    if verts is None or verts.ndim != 2 or verts.shape[1] != 3 or not np.isfinite(verts).all():
        raise InputError(path, "PLY vertices are missing, not (V, 3), or hold NaN/inf")
    nv = len(verts)
    for i, f in enumerate(faces):
        if len(f) < 3 or f.min() < 0 or f.max() >= nv:
            raise InputError(path, f"face {i} has {len(f)} indices {f[:4].tolist()}... outside 0..{nv - 1} "
                                   "or fewer than 3")
    if ids is not None and len(ids) != len(faces):
        raise InputError(path, f"{len(ids)} face object ids for {len(faces)} faces")
    return verts, faces, ids


def _read_ply(path: Path):
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(path, "not a PLY file")
    header = raw[:end].decode("ascii", "replace").splitlines()
    body = raw[raw.index(b"\n", end) + 1:]
    fmt = next((ln.split()[1] for ln in header if ln.startswith("format")), "")
    elements: list[tuple[str, int, list]] = []
    for ln in header:
        parts = ln.split()
        if parts[:1] == ["element"]:
            elements.append((parts[1], int(parts[2]), []))
        elif parts[:1] == ["property"] and elements:
            elements[-1][2].append(parts[1:])
    verts, faces, ids = None, [], None
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for name, count, props in elements:
            rows = []
            for _ in range(count):
                row = []
                for p in props:
                    if p[0] == "list":
                        n = int(tokens[pos]); pos += 1
                        row.append(np.array(tokens[pos:pos + n], dtype=np.int64)); pos += n
                    else:
                        row.append(float(tokens[pos])); pos += 1
                rows.append(row)
            if name == "vertex":
                names = [p[-1] for p in props]
                verts = np.array([[r[names.index(a)] for a in "xyz"] for r in rows], float)
            elif name == "face":
                names = [p[-1] for p in props]
                li = next(i for i, p in enumerate(props) if p[0] == "list")
                faces = [r[li] for r in rows]
                oid = next((i for i, n in enumerate(names) if n in ("object_id", "objectId", "segment_id")), None)
                ids = np.array([int(r[oid]) for r in rows]) if oid is not None else None
        return verts, faces, ids
    if fmt != "binary_little_endian":
        raise InputError(path, f"unsupported PLY format '{fmt}' (ascii or binary_little_endian)")
    pos = 0
    for name, count, props in elements:
        if all(p[0] != "list" for p in props):
            dt = np.dtype([(p[1], "<" + _PLY_TYPES[p[0]]) for p in props])
            arr = np.frombuffer(body, dtype=dt, count=count, offset=pos)
            pos += dt.itemsize * count
            if name == "vertex":
                verts = np.stack([arr[a].astype(float) for a in "xyz"], axis=1)
            continue
        # face-like element with a list property: one vectorised read when every list has the same
        # length (Replica: all quads), else row by row
        fast = _read_fixed_lists(body, pos, count, props)
        if fast is not None:
            rows, nbytes = fast
            pos += nbytes
            if name == "face":
                faces = list(rows["idx"].astype(np.int64))
                idn = next((p[1] for p in props if p[0] != "list" and p[1] in ("object_id", "objectId", "segment_id")), None)
                ids = rows[idn].astype(np.int64) if idn else np.full(count, -1)
            continue
        out_ids, out_faces = [], []
        for _ in range(count):
            row_id = None
            for p in props:
                if p[0] == "list":
                    ct = np.dtype("<" + _PLY_TYPES[p[1]])
                    it = np.dtype("<" + _PLY_TYPES[p[2]])
                    n = int(np.frombuffer(body, ct, 1, pos)[0]); pos += ct.itemsize
                    out_faces.append(np.frombuffer(body, it, n, pos).astype(np.int64)); pos += it.itemsize * n
                else:
                    t = np.dtype("<" + _PLY_TYPES[p[0]])
                    v = np.frombuffer(body, t, 1, pos)[0]; pos += t.itemsize
                    if p[1] in ("object_id", "objectId", "segment_id"):
                        row_id = int(v)
            out_ids.append(row_id if row_id is not None else -1)
        if name == "face":
            faces, ids = out_faces, np.array(out_ids)
    if verts is None or not faces:
        raise InputError(path, "PLY mesh lacks vertices or faces")
    return verts, faces, ids


def _read_fixed_lists(body: bytes, pos: int, count: int, props: list):
    """Rows of an element whose list property has one length throughout, or None."""
    lists = [p for p in props if p[0] == "list"]
    if len(lists) != 1 or count == 0:
        return None
    ct = np.dtype("<" + _PLY_TYPES[lists[0][1]])
    n = int(np.frombuffer(body, ct, 1, pos)[0])
    fields = []
    for p in props:
        if p[0] == "list":
            fields += [("n", ct), ("idx", "<" + _PLY_TYPES[p[2]], (n,))]
        else:
            fields.append((p[1], "<" + _PLY_TYPES[p[0]]))
    dt = np.dtype(fields)
    if pos + dt.itemsize * count > len(body):
        return None
    rows = np.frombuffer(body, dt, count, pos)
    if not np.all(rows["n"] == n):
        return None
    return rows, dt.itemsize * count


def _load_replica(folder: Path, voxel: float, seed: int, chunk: int = 2_000_000, exclude=None) -> GroundTruth:
    """The semantic mesh as the voxels its surface passes through: one point (the voxel's centre,
    on the evaluation's grid) per voxel and object. Each triangle is sampled on a regular lattice
    of its own shape whose cells are at most a quarter of a voxel across (`_surface_cells`), so every
    voxel the surface crosses by more than a sliver holds a sample (random samples at 4 per voxel
    face, before, missed one surface voxel in eight: the exact surface scored IoU 0.88 against
    the GT). No randomness: `seed` is kept for the callers. `exclude`: structural classes whose
    triangles are not sampled at all (the walls and floor are most of a room's area)."""
    hab = folder / "habitat" if (folder / "habitat").is_dir() else folder
    mesh_path, info_path = hab / "mesh_semantic.ply", hab / "info_semantic.json"
    for p in (mesh_path, info_path):
        if not p.exists():
            raise InputError(p, "Replica-layout GT needs habitat/mesh_semantic.ply and habitat/info_semantic.json")
    names = semantic_names(info_path)
    verts, faces, ids = read_ply_with_face_ids(mesh_path)
    if ids is None:
        raise InputError(mesh_path, "faces carry no object_id property")
    tri_a, tri_b, tri_c, tri_id = [], [], [], []
    for f, oid in zip(faces, ids):
        for k in range(1, len(f) - 1):  # fan triangulation of polygons (Replica uses quads)
            tri_a.append(f[0]); tri_b.append(f[k]); tri_c.append(f[k + 1]); tri_id.append(oid)
    if not tri_a:
        raise InputError(mesh_path, "semantic mesh has no faces to sample")
    tri_id = np.asarray(tri_id, dtype=np.int64)
    keep = np.ones(len(tri_id), bool)
    if exclude is not None:
        from ..vocab import is_structural

        dropped = [i for i in np.unique(tri_id) if is_structural(names.get(int(i), ""), exclude)]
        keep = ~np.isin(tri_id, dropped)
        if not keep.any():
            raise InputError(mesh_path, "no GT objects are left after removing structural classes")
    sel = np.flatnonzero(keep)
    a, b, c = verts[np.array(tri_a)[sel]], verts[np.array(tri_b)[sel]], verts[np.array(tri_c)[sel]]
    tri_id = tri_id[sel]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not area.sum() > 0:
        raise InputError(mesh_path, "semantic mesh has no area to sample")
    cells = _surface_cells(a, b, c, tri_id, voxel, chunk, mesh_path)
    pts = (cells[:, :3] + 0.5) * voxel
    inst = cells[:, 3]
    labels = np.array([names.get(int(i), "") for i in inst])
    return GroundTruth(pts, inst, labels, folder)


#: lattice cells per voxel along a triangle's longest edge (`_surface_cells`)
LATTICE_PER_VOXEL = 4.0


def _surface_cells(a, b, c, tri_id, voxel: float, chunk: int, source: Path) -> np.ndarray:
    """The distinct (i, j, k, object id) voxels of every triangle's lattice points. A triangle's
    edges are cut into m equal parts (m: its longest edge over a quarter voxel) and its points
    are a + (i (b - a) + j (c - a)) / m for i + j <= m; everything in voxel units, each point's
    voxel and object one int64 key (indices offset to the mesh's lowest voxel, 15 bits each,
    the object id 15 bits), deduplicated in chunks of at most `chunk` points."""
    lo = np.floor(np.min([a.min(axis=0), b.min(axis=0), c.min(axis=0)], axis=0) / voxel) - 1
    hi = np.floor(np.max([a.max(axis=0), b.max(axis=0), c.max(axis=0)], axis=0) / voxel) + 1
    if (hi - lo).max() >= 2 ** 15 or tri_id.min() < 0 or tri_id.max() >= 2 ** 15:
        raise InputError(source, "the semantic mesh spans more than 32,768 voxels along an axis, "
                                 "or has object ids outside 0..32767: use a coarser voxel_size")
    base = a / voxel - lo                                       # voxel units, offset to be non-negative
    e1, e2 = (b - a) / voxel, (c - a) / voxel
    edge = np.max([np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1), np.linalg.norm(e2 - e1, axis=1)], axis=0)
    m = np.maximum(1, np.ceil(edge * LATTICE_PER_VOXEL)).astype(np.int64)
    keys = []
    for mv in np.unique(m):
        rows = mv + 1 - np.arange(mv + 1)                       # lattice row i holds j = 0 .. mv - i
        i = np.repeat(np.arange(mv + 1), rows)
        j = np.arange(len(i)) - np.repeat(np.cumsum(rows) - rows, rows)
        u, v = (i / mv)[None, :, None], (j / mv)[None, :, None]
        tris = np.flatnonzero(m == mv)
        per = max(1, chunk // len(i))
        for s in range(0, len(tris), per):
            t = tris[s:s + per]
            cell = np.floor(base[t][:, None, :] + u * e1[t][:, None, :] + v * e2[t][:, None, :]).astype(np.int64)
            cell = cell.reshape(-1, 3)
            key = (cell[:, 0] << 45) | (cell[:, 1] << 30) | (cell[:, 2] << 15) | np.repeat(tri_id[t], len(i))
            keys.append(np.unique(key))
    key = np.unique(np.concatenate(keys))
    mask = 2 ** 15 - 1
    out = np.column_stack([(key >> 45) & mask, (key >> 30) & mask, (key >> 15) & mask, key & mask])
    out[:, :3] += lo.astype(np.int64)
    return out


def semantic_names(info_path: Path) -> dict[int, str]:
    """Object id -> class name from Replica's info_semantic.json; malformed content is an
    InputError naming the file and what is wrong."""
    try:
        info = json.loads(info_path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(info_path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    except json.JSONDecodeError as exc:
        raise InputError(info_path, f"not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})") from exc
    if not isinstance(info, dict):
        raise InputError(info_path, f"expected a JSON object at the top, found {type(info).__name__}")
    classes_raw, objects = info.get("classes", []), info.get("objects", [])
    if not isinstance(classes_raw, list) or not isinstance(objects, list):
        raise InputError(info_path, "'classes' and 'objects' must be lists")
    classes = {}
    for i, c in enumerate(classes_raw):
        if not isinstance(c, dict) or "id" not in c or not isinstance(c.get("name", ""), str):
            raise InputError(info_path, f"classes[{i}] needs an 'id' and a string 'name'")
        classes[c["id"]] = c.get("name", "")
    names = {}
    for i, o in enumerate(objects):
        if not isinstance(o, dict) or "id" not in o:
            raise InputError(info_path, f"objects[{i}] has no 'id'")
        try:
            oid = int(o["id"])
        except (TypeError, ValueError):
            raise InputError(info_path, f"objects[{i}]: id {o['id']!r} is not an integer") from None
        name = o.get("class_name") or classes.get(o.get("class_id") if not isinstance(o.get("class_id"), (list, dict)) else None, "")
        names[oid] = name if isinstance(name, str) else str(name)
    return names


def load_gt(path: str | Path, voxel_size: float = 0.02, seed: int = 0, exclude=None) -> GroundTruth:
    """A .npz (points, instance, labels) or a Replica scene folder (its semantic mesh, as the
    voxels of `voxel_size` its surface passes through). `exclude`: structural classes a Replica
    mesh need not sample (the objects are the same; `GroundTruth.groups(exclude)` drops them
    from either kind)."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "ground truth does not exist")
    if path.is_dir():
        return _load_replica(path, voxel=float(voxel_size), seed=seed, exclude=exclude)
    if path.suffix == ".npz":
        return _load_npz(path)
    raise InputError(path, "unknown GT type: give a .npz (points, instance, labels) or a Replica scene folder")
