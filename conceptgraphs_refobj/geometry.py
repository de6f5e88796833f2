"""Small, pure point-cloud helpers shared by every module (numpy in, numpy out)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


_MEMO: dict[int, tuple] | None = None


def points_digest(points: np.ndarray) -> str:
    """A short content hash of an array (cache key for per-cloud preprocessing).

    Inside `digest_memo()` (a stage run, which never mutates its inputs) the digest of an
    array object is remembered: the stage asks for the same 50k-point models thousands of times."""
    import hashlib

    arr = np.asarray(points)
    if _MEMO is not None:
        hit = _MEMO.get(id(arr))
        if hit is not None and hit[0] is arr:
            return hit[1]
    digest = hashlib.blake2b(np.ascontiguousarray(arr).tobytes(), digest_size=12).hexdigest()
    if _MEMO is not None:
        _MEMO[id(arr)] = (arr, digest)
    return digest


class digest_memo:
    """Context manager: remember `points_digest` per array object until exit."""

    def __enter__(self):
        global _MEMO
        self._outer = _MEMO
        if _MEMO is None:
            _MEMO = {}
        return self

    def __exit__(self, *exc):
        global _MEMO
        _MEMO = self._outer
        return False


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def voxel_downsample(points: np.ndarray, voxel: float, colors: np.ndarray | None = None):
    """Centroid-per-voxel downsampling, deterministic (voxels in sorted key order).

    Returns (points, colors) where colors is None when not given.
    """
    if voxel <= 0 or len(points) == 0:
        return points.copy(), None if colors is None else colors.copy()
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # one int64 per voxel
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    n = len(counts)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.stack([np.bincount(inverse, weights=values[:, d], minlength=n) for d in range(values.shape[1])],
                        axis=1) / counts[:, None]

    return mean(points), None if colors is None else mean(colors)


def point_spacing(points: np.ndarray, sample: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance (metres), on a deterministic subsample. A point saved
    twice (or more) is measured to its nearest *other* position: duplicates would give a
    spacing of 0, and with it no tolerance and no normals."""
    if len(points) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(points), size=min(sample, len(points)), replace=False)
    tree = cKDTree(points)
    d, _ = tree.query(points[idx], k=2)
    nn = d[:, 1]
    twins = nn <= 0.0
    if twins.any():                      # only inputs holding duplicates take this path
        dz, _ = tree.query(points[idx[twins]], k=min(len(points), 32))
        nn = nn.copy()
        nn[twins] = np.where(dz > 0.0, dz, np.inf).min(axis=1)
        nn = nn[np.isfinite(nn)]
        if len(nn) == 0:
            return 0.0
    return float(np.median(nn))


def pca_extents(points: np.ndarray) -> np.ndarray:
    """Extents of the points along their principal axes, sorted descending (rotation invariant)."""
    if len(points) < 3:
        return np.zeros(3)
    centered = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centered, full_matrices=False)
    proj = centered @ vt.T
    ext = proj.max(axis=0) - proj.min(axis=0)
    return np.sort(ext)[::-1]


def bbox_is_axis_aligned(corners: np.ndarray, tol: float = 1e-6) -> bool:
    """True when 8 box corners have axis-parallel edges (Open3D AABB corner set)."""
    corners = np.asarray(corners, dtype=np.float64)
    if corners.shape != (8, 3):
        return False
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    on_face = np.isclose(corners, lo, atol=tol) | np.isclose(corners, hi, atol=tol)
    return bool(on_face.all())


