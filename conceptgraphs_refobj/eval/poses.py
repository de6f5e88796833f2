"""Pose errors of a placement against a known true pose, aware of the model's symmetry.

* `sym_rotation_error`: Scan2CAD's convention: the CAD model's symmetry is declared
  (`__SYM_NONE`, `__SYM_ROTATE_UP_2`, `_4`, `_INF`, about the CAD's up axis, y in ShapeNet)
  and the error is the smallest angle over the symmetric copies of the true rotation.
* `shape_symmetries`: for models without a declaration (our synthetic ones), the discrete
  rotations about the model's principal axes that map its surface onto itself.
* `centre_error`: the distance between the model's bounding-box centre placed both ways
  (the same for every symmetric copy).
* `placement_error`: all of the above for one placement, and whether it is **wrong**
  (beyond `rot_tol` degrees or `trans_tol` metres).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import rotation_angle_deg, transform_points

SYMMETRIES = ("__SYM_NONE", "__SYM_ROTATE_UP_2", "__SYM_ROTATE_UP_4", "__SYM_ROTATE_UP_INF")


def axis_rotation(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def symmetry_rotations(sym: str, up=(0.0, 1.0, 0.0)) -> list[np.ndarray]:
    """The model-frame rotations a declared Scan2CAD symmetry allows."""
    if sym not in SYMMETRIES:
        raise ValueError(f"unknown symmetry '{sym}' (known: {', '.join(SYMMETRIES)})")
    n = {"__SYM_NONE": 1, "__SYM_ROTATE_UP_2": 2, "__SYM_ROTATE_UP_4": 4, "__SYM_ROTATE_UP_INF": 360}[sym]
    return [axis_rotation(up, 2 * np.pi * k / n) for k in range(n)]


def sym_rotation_error(R_true: np.ndarray, R_est: np.ndarray, symmetries: list[np.ndarray]) -> float:
    """Smallest rotation angle (degrees) between R_est and R_true @ S over the symmetries S."""
    return min(rotation_angle_deg(R_true @ S, R_est) for S in symmetries)


def shape_symmetries(points: np.ndarray, tol_fraction: float = 0.01, sample: int = 3000) -> list[np.ndarray]:
    """Rotations about the centroid (90/180/270 degrees about each principal axis) that map the
    model onto itself to within `tol_fraction` of its largest extent (mean nearest distance),
    as model-frame rotations about the origin-centred model; the identity always."""
    pts = np.asarray(points, float)
    if len(pts) > sample:
        pts = pts[np.linspace(0, len(pts) - 1, sample).astype(int)]
    c = pts.mean(axis=0)
    centred = pts - c
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    ext = float(np.ptp(centred @ vt.T, axis=0).max())
    tree = cKDTree(centred)
    found = [np.eye(3)]
    for axis in vt:
        for k in (1, 2, 3):
            R = axis_rotation(axis, k * np.pi / 2)
            d, _ = tree.query(centred @ R.T, k=1)
            if d.mean() <= tol_fraction * ext:
                found.append(R)
    return found


def centre_error(T_true: np.ndarray, T_est: np.ndarray, points: np.ndarray) -> float:
    """Metres between the model's bounding-box centre placed by each transform."""
    c = (np.asarray(points).min(axis=0) + np.asarray(points).max(axis=0)) / 2.0
    return float(np.linalg.norm(transform_points(np.asarray(T_true), c[None])[0]
                                - transform_points(np.asarray(T_est), c[None])[0]))


def placement_error(T_est, T_true, points, symmetries: list[np.ndarray] | None = None,
                    rot_tol: float = 5.0, trans_tol: float = 0.05) -> dict:
    """{rot_deg, trans_m, wrong}; `symmetries` as model-frame rotations (None: detected from the
    shape). Symmetries found about the centroid are conjugated so they act about the origin."""
    T_est, T_true = np.asarray(T_est, float), np.asarray(T_true, float)
    pts = np.asarray(points, float)
    if symmetries is None:
        symmetries = shape_symmetries(pts)
    rot = sym_rotation_error(T_true[:3, :3], T_est[:3, :3], symmetries)
    trans = centre_error(T_true, T_est, pts)
    return {"rot_deg": rot, "trans_m": trans, "wrong": bool(rot > rot_tol or trans > trans_tol)}
