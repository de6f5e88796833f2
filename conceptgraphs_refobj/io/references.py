"""The reference library: `refs.yaml` plus the model files it names.

```yaml
references:
  - id: office_chair_01          # unique
    label: office chair          # what is matched against the map's class names / CLIP space
    file: meshes/chair.ply       # relative to refs.yaml; .ply .pcd .obj .stl .off .glb
    description: grey swivel chair with armrests   # optional
    affordances: [sit, roll]                        # optional
    scale: 1.0                                      # optional, model units -> metres
    supported: true     # optional: false for objects that hang or are wall-mounted (no support check)
    up: z               # optional: the model's up axis (x, y, z, -x, ... or [x, y, z]); it stands upright
```
A `.glb` / `.gltf` model is +Y up (the glTF convention) unless `up` says otherwise; other
formats have no convention, so without `up` the stage does not know which way the model stands.
Meshes are sampled to points (seeded, area-uniform); point clouds are used as they are.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from ..domain import Reference, ReferenceLibrary
from ..errors import InputError

log = logging.getLogger(__name__)

MANIFEST = "refs.yaml"
SUPPORTED = (".ply", ".pcd", ".obj", ".stl", ".off", ".glb")
_KNOWN_KEYS = {"id", "label", "file", "description", "affordances", "scale", "supported", "up"}
_AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}


def parse_up(value) -> np.ndarray:
    """'y', '-z', '+x' or [x, y, z] -> a unit vector; ValueError otherwise."""
    if isinstance(value, str):
        v = value.strip().lower()
        sign = -1.0 if v.startswith("-") else 1.0
        v = v.lstrip("+-")
        if v not in _AXES:
            raise ValueError(f"'up' must be x, y, z (optionally signed) or [x, y, z], got {value!r}")
        return sign * np.asarray(_AXES[v], dtype=np.float64)
    if isinstance(value, (list, tuple)) and len(value) == 3 and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value):
        vec = np.asarray(value, dtype=np.float64)
        n = float(np.linalg.norm(vec))
        if not np.isfinite(n) or n < 1e-9:
            raise ValueError(f"'up' must be a non-zero vector, got {value!r}")
        return vec / n
    raise ValueError(f"'up' must be x, y, z (optionally signed) or [x, y, z], got {value!r}")


class _NoAliasLoader(yaml.SafeLoader):
    """YAML without aliases: a manifest never needs them, and 500 bytes of nested aliases
    expand to gigabytes (a "billion laughs" document)."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(None, None, "YAML aliases (*name) are not allowed in refs.yaml",
                                              event.start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        """An entry's id, label, file and description are the text as written: YAML 1.1 would
        read `id: 010` as 8, `id: on` as True and `label: no` as False."""
        mapping = super().construct_mapping(node, deep=deep)
        for key_node, value_node in node.value:
            if (isinstance(key_node, yaml.ScalarNode) and key_node.value in _TEXT_KEYS
                    and isinstance(value_node, yaml.ScalarNode) and value_node.tag != "tag:yaml.org,2002:null"):
                mapping[key_node.value] = value_node.value
        return mapping


_TEXT_KEYS = ("id", "label", "file", "description")


def declared_up(entry: dict, file: Path) -> np.ndarray | None:
    """A manifest entry's up axis: its `up`, else +y for glTF files (their convention), else
    None; ValueError for a malformed `up`."""
    if entry.get("up") is not None:
        return parse_up(entry["up"])
    if file.suffix.lower() in (".glb", ".gltf"):
        return np.array([0.0, 1.0, 0.0])
    return None


