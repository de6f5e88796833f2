"""Pose errors of a placement against a known true pose, aware of the model's symmetry.

* `sym_rotation_error`: Scan2CAD's convention: the CAD model's symmetry is declared
  (`__SYM_NONE`, `__SYM_ROTATE_UP_2`, `_4`, `_INF`, about the CAD's up axis, y in ShapeNet)
  and the error is the smallest angle over the symmetric copies of the true rotation.
* `shape_symmetries`: for models without a declaration (our synthetic ones), the discrete
  rotations about the model's principal axes that map its surface onto itself.
* `centre_error`: the distance between the model's bounding-box centre placed both ways.
* `placement_error`: both errors for one placement, on the symmetric copy of the true pose
  closest to it, and whether it is **wrong** (beyond `rot_tol` degrees or `trans_tol` metres).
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


# a turn smaller than this is the model's own pose, not a symmetric copy (a shelf turned 5 deg
# lies within the tolerance of its own surface; a true discrete symmetry turns by 2pi/n)
MIN_SYMMETRY_DEG = 30.0


def shape_symmetries(points: np.ndarray, tol_fraction: float = 0.01, sample: int = 3000) -> list[np.ndarray]:
    """Rotations about the centroid (90/180/270 degrees about each principal axis) that map the
    model onto itself to within `tol_fraction` of its largest extent (mean nearest distance of
    `sample` turned points to the whole model: a subsample measured against itself would sit
    half its own, coarser spacing away, and no symmetry would pass), as rotations of the
    centred model (`placement_error` applies them about the centroid); the identity always."""
    from ..geometry import point_spacing

    full = np.asarray(points, float)
    pts = full[np.linspace(0, len(full) - 1, sample).astype(int)] if len(full) > sample else full
    c = full.mean(axis=0)
    centred, whole = pts - c, full - c
    _, _, vt = np.linalg.svd(whole, full_matrices=False)
    ext = float(np.ptp(whole @ vt.T, axis=0).max())
    # a turned copy of a symmetric surface lies about one sample spacing from the nearest sample
    tol = max(tol_fraction * ext, 2.0 * point_spacing(full))
    # a plain tree (no compact or balanced nodes) answers the turned copies' queries, which lie
    # off the surface, about twice as fast; the nearest point is the same
    tree = cKDTree(whole, compact_nodes=False, balanced_tree=False)
    found = [np.eye(3)]
    for axis in vt:
        for k in (1, 2, 3):
            R = _settle(axis_rotation(axis, k * np.pi / 2), centred, whole, tree, tol)
            if rotation_angle_deg(np.eye(3), R) < MIN_SYMMETRY_DEG:
                continue                  # settled back onto the model itself: no symmetry
            d, _ = tree.query(centred @ R.T, k=1)
            if d.mean() <= tol:
                found.append(R)
    return found


def _settle(R: np.ndarray, centred: np.ndarray, whole: np.ndarray, tree, tol: float, steps: int = 10) -> np.ndarray:
    """`R` refined by a few rotation-only ICP steps about the centroid (nearest points, then
    the best rotation by SVD): principal axes of a sampled model are a few degrees off, and a
    box's true half turn would otherwise miss its own surface."""
    last = None
    for _ in range(steps):
        d, idx = tree.query(centred @ R.T, k=1)
        if d.mean() <= 0.5 * tol or (last is not None and np.array_equal(idx, last)):
            break                 # close enough, or the same nearest points: R would not change again
        last = idx
        U, _, Vt = np.linalg.svd(centred.T @ whole[idx])
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
    return R


def centre_error(T_true: np.ndarray, T_est: np.ndarray, points: np.ndarray) -> float:
    """Metres between the model's bounding-box centre placed by each transform."""
    c = (np.asarray(points).min(axis=0) + np.asarray(points).max(axis=0)) / 2.0
    return float(np.linalg.norm(transform_points(np.asarray(T_true), c[None])[0]
                                - transform_points(np.asarray(T_est), c[None])[0]))


def placement_error(T_est, T_true, points, symmetries: list[np.ndarray] | None = None,
                    rot_tol: float = 5.0, trans_tol: float = 0.05) -> dict:
    """{rot_deg, trans_m, wrong} against the closest symmetric copy of the true pose;
    `symmetries` as rotations about the model's centroid (`shape_symmetries`; None: detected
    from the shape): each copy is T_true turned by S about the centroid, so its rotation error
    and its centre error are measured on the same copy. A pose with NaN or inf is wrong."""
    T_est, T_true = np.asarray(T_est, float), np.asarray(T_true, float)
    pts = np.asarray(points, float)
    if symmetries is None:
        symmetries = shape_symmetries(pts)
    if not (np.isfinite(T_est).all() and np.isfinite(T_true).all()):
        return {"rot_deg": float("nan"), "trans_m": float("nan"), "wrong": True}
    c = pts.mean(axis=0)
    best = None
    for S in symmetries:
        about = np.eye(4)
        about[:3, :3], about[:3, 3] = S, c - S @ c
        copy = T_true @ about
        err = (rotation_angle_deg(copy[:3, :3], T_est[:3, :3]), centre_error(copy, T_est, pts))
        key = (not (err[0] <= rot_tol and err[1] <= trans_tol), err[0] + 100.0 * err[1])
        if best is None or key < best[0]:
            best = (key, err)
    rot, trans = best[1]
    return {"rot_deg": rot, "trans_m": trans, "wrong": not (rot <= rot_tol and trans <= trans_tol)}
