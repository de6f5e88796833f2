"""Parametric rooms: structure, furniture, clutter, a per-face-labelled semantic mesh.

A `Scene` is a list of instances (class name, mesh in the room frame). `semantic_mesh`
concatenates them with a per-face object id; `write_replica_scene_files` writes the
mesh as Replica does (`habitat/mesh_semantic.ply`, per-face `object_id`) and the class
table (`habitat/info_semantic.json`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from . import shapes

# The room frame is offset from round coordinates, so that the round dimensions of the
# parametric furniture (a seat at 0.48 m, a sofa against y = 2.0) never put a flat face on a
# plane of the evaluation's voxel grid: points sampled on such a face fall on either side of
# the plane at random, and a perfectly placed model lost up to a third of its voxel IoU
# (chair_b 0.65, the sofa 0.68 at the true pose, against 0.90-0.95 for the other models).
ROOM_OFFSET = (0.013, -0.007, 0.011)
SCENE_VERSION = 2      # bump when a scene's geometry changes (experiment caches key on it)


@dataclass
class Instance:
    id: int
    class_name: str
    mesh: trimesh.Trimesh          # room frame, metres
    model: str = ""                # shape kind + variant tag: equal strings = identical models
    structural: bool = False


@dataclass
class Scene:
    name: str
    size: tuple[float, float, float]
    instances: list[Instance] = field(default_factory=list)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)   # room frame -> scene (map) frame

    def trajectory(self, frames: int) -> list[np.ndarray]:
        """The camera path through this room, in the scene frame (camera-to-world)."""
        from .render import trajectory

        poses = trajectory(self.name, self.size, frames)
        for T in poses:
            T[:3, 3] += np.asarray(self.offset, dtype=np.float64)
        return poses

    def add(self, class_name, mesh, model="", structural=False) -> Instance:
        inst = Instance(len(self.instances), class_name, mesh, model, structural)
        self.instances.append(inst)
        return inst


def _colored_box(extents, center, color) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    m.visual.face_colors = np.tile([*color, 255], (len(m.faces), 1))
    return m


def _place(mesh: trimesh.Trimesh, x: float, y: float, yaw_deg: float, z: float = 0.0) -> trimesh.Trimesh:
    m = mesh.copy()
    m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(yaw_deg), (0, 0, 1)))
    m.apply_translation((x, y, z))
    return m


def _clutter(kind: str, rng) -> trimesh.Trimesh:
    if kind == "book":
        return shapes.clutter("book", (0.22, 0.16, 0.04), (170, 50, 50))
    if kind == "cup":
        return shapes.clutter("cup", (0.04, 0.1), (240, 240, 240), sections=12)
    if kind == "plant":
        return shapes.clutter("plant", (0.12, 0.25), (150, 80, 40), sections=12)
    s = rng.uniform(0.25, 0.45)
    return shapes.clutter("box", (s, s * 0.8, s * 0.7), (180, 150, 100))


def build_scene(name: str = "room0_like", seed: int = 0) -> Scene:
    """`room0_like`: a 6 x 5 m studio, furniture spread out (well covered by its trajectory).
    `room2_like`: a 5 x 4 m dining room, chairs tucked under a table, furniture against walls."""
    rng = np.random.default_rng(seed)
    if name not in ("room0_like", "room2_like"):
        raise ValueError(f"unknown scene '{name}' (room0_like, room2_like)")
    W, D, H = (6.0, 5.0, 2.7) if name == "room0_like" else (5.0, 4.0, 2.6)
    sc = Scene(name, (W, D, H))
    t = 0.1
    sc.add("floor", _colored_box((W, D, t), (0, 0, -t / 2), (150, 140, 130)), structural=True)
    sc.add("ceiling", _colored_box((W, D, t), (0, 0, H + t / 2), (235, 235, 235)), structural=True)
    for sx in (-1, 1):
        sc.add("wall", _colored_box((t, D, H), (sx * (W / 2 + t / 2), 0, H / 2), (210, 205, 195)), structural=True)
    for sy in (-1, 1):
        sc.add("wall", _colored_box((W, t, H), (0, sy * (D / 2 + t / 2), H / 2), (215, 210, 200)), structural=True)
    sc.add("door", _colored_box((0.9, 0.04, 2.05), (-W / 2 + 0.8, -D / 2 + 0.02, 1.025), (120, 85, 60)), structural=True)
    sc.add("window", _colored_box((1.4, 0.04, 1.2), (W / 4, D / 2 - 0.02, 1.5), (170, 200, 230)), structural=True)

    def jit(v, s=0.05):
        return v + rng.uniform(-s, s)

    chair_a = shapes.chair()
    chair_b = shapes.chair(arms=True, back_h=0.3, seat_h=0.48, seat=0.5, color=(60, 60, 70))
    if name == "room0_like":
        sc.add("sofa", _place(shapes.sofa(), jit(-0.6), D / 2 - 0.5, 180), "sofa")
        sc.add("table", _place(shapes.table(), jit(0.8), jit(-0.3), jit(0, 5)), "table")
        sc.add("chair", _place(chair_a, 0.3, -0.3, 90 + jit(0, 5)), "chair_a")
        sc.add("chair", _place(chair_a, 1.3, -0.3, -90 + jit(0, 5)), "chair_a")
        sc.add("chair", _place(chair_b, 0.8, -1.2, jit(0, 10)), "chair_b")
        sc.add("bed", _place(shapes.bed(), -W / 2 + 0.85, jit(-0.6), 90), "bed")
        sc.add("cabinet", _place(shapes.cabinet(), W / 2 - 0.3, jit(1.2), -90), "cabinet")
        sc.add("shelf", _place(shapes.shelf(), W / 2 - 0.25, jit(-1.0), -90), "shelf")
        sc.add("stool", _place(shapes.stool(), jit(2.0), jit(0.8), 0), "stool")
        sc.add("lamp", _place(shapes.lamp(), -2.4, 2.0, -45), "lamp")
        sc.add("book", _place(_clutter("book", rng), 0.7, -0.2, 20, z=0.75), "book")
        sc.add("cup", _place(_clutter("cup", rng), 1.0, -0.45, 0, z=0.75), "cup")
        sc.add("plant", _place(_clutter("plant", rng), 2.5, 2.1, 0), "plant")
        sc.add("box", _place(_clutter("box", rng), -1.2, -2.0, 15), "box")
    else:
        sc.add("table", _place(shapes.table(width=1.4, depth=0.8), 0.0, 0.2, 0), "table")
        for x, y, yaw in ((-0.35, -0.35, 0), (0.35, -0.35, 0), (-0.35, 0.75, 180), (0.35, 0.75, 180)):
            sc.add("chair", _place(chair_a, x, y, yaw + jit(0, 4)), "chair_a")     # tucked under the table
        sc.add("chair", _place(chair_b, -1.6, -1.2, 40), "chair_b")
        sc.add("sofa", _place(shapes.sofa(width=1.7), -1.2, D / 2 - 0.45, 180), "sofa")
        sc.add("cabinet", _place(shapes.cabinet(), W / 2 - 0.25, 1.0, -90), "cabinet")
        sc.add("shelf", _place(shapes.shelf(), W / 2 - 0.2, -0.6, -90), "shelf")
        sc.add("bed", _place(shapes.bed(width=1.2, length=1.9), -W / 2 + 0.65, -0.6, 0), "bed")
        sc.add("stool", _place(shapes.stool(), 1.4, 1.5, 0), "stool")
        sc.add("lamp", _place(shapes.lamp(), 2.1, -1.6, 135), "lamp")
        sc.add("book", _place(_clutter("book", rng), -0.2, 0.3, 40, z=0.75), "book")
        sc.add("cup", _place(_clutter("cup", rng), 0.3, 0.1, 0, z=0.75), "cup")
        sc.add("plant", _place(_clutter("plant", rng), 1.9, 1.6, 0), "plant")
        sc.add("box", _place(_clutter("box", rng), 0.9, -1.6, 70), "box")
    for inst in sc.instances:
        inst.mesh.apply_translation(ROOM_OFFSET)
    sc.offset = ROOM_OFFSET
    return sc


def semantic_mesh(scene: Scene):
    """(vertices (V,3), faces (F,3), face object ids (F,), vertex colours (V,3) uint8)."""
    verts, faces, ids, cols = [], [], [], []
    off = 0
    for inst in scene.instances:
        m = inst.mesh
        verts.append(np.asarray(m.vertices, float))
        faces.append(np.asarray(m.faces, np.int64) + off)
        ids.append(np.full(len(m.faces), inst.id, np.int64))
        vc = np.asarray(m.visual.vertex_colors)[:, :3] if m.visual.kind else np.full((len(m.vertices), 3), 128)
        cols.append(vc.astype(np.uint8))
        off += len(m.vertices)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(ids), np.concatenate(cols)


def write_semantic_ply(path: Path, verts, faces, ids, colors) -> None:
    """Binary little-endian PLY: vertex xyz + rgb, face vertex_indices + object_id (Replica's layout)."""
    head = "\n".join([
        "ply", "format binary_little_endian 1.0", f"element vertex {len(verts)}",
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue",
        f"element face {len(faces)}", "property list uchar int vertex_indices", "property int object_id",
        "end_header"]) + "\n"
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    v = np.empty(len(verts), vdt)
    v["x"], v["y"], v["z"] = verts.T
    v["r"], v["g"], v["b"] = colors.T
    fdt = np.dtype([("n", "u1"), ("a", "<i4"), ("b", "<i4"), ("c", "<i4"), ("id", "<i4")])
    f = np.empty(len(faces), fdt)
    f["n"] = 3
    f["a"], f["b"], f["c"] = faces.T
    f["id"] = ids
    with open(path, "wb") as fh:
        fh.write(head.encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def write_replica_scene_files(scene: Scene, out: Path) -> None:
    hab = out / "habitat"
    hab.mkdir(parents=True, exist_ok=True)
    verts, faces, ids, cols = semantic_mesh(scene)
    write_semantic_ply(hab / "mesh_semantic.ply", verts, faces, ids, cols)
    names = sorted({i.class_name for i in scene.instances})
    class_id = {n: k for k, n in enumerate(names)}
    info = {"classes": [{"id": class_id[n], "name": n} for n in names],
            "objects": [{"id": i.id, "class_id": class_id[i.class_name], "class_name": i.class_name,
                         "model": i.model} for i in scene.instances],
            "id_to_label": [class_id[i.class_name] for i in scene.instances]}
    (hab / "info_semantic.json").write_text(json.dumps(info, indent=1))
