"""Real-data cases from ScanNet scans: a map as a short camera sweep sees one scan, references
cut from another scan of the same room (or from the same scan), labels as people type them.

    build_case(scan_map, scan_ref, out, segmentation="realistic", seed=0) -> dict

`scan_map` / `scan_ref` are `sceneXXXX_YY.npz` files (`points`, `colors`, `instance`, `nyu40`;
names in `nyu40.json` beside them); `scan_ref=None` cuts the references from `scan_map` itself.
Writes `out/` in the layout of the synthetic maps (`synth.direct`):

* `map.pkl.gz`  ali-dev layout: one object per visible instance (the union of the points that
  hidden-point removal keeps from a few viewpoints at 1.5 m inside the room), class names the
  NYU40 names (`clean`) or as a detector gives them, pieces split off, neighbours fused, one
  object bled into the floor (`realistic`); floor, walls, ceiling are background objects;
  `clip_ft` a fixed random vector per class (no real image features: text comes from the class
  names), missing for some objects in the realistic variant;
* `refs/`       `refs.yaml` (label drawn from `WORDINGS`, `up: [0, 0, 1]`) and one `.ply` point
  cloud per reference: the full instance, centred, turned by a random yaw, moved by a random
  offset;
* `truth.yaml`  `synth.direct.TRUTH_KEYS` plus `object_index`: for every reference, one entry per
  map object that holds a piece of its instance, and (`copy: true`) one per map object of every
  other instance of its class the reference fits as tightly (identical chairs);
* `gt.npz`      the map scan's full instances (map frame), NYU40 labels;
  (the map frame is the scan's, levelled when its floor is more than 2 degrees off z);
* `views/`      the sweep's frames as a Replica-layout sequence (`io.replica`: `traj.txt`,
  `results/depth*.png`, `cam_params.json`; grey colour images): five depth images from each
  camera position of the sweep (four horizontal, one down; 90 degree field of view, 256 x 256),
  the scan's points drawn as squares of its point spacing, the nearest kept per pixel. What a
  ConceptGraphs run has beside its map (its RGB-D frames): `refine ... dataset=<case>/views`
  checks every pose against the space these cameras saw empty;
* `case.json`   what was built (counts, fits, the segmentation's edits), returned by `build_case`.

True poses: the reference scan is aligned to the map scan (point-to-plane ICP of the whole
scans, from their centroids at four yaws), then every instance pair of one NYU40 class by
point-to-plane ICP, from that alignment and, for furniture that moved, from the map instance's
centroid at eight yaws. A pair is kept only when the fit is tight both ways (`TIGHT`); each map
instance takes the same physical object where the alignment puts one, else its best tight fit
(one reference instance per map instance). When fewer than `MIN_REFS` instances fit, the rest
are cut from the map's scan itself (reference ids ending in `_s`). At most `MAX_REFS`
references. Every random draw comes from one generator in call order, so a seed gives one
folder.
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from ..domain import Camera
from ..geometry import box_corners, rigid, transform_points
from ..io.atomic import atomic_write
from ..io.mapfile import MapFile, save_map
from ..vocab import BACKGROUND_CLASSES
from .direct import DirectMap, write_truth

VERSION = 3
VOXEL = 0.02                    # the map's downsample_voxel_size (the scans: 1.6-1.9 cm spacing)
VIEW_SIZE = 256                 # the views' pixels (square, 90 deg); the refine command pools them 4x to 64 x 64
SPLAT = 0.025                   # a scan point drawn as a square this wide (m; the scans' point spacing)

#: NYU40 classes a user would hand over as a reference (furniture, appliances)
REFERENCE_CLASSES = ("bed", "chair", "sofa", "table", "bookshelf", "desk", "dresser", "night stand", "toilet",
                     "sink", "bathtub", "refrigerator", "television", "cabinet", "shelves")
#: NYU40 classes that are the room itself: background objects of their own class
STRUCTURE_CLASSES = ("wall", "floor", "ceiling")
MIN_REF_POINTS = 300            # a reference instance holds at least this many scan points ...
MIN_VISIBLE = 80                # ... and the map at least this many of them
MIN_REFS = 6                    # fewer tight fits in the other scan: the rest cut from the map's scan
MAX_REFS = 12

#: a tight fit, both ways: the share of points within `distance` of a point of the other cloud,
#: the RMSE of those points' distance to the other's surface, the median surface distance of the
#: reference's points (surface, not point to point: two random vertex samplings of one surface
#: are 1.7-2.1 cm apart point to point, the scans' point spacing, but 2-5 mm off each other's
#: tangent planes)
TIGHT = {"distance": 0.03, "min_fitness": 0.6, "max_rmse": 0.02, "max_median": 0.015}

#: how people type each class (British and American); never the NYU40 name itself
WORDINGS = {
    "chair": ["dining chair", "office chair", "seat", "desk chair", "armchair", "kitchen chair"],
    "sofa": ["couch", "settee", "loveseat", "sectional", "two-seater"],
    "table": ["coffee table", "dining table", "desk", "side table", "kitchen table", "end table"],
    "desk": ["writing desk", "office desk", "computer desk", "work table", "study desk"],
    "cabinet": ["cupboard", "storage cabinet", "kitchen cabinet", "filing cabinet", "sideboard", "cabinets"],
    "bookshelf": ["bookcase", "book shelf", "shelving unit", "bookshelves"],
    "shelves": ["shelving unit", "shelf", "bookcase", "rack", "shelving"],
    "bed": ["double bed", "single bed", "cot", "bunk"],
    "dresser": ["chest of drawers", "bureau", "drawers", "dressing table"],
    "night stand": ["bedside table", "nightstand", "bedside cabinet", "night table"],
    "toilet": ["loo", "wc", "commode", "toilet bowl", "lavatory"],
    "sink": ["washbasin", "basin", "wash basin", "kitchen sink", "washstand"],
    "bathtub": ["bath", "tub", "bath tub", "soaking tub"],
    "refrigerator": ["fridge", "fridge freezer", "icebox", "refrigerator freezer"],
    "television": ["tv", "telly", "flat screen", "tv screen", "flatscreen tv"],
}

#: what an open-vocabulary detector calls each class (the first: most often)
DETECTOR_NAMES = {
    "chair": ["chair", "chair", "armchair", "office chair"],
    "sofa": ["sofa", "couch"],
    "table": ["table", "table", "desk", "coffee table"],
    "desk": ["desk", "table"],
    "cabinet": ["cabinet", "cupboard", "drawer"],
    "bookshelf": ["bookshelf", "bookcase"],
    "shelves": ["shelf", "bookshelf"],
    "dresser": ["dresser", "chest of drawers"],
    "night stand": ["side table", "nightstand"],
    "sink": ["sink", "basin"],
    "bathtub": ["bathtub", "tub"],
    "refrigerator": ["refrigerator", "fridge"],
    "television": ["tv", "monitor", "television"],
    "counter": ["counter", "countertop"],
    "pillow": ["pillow", "cushion"],
    "otherfurniture": ["furniture"],
    "otherprop": ["object"],
    "otherstructure": ["object"],
    "floor mat": ["rug", "mat"],
}
FURNITURE_LIKE = set(REFERENCE_CLASSES) | {"counter", "otherfurniture"}
GENERIC_SHARE = 0.2             # realistic: a generic "furniture" / "object" for about one object in five
SPLIT_SHARE = 1 / 3             # realistic: about a third of the instances in 2-3 pieces
FUSED_PAIRS = 2                 # realistic: pairs of touching / nearby objects fused into one segment
NO_CLIP_SHARE = 0.15            # realistic: objects without a clip_ft

#: the benchmark's cases: name -> (map scan, reference scan or None, segmentation)
CASES = {
    "0001-clean": ("scene0001_00", "scene0001_01", "clean"),
    "0001-real": ("scene0001_00", "scene0001_01", "realistic"),
    "0002-real": ("scene0002_01", "scene0002_00", "realistic"),
    "0003-real": ("scene0003_01", "scene0003_02", "realistic"),
    "0005-clean": ("scene0005_00", "scene0005_01", "clean"),
    "0005-real": ("scene0005_01", "scene0005_00", "realistic"),
    "0010-real": ("scene0010_00", "scene0010_01", "realistic"),
    "0004-real": ("scene0004_00", None, "realistic"),
    "0008-real": ("scene0008_00", None, "realistic"),
    # two rooms no rule of the stage was set on: first run on 2026-12-21 (docs/RESULTS.md), to
    # be kept out of tuning (a change is judged on them, not fitted to them)
    "0009-clean": ("scene0009_02", "scene0009_01", "clean"),
    "0009-real": ("scene0009_01", "scene0009_00", "realistic"),
    "0009-real2": ("scene0009_00", "scene0009_02", "realistic"),
    "0007-real": ("scene0007_00", None, "realistic"),
}
HELD_OUT_CASES = ("0009-clean", "0009-real", "0009-real2", "0007-real")
TUNED_CASES = tuple(c for c in CASES if c not in HELD_OUT_CASES)
QUICK_CASES = ("0005-real", "0001-clean", "0004-real")


# -- scans ----------------------------------------------------------------------------------
@dataclass
class Scan:
    name: str
    points: np.ndarray          # (N, 3) float64, z up
    colors: np.ndarray          # (N, 3) float64 in [0, 1]
    instance: np.ndarray        # (N,) int64, 0 = unannotated
    classes: dict               # instance id -> NYU40 name (its points' majority class)

    def ids(self) -> list[int]:
        return sorted(self.classes)

    def of(self, inst: int) -> np.ndarray:
        return np.flatnonzero(self.instance == inst)

    def floor_z(self) -> float:
        floor = np.isin(self.instance, [i for i, c in self.classes.items() if c == "floor"])
        z = self.points[floor, 2] if floor.sum() > 100 else self.points[:, 2]
        return float(np.median(z)) if floor.sum() > 100 else float(np.quantile(z, 0.02))


def nyu40_names(folder: Path) -> list[str]:
    return list(json.loads((Path(folder) / "nyu40.json").read_text())["nyu40_names"])


def level_rotation(floor: np.ndarray, min_tilt_deg: float = 2.0) -> np.ndarray:
    """The rotation that turns the floor's plane normal onto +z (identity within `min_tilt_deg`):
    a scan's axis alignment is not always level (scene0004_00's floor is 15 degrees off z)."""
    n = np.linalg.svd(floor - floor.mean(0), full_matrices=False)[2][2]
    n = n if n[2] > 0 else -n
    if np.degrees(np.arccos(np.clip(n[2], -1, 1))) < min_tilt_deg:
        return np.eye(3)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), n[2]
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def load_scan(path: str | Path, level: bool = True) -> Scan:
    """A scan, levelled (`level_rotation` about its floor's centroid) unless `level=False`."""
    path = Path(path)
    names = nyu40_names(path.parent)
    with np.load(path) as z:
        pts, cols = np.asarray(z["points"], np.float64), np.asarray(z["colors"], np.float64) / 255.0
        inst, nyu = np.asarray(z["instance"]).astype(np.int64), np.asarray(z["nyu40"]).astype(np.int64)
    classes = {}
    for i in np.unique(inst):
        if i > 0:
            classes[int(i)] = names[int(np.bincount(nyu[inst == i]).argmax())]
    floor = np.isin(inst, [i for i, c in classes.items() if c == "floor"])
    if level and floor.sum() > 1000:
        R = level_rotation(pts[floor])
        if not np.allclose(R, np.eye(3)):
            c = pts[floor].mean(0)
            pts = (pts - c) @ R.T + c
    return Scan(path.stem, pts, cols, inst, classes)


# -- fits -----------------------------------------------------------------------------------
def _cloud(points: np.ndarray, radius: float = 0.08):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return pc


def _icp(src, dst, T: np.ndarray, distances) -> np.ndarray:
    """Point-to-plane ICP of `src` onto `dst` (Open3D clouds, `dst` with normals) at each
    distance in turn: the deterministic `geometry.point_to_plane_icp` (Open3D's own ICP gives
    other last bits run to run, and the truth must be one truth)."""
    from scipy.spatial import cKDTree

    from ..geometry import point_to_plane_icp

    src_pts, dst_pts = np.asarray(src.points), np.asarray(dst.points)
    tree = cKDTree(dst_pts)
    T = np.asarray(T, dtype=np.float64)
    for d in distances:
        T = point_to_plane_icp(src_pts, dst_pts, np.asarray(dst.normals), T, d, 30, tree=tree).transformation
    return T


def _yaw(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _normals(points: np.ndarray, tree, k: int = 12) -> np.ndarray:
    """Unit normals: the least-variance direction of each point's `k` nearest neighbours."""
    _, nn = tree.query(points, k=min(k, len(points)))
    nb = points[nn] - points[nn].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vecs[:, :, 0]


def surface_distance(points: np.ndarray, surface: np.ndarray, near: float = TIGHT["distance"]) -> np.ndarray:
    """Distance of each point to the sampled `surface`: to the tangent plane of its nearest
    surface point when that is within `near` (two random samplings of one surface are about
    a point spacing apart point to point, but on one plane), else to the point."""
    from scipy.spatial import cKDTree

    tree = cKDTree(surface)
    d, nn = tree.query(points, k=1)
    plane = np.abs(np.einsum("ni,ni->n", points - surface[nn], _normals(surface, tree)[nn]))
    return np.where(d <= near, plane, d)


def fit_stats(src: np.ndarray, dst: np.ndarray, T: np.ndarray, distance: float = TIGHT["distance"]) -> dict:
    """How tightly `T @ src` lies on `dst`, both ways: fitness (the share of points within
    `distance` of a point of the other cloud), the RMSE of those points' surface distance
    (`surface_distance`), the median surface distance of the moved `src` points."""
    from scipy.spatial import cKDTree

    moved = transform_points(T, src)
    out = {}
    for side, a, b in (("ref", moved, dst), ("map", dst, moved)):
        d = cKDTree(b).query(a, k=1)[0]
        inl = d <= distance
        ds = surface_distance(a, b, distance)
        out[f"fitness_{side}"] = float(inl.mean())
        out[f"rmse_{side}"] = float(np.sqrt(np.mean(ds[inl] ** 2))) if inl.any() else float("inf")
        if side == "ref":
            out["median"] = float(np.median(ds))
    out["fitness"] = min(out["fitness_ref"], out["fitness_map"])
    out["rmse"] = max(out["rmse_ref"], out["rmse_map"])
    return out


def is_tight(stats: dict) -> bool:
    return (stats["fitness"] >= TIGHT["min_fitness"] and stats["rmse"] < TIGHT["max_rmse"]
            and stats["median"] < TIGHT["max_median"])


def align_scans(ref: Scan, target: Scan) -> np.ndarray:
    """T_target_ref: the reference scan onto the map scan (whole scans at 5 cm, point-to-plane
    ICP from their centroids at yaws 0/90/180/270, floors level; the one with most overlap)."""
    import open3d as o3d

    a = _cloud(ref.points).voxel_down_sample(0.05)
    b = _cloud(target.points).voxel_down_sample(0.05)
    for pc in (a, b):
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.15, max_nn=30))
    ca, cb = np.asarray(a.points).mean(0), np.asarray(b.points).mean(0)
    best, best_fit = np.eye(4), -1.0
    for k in range(4):
        R = _yaw(k * np.pi / 2)
        t = cb - R @ ca
        t[2] = target.floor_z() - ref.floor_z()
        T = _icp(a, b, rigid(R, t), (0.5, 0.25, 0.1, 0.05))
        fit = o3d.pipelines.registration.evaluate_registration(a, b, 0.05, T).fitness
        if fit > best_fit + 1e-9:
            best, best_fit = T, fit
    return best