def box_corners(points: np.ndarray, axis_aligned: bool) -> np.ndarray:
    """8 corners in Open3D's `get_box_points` order, of the AABB or the OBB of the points."""
    import open3d as o3d

    vec = o3d.utility.Vector3dVector(points)
    if axis_aligned or len(points) < 4:
        box = o3d.geometry.AxisAlignedBoundingBox.create_from_points(vec)
    else:
        try:
            box = o3d.geometry.OrientedBoundingBox.create_from_points(vec)
        except RuntimeError:  # degenerate (planar) cloud
            box = o3d.geometry.AxisAlignedBoundingBox.create_from_points(vec)
    return np.asarray(box.get_box_points(), dtype=np.float64)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees."""
    R = R_a.T @ R_b
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation matrix (via a random unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass(frozen=True)
class IcpResult:
    transformation: np.ndarray   # 4x4, source -> target
    fitness: float               # share of source points with a correspondence
    inlier_rmse: float           # RMS point distance over the correspondences (inf: none)
    iterations: int


def point_to_plane_icp(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray, init: np.ndarray,
                       max_distance: float, max_iteration: int = 30, tree=None,
                       relative_fitness: float = 1e-6, relative_rmse: float = 1e-6,
                       up: np.ndarray | None = None) -> IcpResult:
    """Point-to-plane ICP (Gauss-Newton on the linearised rotation), bit-for-bit deterministic:
    nearest neighbours from a KD-tree, every sum in a fixed order (no threads). Open3D's
    `registration_icp` sums with a parallel reduction whose order changes run to run, so two
    runs of one configuration part after a few iterations. Stops when fitness and RMSE change
    by less than `relative_fitness` / `relative_rmse` (absolute changes, as Open3D's criteria).
    `tree`: a `cKDTree` over `target`, built once by the caller for many calls.

    `up` (the target frame's unit up axis): the *upright* ICP, 4 degrees of freedom: every step
    turns about `up` only (yaw) and translates (a 4 x 4 normal-equation solve), so a pose that
    maps the source's up onto `up` stays so; without it, the free 6-DoF ICP."""
    from scipy.spatial import cKDTree

    src = np.asarray(source, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    nrm = np.asarray(target_normals, dtype=np.float64)
    tree = tree if tree is not None else cKDTree(tgt)
    T = np.asarray(init, dtype=np.float64).copy()
    axis = None if up is None else unit_vector(up, "up")

    def correspond(T):
        moved = src @ T[:3, :3].T + T[:3, 3]
        d, idx = tree.query(moved, k=1, distance_upper_bound=max_distance)
        ok = np.isfinite(d)
        fit = float(ok.mean()) if len(src) else 0.0
        rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")
        return moved[ok], idx[ok], fit, rmse

    moved, idx, fit, rmse = correspond(T)
    it = 0
    for it in range(1, max_iteration + 1):
        if len(moved) < 6:
            break
        q, n = tgt[idx], nrm[idx]
        r = np.einsum("ij,ij->i", moved - q, n)
        if axis is None:
            J = np.empty((len(moved), 6))                                 # d r / d (omega, t)
            _cross(moved, n, J[:, :3])
            J[:, 3:] = n
        else:
            J = np.empty((len(moved), 4))                                 # d r / d (yaw, t)
            J[:, 0] = _cross(moved, n, np.empty_like(moved)) @ axis
            J[:, 1:] = n
        A = np.einsum("ki,kj->ij", J, J)
        b = -np.einsum("ki,k->i", J, r)
        try:
            x = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            break
        step = np.eye(4)
        if axis is None:
            step[:3, :3] = _euler_zyx(x[0], x[1], x[2])
            step[:3, 3] = x[3:]
        else:
            step[:3, :3] = axis_angle(axis, x[0])
            step[:3, 3] = x[1:]
        T = step @ T
        prev_fit, prev_rmse = fit, rmse
        moved, idx, fit, rmse = correspond(T)
        if abs(prev_fit - fit) < relative_fitness and abs(prev_rmse - rmse) < relative_rmse:
            break
    return IcpResult(T, fit, rmse, it)


def _cross(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N, 3) arrays into `out`: the same products and differences as
    `np.cross`, bit for bit, without its generic-axis overhead (a fifth of an ICP iteration)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out


def unit_vector(v, name: str = "axis") -> np.ndarray:
    """`v` as a unit float64 3-vector; ValueError naming `name` when it is not one (None,
    zero, non-finite, wrong shape)."""
    if v is None:
        raise ValueError(f"{name} is missing (None)")
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(a)) if a.shape == (3,) and np.isfinite(a).all() else 0.0
    if norm < 1e-12:
        raise ValueError(f"{name} must be a finite, non-zero 3-vector, got {v!r}")
    return a / norm


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by `angle` (radians) about the unit vector `axis` (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b (a half turn about an axis
    perpendicular to a when they are opposite)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return axis_angle(perp, np.pi)
    return axis_angle(v, float(np.arctan2(np.linalg.norm(v), c)))


def _euler_zyx(a: float, b: float, c: float) -> np.ndarray:
    """R = Rz(c) Ry(b) Rx(a)."""
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def plane_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to `up` (a floor's horizontal axes)."""
    up = np.asarray(up, dtype=np.float64)
    e1 = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 0.1:
        e1 = np.cross(up, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)
