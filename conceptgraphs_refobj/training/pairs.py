"""Training pairs for PREDATOR: synthetic furniture, and one physical object seen in two real scans.

    python -m conceptgraphs_refobj.training.pairs scans=../shared/data/scannet_scenes out=PAIRS.npz
        [rooms=train | held_out | scene0001,scene0002] [seed=0] [draws=4]

writes the real pairs of those rooms (default: the training rooms) for the trainer's
`real_pairs=PAIRS.npz p_real=0.5 rotation=yaw`.

A pair is (source, target, T_target_source).

* **Synthetic** (`make_pair`): the source is the complete reference model (or, sometimes, a
  large partial view of it), the target an independent partial view of the same model cropped
  to a target overlap, with sensor noise, a different sampling density and a random pose
  (`PairRecipe.rotation`: any rotation, or yaw only with a few degrees of tilt noise). Both are
  grid-subsampled at the network's first voxel.
* **Real** (`real_pairs`): one object of a room that was scanned two or three times
  (`../shared/data/scannet_scenes`), each side as a short camera sweep of *its* scan sees it
  (hidden-point removal of the whole scan from 1-3 viewpoints around the object, so other
  furniture occludes it), the true relative pose from the ICP fit of the two full instances
  (`synth.scannet.fit_instance`), kept only when that fit is tight both ways
  (`synth.scannet.TIGHT`); the views' overlap (`overlap`: the smaller of the two shares of one
  side within 3 cm of the other after the true transform) drawn and kept in 20-90 %.
  `augment_real` poses a stored pair for training (yaw only, a few degrees of tilt noise) and
  subsamples it. Rooms `HELD_OUT_ROOMS` are kept out of training (validation, and the real
  pairs of `bench/predator_vs_fpfh.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..geometry import random_rotation, rigid, transform_points, voxel_downsample
from ..synth import shapes
from ..registration.predator.neighbors import grid_subsample

GENERIC_KINDS = ("chair", "table", "sofa", "cabinet", "shelf", "stool", "lamp", "bed", "desk")


def scene_references(scene: str = "room0_like", seed: int = 0, classes=("chair", "table", "sofa")) -> dict:
    """{model name: mesh centred on its box centre} for the distinct models of `classes`
    in a synthetic scene (the same models `synth.replica.extract_references` writes)."""
    from ..synth.scene import build_scene

    out = {}
    for inst in build_scene(scene, seed=seed).instances:
        if inst.structural or inst.class_name not in classes or inst.model in out:
            continue
        mesh = inst.mesh.copy()
        mesh.apply_translation(-mesh.bounding_box.centroid)
        out[inst.model] = mesh
    return out


def load_reference_meshes(refs_dir) -> dict:
    """{id: mesh in metres, centred, its declared up axis turned onto +z} from a reference
    library folder (`refs.yaml`, read as the library reads it: the same ids, the same `up`, +y
    for glTF files), so that yaw-only pairs (`rotation=yaw`) spin each model about its own up.

    Training renders views from surfaces, so every entry must be a mesh; a point-cloud
    entry is an error naming the file."""
    from pathlib import Path

    from ..errors import InputError
    from ..geometry import rotation_between
    from ..io.references import declared_up, read_manifest

    refs_dir = Path(refs_dir)
    manifest = refs_dir / "refs.yaml"
    out = {}
    for k, entry in enumerate(read_manifest(manifest)):
        path = refs_dir / entry["file"]
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as exc:  # noqa: BLE001 - trimesh raises many types on bad or missing files
            raise InputError(path, f"cannot read model file ({type(exc).__name__}: {exc})") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise InputError(path, "PREDATOR training needs a mesh (faces), not a point cloud")
        mesh.apply_scale(float(entry.get("scale", 1.0)))
        try:
            up = declared_up(entry, path)
        except ValueError as exc:
            raise InputError(manifest, f"references[{k}]: {exc}") from None
        if up is not None:
            T = np.eye(4)
            T[:3, :3] = rotation_between(up, np.array([0.0, 0.0, 1.0]))
            mesh.apply_transform(T)
        mesh.apply_translation(-mesh.bounding_box.centroid)
        out[str(entry["id"])] = mesh
    return out


def generic_shape(rng: np.random.Generator) -> trimesh.Trimesh:
    """A built-in furniture shape, stretched by 0.75-1.3 per axis."""
    mesh = shapes.build(GENERIC_KINDS[rng.integers(len(GENERIC_KINDS))])
    mesh.apply_transform(np.diag([*rng.uniform(0.75, 1.3, 3), 1.0]))
    mesh.apply_translation(-mesh.bounding_box.centroid)
    return mesh


@dataclass(frozen=True)
class PairRecipe:
    dl: float = 0.025                     # the network's first voxel
    low_overlap: tuple = (0.1, 0.3)       # target keep fraction, drawn from here with p_low
    high_overlap: tuple = (0.3, 0.9)
    p_low: float = 0.5
    p_partial_source: float = 0.3         # source is itself a partial view (keep 0.5-0.9)
    noise: tuple = (0.0, 0.01)            # Gaussian sigma, metres
    density: tuple = (4000.0, 20000.0)    # surface samples per m^2 before the 1 cm map voxel
    map_voxel: float = 0.01
    max_points: int = 3000                # cap per cloud (seeded random subset)
    rotation: str = "any"                 # any: uniformly random poses; yaw: upright, a random yaw ...
    tilt_deg: float = 3.0                 # ... and a tilt of up to this many degrees (rotation: yaw)


def view_direction(rng: np.random.Generator) -> np.ndarray:
    """A viewing direction from a random azimuth, -10 to 60 degrees above the horizon (z up)."""
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(-10, 60))
    return np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])


def partial_view(points: np.ndarray, keep: float, direction: np.ndarray) -> np.ndarray:
    h = (points - points.mean(axis=0)) @ direction
    return points[h >= np.quantile(h, 1.0 - keep)]


def _sample(mesh: trimesh.Trimesh, rng, recipe: PairRecipe) -> np.ndarray:
    n = max(int(mesh.area * rng.uniform(*recipe.density)), 500)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    return np.asarray(pts, float)


def _finish(points: np.ndarray, rng, recipe: PairRecipe) -> np.ndarray:
    sigma = rng.uniform(*recipe.noise)
    if sigma > 0:
        points = points + rng.normal(scale=sigma, size=points.shape)
    points, _ = voxel_downsample(points, recipe.map_voxel)
    sub = grid_subsample(points, recipe.dl)
    if len(sub) > recipe.max_points:
        sub = sub[np.sort(rng.choice(len(sub), recipe.max_points, replace=False))]
    return sub


def make_pair(mesh: trimesh.Trimesh, rng: np.random.Generator, recipe: PairRecipe = PairRecipe()) -> dict:
    """{"source", "target", "T" (target <- source), "keep"} for one model."""
    src = _sample(mesh, rng, recipe)
    if rng.random() < recipe.p_partial_source:
        src = partial_view(src, rng.uniform(0.5, 0.9), view_direction(rng))
    lo, hi = recipe.low_overlap if rng.random() < recipe.p_low else recipe.high_overlap
    keep = rng.uniform(lo, hi)
    tgt = partial_view(_sample(mesh, rng, recipe), keep, view_direction(rng))
    if recipe.rotation == "yaw":
        R_s, R_t = yaw_tilt(rng, recipe.tilt_deg), yaw_tilt(rng, recipe.tilt_deg)
    elif recipe.rotation == "any":
        R_s, R_t = random_rotation(rng), random_rotation(rng)
    else:
        raise ValueError(f"PairRecipe.rotation must be 'any' or 'yaw', got {recipe.rotation!r}")
    t_s, t_t = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    T_s, T_t = rigid(R_s, t_s), rigid(R_t, t_t)
    source = _finish(transform_points(T_s, src), rng, recipe)
    target = _finish(transform_points(T_t, tgt), rng, recipe)
    return {"source": source, "target": target, "T": T_t @ np.linalg.inv(T_s), "keep": keep}


def yaw_tilt(rng: np.random.Generator, tilt_deg: float) -> np.ndarray:
    """A random yaw about z, then a tilt of up to `tilt_deg` about a random horizontal axis."""
    from ..geometry import axis_angle

    yaw = axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * np.pi))
    a = rng.uniform(0, 2 * np.pi)
    tilt = axis_angle(np.array([np.cos(a), np.sin(a), 0.0]), np.radians(rng.uniform(0, tilt_deg)))
    return tilt @ yaw


# -- real cross-scan pairs -------------------------------------------------------------------
#: rooms kept out of training: validation, and the real pairs of bench/predator_vs_fpfh.py
HELD_OUT_ROOMS = ("scene0005", "scene0010")


@dataclass(frozen=True)
class RealPairRecipe:
    overlap: tuple = (0.2, 0.9)           # keep views whose overlap lies here
    overlap_distance: float = 0.03        # a point overlaps when the other side has one this near
    views: tuple = (1, 2)                 # viewpoints per side (inclusive) ...
    spread_deg: tuple = (20.0, 60.0)      # ... the others this far in azimuth from the first
    turn_deg: tuple = (0.0, 180.0)        # the target side's first azimuth this far from the source's
    cam_distance: tuple = (1.0, 2.5)      # horizontal distance of a viewpoint from the object (m)
    cam_height: tuple = (1.0, 1.7)        # its height above the floor (m)
    cam_clearance: float = 0.3            # no scan point nearer the camera than this
    min_visible: int = 100                # a side holds at least this many of the instance's points
    draws: int = 4                        # view draws per fitted object (each kept when in range)
    max_objects: int | None = None        # per scan pair (None: every fitted object)


def room_scans(folder) -> dict[str, list[Path]]:
    """{room: its scans} of a `scannet_scenes` folder, rooms with at least two scans."""
    rooms: dict[str, list[Path]] = {}
    for path in sorted(Path(folder).glob("scene*_*.npz")):
        rooms.setdefault(path.stem.rsplit("_", 1)[0], []).append(path)
    return {r: p for r, p in rooms.items() if len(p) >= 2}


def split_rooms(folder, held_out=HELD_OUT_ROOMS) -> tuple[list[str], list[str]]:
    """(training rooms, held-out rooms) among the rooms scanned at least twice."""
    rooms = sorted(room_scans(folder))
    return [r for r in rooms if r not in held_out], [r for r in rooms if r in held_out]


def object_fits(scan_a, scan_b, max_objects: int | None = None) -> list[dict]:
    """Tight fits of one physical object in two scans of a room: for every furniture instance of
    `scan_b` (`synth.scannet.REFERENCE_CLASSES`, large enough), the instance of its class in
    `scan_a` that the scans' alignment puts nearest, fitted by `fit_instance` (ICP from the
    alignment, else from its centroid at eight yaws), kept when tight both ways; each `scan_a`
    instance used once. [{"a", "b" (instance ids), "nyu40", "T" (b <- a), "stats"}]."""
    from ..synth.scannet import MIN_REF_POINTS, REFERENCE_CLASSES, align_scans, fit_instance, is_tight

    T_align = align_scans(scan_a, scan_b)
    big = lambda scan, i: len(scan.of(i)) >= MIN_REF_POINTS  # noqa: E731
    out, used = [], set()
    for i in scan_b.ids():
        cls = scan_b.classes[i]
        if cls not in REFERENCE_CLASSES or not big(scan_b, i):
            continue
        centre = scan_b.points[scan_b.of(i)].mean(0)
        cands = [j for j in scan_a.ids() if scan_a.classes[j] == cls and big(scan_a, j) and j not in used]
        if not cands:
            continue
        near = lambda j: float(np.linalg.norm(transform_points(T_align, scan_a.points[scan_a.of(j)].mean(0)[None])[0]  # noqa: E731
                                              - centre))
        j = min(cands, key=near)
        T, st = fit_instance(scan_a.points[scan_a.of(j)], scan_b.points[scan_b.of(i)], T_align)
        if not is_tight(st):
            continue
        used.add(j)
        out.append({"a": int(j), "b": int(i), "nyu40": cls, "T": T, "stats": st})
        if max_objects is not None and len(out) >= max_objects:
            break
    return out


def prepare_sweep(scan) -> tuple:
    """What `sweep_view` needs of a scan, built once: (Open3D cloud, KD-tree, diameter)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    return (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points)), cKDTree(scan.points),
            float(np.linalg.norm(scan.points.max(0) - scan.points.min(0))))