def fit_instance(ref_pts: np.ndarray, map_pts: np.ndarray, T_init: np.ndarray | None) -> tuple[np.ndarray, dict]:
    """T_map_ref of one instance pair and its `fit_stats`: ICP from `T_init` (the scans'
    alignment) and, when that is not tight (moved furniture, another copy), from the map
    instance's centroid at eight yaws, feet on its feet (the one with the best two-way fitness)."""
    import open3d as o3d

    src, dst = _cloud(ref_pts), _cloud(map_pts)
    d = TIGHT["distance"]
    evaluate = o3d.pipelines.registration.evaluate_registration
    if T_init is not None:
        T = _icp(src, dst, np.asarray(T_init, np.float64), (0.1, 0.05, 0.03))
        st = fit_stats(ref_pts, map_pts, T)
        if is_tight(st):
            return T, st
    cr, cm = ref_pts.mean(0), map_pts.mean(0)
    best, best_fit = None, -1.0
    for k in range(8):
        R = _yaw(k * np.pi / 4)
        t = cm - R @ cr
        t[2] = map_pts[:, 2].min() - ref_pts[:, 2].min()
        T = _icp(src, dst, rigid(R, t), (0.2, 0.1, 0.05, 0.03))
        fit = min(evaluate(src, dst, d, T).fitness, evaluate(dst, src, d, np.linalg.inv(T)).fitness)
        if fit > best_fit + 1e-9:
            best, best_fit = T, fit
    return best, fit_stats(ref_pts, map_pts, best)


