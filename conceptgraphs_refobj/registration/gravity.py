"""Gravity-aware registration: 4 degrees of freedom (yaw about the vertical, translation).

When the vertical is known on both sides (the map's floor gives the map's up, the reference
declares `up` in refs.yaml), a placement of standing furniture has 4 unknowns, not 6. Both clouds
are expressed with their up along +z (`levelling`); then

* a **minimal sample is two correspondences**: the yaw is the angle between the horizontal
  parts of the two difference vectors (source pair, target pair), the translation the mean of
  what is left; a sample is kept when its horizontal lengths agree within `edge_similarity`
  and are at least `distance` long (a shorter one fixes no yaw), and when both points land
  within `distance` of their partners;
* hypotheses are scored exactly as the 6-DoF RANSAC scores its own (`ransac._search`: the
  target's distance field, the same stopping rule with two points per sample instead of three,
  the same exact rescoring of the best few), deterministic for a seed.

The transform returned maps the source's up exactly onto the target's up. The ICP that follows
keeps it so (`geometry.point_to_plane_icp(..., up=)`). `ransac_upright` refuses to run without
both axes (ValueError naming the missing one).
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotation_between, unit_vector
from .ransac import RansacResult, _prepare, _search

Z = np.array([0.0, 0.0, 1.0])


def levelling(up) -> np.ndarray:
    """The smallest rotation taking the unit vector `up` onto +z."""
    return rotation_between(unit_vector(up, "up"), Z)


def make_upright(T: np.ndarray, up_source, up_target, about: np.ndarray | None = None) -> np.ndarray:
    """T (target <- source) turned by the smallest rotation that maps the source's up onto the
    target's, about the image of `about` (a source point, e.g. its centroid; default the
    origin) so that point stays where T put it."""
    T = np.asarray(T, dtype=np.float64)
    u_s, u_t = unit_vector(up_source, "up_source"), unit_vector(up_target, "up_target")
    fix = rotation_between(T[:3, :3] @ u_s, u_t)
    c = T[:3, :3] @ (np.zeros(3) if about is None else np.asarray(about, float)) + T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = fix @ T[:3, :3]
    out[:3, 3] = c - fix @ (c - T[:3, 3])
    return out


def yaw_transforms(ps: np.ndarray, pt: np.ndarray) -> np.ndarray:
    """Batched upright transforms from 2-point samples of *levelled* clouds: ps, pt (B, 2, 3)
    -> (B, 4, 4), the yaw from the horizontal difference vectors, the translation the mean
    residual of the two points."""
    ds, dt = ps[:, 1] - ps[:, 0], pt[:, 1] - pt[:, 0]
    cross = ds[:, 0] * dt[:, 1] - ds[:, 1] * dt[:, 0]
    dot = ds[:, 0] * dt[:, 0] + ds[:, 1] * dt[:, 1]
    yaw = np.arctan2(cross, dot)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.tile(np.eye(4), (len(ps), 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    moved = np.einsum("bij,bkj->bki", T[:, :3, :3], ps)
    T[:, :3, 3] = (pt - moved).mean(axis=1)
    return T


def ransac_upright(source: np.ndarray, target, corr: np.ndarray, distance: float, seed: int, up_source,
                   up_target, max_iteration: int = 30000, confidence: float = 0.999,
                   edge_similarity: float = 0.9, batch: int = 4000, rescore: int = 10) -> RansacResult:
    """Best upright T_target_source (T maps `up_source` onto `up_target`) from correspondences
    `corr` (n, 2: source index, target index), by 2-point samples. `target`: points or a
    prepared `ransac.Target`, as for `ransac.ransac`."""
    if up_source is None or up_target is None:
        missing = " and ".join(n for n, v in (("up_source", up_source), ("up_target", up_target)) if v is None)
        raise ValueError(f"4-DoF RANSAC needs both up axes: {missing} missing")
    L_s, L_t = levelling(up_source), levelling(up_target)
    src, target, corr = _prepare(source, target, corr, distance)

    def propose(ps, pt):
        ls, lt = ps @ L_s.T, pt @ L_t.T                     # levelled: up along +z on both sides
        hs = np.linalg.norm((ls[:, 1] - ls[:, 0])[:, :2], axis=1)
        ht = np.linalg.norm((lt[:, 1] - lt[:, 0])[:, :2], axis=1)
        lo, hi = np.minimum(hs, ht), np.maximum(hs, ht)
        sel = np.flatnonzero((lo >= edge_similarity * hi) & (lo >= distance))
        if not len(sel):
            return None, sel
        Y = yaw_transforms(ls[sel], lt[sel])
        T = Y.copy()                                        # back to the clouds' own frames
        T[:, :3, :3] = np.einsum("ij,bjk,kl->bil", L_t.T, Y[:, :3, :3], L_s)
        T[:, :3, 3] = Y[:, :3, 3] @ L_t
        return T, sel

    return _search(src, target, corr, distance, seed, 2, propose, max_iteration, confidence, batch, rescore)
