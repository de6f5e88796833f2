"""Grid subsampling and radius neighbours for stacked point clouds (numpy + scipy).

Two clouds are processed as one stacked array with `lengths`, the layout KPConv
networks expect. Neighbour lists are padded with the *shadow index* (the total
number of support points) and sorted by distance, so column 0 is the nearest
support point (used by nearest upsampling).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def grid_subsample(points: np.ndarray, dl: float) -> np.ndarray:
    """Barycentre of the points in each cell of a `dl` grid anchored at the cloud's minimum."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros((0, 3))
    cells = np.floor((points - points.min(axis=0)) / dl).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def batch_grid_subsample(points: np.ndarray, lengths, dl: float) -> tuple[np.ndarray, np.ndarray]:
    out, out_len, start = [], [], 0
    for n in lengths:
        sub = grid_subsample(points[start:start + n], dl)
        out.append(sub)
        out_len.append(len(sub))
        start += n
    return np.concatenate(out, axis=0), np.asarray(out_len, dtype=np.int64)


def batch_radius_neighbors(queries: np.ndarray, supports: np.ndarray, q_lengths, s_lengths,
                           radius: float, max_neighbors: int) -> np.ndarray:
    """(Nq, max_neighbors) indices into the stacked supports, nearest first, padded with len(supports)."""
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


def cloud_pyramid(points: np.ndarray, num_layers: int, first_dl: float, conv_radius: float,
                  neighbor_limits) -> dict:
    """KPConv inputs of one cloud, already grid-subsampled at `first_dl`.

    Layer l has radius first_dl * conv_radius * 2**l; layer l+1 is the grid
    subsampling of layer l at 2 * first_dl * 2**l. pools[l] index layer-l points
    around layer-(l+1) points; upsamples[l] index layer-(l+1) points around
    layer-l points (twice the radius). Indices are local, padding = len(supports).
    """
    points = np.asarray(points, dtype=np.float64)
    r = first_dl * conv_radius
    out = {"points": [], "neighbors": [], "pools": [], "upsamples": []}
    for layer in range(num_layers):
        limit = int(neighbor_limits[min(layer, len(neighbor_limits) - 1)])
        n = [len(points)]
        out["points"].append(points)
        out["neighbors"].append(batch_radius_neighbors(points, points, n, n, r, limit))
        if layer < num_layers - 1:
            pool = grid_subsample(points, 2 * r / conv_radius)
            out["pools"].append(batch_radius_neighbors(pool, points, [len(pool)], n, r, limit))
            out["upsamples"].append(batch_radius_neighbors(points, pool, n, [len(pool)], 2 * r, limit))
            points = pool
        r *= 2
    return out


def _shift(idx: np.ndarray, n_own: int, offset: int, total: int) -> np.ndarray:
    return np.where(idx >= n_own, total, idx + offset)


def stack_pyramids(a: dict, b: dict) -> dict:
    """The stacked layout of two single-cloud pyramids (a first), indices moved to the stack."""
    out = {"points": [], "neighbors": [], "pools": [], "upsamples": [], "lengths": []}
    L = len(a["points"])
    for l in range(L):
        na, nb = len(a["points"][l]), len(b["points"][l])
        out["points"].append(np.concatenate([a["points"][l], b["points"][l]], axis=0))
        out["lengths"].append(np.asarray([na, nb], dtype=np.int64))
        out["neighbors"].append(np.concatenate([_shift(a["neighbors"][l], na, 0, na + nb),
                                                _shift(b["neighbors"][l], nb, na, na + nb)], axis=0))
        if l < L - 1:
            ma, mb = len(a["points"][l + 1]), len(b["points"][l + 1])
            out["pools"].append(np.concatenate([_shift(a["pools"][l], na, 0, na + nb),
                                                _shift(b["pools"][l], nb, na, na + nb)], axis=0))
            out["upsamples"].append(np.concatenate([_shift(a["upsamples"][l], ma, 0, ma + mb),
                                                    _shift(b["upsamples"][l], mb, ma, ma + mb)], axis=0))
        else:
            out["pools"].append(np.zeros((0, 1), dtype=np.int64))
            out["upsamples"].append(np.zeros((0, 1), dtype=np.int64))
    return out


def build_pyramid(src: np.ndarray, tgt: np.ndarray, num_layers: int, first_dl: float, conv_radius: float,
                  neighbor_limits) -> dict:
    """Stacked KPConv inputs of the pair (src first)."""
    args = (num_layers, first_dl, conv_radius, neighbor_limits)
    return stack_pyramids(cloud_pyramid(src, *args), cloud_pyramid(tgt, *args))


def to_torch_batch(pyramid: dict, device="cpu") -> dict:
    """The pyramid as torch tensors plus the all-ones input feature (in_feats_dim = 1)."""
    import torch

    batch = {k: [torch.as_tensor(v, device=device) for v in pyramid[k]] for k in ("neighbors", "pools", "upsamples")}
    batch["points"] = [torch.as_tensor(p, dtype=torch.float32, device=device) for p in pyramid["points"]]
    batch["lengths"] = [torch.as_tensor(v) for v in pyramid["lengths"]]
    batch["features"] = torch.ones((len(pyramid["points"][0]), 1), dtype=torch.float32, device=device)
    return batch