def sweep_view(scan, inst: int, rng: np.random.Generator, recipe: RealPairRecipe = RealPairRecipe(),
               prepared: tuple | None = None, azimuth: float | None = None) -> np.ndarray:
    """The points of instance `inst` that hidden-point removal of the whole scan keeps from
    `recipe.views` viewpoints around it (the first at `azimuth`, random when None, the others
    `spread_deg` from it; `cam_distance` away, `cam_height` above the floor, clear of every scan
    point by `cam_clearance`): what a short sweep of that scan sees of it, other furniture in the
    way included. Indices into the scan's points (possibly few). `prepared`:
    `prepare_sweep(scan)`, when many views are drawn of one scan."""
    idx = scan.of(inst)
    centre = scan.points[idx].mean(0)
    cloud, tree, diameter = prepared if prepared is not None else prepare_sweep(scan)
    seen = np.zeros(len(scan.points), bool)
    first = rng.uniform(0, 2 * np.pi) if azimuth is None else float(azimuth)
    for view in range(int(rng.integers(recipe.views[0], recipe.views[1] + 1))):
        for attempt in range(20):
            spread = 0.0 if view == 0 else np.radians(rng.uniform(*recipe.spread_deg)) * rng.choice([-1, 1])
            jitter = 0.0 if attempt == 0 else rng.normal(scale=np.radians(10.0 * attempt))
            az, d = first + spread + jitter, rng.uniform(*recipe.cam_distance)
            cam = np.array([centre[0] + d * np.cos(az), centre[1] + d * np.sin(az),
                            scan.floor_z() + rng.uniform(*recipe.cam_height)])
            if tree.query(cam, k=1)[0] >= recipe.cam_clearance:
                break
        _, vis = cloud.hidden_point_removal(cam, 100.0 * diameter)
        seen[np.asarray(vis, dtype=np.int64)] = True
    return idx[seen[idx]]


