"""The embedded example: a small room as a ConceptGraphs map with partial objects, plus references.

`python -m conceptgraphs_refobj.synth.example out=DIR [seed=0]` writes

  DIR/map.pkl.gz        ali-dev layout map (objects, cfg, class_names, class_colors, edges)
  DIR/refs/refs.yaml    reference library (centred, randomly rotated models: .ply/.obj/.glb)
  DIR/truth.yaml        true T_map_ref of every object built from a reference model
  DIR/gt.npz            complete per-instance points (points, instance, labels)

Objects are seen from one side (about half their surface), with 5 mm noise and
the map's voxel downsampling. Two identical chairs, a *different* chair of similar
size (a distractor), a table, a sofa, a cabinet and a lamp with no reference,
small clutter, and the floor as a background object. The synthetic map has no
real CLIP features: each class gets a fixed random unit vector as `clip_ft`, so the
stage matches on class names with the text embedder, exactly as it does for any
map whose features come from another encoder.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh

from ..geometry import rigid, transform_points, voxel_downsample
from . import shapes
from .direct import DirectMap
from .partial import observe_partial, sample_mesh

VOXEL = 0.02
CAMERA = np.array([0.0, -0.5, 1.6])
# the map frame is not aligned with the room (as after SLAM): a small yaw and an offset keep
# flat furniture faces off the evaluation's voxel planes
T_MAP_ROOM = rigid(trimesh.transformations.rotation_matrix(np.radians(7.0), (0, 0, 1))[:3, :3],
                   (0.013, -0.007, 0.011))

# (class_name, shape kind, variant, reference id or None, x, y, yaw degrees)
LAYOUT = [
    ("chair", "chair", {}, "chair_oak", -1.2, 0.9, 0),
    ("chair", "chair", {}, "chair_oak", -0.4, 0.9, 0),
    ("chair", "chair", dict(arms=True, back_h=0.25, seat_h=0.5, seat=0.5), None, 1.6, -1.2, 120),
    ("table", "table", {}, "dining_table", -0.8, 0.2, 0),
    ("sofa", "sofa", {}, "sofa_blue", 1.5, 1.2, 180),
    ("cabinet", "cabinet", {}, None, -2.1, -1.2, 90),
    ("lamp", "lamp", {}, None, 2.2, -0.2, 200),
    ("book", None, {}, None, 0.5, -0.9, 30),
    ("box", None, {}, None, -1.9, 1.4, 10),
]
REFS = {
    "chair_oak": dict(label="chair", kind="chair", variant={}, ext=".ply",
                      description="oak dining chair, straight back, no armrests", affordances=["sit"]),
    "dining_table": dict(label="table", kind="table", variant={}, ext=".obj",
                         description="dining table with one drawer", affordances=["place objects on", "open drawer"]),
    "sofa_blue": dict(label="couch", kind="sofa", variant={}, ext=".glb",
                      description="blue two-seat sofa with a left armrest", affordances=["sit", "lie down"]),
}


def _clutter(kind: str) -> trimesh.Trimesh:
    if kind == "book":
        return shapes.clutter("book", (0.22, 0.16, 0.05), (180, 60, 60))
    return shapes.clutter("box", (0.4, 0.3, 0.3), (160, 130, 90))


def build_example(out: str | Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    built = DirectMap({c for c, *_ in LAYOUT} | {"floor"}, rng, VOXEL)
    ref_models = {}
    for i, (cls, kind, variant, ref_id, x, y, yaw) in enumerate(LAYOUT):
        mesh = shapes.build(kind, **variant) if kind else _clutter(cls)
        if ref_id and ref_id not in ref_models:
            ref_models[ref_id] = mesh
        T = T_MAP_ROOM @ rigid(trimesh.transformations.rotation_matrix(np.radians(yaw), (0, 0, 1))[:3, :3], (x, y, 0.0))
        full, cols = sample_mesh(mesh, None, seed=seed * 1000 + i, density=40000.0)
        world = transform_points(T, full)
        centre = world.mean(axis=0)
        view = transform_points(T_MAP_ROOM, CAMERA[None])[0] - centre
        obs, obs_cols = observe_partial(world, cols, rng, keep_fraction=0.5, noise=0.005, voxel=VOXEL,
                                        direction=view)
        built.add(cls, obs, obs_cols, gt_points=voxel_downsample(world, 0.01)[0], ref_id=ref_id, T_map_model=T)
    fx, fy = np.meshgrid(np.arange(-2.6, 2.6, VOXEL), np.arange(-1.8, 1.8, VOXEL))
    floor = transform_points(T_MAP_ROOM, np.c_[fx.ravel(), fy.ravel(), rng.normal(0, 0.003, fx.size)])
    built.add("floor", floor, np.full((len(floor), 3), 0.6), background=True)
    return built.write(out, [(rid, ref_models[rid], spec) for rid, spec in REFS.items()],
                       {"dbscan_eps": 0.1, "dataset": "synthetic example", "seed": seed})


def main(argv: list[str] | None = None) -> int:
    from ..cli import as_int, parse_kv, run_command

    def body():
        args = parse_kv(argv, {"out": "demo_out", "seed": 0})
        out = build_example(args["out"], seed=as_int(args, "seed"))
        print(f"wrote example map and references to {out}/ (map.pkl.gz, refs/refs.yaml, truth.yaml, gt.npz)")
        return 0

    return run_command("synth.example", "python -m conceptgraphs_refobj.synth.example [out=demo_out] [seed=0]", body)


if __name__ == "__main__":
    sys.exit(main())