# -- the camera sweep -----------------------------------------------------------------------
def viewpoints(scan: Scan, rng: np.random.Generator, n: int = 4, height: float = 1.5) -> np.ndarray:
    """`n` camera positions at `height` above the floor inside the room: drawn in the floor's
    inner box, at least 0.5 m from any scan point, spread out (farthest-point order)."""
    from scipy.spatial import cKDTree

    floor = np.isin(scan.instance, [i for i, c in scan.classes.items() if c == "floor"])
    xy = scan.points[floor, :2] if floor.sum() > 100 else scan.points[:, :2]
    lo, hi = np.quantile(xy, 0.1, axis=0), np.quantile(xy, 0.9, axis=0)
    tree = cKDTree(scan.points)
    z = scan.floor_z() + height
    pool = []
    for _ in range(400):
        p = np.array([*rng.uniform(lo, hi), z])
        if tree.query(p, k=1)[0] >= 0.5:
            pool.append(p)
        if len(pool) >= 40:
            break
    if not pool:        # a cramped room: the points farthest from everything on a grid
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 15), np.linspace(lo[1], hi[1], 15))
        grid = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)])
        pool = list(grid[np.argsort(-tree.query(grid, k=1)[0])[:n]])
    pool = np.asarray(pool)
    chosen = [int(rng.integers(len(pool)))]
    while len(chosen) < min(n, len(pool)):
        d = np.min(np.linalg.norm(pool[:, None] - pool[chosen][None], axis=2), axis=1)
        chosen.append(int(np.argmax(d)))
    return pool[chosen]