def overlap_shares(source: np.ndarray, target: np.ndarray, T: np.ndarray, distance: float = 0.03) -> tuple[float, float]:
    """(share of T @ source within `distance` of target, share of target within `distance` of T @ source)."""
    from scipy.spatial import cKDTree

    moved = transform_points(T, source)
    a = float((cKDTree(target).query(moved, k=1)[0] <= distance).mean())
    b = float((cKDTree(moved).query(target, k=1)[0] <= distance).mean())
    return a, b


def real_pairs(folder, rooms=None, seed: int = 0, recipe: RealPairRecipe = RealPairRecipe(),
               progress: bool = False) -> list[dict]:
    """Real cross-scan object pairs of `rooms` (default: the training rooms, `split_rooms`), for
    every ordered pair of scans of a room. Each: {"source" (points of scan a, its frame),
    "target" (points of scan b, its frame), "T" (target <- source: the instances' tight fit),
    "overlap" (the smaller share), "overlap_source", "overlap_target", "room", "scans",
    "instances", "nyu40", "fit" (the fit's stats)}. Clouds at the scans' resolution (1.6-1.9 cm),
    z up; `augment_real` poses and subsamples one for training. Seeded: one seed, one list."""
    from ..synth.scannet import load_scan

    folder = Path(folder)
    all_rooms = room_scans(folder)
    rooms = split_rooms(folder)[0] if rooms is None else list(rooms)
    unknown = [r for r in rooms if r not in all_rooms]
    if unknown:
        raise ValueError(f"no room scanned twice named {', '.join(unknown)} in {folder} "
                         f"(known: {', '.join(sorted(all_rooms))})")
    rng = np.random.default_rng(seed)
    out = []
    for room in rooms:
        scans = [load_scan(p) for p in all_rooms[room]]
        prepared = [prepare_sweep(sc) for sc in scans]
        for ia in range(len(scans)):
            for ib in range(ia + 1, len(scans)):
                fits = object_fits(scans[ia], scans[ib], recipe.max_objects)
                for fit in fits:
                    for forward in (True, False):          # both directions: a -> b and b -> a
                        a, b = (scans[ia], scans[ib]) if forward else (scans[ib], scans[ia])
                        pa, pb = (prepared[ia], prepared[ib]) if forward else (prepared[ib], prepared[ia])
                        ja, jb = (fit["a"], fit["b"]) if forward else (fit["b"], fit["a"])
                        T = fit["T"] if forward else np.linalg.inv(fit["T"])
                        for _ in range(recipe.draws):
                            # azimuths in scan b's frame: the target side turned from the source's
                            az = rng.uniform(0, 2 * np.pi)
                            turn = np.radians(rng.uniform(*recipe.turn_deg)) * rng.choice([-1, 1])
                            yaw = np.arctan2(T[1, 0], T[0, 0])            # scan a's azimuths in scan b
                            src = a.points[sweep_view(a, ja, rng, recipe, pa, az - yaw)]
                            tgt = b.points[sweep_view(b, jb, rng, recipe, pb, az + turn)]
                            if min(len(src), len(tgt)) < recipe.min_visible:
                                continue
                            o_s, o_t = overlap_shares(src, tgt, T, recipe.overlap_distance)
                            ov = min(o_s, o_t)
                            if not recipe.overlap[0] <= ov <= recipe.overlap[1]:
                                continue
                            out.append({"source": src, "target": tgt, "T": T, "overlap": ov, "overlap_source": o_s,
                                        "overlap_target": o_t, "room": room, "scans": (a.name, b.name),
                                        "instances": (int(ja), int(jb)), "nyu40": fit["nyu40"],
                                        "fit": {k: float(v) for k, v in fit["stats"].items()}})
                if progress:
                    print(f"{scans[ia].name} / {scans[ib].name}: {len(fits)} tight object fits, {len(out)} pairs so far")
    return out


