"""Benchmark workloads: room- and house-scale maps with many partial objects and a reference library.

`build_workload(out, rooms=1, objects_per_room=80, seed=0)` writes the same files as the
example (`map.pkl.gz`, `refs/refs.yaml` + models, `gt.npz`, `truth.yaml`):

* 10 references with distinct labels (chair, armchair, table, desk, sofa, cabinet, shelf,
  stool, lamp, bed), each centred and randomly rotated;
* per room, two instances of every reference model (20 objects, seen from one side,
  5 mm noise), one same-label distractor per five references (a different model with the
  reference's label), and clutter (boxes, books, cups, plants of random sizes) up to
  `objects_per_room`; floor and two walls as background objects;
* the map's voxel is 2 cm (the embedded mapper's), so a room holds about 0.6 million points;
* rooms are laid side by side (a house is `rooms=10`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
import yaml

from ..geometry import random_rotation, rigid, transform_points, voxel_downsample
from ..io.atomic import atomic_write
from ..io.mapfile import MapFile, save_map
from . import shapes
from .example import _serial
from .partial import observe_partial, sample_mesh

VOXEL = 0.02
ROOM = 8.0          # metres per side
REFERENCES = [      # id, label, shape kind, variant
    ("chair_oak", "chair", "chair", {}),
    ("armchair", "armchair", "chair", dict(arms=True, seat=0.55, depth=0.55, back_h=0.4)),
    ("dining_table", "table", "table", {}),
    ("desk", "desk", "desk", {}),
    ("sofa", "sofa", "sofa", {}),
    ("cabinet", "cabinet", "cabinet", {}),
    ("shelf", "shelf", "shelf", {}),
    ("stool", "stool", "stool", {}),
    ("lamp", "lamp", "lamp", {}),
    ("bed", "bed", "bed", {}),
]
DISTRACTORS = [     # same label as a reference, a different model
    ("chair", "chair", dict(back_h=0.25, seat_h=0.5, seat=0.5, leg=0.03)),
    ("table", "table", dict(width=0.8, depth=0.8, drawer=False)),
]
CLUTTER = ("box", "book", "cup", "plant")


def _clutter(kind: str, rng) -> trimesh.Trimesh:
    if kind == "cup":
        m = trimesh.creation.cylinder(radius=rng.uniform(0.035, 0.05), height=rng.uniform(0.08, 0.12), sections=16)
    elif kind == "plant":
        m = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.15, 0.3))
    else:
        size = rng.uniform((0.15, 0.1, 0.03), (0.25, 0.18, 0.06)) if kind == "book" else rng.uniform(0.2, 0.5, 3)
        m = trimesh.creation.box(extents=size)
    m.apply_translation((0, 0, -m.bounds[0][2]))
    colour = (rng.uniform(60, 220, 3)).astype(int).tolist() + [255]
    m.visual.face_colors = np.tile(colour, (len(m.faces), 1))
    return m


def _room_items(objects_per_room: int, rng) -> list[tuple]:
    """(class, mesh, reference id or None) for one room."""
    items = []
    models = {rid: shapes.build(kind, **variant) for rid, _, kind, variant in REFERENCES}
    for rid, label, _, _ in REFERENCES:
        items += [(label, models[rid], rid), (label, models[rid], rid)]
    for label, kind, variant in DISTRACTORS:
        items.append((label, shapes.build(kind, **variant), None))
    while len(items) < objects_per_room:
        kind = CLUTTER[int(rng.integers(len(CLUTTER)))]
        items.append((kind, _clutter(kind, rng), None))
    return items[:max(objects_per_room, 0)]


def build_workload(out: str | Path, rooms: int = 1, objects_per_room: int = 80, seed: int = 0) -> Path:
    out = Path(out)
    rng = np.random.default_rng(seed)
    (out / "refs" / "models").mkdir(parents=True, exist_ok=True)
    labels = sorted({r[1] for r in REFERENCES} | set(CLUTTER) | {"floor", "wall"})
    class_ids = {c: k for k, c in enumerate(labels)}
    clip_by_class = {c: (v := rng.normal(size=1024)) / np.linalg.norm(v) for c in labels}
    objects, truth, gt_pts, gt_inst, gt_lab = [], [], [], [], []
    ref_models: dict[str, trimesh.Trimesh] = {}
    n_grid = int(np.ceil(np.sqrt(max(objects_per_room, 1))))
    cell = ROOM / n_grid
    for room in range(rooms):
        origin = np.array([room * (ROOM + 1.0), 0.0, 0.0])
        items = _room_items(objects_per_room, rng)
        order = rng.permutation(len(items))
        for slot, k in enumerate(order):
            cls, mesh, rid = items[k]
            if rid and rid not in ref_models:
                ref_models[rid] = mesh
            gx, gy = slot % n_grid, slot // n_grid
            # big furniture may overhang its cell; scale the offset so neighbours do not touch
            xy = origin[:2] + (np.array([gx, gy]) + 0.5) * cell + rng.uniform(-0.05, 0.05, 2) * cell
            yaw = rng.uniform(0, 360)
            T = rigid(trimesh.transformations.rotation_matrix(np.radians(yaw), (0, 0, 1))[:3, :3], (*xy, 0.0))
            i = len(objects)
            full, cols = sample_mesh(mesh, None, seed=seed * 100003 + i, density=60000.0)
            if cols is None:
                cols = np.full((len(full), 3), 0.5)
            world = transform_points(T, full)
            view = np.r_[rng.normal(size=2), rng.uniform(0.3, 1.0)]
            obs, obs_cols = observe_partial(world, cols, rng, keep_fraction=float(rng.uniform(0.4, 0.7)),
                                            noise=0.005, voxel=VOXEL, direction=view)
            objects.append(_serial(i, cls, class_ids[cls], obs, obs_cols, clip_by_class[cls], rng))
            gp, _ = voxel_downsample(world, VOXEL)
            gt_pts.append(gp)
            gt_inst.append(np.full(len(gp), i))
            gt_lab += [cls] * len(gp)
            if rid:
                truth.append({"object_index": i, "ref_id": rid, "T_map_model": T.tolist()})
        fx, fy = np.meshgrid(np.arange(0, ROOM, VOXEL), np.arange(0, ROOM, VOXEL))
        floor = np.c_[fx.ravel() + origin[0], fy.ravel(), rng.normal(0, 0.003, fx.size)]
        objects.append(_serial(len(objects), "floor", class_ids["floor"], floor, np.full((len(floor), 3), 0.6),
                               clip_by_class["floor"], rng, background=True))
        wz, wl = np.meshgrid(np.arange(0, 2.5, VOXEL), np.arange(0, ROOM, VOXEL))
        for wall in (np.c_[wl.ravel() + origin[0], np.full(wl.size, -0.05), wz.ravel()],
                     np.c_[np.full(wl.size, origin[0] - 0.05), wl.ravel(), wz.ravel()]):
            objects.append(_serial(len(objects), "wall", class_ids["wall"], wall, np.full((len(wall), 3), 0.8),
                                   clip_by_class["wall"], rng, background=True))
    manifest = []
    for rid, label, _, _ in REFERENCES:
        if rid not in ref_models:
            continue
        mesh = ref_models[rid].copy()
        R = random_rotation(rng)
        T_ref_model = rigid(R, -R @ mesh.bounding_box.centroid)
        mesh.apply_transform(T_ref_model)
        rel = f"models/{rid}.ply"
        mesh.export(out / "refs" / rel)
        manifest.append({"id": rid, "label": label, "file": rel, "description": f"the known {label}",
                         "affordances": [], "up": [round(float(v), 6) for v in R[:, 2]]})
        for t in truth:
            if t["ref_id"] == rid:
                t["T_map_ref"] = (np.asarray(t["T_map_model"]) @ np.linalg.inv(T_ref_model)).tolist()
    with atomic_write(out / "refs" / "refs.yaml", "w") as fh:
        yaml.safe_dump({"references": manifest}, fh, sort_keys=False)
    with atomic_write(out / "truth.yaml", "w") as fh:
        yaml.safe_dump({"placements": truth}, fh, sort_keys=False)
    data = {"objects": objects,
            "cfg": {"downsample_voxel_size": VOXEL, "dataset": f"synthetic workload ({rooms} room(s))", "seed": seed},
            "class_names": labels,
            "class_colors": {str(k): rng.uniform(0, 1, 3).tolist() for k in range(len(labels))}, "edges": None}
    save_map(MapFile(data, "ali-dev"), out / "map.pkl.gz")
    with atomic_write(out / "gt.npz", "wb") as fh:
        np.savez_compressed(fh, points=np.concatenate(gt_pts), instance=np.concatenate(gt_inst),
                            labels=np.array(gt_lab))
    return out