def read_manifest(manifest: Path) -> list:
    """The entries of a `refs.yaml` (no aliases; ids, labels and files as text); InputError
    naming the file when it is missing, unreadable, not UTF-8, not YAML or has no list."""
    if not manifest.exists():
        raise InputError(manifest, "reference manifest is missing")
    if not manifest.is_file():
        raise InputError(manifest, "reference manifest is not a file")
    try:
        text = manifest.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(manifest, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise InputError(manifest, f"cannot be read ({exc.strerror or exc})") from None
    try:
        doc = yaml.load(text, Loader=_NoAliasLoader)   # noqa: S506 - a SafeLoader without aliases
    except yaml.YAMLError as exc:
        raise InputError(manifest, f"not valid YAML ({exc})") from exc
    if not isinstance(doc, dict) or "references" not in doc:
        raise InputError(manifest, "expected a mapping with a 'references:' list")
    if not isinstance(doc["references"], list):
        raise InputError(manifest, "'references' must be a list")
    return doc["references"]


@dataclass(frozen=True)
class Sampling:
    """How meshes become points: a fixed count, or `density` points per m² within [min, max]."""

    n_points: int | None = None
    density: float = 10000.0
    min_points: int = 5000
    max_points: int = 200000

    def count(self, area: float) -> int:
        if self.n_points:
            return int(self.n_points)
        return int(np.clip(area * self.density, self.min_points, self.max_points))


def _read_geometry(path: Path, sampling: Sampling, seed: int, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (and colours in [0,1] when the file has them) of a model file, in the file's
    units; a mesh gets as many samples as its area *after* `scale` asks for (the same density
    whatever unit the file is in)."""
    ext = path.suffix.lower()
    if ext not in SUPPORTED:
        raise InputError(path, f"unsupported model format '{ext}' (supported: {' '.join(SUPPORTED)})")
    if ext == ".pcd":
        import open3d as o3d

        pcd = o3d.io.read_point_cloud(str(path))
        pts = np.asarray(pcd.points, dtype=np.float64)
        cols = np.asarray(pcd.colors, dtype=np.float64) if pcd.has_colors() else None
        if len(pts) == 0:
            raise InputError(path, "point cloud file holds no points (unreadable or empty)")
        return pts, cols
    import trimesh

    try:
        geom = trimesh.load(str(path), process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types on bad files
        raise InputError(path, f"cannot read model file ({type(exc).__name__}: {exc})") from exc
    if isinstance(geom, trimesh.Scene):
        parts = geom.dump() if geom.geometry else []           # every node, its transform applied
        meshes = [g for g in parts if isinstance(g, trimesh.Trimesh)]
        clouds = [g for g in parts if isinstance(g, trimesh.PointCloud)]
        if meshes and clouds:
            raise InputError(path, f"model file mixes {len(meshes)} mesh(es) and {len(clouds)} point cloud(s): "
                                   "give one kind")
        if clouds:
            colored = all(getattr(c, "colors", None) is not None and len(c.colors) == len(c.vertices) for c in clouds)
            geom = trimesh.PointCloud(np.vstack([c.vertices for c in clouds]),
                                      colors=np.vstack([c.colors for c in clouds]) if colored else None)
        elif meshes:
            coloured_parts = {m.visual.kind in ("vertex", "face") for m in meshes}
            geom = trimesh.util.concatenate(meshes)
            if coloured_parts != {True}:
                geom.visual = trimesh.visual.ColorVisuals(geom)     # some parts have no colour: none has
        else:
            raise InputError(path, "model file holds no mesh or point geometry")
    if isinstance(geom, trimesh.PointCloud):
        pts = np.asarray(geom.vertices, dtype=np.float64)
        cols = None
        vc = getattr(geom, "colors", None)
        if vc is not None and len(vc) == len(pts):
            cols = np.asarray(vc, dtype=np.float64)[:, :3] / 255.0
        if len(pts) == 0:
            raise InputError(path, "point cloud file holds no points")
        return pts, cols
    if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
        pts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
        if len(pts) == 0:
            raise InputError(path, "model file holds no faces and no points")
        log.warning("%s: a mesh file without faces: its %d vertices are used as the model's points", path, len(pts))
        return pts, None
    if not np.isfinite(np.asarray(geom.vertices, dtype=np.float64)).all():
        raise InputError(path, "mesh has NaN/inf vertex coordinates")
    faces = np.asarray(geom.faces)
    if faces.min() < 0 or faces.max() >= len(geom.vertices):
        raise InputError(path, f"mesh faces index vertices outside 0..{len(geom.vertices) - 1} "
                               f"(found {int(faces.min())}..{int(faces.max())}): a corrupt file")
    if not np.isfinite(geom.area) or geom.area <= 0:
        raise InputError(path, "mesh has zero surface area")
    has_color = geom.visual.kind in ("vertex", "face")
    n_points = sampling.count(float(geom.area) * float(scale) ** 2)
    if has_color:
        pts, _, cols = trimesh.sample.sample_surface(geom, n_points, sample_color=True, seed=seed)
        cols = np.asarray(cols, dtype=np.float64)[:, :3] / 255.0
    else:
        pts, _ = trimesh.sample.sample_surface(geom, n_points, seed=seed)
        cols = None
    return np.asarray(pts, dtype=np.float64), cols


def load_library(refs_dir: str | Path, n_points: int | None = None, seed: int = 0,
                 sampling: Sampling | None = None) -> ReferenceLibrary:
    """Read `refs_dir/refs.yaml` and every model it lists; InputError on any problem.

    Meshes are sampled with `sampling` (default: 10,000 points per m², 5k..200k per model);
    `n_points` fixes the count instead.
    """
    sampling = sampling or Sampling()
    if n_points:
        sampling = Sampling(n_points=int(n_points))
    root = Path(refs_dir)
    if root.name == MANIFEST and root.is_file():  # the manifest itself was given
        root = root.parent
    if not root.is_dir():
        raise InputError(root, f"reference library folder does not exist (expected a folder holding {MANIFEST})")
    manifest = root / MANIFEST
    entries = read_manifest(manifest)
    if not entries:
        raise InputError(manifest, "the reference library is empty: 'references' lists nothing")
    refs: list[Reference] = []
    seen: set[str] = set()
    for k, entry in enumerate(entries):
        where = f"references[{k}]"
        if not isinstance(entry, dict):
            raise InputError(manifest, f"{where} must be a mapping with id, label, file")
        for key in ("id", "label", "file"):
            if not entry.get(key) or not isinstance(entry[key], (str, int)):
                raise InputError(manifest, f"{where} lacks a non-empty '{key}'")
        rid = str(entry["id"])
        if rid in seen:
            raise InputError(manifest, f"{where}: duplicate reference id '{rid}'")
        seen.add(rid)
        file = (manifest.parent / str(entry["file"])).resolve()
        if not file.exists():
            raise InputError(file, f"reference file of '{rid}' ({where}) does not exist")
        aff = entry.get("affordances") or []
        if isinstance(aff, str):
            aff = [aff]
        if not isinstance(aff, list) or not all(isinstance(a, str) for a in aff):
            raise InputError(manifest, f"{where}: 'affordances' must be a list of strings")
        scale = entry.get("scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
            raise InputError(manifest, f"{where}: 'scale' must be a positive, finite number, got {scale!r}")
        supported = entry.get("supported", True)
        if not isinstance(supported, bool):
            raise InputError(manifest, f"{where}: 'supported' must be true or false, got {supported!r}")
        try:
            up = declared_up(entry, file)
        except ValueError as exc:
            raise InputError(manifest, f"{where}: {exc}") from None
        pts, cols = _read_geometry(file, sampling, seed, float(scale))
        if not np.isfinite(pts).all():
            raise InputError(file, "model holds NaN/inf coordinates")
        if len(pts) < 10:
            raise InputError(file, f"model yields only {len(pts)} points; at least 10 are needed")
        pts = pts * float(scale)
        refs.append(Reference(
            id=rid, label=str(entry["label"]), file=file, points=pts, colors=cols,
            description=str(entry.get("description") or ""), affordances=list(aff), supported=supported, up=up,
            extra={k2: v for k2, v in entry.items() if k2 not in _KNOWN_KEYS},
        ))
        log.info("reference %s (%s): %d points from %s", rid, entry["label"], len(pts), file.name)
    return ReferenceLibrary(root.resolve(), refs)