def visible(scan: Scan, cameras: np.ndarray) -> np.ndarray:
    """Boolean mask: the points hidden-point removal keeps from any of `cameras`."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points))
    diameter = float(np.linalg.norm(scan.points.max(0) - scan.points.min(0)))
    seen = np.zeros(len(scan.points), bool)
    for cam in cameras:
        _, idx = pc.hidden_point_removal(np.asarray(cam, np.float64), 100.0 * diameter)
        seen[np.asarray(idx, dtype=np.int64)] = True
    return seen


# -- segmentations --------------------------------------------------------------------------
def _kmeans(points: np.ndarray, k: int, rng: np.random.Generator, iters: int = 15) -> np.ndarray:
    centres = points[rng.choice(len(points), size=k, replace=False)]
    lab = np.zeros(len(points), np.int64)
    for _ in range(iters):
        lab = np.argmin(np.linalg.norm(points[:, None] - centres[None], axis=2), axis=1)
        centres = np.array([points[lab == j].mean(0) if (lab == j).any() else centres[j] for j in range(k)])
    return lab


def _split(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """Piece labels (2-3 pieces) of one segment: a horizontal cut (seat and legs), a vertical
    plane, or k-means."""
    kind = ("horizontal", "vertical", "kmeans")[int(rng.integers(3))]
    if kind == "kmeans":
        return _kmeans(points, int(rng.integers(2, 4)), rng), "kmeans"
    if kind == "horizontal":
        z = points[:, 2]
        cut = np.quantile(z, rng.uniform(0.3, 0.7))
        return (z > cut).astype(np.int64), "horizontal plane"
    a = rng.uniform(0, np.pi)
    s = points[:, :2] @ np.array([np.cos(a), np.sin(a)])
    cut = np.quantile(s, rng.uniform(0.35, 0.65))
    return (s > cut).astype(np.int64), "vertical plane"


def _detector_name(nyu: str, rng: np.random.Generator) -> str:
    generic = rng.uniform() < GENERIC_SHARE
    names = DETECTOR_NAMES.get(nyu, [nyu])
    pick = names[int(rng.integers(len(names)))]
    if generic:
        return "furniture" if nyu in FURNITURE_LIKE else "object"
    return pick


def _is_background(name: str) -> bool:
    return name in STRUCTURE_CLASSES or name in BACKGROUND_CLASSES


def segment(scan: Scan, seen: np.ndarray, kind: str, rng: np.random.Generator, protect: list[int],
            min_points: int = 30) -> tuple[list[dict], dict]:
    """Map segments (dicts: `index` into the scan's points, `instances`, `nyu`, `name`,
    `background`) and the edits made. `clean`: one per visible instance, the NYU40 name.
    `realistic`: pieces, fused pairs, one object bled into the floor (preferably one of
    `protect`, the references), detector names."""
    from scipy.spatial import cKDTree

    segs = []
    for inst in scan.ids():
        idx = np.flatnonzero(seen & (scan.instance == inst))
        if len(idx) < min_points:
            continue
        nyu = scan.classes[inst]
        segs.append({"index": idx, "instances": [inst], "nyu": nyu, "name": nyu, "background": _is_background(nyu)})
    edits = {"split": [], "fused": [], "bled": None, "renamed": 0, "generic": 0}
    if kind == "clean":
        return segs, edits
    if kind != "realistic":
        raise ValueError(f"segmentation must be 'clean' or 'realistic', got {kind!r}")
    things = [k for k, s in enumerate(segs) if not s["background"]]
    # fused: nearby pairs (closest points within 5 cm), drawn among the objects
    trees = {k: cKDTree(scan.points[segs[k]["index"]]) for k in things}
    pairs = []
    for a_pos, a in enumerate(things):
        for b in things[a_pos + 1:]:
            d = trees[b].query(scan.points[segs[a]["index"]], k=1, distance_upper_bound=0.05)[0]
            if np.isfinite(d).any():
                pairs.append((a, b))
    fused_into: dict[int, int] = {}
    for j in rng.permutation(len(pairs)):
        a, b = pairs[int(j)]
        if len(edits["fused"]) >= FUSED_PAIRS or a in fused_into or b in fused_into:
            continue
        fused_into[a], fused_into[b] = a, a
        edits["fused"].append([segs[a]["instances"][0], segs[b]["instances"][0]])
    # bled into the floor: one standing object, a reference when one stands free
    floor_segs = [k for k, s in enumerate(segs) if s["nyu"] == "floor"]
    fz = scan.floor_z()
    standing = [k for k in things if k not in fused_into
                and scan.points[segs[k]["index"], 2].min() < fz + 0.1]
    preferred = [k for k in standing if segs[k]["instances"][0] in protect] or standing
    bled = int(preferred[int(rng.integers(len(preferred)))]) if preferred and floor_segs else None
    # split: about a third of the objects, not the fused or the bled one
    free = [k for k in things if k not in fused_into and k != bled and len(segs[k]["index"]) >= 2 * min_points]
    n_split = int(round(SPLIT_SHARE * len(things)))
    split_set = sorted(int(k) for k in rng.permutation(free)[:n_split]) if free else []
    out = []
    for k, s in enumerate(segs):
        if k in fused_into and fused_into[k] != k:
            continue
        if k in fused_into:
            b = next(j for j, a in fused_into.items() if a == k and j != k)
            s = {**s, "index": np.concatenate([s["index"], segs[b]["index"]]),
                 "instances": s["instances"] + segs[b]["instances"],
                 "nyu": s["nyu"] if len(s["index"]) >= len(segs[b]["index"]) else segs[b]["nyu"]}
        if k == bled:
            foot = cKDTree(scan.points[s["index"], :2])
            taken = []
            for f in floor_segs:
                fi = segs[f]["index"]
                near = foot.query(scan.points[fi, :2], k=1, distance_upper_bound=0.25)[0] < np.inf
                taken.append(fi[near])
                segs[f]["index"] = fi[~near]
            taken = np.concatenate(taken)
            s = {**s, "index": np.concatenate([s["index"], taken])}
            edits["bled"] = {"instance": s["instances"][0], "floor_points": int(len(taken))}
        if k in split_set:
            lab, how = _split(scan.points[s["index"]], rng)
            pieces = [s["index"][lab == j] for j in np.unique(lab)]
            big = [p for p in pieces if len(p) >= 10]
            small = [p for p in pieces if len(p) < 10]
            if len(big) >= 2:
                big[0] = np.concatenate([big[0], *small]) if small else big[0]
                edits["split"].append({"instance": s["instances"][0], "pieces": len(big), "how": how})
                out += [{**s, "index": p} for p in big]
                continue
        out.append(s)
    for s in out:
        if s["background"]:
            continue
        s["name"] = _detector_name(s["nyu"], rng)
        edits["renamed"] += s["name"] != s["nyu"]
        edits["generic"] += s["name"] in ("furniture", "object") and s["nyu"] not in ("otherfurniture", "otherprop",
                                                                                      "otherstructure")
    return [s for s in out if len(s["index"])], edits


def _supported(scan: Scan, inst: int) -> bool:
    """False for an instance that hangs: its lowest band well above the floor with no other
    scan point just under it."""
    from scipy.spatial import cKDTree

    pts = scan.points[scan.of(inst)]
    low = pts[:, 2].min()
    if low < scan.floor_z() + 0.15:
        return True
    band = pts[pts[:, 2] < low + 0.03]
    other = scan.points[(scan.instance != inst) & (scan.points[:, 2] < low + 0.01) & (scan.points[:, 2] > low - 0.1)]
    if not len(other):
        return False
    d = cKDTree(other).query(band - np.array([0, 0, 0.03]), k=1)[0]
    return bool(np.mean(d < 0.06) >= 0.1)


# -- the case ---------------------------------------------------------------------------------
class _FitMemo:
    """`build_case`'s view of a caller's `shared_fits` dict, keyed by the two scans' files: a value
    is computed on first use and a copy handed out (no dict: nothing is kept)."""

    def __init__(self, store: dict | None, ref_scan: str, map_scan: str):
        self.store, self.scans = store, (ref_scan, map_scan)

    def __call__(self, key, compute):
        if self.store is None:
            return compute()
        full = (*self.scans, key)
        if full not in self.store:
            self.store[full] = compute()
        return copy.deepcopy(self.store[full])


def case_key(scan_map: Path, scan_ref: Path | None, segmentation: str, seed: int) -> dict:
    return {"version": VERSION, "map_scan": Path(scan_map).stem, "ref_scan": Path(scan_ref).stem if scan_ref else None,
            "segmentation": segmentation, "seed": int(seed)}


def build_case(scan_map: str | Path, scan_ref: str | Path | None, out: str | Path, segmentation: str = "realistic",
               seed: int = 0, progress: bool = False, cache: bool = True, shared_fits: dict | None = None) -> dict:
    """Write one case to `out` (see the module's doc); returns its `case.json` summary. With
    `cache`, a folder already built from the same inputs (same `case_key`) is returned as it is.
    `shared_fits`: a dict the caller shares between builds in one process: the scans' alignment and
    each instance pair's ICP fit (pure functions of the two scans, whatever the seed or the
    segmentation) are computed once and read from it after (most of a build's time)."""
    out = Path(out)
    key = case_key(Path(scan_map), Path(scan_ref) if scan_ref else None, segmentation, seed)
    done = out / "case.json"
    if cache and done.exists():
        info = json.loads(done.read_text())
        if info.get("key") == key:
            if not (out / "views" / "traj.txt").exists():      # a case built before the views were written
                write_views(load_scan(scan_map), np.asarray(info["cameras"], np.float64), out / "views")
            return info
    if segmentation not in ("clean", "realistic"):
        raise ValueError(f"segmentation must be 'clean' or 'realistic', got {segmentation!r}")
    rng = np.random.default_rng(seed)
    mscan = load_scan(scan_map)
    rscan = load_scan(scan_ref) if scan_ref else mscan
    same = scan_ref is None

    # the map's view of the scan
    cams = viewpoints(mscan, rng)
    seen = visible(mscan, cams)
    n_seen = {i: int(np.count_nonzero(seen[mscan.of(i)])) for i in mscan.ids()}

    # references: instances of the furniture classes, large enough, seen by the map
    eligible = [i for i in mscan.ids() if mscan.classes[i] in REFERENCE_CLASSES
                and len(mscan.of(i)) >= MIN_REF_POINTS and n_seen[i] >= MIN_VISIBLE]
    # pairs[map instance] = (source scan, its instance); fits[(source, its instance, map instance)]
    scans = {"ref": rscan, "map": mscan}
    fits: dict[tuple[str, int, int], tuple[np.ndarray, dict]] = {}
    pairs: dict[int, tuple[str, int]] = {}
    bar = _bar(progress, f"{mscan.name}: fits")
    memo = _FitMemo(shared_fits, str(Path(scan_ref or scan_map).resolve()), str(Path(scan_map).resolve()))
    if not same:
        T_align = memo("align", lambda: align_scans(rscan, mscan))
        cands = []
        jobs = [(j, i) for i in eligible for j in rscan.ids() if rscan.classes[j] == mscan.classes[i]
                and len(rscan.of(j)) >= MIN_REF_POINTS]
        bar.reset(total=len(jobs))
        for j, i in jobs:
            T, st = memo(("ref", j, i), lambda: fit_instance(rscan.points[rscan.of(j)], mscan.points[mscan.of(i)],
                                                             T_align))
            bar.update()
            if not is_tight(st):
                continue
            fits[("ref", j, i)] = (T, st)
            # the same physical object first (where the scans' alignment puts it), then the best fit
            here = float(np.linalg.norm(transform_points(T_align, rscan.points[rscan.of(j)]).mean(0)
                                        - mscan.points[mscan.of(i)].mean(0)))
            cands.append((here > 0.3, -st["fitness"], j, i))
        used = set()
        for _, _, j, i in sorted(cands):
            if i not in pairs and j not in used:
                pairs[i] = ("ref", j)
                used.add(j)
    matched = len(pairs)
    # the same scan: every eligible instance (a room scanned once), or enough to reach MIN_REFS
    rest = [i for i in eligible if i not in pairs]
    fill = rest if same else sorted(int(i) for i in rng.permutation(rest)[:max(0, MIN_REFS - len(pairs))])
    for i in fill:
        pairs[i] = ("map", i)
        fits[("map", i, i)] = (np.eye(4), fit_stats(mscan.points[mscan.of(i)], mscan.points[mscan.of(i)], np.eye(4)))
    chosen = sorted(pairs)
    if len(chosen) > MAX_REFS:
        chosen = sorted(int(i) for i in rng.choice(chosen, size=MAX_REFS, replace=False))

    # copies: every other map instance of the class the reference fits as tightly
    copies: dict[int, list[tuple[int, np.ndarray, dict]]] = {i: [] for i in chosen}
    jobs = [(i, i2) for i in chosen for i2 in eligible if i2 != i and mscan.classes[i2] == mscan.classes[i]]
    bar.reset(total=len(jobs))
    bar.set_description(f"{mscan.name}: copies")
    for i, i2 in jobs:
        src, j = pairs[i]
        if src == "map" and (src, j, i2) not in fits:     # (the other scan's pairs were all fitted above)
            T, st = memo(("map", j, i2), lambda: fit_instance(mscan.points[mscan.of(j)], mscan.points[mscan.of(i2)],
                                                              None))
            if is_tight(st):
                fits[(src, j, i2)] = (T, st)
        bar.update()
        if (src, j, i2) in fits:
            copies[i].append((i2, *fits[(src, j, i2)]))
    bar.close()

    segs, edits = segment(mscan, seen, segmentation, rng, chosen)

    # the map
    names = sorted({s["name"] for s in segs})
    dm = DirectMap(names, rng, VOXEL)
    for s in segs:
        idx = s["index"]
        dm.add(s["name"], mscan.points[idx], mscan.colors[idx], background=s["background"])
    no_clip = []
    if segmentation == "realistic":
        for k, s in enumerate(segs):
            if not s["background"] and rng.uniform() < NO_CLIP_SHARE:
                dm.objects[k]["clip_ft"] = None
                no_clip.append(k)
    for k, o in enumerate(dm.objects):
        o["bbox_np"] = box_corners(o["pcd_np"], axis_aligned=True)

    # references, their frames and the truth
    (out / "refs" / "models").mkdir(parents=True, exist_ok=True)
    seg_inst = [np.asarray(mscan.instance[s["index"]]) for s in segs]
    manifest, truth, refs_info = [], [], []
    for i in chosen:
        src, j = pairs[i]
        sscan = scans[src]
        nyu = mscan.classes[i]
        rid = f"{nyu.replace(' ', '_')}_{j:02d}" + ("" if same or src == "ref" else "_s")
        pts, cols = sscan.points[sscan.of(j)], sscan.colors[sscan.of(j)]
        R = _yaw(rng.uniform(0, 2 * np.pi))
        T_ref_scan = rigid(R, -R @ pts.mean(0) + rng.uniform(-0.3, 0.3, 3))
        _write_cloud(out / "refs" / "models" / f"{rid}.ply", transform_points(T_ref_scan, pts), cols)
        wordings = WORDINGS[nyu]
        label = wordings[int(rng.integers(len(wordings)))]
        entry = {"id": rid, "label": label, "file": f"models/{rid}.ply", "description": "",
                 "affordances": [], "up": [0, 0, 1]}
        if not _supported(sscan, j):
            entry["supported"] = False
        manifest.append(entry)
        T_inv = np.linalg.inv(T_ref_scan)
        own = [(i, *fits[(src, j, i)], False)] + [(i2, T, st, True) for i2, T, st in copies[i]]
        objects = []
        for inst, T_map_scan, st, is_copy in own:
            T_map_ref = np.round(T_map_scan @ T_inv, 9)
            for k, si in enumerate(seg_inst):
                if np.count_nonzero(si == inst) >= 10:
                    truth.append({"object_index": k, "instance_id": int(inst), "ref_id": rid,
                                  "T_map_ref": T_map_ref.tolist(), **({"copy": True} if is_copy else {}),
                                  "fitness": round(st["fitness"], 4), "median_m": round(st["median"], 4)})
                    if not is_copy:
                        objects.append(k)
        refs_info.append({"id": rid, "label": label, "nyu40": nyu, "instance": int(i), "source": sscan.name,
                          "source_instance": int(j), "objects": objects, "copies": [int(c[0]) for c in copies[i]],
                          "fitness": round(fits[(src, j, i)][1]["fitness"], 4),
                          "median_m": round(fits[(src, j, i)][1]["median"], 4),
                          "n_points": int(len(pts)), "n_seen": n_seen[i]})
    with atomic_write(out / "refs" / "refs.yaml", "w") as fh:
        yaml.safe_dump({"references": manifest}, fh, sort_keys=False)
    write_truth(out / "truth.yaml", truth)
    data = {"objects": dm.objects, "cfg": {"downsample_voxel_size": VOXEL, "dataset": "scannet",
                                           "scene_id": mscan.name},
            "class_names": dm.class_names,
            "class_colors": {str(k): rng.uniform(0, 1, 3).tolist() for k in range(len(dm.class_names))},
            "edges": None}
    save_map(MapFile(data, "ali-dev"), out / "map.pkl.gz")
    write_views(mscan, np.round(cams, 4), out / "views")
    gt_mask = mscan.instance > 0
    with atomic_write(out / "gt.npz", "wb") as fh:
        np.savez_compressed(fh, points=mscan.points[gt_mask], instance=mscan.instance[gt_mask],
                            labels=np.array([mscan.classes[int(i)] for i in mscan.instance[gt_mask]]))
    info = {"key": key, "cameras": np.round(cams, 4).tolist(), "n_objects": len(segs),
            "n_background": sum(s["background"] for s in segs), "n_instances_seen": sum(v >= 30 for v in n_seen.values()),
            "eligible": len(eligible), "matched": matched, "references": refs_info,
            "segments": [{"instances": [int(v) for v in s["instances"]], "nyu40": s["nyu"], "name": s["name"],
                          "n": int(len(s["index"]))} for s in segs],
            "edits": {**edits, "no_clip": no_clip}}
    info = json.loads(json.dumps(info))         # what a cached folder returns: lists, plain numbers
    with atomic_write(done, "w") as fh:
        json.dump(info, fh, indent=1)
    return info


# -- the sweep's frames ------------------------------------------------------------------------
def view_rotations() -> list[np.ndarray]:
    """Camera-to-world rotations (OpenCV axes: x right, y down, z forward) of one camera
    position's five views: looking along +x, +y, -x, -y (horizontal, image down = -z) and down."""
    out = []
    for k in range(4):
        forward = np.array([np.cos(k * np.pi / 2), np.sin(k * np.pi / 2), 0.0]).round(12)
        down = np.array([0.0, 0.0, -1.0])
        out.append(np.column_stack([np.cross(down, forward), down, forward]))
    forward, down = np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0])
    out.append(np.column_stack([np.cross(down, forward), down, forward]))
    return out


