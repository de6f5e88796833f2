"""Write a synthetic scene as a Replica-layout sequence, and extract reference objects from it.

`python -m conceptgraphs_refobj.synth out=DIR scene=room0_like seed=0 frames=2000 [scale=1.0]
[refs=chair,table,sofa] [ref_ids=3,7]`
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import yaml

from ..domain import Camera
from ..geometry import random_rotation, rigid
from ..io.atomic import atomic_write
from .direct import write_truth
from .render import Renderer
from .scene import Scene, build_scene, semantic_mesh, write_replica_scene_files


def write_sequence(scene: Scene, out: Path, frames: int, camera: Camera, progress: bool = True) -> None:
    import cv2

    res = out / "results"
    res.mkdir(parents=True, exist_ok=True)
    write_replica_scene_files(scene, out)
    renderer = Renderer(*semantic_mesh(scene))
    poses = scene.trajectory(frames)
    it = range(len(poses))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"rendering {scene.name}", unit="frame")
    for k in it:
        depth, _, rgb = renderer.render(camera, poses[k])
        cv2.imwrite(str(res / f"frame{k:06d}.jpg"), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92])
        cv2.imwrite(str(res / f"depth{k:06d}.png"), np.clip(depth * camera.depth_scale, 0, 65535).astype(np.uint16))
    with atomic_write(out / "traj.txt", "w") as fh:
        for T in poses:
            fh.write(" ".join(f"{v:.9f}" for v in T.reshape(-1)) + "\n")
    (out / "cam_params.json").write_text(json.dumps(asdict(camera)))


def extract_references(scene: Scene, out: Path, classes=(), seed: int = 0, ids=()) -> list[dict]:
    """One reference per distinct model of the chosen classes (or instance ids): centred, randomly
    rotated mesh files.

    Returns the truth: for every instance of those models, T_map_ref (room frame <- reference frame).
    """
    rng = np.random.default_rng(seed)
    (out / "models").mkdir(parents=True, exist_ok=True)
    manifest, truth, done = [], [], {}
    for inst in scene.instances:
        if inst.structural or not (inst.class_name in classes or inst.id in ids):
            continue
        if inst.model not in done:
            mesh = inst.mesh.copy()
            R = random_rotation(rng)
            c = mesh.bounding_box.centroid
            T_ref_room = rigid(R, -R @ c)       # reference frame <- room frame, for this first instance
            mesh.apply_transform(T_ref_room)
            rel = f"models/{inst.model}.ply"
            mesh.export(out / rel)
            manifest.append({"id": inst.model, "label": inst.class_name, "file": rel,
                             "description": f"synthetic {inst.class_name} model '{inst.model}'",
                             "affordances": [], "up": _up(R)})
            done[inst.model] = (np.linalg.inv(T_ref_room), inst)
        T_room_first, first = done[inst.model]
        # identical models: this instance's pose relative to the first one's
        A = np.asarray(first.mesh.vertices)
        B = np.asarray(inst.mesh.vertices)
        T_inst_first = _rigid_from_points(A, B)
        truth.append({"instance_id": inst.id, "ref_id": inst.model, "T_map_ref": (T_inst_first @ T_room_first).tolist()})
    with atomic_write(out / "refs.yaml", "w") as fh:
        yaml.safe_dump({"references": manifest}, fh, sort_keys=False)
    write_truth(out / "truth.yaml", truth)
    return truth


def render_scene(name: str, out: Path, frames: int, scale: float, seed: int = 0,
                 refs=("chair", "table", "sofa"), progress: bool = True) -> Path:
    """Render a synthetic scene and its references into `out`, atomically: written into a
    temporary folder beside it, then renamed (a parallel run that finished first keeps its copy)."""
    import shutil
    import tempfile

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        scene = build_scene(name, seed=int(seed))
        write_sequence(scene, tmp, int(frames), Camera().scaled(float(scale)), progress=progress)
        extract_references(scene, tmp / "refs", list(refs), seed=int(seed))
        tmp.rename(out)
    except OSError:
        if not (out / "refs" / "refs.yaml").exists():
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _up(R: np.ndarray) -> list[float]:
    """The room's up (+z) in the rotated model's frame, for refs.yaml."""
    return [round(float(v), 6) for v in np.asarray(R)[:, 2]]


def _rigid_from_points(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The rigid transform taking points A onto B (Kabsch)."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, 1, d]) @ U.T
    return rigid(R, cb - R @ ca)


USAGE = ("python -m conceptgraphs_refobj.synth out=DIR [scene=room0_like] [seed=0] [frames=2000] [scale=1.0] "
         "[refs=chair,table,sofa] [ref_ids=] [progress=true]")


def main(argv: list[str] | None = None) -> int:
    from ..cli import as_bool, as_float, as_int, parse_kv, run_command

    def body():
        args = parse_kv(argv, {"out": "synthetic_scene", "scene": "room0_like", "seed": 0, "frames": 2000,
                               "scale": 1.0, "refs": "chair,table,sofa", "ref_ids": "", "progress": "true"})
        out = Path(args["out"])
        seed = as_int(args, "seed")
        try:
            scene = build_scene(args["scene"], seed=seed)
        except ValueError as exc:
            from ..cli import UsageError

            raise UsageError(str(exc)) from None
        cam = Camera().scaled(as_float(args, "scale"))
        write_sequence(scene, out, as_int(args, "frames"), cam, progress=as_bool(args, "progress"))
        classes = [c for c in args["refs"].split(",") if c]
        try:
            ids = [int(i) for i in args["ref_ids"].split(",") if i]
        except ValueError:
            from ..cli import UsageError

            raise UsageError(f"ref_ids={args['ref_ids']!r} is not a comma-separated list of integers") from None
        extract_references(scene, out / "refs", classes, seed=seed, ids=ids)
        print(f"wrote {scene.name} ({len(scene.instances)} instances) to {out}/ in Replica layout, "
              f"references in {out}/refs")
        return 0

    return run_command("synth", USAGE, body)


