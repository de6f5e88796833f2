"""A posed RGB-D sequence in the Redwood / Open3D layout: `color/*.jpg`, `depth/*.png` (mm),
`trajectory.log` (a header line, then 4 rows of a camera-to-world matrix per frame) and a
`camera_*.json` PinholeCameraIntrinsic (column-major `intrinsic_matrix`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..domain import Camera
from .replica import ReplicaSequence


def load_redwood_sequence(root: str | Path, depth_scale: float = 1000.0) -> ReplicaSequence:
    root = Path(root)
    log = root / "trajectory.log"
    if not log.exists():
        raise InputError(log, "trajectory.log is missing")
    rows = [ln.split() for ln in log.read_text().splitlines() if ln.strip()]
    if len(rows) % 5:
        raise InputError(log, "expected blocks of 5 lines (header + 4 matrix rows)")
    poses = np.array([[list(map(float, r)) for r in rows[k + 1:k + 5]] for k in range(0, len(rows), 5)])
    cams = sorted(root.glob("camera*.json"))
    if not cams:
        raise InputError(root, "no camera_*.json intrinsics file")
    cj = json.loads(cams[0].read_text())
    K = np.asarray(cj["intrinsic_matrix"], float).reshape(3, 3).T  # stored column-major
    cam = Camera(int(cj["width"]), int(cj["height"]), K[0, 0], K[1, 1], K[0, 2], K[1, 2], depth_scale)
    colors = sorted((root / "color").glob("*.jpg")) + sorted((root / "color").glob("*.png"))
    depths = sorted((root / "depth").glob("*.png"))
    if not (len(colors) == len(depths) == len(poses)) or not poses.size:
        raise InputError(root, f"{len(colors)} colour, {len(depths)} depth images and {len(poses)} poses")
    return ReplicaSequence(root, cam, poses, colors, depths)