def view_camera(size: int = VIEW_SIZE) -> Camera:
    """The views' pinhole camera: 90 degrees across, centred (Replica's depth scale)."""
    return Camera(size, size, size / 2.0, size / 2.0, (size - 1) / 2, (size - 1) / 2)


def render_depth(points: np.ndarray, T_world_cam: np.ndarray, size: int = VIEW_SIZE,
                 splat: float = SPLAT) -> np.ndarray:
    """Depth (metres, 0: no point) of `points` seen by the `view_camera` at `T_world_cam`: each
    point a square about `splat` wide (3 to 17 pixels), the nearest reading kept per pixel, so a
    sampled surface is closed and the space behind it hidden."""
    cam = view_camera(size)
    T = np.asarray(T_world_cam, np.float64)
    pc = (np.asarray(points, np.float64) - T[:3, 3]) @ T[:3, :3]
    pc = pc[pc[:, 2] > 0.1]
    z = pc[:, 2]
    u = np.round(cam.fx * pc[:, 0] / z + cam.cx).astype(np.int64)
    v = np.round(cam.fy * pc[:, 1] / z + cam.cy).astype(np.int64)
    half = np.clip(np.ceil(cam.fx * splat / 2 / z), 1, 8).astype(np.int64)
    depth = np.full(size * size, np.inf, np.float32)
    zf = z.astype(np.float32)
    r = int(half.max()) if len(half) else 0
    for du in range(-r, r + 1):
        for dv in range(-r, r + 1):
            m = np.maximum(abs(du), abs(dv)) <= half
            uu, vv = u[m] + du, v[m] + dv
            inside = (uu >= 0) & (uu < size) & (vv >= 0) & (vv < size)
            np.minimum.at(depth, vv[inside] * size + uu[inside], zf[m][inside])
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(size, size)


