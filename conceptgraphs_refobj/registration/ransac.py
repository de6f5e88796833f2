"""Correspondence RANSAC in numpy: deterministic for a given seed.

Open3D's RANSAC (`registration_ransac_based_on_feature_matching` / `..._correspondence`)
draws its samples from one global generator shared by its OpenMP threads, so which thread
draws which sample depends on timing and the same seed can give a different pose from run to
run. Here the samples come from one seeded `numpy.random.Generator`, in batches, so a seed
always gives the same transform. The recipe is Open3D's (and the PREDATOR demo's):

1. draw 3 correspondences; keep the triplet when every edge length agrees between the two
   sides within `edge_similarity` (Open3D's `CorrespondenceCheckerBasedOnEdgeLength`);
2. estimate the rigid transform (Kabsch); keep it when the three points land within
   `distance` of their partners (`CorrespondenceCheckerBasedOnDistance`);
3. score it as Open3D does, by the fraction of source points that land within `distance` of
   the target cloud (on a distance field, for thousands of hypotheses at once);
4. stop after `max_iteration` samples, or earlier once `confidence` is reached for the
   best hypothesis's share of consistent correspondences (the textbook RANSAC rule; Open3D
   computes it from the fitness but only applies it after its sampling loop, so it always
   draws `max_iteration` samples). The number of samples is updated after every batch.

The best few hypotheses are finally re-scored exactly (nearest neighbours, then RMSE).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class RansacResult:
    transformation: np.ndarray   # T_target_source
    fitness: float               # fraction of source points within `distance` of the target
    inlier_rmse: float
    correspondence_inliers: int
    iterations: int


def kabsch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Batched rigid transforms taking P (B, k, 3) onto Q (B, k, 3): (B, 4, 4)."""
    cp, cq = P.mean(axis=1, keepdims=True), Q.mean(axis=1, keepdims=True)
    H = np.einsum("bki,bkj->bij", P - cp, Q - cq)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", Vt.transpose(0, 2, 1), U.transpose(0, 2, 1))))
    D = np.tile(np.eye(3), (len(P), 1, 1))
    D[:, 2, 2] = d
    R = np.einsum("bij,bjk,bkl->bil", Vt.transpose(0, 2, 1), D, U.transpose(0, 2, 1))
    T = np.tile(np.eye(4), (len(P), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cq[:, 0] - np.einsum("bij,bj->bi", R, cp[:, 0])
    return T


class _DistanceField:
    """Distance to the target cloud on a grid of cells `distance / 4` wide (exact Euclidean
    distance transform of the occupied cells), so thousands of hypotheses are scored at once:
    a transformed source point is an inlier when the field there is within `distance`
    (Open3D's `fitness`, to a quarter of the inlier distance)."""

    def __init__(self, target: np.ndarray, distance: float, max_cells: int = 8_000_000):
        from scipy.ndimage import distance_transform_edt

        cell = max(distance / 4.0, 1e-6)
        lo, hi = target.min(axis=0) - 2 * distance, target.max(axis=0) + 2 * distance
        while np.prod(np.ceil((hi - lo) / cell) + 1) > max_cells:
            cell *= 1.25
        self.lo, self.cell, self.distance = lo, cell, float(distance)
        self.shape = tuple((np.ceil((hi - lo) / cell) + 1).astype(int))
        empty = np.ones(self.shape, bool)
        ijk = np.floor((target - lo) / cell).astype(int)
        empty[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = False
        # cell centres to the nearest occupied cell centre; a point sits within half a cell
        self.inlier = distance_transform_edt(empty) * cell <= distance

    def fitness(self, moved: np.ndarray) -> np.ndarray:
        """(B, n, 3) transformed source points -> (B,) fraction within `distance` of the target."""
        ijk = np.floor((moved - self.lo) / self.cell).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < np.asarray(self.shape)), axis=2)
        ijk = np.where(inside[..., None], ijk, 0)
        hit = self.inlier[ijk[..., 0], ijk[..., 1], ijk[..., 2]] & inside
        return hit.mean(axis=1)


class Target:
    """The target side of RANSAC, prepared once and reused by every attempt against it: its
    points, a KD-tree over them, its distance field at `distance`, and (optionally) a KD-tree
    over its features."""

    def __init__(self, points: np.ndarray, distance: float, features: np.ndarray | None = None):
        self.points = np.asarray(points, dtype=np.float64)
        self.distance = float(distance)
        self.tree = cKDTree(self.points)
        self.field = _DistanceField(self.points, self.distance) if len(self.points) and self.distance > 0 else None
        self.features = None if features is None else np.asarray(features, dtype=np.float64)
        self.feature_tree = None if features is None or not len(features) else cKDTree(self.features)

    def correspondences(self, source_features: np.ndarray, mutual: bool = False) -> np.ndarray:
        """(n, 2) source -> target nearest neighbours in feature space (features as rows)."""
        fs = np.asarray(source_features, dtype=np.float64)
        if self.feature_tree is None or not len(fs):
            return np.zeros((0, 2), np.int64)
        _, nn = self.feature_tree.query(fs, k=1)
        corr = np.stack([np.arange(len(fs)), nn], axis=1).astype(np.int64)
        if mutual:
            _, back = cKDTree(fs).query(self.features, k=1)
            corr = corr[back[corr[:, 1]] == corr[:, 0]]
        return corr


def _prepare(source, target, corr, distance):
    if not isinstance(target, Target) or abs(target.distance - distance) > 1e-12:
        target = Target(np.asarray(target.points if isinstance(target, Target) else target), distance)
    return (np.asarray(source, dtype=np.float64), target,
            np.asarray(corr, dtype=np.int64).reshape(-1, 2))


def ransac(source: np.ndarray, target, corr: np.ndarray, distance: float, seed: int,
           max_iteration: int = 30000, confidence: float = 0.999, edge_similarity: float = 0.9,
           batch: int = 4000, rescore: int = 10) -> RansacResult:
    """Best rigid T_target_source from correspondences `corr` (n, 2: source index, target index).

    `target`: points, or a `Target` prepared at this `distance` (reused across attempts)."""
    src, target, corr = _prepare(source, target, corr, distance)

    def propose(ps, pt):
        """Triplets whose edge lengths agree, by Kabsch: (T, kept rows)."""
        es = np.linalg.norm(ps[:, [0, 1, 2]] - ps[:, [1, 2, 0]], axis=2)
        et = np.linalg.norm(pt[:, [0, 1, 2]] - pt[:, [1, 2, 0]], axis=2)
        lo, hi = np.minimum(es, et), np.maximum(es, et)
        ok = np.all(lo >= edge_similarity * hi, axis=1) & np.all(hi > 1e-9, axis=1)
        sel = np.flatnonzero(ok)
        return (kabsch(ps[sel], pt[sel]) if len(sel) else None), sel

    return _search(src, target, corr, distance, seed, 3, propose, max_iteration, confidence, batch, rescore)


def _search(src: np.ndarray, target: Target, corr: np.ndarray, distance: float, seed: int, k: int, propose,
            max_iteration: int, confidence: float, batch: int, rescore: int) -> RansacResult:
    """The sampling loop shared by the 6-DoF (`ransac`, triplets) and the 4-DoF
    (`gravity.ransac_upright`, pairs) solvers: `k` correspondences per sample;
    `propose(ps, pt)` turns a batch of samples (b, k, 3) into hypotheses (T, rows kept)."""
    tgt = target.points
    n = len(corr)
    if n < k or not len(src) or not len(tgt):
        return RansacResult(np.eye(4), 0.0, float("inf"), 0, 0)
    rng = np.random.default_rng(int(seed))
    cs, ct = src[corr[:, 0]], tgt[corr[:, 1]]
    occ = target.field
    best: list[tuple] = []        # (fitness, sample number, T), best first
    needed, done = int(max_iteration), 0
    log_miss = np.log(max(1e-12, 1.0 - confidence))
    while done < min(needed, max_iteration):
        b = int(min(batch, max_iteration - done))
        idx = rng.integers(0, n, size=(b, k))
        ps, pt = cs[idx], ct[idx]
        first = done
        done += b
        T, sel = propose(ps, pt)
        if not len(sel):
            continue
        moved = np.einsum("bij,bkj->bki", T[:, :3, :3], ps[sel]) + T[:, None, :3, 3]
        close = np.all(np.linalg.norm(moved - pt[sel], axis=2) <= distance, axis=1)
        if not close.any():
            continue
        T, sel = T[close], sel[close]
        for start in range(0, len(T), 256):          # chunks: memory
            Tc = T[start:start + 256]
            fit = occ.fitness(np.einsum("bij,kj->bki", Tc[:, :3, :3], src) + Tc[:, None, :3, 3])
            for j in np.argsort(-fit, kind="stable")[:rescore]:
                best.append((float(fit[j]), first + int(sel[start + j]), Tc[j]))
        best.sort(key=lambda h: (-h[0], h[1]))
        best = best[:rescore]
        # the stopping rule needs the chance that a sample is all inliers: the best
        # hypothesis's share of consistent *correspondences* (not its fitness, which is
        # high for any pose that lays a partial view onto the model)
        Tb = best[0][2]
        w = float((np.linalg.norm(cs @ Tb[:3, :3].T + Tb[:3, 3] - ct, axis=1) <= distance).mean())
        if w > 0:
            p = w ** k
            needed = int(np.ceil(log_miss / np.log(1.0 - p))) if p < 1.0 else 0
    if not best:
        return RansacResult(np.eye(4), 0.0, float("inf"), 0, done)
    tree = target.tree
    scored = []
    for _, order, T in best:
        moved = src @ T[:3, :3].T + T[:3, 3]
        d, _ = tree.query(moved, k=1, distance_upper_bound=distance)
        inl = np.isfinite(d)
        fit = float(inl.mean())
        rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
        scored.append((fit, -rmse, -order, T))
    fit, neg_rmse, _, T = max(scored, key=lambda s: (s[0], s[1], s[2]))
    moved = cs @ T[:3, :3].T + T[:3, 3]
    inliers = int((np.linalg.norm(moved - ct, axis=1) <= distance).sum())
    return RansacResult(np.asarray(T), fit, -neg_rmse, inliers, done)

