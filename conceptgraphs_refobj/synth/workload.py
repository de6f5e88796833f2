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

from ..geometry import rigid, transform_points, voxel_downsample
from . import shapes
from .direct import DirectMap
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
    """Clutter of random size and colour (sizes drawn first, then the colour)."""
    if kind == "cup":
        shape, size = "cup", (rng.uniform(0.035, 0.05), rng.uniform(0.08, 0.12))
    elif kind == "plant":
        shape, size = "ball", rng.uniform(0.15, 0.3)
    else:
        shape = kind
        size = rng.uniform((0.15, 0.1, 0.03), (0.25, 0.18, 0.06)) if kind == "book" else rng.uniform(0.2, 0.5, 3)
    colour = (rng.uniform(60, 220, 3)).astype(int).tolist()
    return shapes.clutter(shape, size, colour)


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
    rng = np.random.default_rng(seed)
    built = DirectMap({r[1] for r in REFERENCES} | set(CLUTTER) | {"floor", "wall"}, rng, VOXEL)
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
            full, cols = sample_mesh(mesh, None, seed=seed * 100003 + len(built), density=60000.0)
            if cols is None:
                cols = np.full((len(full), 3), 0.5)
            world = transform_points(T, full)
            view = np.r_[rng.normal(size=2), rng.uniform(0.3, 1.0)]
            obs, obs_cols = observe_partial(world, cols, rng, keep_fraction=float(rng.uniform(0.4, 0.7)),
                                            noise=0.005, voxel=VOXEL, direction=view)
            built.add(cls, obs, obs_cols, gt_points=voxel_downsample(world, VOXEL)[0], ref_id=rid, T_map_model=T)
        fx, fy = np.meshgrid(np.arange(0, ROOM, VOXEL), np.arange(0, ROOM, VOXEL))
        floor = np.c_[fx.ravel() + origin[0], fy.ravel(), rng.normal(0, 0.003, fx.size)]
        built.add("floor", floor, np.full((len(floor), 3), 0.6), background=True)
        wz, wl = np.meshgrid(np.arange(0, 2.5, VOXEL), np.arange(0, ROOM, VOXEL))
        for wall in (np.c_[wl.ravel() + origin[0], np.full(wl.size, -0.05), wz.ravel()],
                     np.c_[np.full(wl.size, origin[0] - 0.05), wl.ravel(), wz.ravel()]):
            built.add("wall", wall, np.full((len(wall), 3), 0.8), background=True)
    references = [(rid, ref_models[rid], {"label": label, "description": f"the known {label}"})
                  for rid, label, _, _ in REFERENCES if rid in ref_models]
    return built.write(out, references, {"dataset": f"synthetic workload ({rooms} room(s))", "seed": seed})