def augment_real(pair: dict, rng: np.random.Generator, recipe: PairRecipe = PairRecipe()) -> dict:
    """A stored real pair posed for training, each side upright up to `recipe.tilt_deg` of tilt
    at a random yaw and offset (`rotation: any`: any rotation), grid-subsampled at `recipe.dl` and
    capped at `recipe.max_points`: {"source", "target", "T", "keep" (the overlap)}."""
    rot = (lambda: yaw_tilt(rng, recipe.tilt_deg)) if recipe.rotation == "yaw" else (lambda: random_rotation(rng))  # noqa: E731
    T_s = rigid(rot(), rng.uniform(-1, 1, 3))
    T_t = rigid(rot(), rng.uniform(-1, 1, 3))
    cs, ct = pair["source"].mean(0), pair["target"].mean(0)
    T_s = T_s @ rigid(np.eye(3), -cs)
    T_t = T_t @ rigid(np.eye(3), -ct)

    def finish(points):
        sub = grid_subsample(points, recipe.dl)
        if len(sub) > recipe.max_points:
            sub = sub[np.sort(rng.choice(len(sub), recipe.max_points, replace=False))]
        return sub

    return {"source": finish(transform_points(T_s, pair["source"])),
            "target": finish(transform_points(T_t, pair["target"])),
            "T": T_t @ np.asarray(pair["T"]) @ np.linalg.inv(T_s), "keep": float(pair["overlap"])}


