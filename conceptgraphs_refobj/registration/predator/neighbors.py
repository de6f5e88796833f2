"""Grid subsampling and radius neighbours for stacked point clouds (numpy + scipy).

Two clouds are processed as one stacked array with `lengths`, the layout KPConv
networks expect. Neighbour lists are padded with the *shadow index* (the total
number of support points) and sorted by distance, so column 0 is the nearest
support point (used by nearest upsampling).

Two styles:

* ``"ours"`` (what the shipped model was trained with): grid cells anchored at the cloud's
  minimum, float64 arithmetic, every neighbour list padded to the fixed limit;
* ``"official"`` (the conventions of the official PREDATOR / KPConv preprocessing, so that
  official checkpoints see what they were trained on): cells anchored at
  ``floor(min / dl) * dl``, float32 arithmetic for cells, barycentres and squared distances,
  a neighbour is strictly inside the radius, ties at equal distance kept in index order,
  and the lists padded only up to the largest neighbourhood found (at most the limit), which
  matters for strided max pooling (a padded column is a zero feature).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


STYLES = ("ours", "official")


def _check_style(style: str) -> None:
    if style not in STYLES:
        raise ValueError(f"unknown neighbour style '{style}' ({', '.join(STYLES)})")


def grid_subsample(points: np.ndarray, dl: float, style: str = "ours") -> np.ndarray:
    """Barycentre of the points in each cell of a `dl` grid.

    ours: cells anchored at the cloud's minimum (float64). official: anchored at
    floor(min / dl) * dl, computed in float32 (returns float32 points)."""
    _check_style(style)
    if style == "official":
        return _grid_subsample_official(points, dl)
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros((0, 3))
    cells = np.floor((points - points.min(axis=0)) / dl).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def _grid_subsample_official(points: np.ndarray, dl: float) -> np.ndarray:
    p = np.asarray(points, dtype=np.float32)
    if len(p) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    f = np.float32(dl)
    origin = (np.floor(p.min(axis=0) * (np.float32(1.0) / f)) * f).astype(np.float32)
    cells = np.floor((p - origin) / f).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3), dtype=np.float32)
    np.add.at(sums, inverse, p)           # float32, in input order
    return (sums * (np.float32(1.0) / counts.astype(np.float32))[:, None]).astype(np.float32)


def batch_radius_neighbors(queries: np.ndarray, supports: np.ndarray, q_lengths, s_lengths,
                           radius: float, max_neighbors: int, style: str = "ours") -> np.ndarray:
    """(Nq, width) indices into the stacked supports, nearest first, padded with len(supports).

    ours: width = max_neighbors. official: width = the largest neighbourhood found, at most
    max_neighbors (see the module docstring for the distance rule)."""
    _check_style(style)
    if style == "official":
        return _radius_neighbors_official(queries, supports, q_lengths, s_lengths, radius, max_neighbors)
    total = int(sum(s_lengths))
    out = np.full((int(sum(q_lengths)), max_neighbors), total, dtype=np.int64)
    q0 = s0 = 0
    for nq, ns in zip(q_lengths, s_lengths):
        nq, ns = int(nq), int(ns)
        if nq and ns:
            k = min(max_neighbors, ns)
            dist, idx = cKDTree(supports[s0:s0 + ns]).query(queries[q0:q0 + nq], k=k, distance_upper_bound=radius)
            if k == 1:
                dist, idx = dist[:, None], idx[:, None]
            ok = np.isfinite(dist)
            block = np.where(ok, idx + s0, total)
            out[q0:q0 + nq, :k] = block
        q0 += nq
        s0 += ns
    return out


def _sq_dist32(q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """float32 squared distances summed x, y, z in that order (as a float32 k-d tree does)."""
    d = (q - s).astype(np.float32)
    d2 = d * d
    return (d2[..., 0] + d2[..., 1]) + d2[..., 2]


def _radius_neighbors_official(queries, supports, q_lengths, s_lengths, radius, max_neighbors) -> np.ndarray:
    total = int(sum(s_lengths))
    r = np.float32(radius)
    r2 = r * r
    rows, counts = [], []
    q0 = s0 = 0
    for nq, ns in zip(q_lengths, s_lengths):
        nq, ns = int(nq), int(ns)
        q = np.asarray(queries[q0:q0 + nq], dtype=np.float32)
        sp = np.asarray(supports[s0:s0 + ns], dtype=np.float32)
        if nq and ns:
            # candidates from a float64 search a little wider than the radius, then the float32 rule
            cand = cKDTree(sp.astype(np.float64)).query_ball_point(q.astype(np.float64), float(r) * (1 + 1e-5) + 1e-9)
            lens = np.fromiter((len(c) for c in cand), dtype=np.int64, count=nq)
            flat = np.fromiter((j for c in cand for j in c), dtype=np.int64, count=int(lens.sum()))
            qi = np.repeat(np.arange(nq), lens)
            d2 = _sq_dist32(q[qi], sp[flat])
            keep = d2 < r2
            qi, flat, d2 = qi[keep], flat[keep], d2[keep]
            order = np.lexsort((flat, d2, qi))            # by query, then distance, then index
            qi, flat = qi[order], flat[order]
            n_per = np.bincount(qi, minlength=nq)
            start = np.concatenate([[0], np.cumsum(n_per)[:-1]])
            rank = np.arange(len(qi)) - start[qi]
            rows.append((qi, rank, flat + s0, nq))
            counts.append(int(n_per.max()) if nq else 0)
        else:
            rows.append((np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), nq))
        q0 += nq
        s0 += ns
    width = max(1, min(int(max_neighbors), max(counts, default=0)))
    out = np.full((int(sum(int(n) for n in q_lengths)), width), total, dtype=np.int64)
    base = 0
    for qi, rank, idx, nq in rows:
        ok = rank < width
        out[base + qi[ok], rank[ok]] = idx[ok]
        base += nq
    return out


def histogram_size(deform_radius: float = 5.0) -> int:
    """Bins of the official neighbourhood-size histogram: ceil(4/3 pi (deform_radius + 1)^3)."""
    return int(np.ceil(4 / 3 * np.pi * (deform_radius + 1) ** 3))


def neighbor_histogram(pyramid: dict, hist_n: int | None = None) -> np.ndarray:
    """(levels, hist_n) histogram of the neighbourhood sizes of a single-cloud pyramid built
    with uncapped lists (sizes >= hist_n are dropped, as in the official calibration)."""
    hist_n = histogram_size() if hist_n is None else int(hist_n)
    out = np.zeros((len(pyramid["neighbors"]), hist_n), dtype=np.int64)
    for level, nb in enumerate(pyramid["neighbors"]):
        counts = (nb < len(pyramid["points"][level])).sum(axis=1)
        out[level] = np.bincount(counts, minlength=hist_n)[:hist_n]
    return out


def limits_from_histogram(hist: np.ndarray, keep_ratio: float = 0.8) -> list[int]:
    """The official rule: per level, the number of bins whose cumulative count stays below
    `keep_ratio` of the total."""
    cumsum = np.cumsum(np.asarray(hist).T, axis=0)
    return [int(v) for v in np.sum(cumsum < keep_ratio * cumsum[-1, :], axis=0)]


def truncate_pyramid(pyramid: dict, limits) -> dict:
    """A single-cloud pyramid with every list cut to its level's limit (official: the full,
    sorted list cut to the limit, so the width is min(largest neighbourhood, limit))."""
    out = dict(pyramid)
    for key in ("neighbors", "pools", "upsamples"):
        out[key] = [nb[:, :int(limits[min(l, len(limits) - 1)])] for l, nb in enumerate(pyramid[key])]
    return out


UNCAPPED = 10**9


def cloud_pyramid(points: np.ndarray, num_layers: int, first_dl: float, conv_radius: float,
                  neighbor_limits, style: str = "ours") -> dict:
    """KPConv inputs of one cloud, already grid-subsampled at `first_dl`.

    Layer l has radius first_dl * conv_radius * 2**l; layer l+1 is the grid
    subsampling of layer l at 2 * first_dl * 2**l. pools[l] index layer-l points
    around layer-(l+1) points; upsamples[l] index layer-(l+1) points around
    layer-l points (twice the radius). Indices are local, padding = len(supports).
    `neighbors_only`: skip pools and upsamples (for calibration).
    """
    _check_style(style)
    points = np.asarray(points, dtype=np.float32 if style == "official" else np.float64)
    r = first_dl * conv_radius
    out = {"points": [], "neighbors": [], "pools": [], "upsamples": []}
    for layer in range(num_layers):
        limit = int(neighbor_limits[min(layer, len(neighbor_limits) - 1)])
        n = [len(points)]
        out["points"].append(points)
        out["neighbors"].append(batch_radius_neighbors(points, points, n, n, r, limit, style))
        if layer < num_layers - 1:
            pool = grid_subsample(points, 2 * r / conv_radius, style)
            out["pools"].append(batch_radius_neighbors(pool, points, [len(pool)], n, r, limit, style))
            out["upsamples"].append(batch_radius_neighbors(points, pool, n, [len(pool)], 2 * r, limit, style))
            points = pool
        r *= 2
    return out


def _shift(idx: np.ndarray, n_own: int, offset: int, total: int, width: int) -> np.ndarray:
    moved = np.where(idx >= n_own, total, idx + offset)
    if moved.shape[1] < width:   # pad a narrower list (official style widths differ per cloud)
        moved = np.concatenate([moved, np.full((len(moved), width - moved.shape[1]), total, moved.dtype)], axis=1)
    return moved


def _pair(a: np.ndarray, b: np.ndarray, na: int, nb: int) -> np.ndarray:
    w = max(a.shape[1], b.shape[1])
    return np.concatenate([_shift(a, na, 0, na + nb, w), _shift(b, nb, na, na + nb, w)], axis=0)


def stack_pyramids(a: dict, b: dict) -> dict:
    """The stacked layout of two single-cloud pyramids (a first), indices moved to the stack."""
    out = {"points": [], "neighbors": [], "pools": [], "upsamples": [], "lengths": []}
    L = len(a["points"])
    for l in range(L):
        na, nb = len(a["points"][l]), len(b["points"][l])
        out["points"].append(np.concatenate([a["points"][l], b["points"][l]], axis=0))
        out["lengths"].append(np.asarray([na, nb], dtype=np.int64))
        out["neighbors"].append(_pair(a["neighbors"][l], b["neighbors"][l], na, nb))
        if l < L - 1:
            ma, mb = len(a["points"][l + 1]), len(b["points"][l + 1])
            out["pools"].append(_pair(a["pools"][l], b["pools"][l], na, nb))
            out["upsamples"].append(_pair(a["upsamples"][l], b["upsamples"][l], ma, mb))
        else:
            out["pools"].append(np.zeros((0, 1), dtype=np.int64))
            out["upsamples"].append(np.zeros((0, 1), dtype=np.int64))
    return out


def build_pyramid(src: np.ndarray, tgt: np.ndarray, num_layers: int, first_dl: float, conv_radius: float,
                  neighbor_limits, style: str = "ours") -> dict:
    """Stacked KPConv inputs of the pair (src first)."""
    args = (num_layers, first_dl, conv_radius, neighbor_limits, style)
    return stack_pyramids(cloud_pyramid(src, *args), cloud_pyramid(tgt, *args))


def to_torch_batch(pyramid: dict, device="cpu") -> dict:
    """The pyramid as torch tensors plus the all-ones input feature (in_feats_dim = 1)."""
    import torch

    batch = {k: [torch.as_tensor(v, device=device) for v in pyramid[k]] for k in ("neighbors", "pools", "upsamples")}
    batch["points"] = [torch.as_tensor(p, dtype=torch.float32, device=device) for p in pyramid["points"]]
    batch["lengths"] = [torch.as_tensor(v) for v in pyramid["lengths"]]
    batch["features"] = torch.ones((len(pyramid["points"][0]), 1), dtype=torch.float32, device=device)
    return batch
