"""What the map says about the space around a placement: gravity, the floor, what can hold an
object up, the other objects, and (when camera poses and depth are known) the free space the
cameras looked through.

A `SceneContext` is built once per stage run from the map objects; every check is a pure
function of a placed model cloud (map frame) and returns a measurement, never a decision
(`verify.py` decides). Nothing here is specific to a data set: the floor and its normal are
measured from the map's own floor object, tolerances come from the caller.

* **Up and floor**: the plane of the map's floor-class objects (`FLOOR_CLASSES`), fitted
  robustly; `up` points to the side where the other objects are. Without a floor object the
  map says nothing about gravity and the support and floor checks are not made.
* **Support**: a standing object rests on something. The lowest band of the placed model
  must touch a *horizontal* surface of another object (the floor, a table top, a shelf):
  map points whose normal is within 30 degrees of `up`. Walls do not hold a chair up; the
  candidate's own observation does not either (a model lying on its side rests on nothing
  but the part that was seen).
* **Below the floor**: the fraction of the placed model under the floor plane.
* **Collisions**: the fraction of the placed model near points of other solid objects.
* **Free space** (`Views`): the fraction of the placed model that some camera looked
  *through*: the depth image measured a surface farther away than the model point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .geometry import plane_basis  # noqa: E402
from .vocab import FLOOR_CLASSES  # noqa: E402
HORIZONTAL_COS = float(np.cos(np.radians(30.0)))


@dataclass(frozen=True)
class Floor:
    up: np.ndarray         # unit normal, pointing to where the objects are
    height: float          # up . p of the floor plane
    noise: float           # robust spread of the floor points about the plane (m)


def _dominant_plane(pts: np.ndarray, dist: float = 0.03, trials: int = 256) -> np.ndarray:
    """Inliers of the plane through the most points (a fixed-seed RANSAC): a floor segment
    that also holds furniture, wall or clutter points (a real or simulated mask that bled)
    still has the floor as its dominant plane."""
    rng = np.random.default_rng(0)
    sample = pts if len(pts) <= 20000 else pts[rng.choice(len(pts), 20000, replace=False)]
    best, best_n = None, -1
    for _ in range(trials):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        count = int((np.abs((sample - a) @ n) <= dist).sum())
        if count > best_n:
            best, best_n = (n, a), count
    if best is None:
        return np.ones(len(pts), bool)
    n, a = best
    return np.abs((pts - a) @ n) <= dist


def fit_floor(floor_points: np.ndarray, other_points: np.ndarray | None) -> Floor | None:
    """Robust plane through the floor points (the dominant plane, then trimmed PCA); None if
    they do not form a plane."""
    pts = np.asarray(floor_points, dtype=np.float64)
    if len(pts) < 50:
        return None
    keep = _dominant_plane(pts)
    if keep.mean() < 0.3:                          # no plane holds a third of the points
        return None
    normal, centre = np.array([0.0, 0.0, 1.0]), pts.mean(axis=0)
    for _ in range(4):
        sel = pts[keep]
        centre = sel.mean(axis=0)
        _, s, vt = np.linalg.svd(sel - centre, full_matrices=False)
        normal = vt[2]
        if s[1] < 1e-9 or s[2] > 0.5 * s[1]:      # not a plane (a line, or a blob)
            return None
        resid = np.abs((pts - centre) @ normal)
        mad = float(np.median(resid[keep])) * 1.4826 + 1e-6
        keep = resid <= 3.0 * mad + 1e-3
    if other_points is not None and len(other_points):
        if np.median((other_points - centre) @ normal) < 0:
            normal = -normal
    elif normal[np.argmax(np.abs(normal))] < 0:   # no objects to tell: the larger component positive
        normal = -normal
    resid = (pts[keep] - centre) @ normal
    return Floor(normal, float(centre @ normal), float(np.median(np.abs(resid)) * 1.4826))


def horizontal_mask(points: np.ndarray, up: np.ndarray, radius: float) -> np.ndarray:
    """Points whose local surface normal is within 30 degrees of `up` (Open3D normals). A point
    with fewer than 3 neighbours within `radius` (itself included) has no surface to tell: it
    is not horizontal (Open3D gives it the normal +z, which a z-up map would count as support)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    if len(points) < 3:
        return np.zeros(len(points), bool)
    pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(search_param=o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    flat = np.abs(np.asarray(pcd.normals) @ up) >= HORIZONTAL_COS
    if flat.any():
        pts = np.asarray(points, dtype=np.float64)
        count = cKDTree(pts).query_ball_point(pts[flat], r=radius, return_length=True)
        flat[np.flatnonzero(flat)[count < 3]] = False
    return flat


def min_pool(depth: np.ndarray, f: int) -> np.ndarray:
    """Block-wise minimum of the valid (> 0) depths; 0 where a block has no reading."""
    d = np.asarray(depth, dtype=np.float32)
    if f <= 1:
        return d
    h, w = (d.shape[0] // f) * f, (d.shape[1] // f) * f
    blocks = np.where(d[:h, :w] > 0, d[:h, :w], np.inf).reshape(h // f, f, w // f, f)
    out = blocks.min(axis=(1, 3))
    return np.where(np.isfinite(out), out, 0.0).astype(np.float32)


class Views:
    """Depth images with their poses: which space the cameras saw as empty.

    `frames`: (depth (H, W) metres, K (3, 3), T_world_cam (4, 4)) triples; depth 0 is no reading."""

    def __init__(self, frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], min_depth: float = 0.1):
        if not frames:
            raise ValueError("Views needs at least one frame")
        self.depths = [np.asarray(d, dtype=np.float32) for d, _, _ in frames]
        self.K = [np.asarray(k, dtype=np.float64) for _, k, _ in frames]
        self.T_cam_world = [np.linalg.inv(np.asarray(t, dtype=np.float64)) for _, _, t in frames]
        self.min_depth = float(min_depth)

    def __len__(self) -> int:
        return len(self.depths)

    @classmethod
    def from_sequence(cls, seq, max_frames: int = 40, downscale: int = 4) -> "Views":
        """`max_frames` frames spread over a posed RGB-D sequence (`io.replica.ReplicaSequence`),
        depth downscaled by `downscale` keeping the *nearest* valid reading of each block, so a
        coarse pixel never claims to see farther than any of the pixels it stands for."""
        n = len(seq)
        if n == 0:
            raise ValueError("the sequence has no frames")
        idx = np.unique(np.linspace(0, n - 1, num=min(max_frames, n)).round().astype(int))
        cam = seq.camera
        K = cam.K.copy()
        K[:2] /= downscale
        K[0, 2] = (cam.cx + 0.5) / downscale - 0.5
        K[1, 2] = (cam.cy + 0.5) / downscale - 0.5
        return cls([(min_pool(seq.depth(int(i)), downscale), K, seq.poses[int(i)]) for i in idx])

    def seen_through(self, points: np.ndarray, tol: float) -> tuple[float, int]:
        """(fraction of the points that a camera looked through by more than `tol`, how many
        points fell in some view). A point counts when two views saw past it, or the only view
        that saw its pixel did."""
        pts = np.asarray(points, dtype=np.float64)
        through = np.zeros(len(pts), np.int32)
        seen = np.zeros(len(pts), np.int32)
        for depth, K, T in zip(self.depths, self.K, self.T_cam_world):
            pc = pts @ T[:3, :3].T + T[:3, 3]
            z = pc[:, 2]
            front = z > self.min_depth
            if not front.any():
                continue
            u = np.full(len(pts), -1, np.int64)
            v = np.full(len(pts), -1, np.int64)
            u[front] = np.round(K[0, 0] * pc[front, 0] / z[front] + K[0, 2]).astype(np.int64)
            v[front] = np.round(K[1, 1] * pc[front, 1] / z[front] + K[1, 2]).astype(np.int64)
            h, w = depth.shape
            inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            if not inside.any():
                continue
            d = np.zeros(len(pts), np.float32)
            d[inside] = depth[v[inside], u[inside]]
            valid = inside & (d > 0)
            seen += valid
            through += valid & (d > z + tol)
        counted = seen > 0
        if not counted.any():
            return 0.0, 0
        flagged = (through >= 2) | ((through >= 1) & (seen == 1))
        return float(flagged[counted].mean()), int(counted.sum())


class SceneContext:
    """Map-level facts the verification of one placement needs (see the module docstring)."""

    def __init__(self, objects, voxel: float, views: Views | None = None):
        self.voxel = float(voxel)
        self.views = views
        usable = [o for o in objects if o.usable and len(o.points)]
        floor_objs = [o for o in usable if o.class_name.strip().lower() in FLOOR_CLASSES]
        others = [o for o in usable if o not in floor_objs]
        self.floor: Floor | None = None
        if floor_objs:
            other_pts = np.concatenate([o.points for o in others if not o.is_background] or [np.zeros((0, 3))])
            self.floor = fit_floor(np.concatenate([o.points for o in floor_objs]), other_pts)
        # solid objects: collisions
        solid = [o for o in usable if not o.is_background]
        self.solid_owners = np.concatenate([np.full(len(o.points), o.index) for o in solid]) if solid else np.zeros(0, int)
        self.solid_tree = cKDTree(np.concatenate([o.points for o in solid])) if solid else None
        # every object: what a split segment's rest may belong to
        self.all_owners = np.concatenate([np.full(len(o.points), o.index) for o in usable]) if usable else np.zeros(0, int)
        self.all_tree = cKDTree(np.concatenate([o.points for o in usable])) if usable else None
        # support surfaces: the floor, and horizontal surfaces of every other object
        self.support_tree, self.support_owners = None, np.zeros(0, int)
        self._footprint = None
        if self.floor is not None:
            fl = np.concatenate([o.points for o in floor_objs])
            fl = fl[np.abs(fl @ self.floor.up - self.floor.height) <= max(0.05, 3.0 * self.floor.noise)]
            if len(fl):
                e1, e2 = plane_basis(self.floor.up)
                uv = np.stack([fl @ e1, fl @ e2], axis=1)
                self._footprint = (e1, e2, uv.min(axis=0), uv.max(axis=0))
            pts, own = [], []
            radius = max(3.0 * self.voxel, 0.03)
            for o in usable:
                mask = np.ones(len(o.points), bool) if o in floor_objs else \
                    horizontal_mask(o.points, self.floor.up, radius)
                pts.append(o.points[mask])
                own.append(np.full(int(mask.sum()), o.index))
            allpts = np.concatenate(pts)
            if len(allpts):
                self.support_tree, self.support_owners = cKDTree(allpts), np.concatenate(own)

    # -- measurements -------------------------------------------------------------------
    @property
    def up(self) -> np.ndarray | None:
        return None if self.floor is None else self.floor.up

    def support(self, placed: np.ndarray, own, contact: float, band: float) -> float | None:
        """Fraction of the placed model's lowest band (`band` thick) that rests within `contact`
        of a support surface of another object (`own`: the candidate's own object index, or the
        indices of a group), or on the fitted floor plane inside the floor's footprint: nobody
        sees the floor under a bed or a desk, but the plane goes on under it. None when the map
        has no floor."""
        if self.floor is None or not len(placed):
            return None
        own_ix = np.atleast_1d(np.asarray(sorted(own) if isinstance(own, (set, frozenset)) else own, dtype=int))
        h = placed @ self.floor.up
        bottom = placed[h <= h.min() + band]
        ok_any = self.on_floor_plane(bottom, contact)
        if self.support_tree is not None:
            dist, idx = self.support_tree.query(bottom, k=4, distance_upper_bound=contact)
            dist, idx = dist.reshape(len(bottom), -1), idx.reshape(len(bottom), -1)
            ok = np.isfinite(dist)
            owners = self.support_owners[np.where(ok, idx, 0)]
            ok_any |= (ok & ~np.isin(owners, own_ix)).any(axis=1)
        return float(ok_any.mean())

    def on_floor_plane(self, points: np.ndarray, contact: float) -> np.ndarray:
        """Per point: within `contact` (plus the floor's noise) of the floor plane, inside the
        floor's footprint (its observed extent in the plane, grown by 0.5 m)."""
        if self.floor is None or self._footprint is None or not len(points):
            return np.zeros(len(points), bool)
        near = np.abs(points @ self.floor.up - self.floor.height) <= contact + 3.0 * self.floor.noise
        e1, e2, lo, hi = self._footprint
        uv = np.stack([points @ e1, points @ e2], axis=1)
        inside = np.all((uv >= lo - 0.5) & (uv <= hi + 0.5), axis=1)
        return near & inside

    def elsewhere(self, points: np.ndarray, own_index: int, dist: float) -> np.ndarray:
        """Per point: on the floor (within a band above its plane) or within `dist` of another
        map object's points: the part of a segment that belongs to something else."""
        out = np.zeros(len(points), bool)
        if not len(points):
            return out
        if self.floor is not None:
            band = max(2.0 * self.voxel, 0.02) + 3.0 * self.floor.noise
            out |= (points @ self.floor.up - self.floor.height) <= band
        if self.all_tree is not None:
            k = min(4, len(self.all_owners))
            d, idx = self.all_tree.query(points, k=k, distance_upper_bound=dist)
            d, idx = d.reshape(len(points), k), idx.reshape(len(points), k)
            valid = np.isfinite(d)
            own = self.all_owners[np.where(valid, idx, 0)]
            out |= (valid & (own != own_index)).any(axis=1)
        return out

    def below_floor(self, placed: np.ndarray, tol: float) -> float | None:
        """Fraction of the placed model deeper than `tol` under the floor plane."""
        if self.floor is None or not len(placed):
            return None
        depth = self.floor.height - placed @ self.floor.up
        return float((depth > tol + 3.0 * self.floor.noise).mean())

    def collisions(self, placed: np.ndarray, exempt: set[int], dist: float) -> tuple[float, list[int]]:
        """(fraction of the placed model within `dist` of another solid object, those objects)."""
        if self.solid_tree is None or not len(placed):
            return 0.0, []
        k = min(8, len(self.solid_owners))
        d, idx = self.solid_tree.query(placed, k=k, distance_upper_bound=dist)
        d, idx = d.reshape(len(placed), k), idx.reshape(len(placed), k)
        valid = np.isfinite(d)
        own = self.solid_owners[np.where(valid, idx, 0)]
        foreign = valid & ~np.isin(own, np.array(sorted(exempt), dtype=int))
        hit = foreign.any(axis=1)
        return float(hit.mean()), sorted({int(x) for x in own[foreign]})

    def free_space(self, placed: np.ndarray, tol: float, max_points: int = 1500) -> float | None:
        """Fraction of the placed model in space a camera saw through; None without views."""
        if self.views is None or not len(placed):
            return None
        pts = placed
        if len(pts) > max_points:
            pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
        frac, n = self.views.seen_through(pts, tol)
        return frac if n else None