def write_views(scan: Scan, cameras: np.ndarray, out: Path) -> int:
    """`out` as a Replica-layout sequence of the sweep (the module's `views/`); returns its
    frame count. Written beside and renamed into place, so a folder is whole or absent."""
    import shutil

    import cv2

    cam = view_camera()
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "results").mkdir(parents=True)
    grey = np.full((cam.height, cam.width, 3), 128, np.uint8)
    poses = []
    for position in np.asarray(cameras, np.float64):
        for R in view_rotations():
            T = rigid(R, position)
            depth = render_depth(scan.points, T)
            k = len(poses)
            png = np.round(depth.astype(np.float64) * cam.depth_scale).clip(0, 65535).astype(np.uint16)
            if not (cv2.imwrite(str(tmp / "results" / f"depth{k:06d}.png"), png)
                    and cv2.imwrite(str(tmp / "results" / f"frame{k:06d}.jpg"), grey)):
                raise OSError(f"cannot write the views in {tmp}")
            poses.append(T.reshape(-1))
    np.savetxt(tmp / "traj.txt", np.asarray(poses))
    (tmp / "cam_params.json").write_text(json.dumps(asdict(cam)))
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return len(poses)


def _write_cloud(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colors, np.float64), 0, 1))
    if not o3d.io.write_point_cloud(str(path), pc):
        raise OSError(f"cannot write {path}")


class _NoBar:
    def update(self, n=1): pass
    def reset(self, total=None): pass
    def set_description(self, d): pass
    def close(self): pass


def _bar(progress: bool, desc: str):
    if not progress:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=0, desc=desc, leave=False)
