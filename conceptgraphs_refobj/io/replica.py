"""A Replica-layout RGB-D sequence (as NICE-SLAM / ConceptGraphs use it), read lazily.

    DIR/results/frame000000.jpg   colour
    DIR/results/depth000000.png   16-bit depth, metres * depth_scale (6553.5)
    DIR/traj.txt                  one camera-to-world 4x4 per line (16 numbers, row-major)
    DIR/habitat/mesh_semantic.ply semantic mesh, per-face object_id (optional: GT, oracle masks)
    DIR/habitat/info_semantic.json
    DIR/cam_params.json           optional; Replica's camera when absent
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..domain import Camera


@dataclass
class ReplicaSequence:
    root: Path
    camera: Camera
    poses: np.ndarray          # (N, 4, 4) camera-to-world
    color_paths: list[Path]
    depth_paths: list[Path]

    def __len__(self) -> int:
        return len(self.poses)

    def depth(self, i: int) -> np.ndarray:
        import cv2

        d = cv2.imread(str(self.depth_paths[i]), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError(self.depth_paths[i], "unreadable depth image")
        self._check_size(self.depth_paths[i], d, "depth")
        return d.astype(np.float32) / float(self.camera.depth_scale)

    def _check_size(self, path: Path, image: np.ndarray, what: str) -> None:
        """An image of another size than the camera's would be cropped or overrun silently."""
        h, w = image.shape[:2]
        if (h, w) != (self.camera.height, self.camera.width):
            raise InputError(path, f"{what} image is {w}x{h}, the camera (cam_params.json or the default) "
                                   f"says {self.camera.width}x{self.camera.height}")

    def color(self, i: int) -> np.ndarray:
        import cv2

        c = cv2.imread(str(self.color_paths[i]), cv2.IMREAD_COLOR)
        if c is None:
            raise InputError(self.color_paths[i], "unreadable colour image")
        self._check_size(self.color_paths[i], c, "colour")
        return c[..., ::-1].copy()

    @property
    def semantic_mesh(self) -> Path:
        return self.root / "habitat" / "mesh_semantic.ply"


def load_replica_sequence(root: str | Path) -> ReplicaSequence:
    root = Path(root)
    traj = root / "traj.txt"
    if not traj.exists():
        raise InputError(traj, "not a Replica-layout sequence: traj.txt is missing")
    try:
        poses = np.loadtxt(traj, dtype=np.float64).reshape(-1, 4, 4)
    except ValueError as exc:
        raise InputError(traj, f"each line must hold 16 numbers ({exc})") from exc
    colors = sorted((root / "results").glob("frame*.jpg"))
    depths = sorted((root / "results").glob("depth*.png"))
    if not colors or len(colors) != len(depths) or len(colors) != len(poses):
        raise InputError(root / "results", f"{len(colors)} colour, {len(depths)} depth images and {len(poses)} poses: "
                                           "they must be equal and non-zero")
    cam = Camera()
    cam_file = root / "cam_params.json"
    if cam_file.exists():
        cam = Camera(**json.loads(cam_file.read_text()))
    return ReplicaSequence(root, cam, poses, colors, depths)