def in_own_frame(pair: dict, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A real pair's reference side in a frame of its own, as a user's reference would be:
    centred on its centroid, turned by a random yaw about z and offset up to 30 cm (one draw
    of each from `rng`). Returns (reference points, T_map_ref), the truth that maps them onto
    the observed side."""
    from ..synth.trials import yaw_rotation

    T_ref_src = rigid(yaw_rotation(rng.uniform(0, 2 * np.pi)), rng.uniform(-0.3, 0.3, 3)) @ rigid(
        np.eye(3), -pair["source"].mean(0))
    return transform_points(T_ref_src, pair["source"]), np.asarray(pair["T"]) @ np.linalg.inv(T_ref_src)


def save_real_pairs(pairs: list[dict], path) -> None:
    """The pairs in one `.npz` (arrays only, no pickle): clouds concatenated, metadata as JSON."""
    import json

    from ..io.atomic import atomic_write

    meta = [{k: v for k, v in p.items() if k not in ("source", "target", "T")} for p in pairs]
    arrays = {"meta": np.array(json.dumps(meta))}
    for k, p in enumerate(pairs):
        arrays[f"source_{k}"], arrays[f"target_{k}"], arrays[f"T_{k}"] = p["source"], p["target"], np.asarray(p["T"])
    with atomic_write(Path(path), "wb") as fh:
        np.savez_compressed(fh, **arrays)


def load_real_pairs(path) -> list[dict]:
    import json

    with np.load(Path(path), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        return [{**m, "source": z[f"source_{k}"], "target": z[f"target_{k}"], "T": z[f"T_{k}"],
                 "scans": tuple(m["scans"]), "instances": tuple(m["instances"])} for k, m in enumerate(meta)]


USAGE = ("python -m conceptgraphs_refobj.training.pairs scans=DIR out=PAIRS.npz "
         "[rooms=train|held_out|sceneXXXX,...] [seed=0] [draws=4]")


def main(argv: list[str] | None = None) -> int:
    import sys

    from ..cli import UsageError, as_int, parse_kv, run_command

    def body():
        args = parse_kv(sys.argv[1:] if argv is None else argv,
                        {"scans": None, "out": None, "rooms": "train", "seed": "0", "draws": "4"}, ("scans", "out"))
        train, held = split_rooms(args["scans"])
        rooms = {"train": train, "held_out": held}.get(args["rooms"]) or args["rooms"].split(",")
        try:
            pairs = real_pairs(args["scans"], rooms, as_int(args, "seed"),
                               RealPairRecipe(draws=as_int(args, "draws")), progress=True)
        except ValueError as exc:
            raise UsageError(str(exc)) from exc
        save_real_pairs(pairs, args["out"])
        bins = np.histogram([p["overlap"] for p in pairs], bins=[0.2, 0.4, 0.6, 0.9 + 1e-9])[0]
        print(f"{len(pairs)} pairs of rooms {', '.join(rooms)} (overlap 20-40 % {bins[0]}, 40-60 % {bins[1]}, "
              f"> 60 % {bins[2]}) -> {args['out']}")
        return 0

    return run_command("training.pairs", USAGE, body)


if __name__ == "__main__":
    raise SystemExit(main())
