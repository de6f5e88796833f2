"""Mean per-object IoU, global IoU, unmatched GT objects and orphan segments (paper sec. 5.1).

Both ground truth and prediction are voxelised at one `voxel_size`; an instance
is its set of occupied voxels. GT objects and predicted segments are associated
one to one by the Hungarian algorithm on IoU (pairs with IoU 0 are no match).

* mIoU: mean over GT objects of the IoU with the associated segment (0 if none).
* gIoU: |union over matched pairs of (GT_i ∩ Pred_j)| / |(∪ GT) ∪ (∪ Pred)|.
* unmatched: GT objects with no associated segment.
* orphans: predicted segments associated with no GT object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.optimize import linear_sum_assignment


@dataclass
class EvalResult:
    miou: float
    giou: float
    unmatched: int
    orphans: int
    n_gt: int
    n_pred: int
    voxel_size: float
    per_object: list[dict] = field(default_factory=list)
    iou: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {"miou": self.miou, "giou": self.giou, "unmatched": self.unmatched, "orphans": self.orphans,
                "n_gt": self.n_gt, "n_pred": self.n_pred, "voxel_size": self.voxel_size,
                "per_object": self.per_object}


def _voxel_ids(groups: list[np.ndarray], voxel: float):
    """Integer voxel coordinates of every group, as rows into one shared table of occupied voxels."""
    coords = [np.unique(np.floor(np.asarray(g, float) / voxel).astype(np.int64), axis=0) if len(g) else
              np.zeros((0, 3), np.int64) for g in groups]
    return coords


def _membership(coords_a: list[np.ndarray], coords_b: list[np.ndarray]):
    allc = np.concatenate(coords_a + coords_b) if (coords_a or coords_b) else np.zeros((0, 3), np.int64)
    table, inverse = np.unique(allc, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    mats, start = [], 0
    for coords in (coords_a, coords_b):
        rows, cols = [], []
        for k, c in enumerate(coords):
            rows.append(inverse[start:start + len(c)])
            cols.append(np.full(len(c), k))
            start += len(c)
        r = np.concatenate(rows) if rows else np.zeros(0, int)
        cc = np.concatenate(cols) if cols else np.zeros(0, int)
        mats.append(sparse.csr_matrix((np.ones(len(r), np.int64), (r, cc)), shape=(len(table), len(coords))))
    return len(table), mats[0], mats[1]


def evaluate_segments(gt_groups: list[np.ndarray], pred_groups: list[np.ndarray], voxel_size: float = 0.02,
                      gt_names: list[str] | None = None, pred_names: list[str] | None = None,
                      pred_is_reference: list[bool] | None = None) -> EvalResult:
    """Metrics for GT instances and predicted segments given as point arrays (same frame)."""
    if voxel_size <= 0:
        raise ValueError("voxel_size must be > 0")
    g_coords, p_coords = _voxel_ids(gt_groups, voxel_size), _voxel_ids(pred_groups, voxel_size)
    n_vox, G, P = _membership(g_coords, p_coords)
    n_gt, n_pred = G.shape[1], P.shape[1]
    inter = (G.T @ P).toarray().astype(float) if n_gt and n_pred else np.zeros((n_gt, n_pred))
    g_size = np.asarray(G.sum(axis=0)).reshape(-1).astype(float)
    p_size = np.asarray(P.sum(axis=0)).reshape(-1).astype(float)
    union = g_size[:, None] + p_size[None, :] - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    matched_gt = np.full(n_gt, -1)
    if n_gt and n_pred:
        rows, cols = linear_sum_assignment(-iou)
        for r, c in zip(rows, cols):
            if iou[r, c] > 0:
                matched_gt[r] = c
    per_iou = np.array([iou[i, j] if j >= 0 else 0.0 for i, j in enumerate(matched_gt)])
    miou = float(per_iou.mean()) if n_gt else 0.0
    # global IoU over voxels
    covered = np.zeros(n_vox, bool)
    for i, j in enumerate(matched_gt):
        if j >= 0:
            gi = G[:, i].toarray().reshape(-1) > 0
            pj = P[:, j].toarray().reshape(-1) > 0
            covered |= gi & pj
    any_gt = np.asarray(G.sum(axis=1)).reshape(-1) > 0
    any_pred = np.asarray(P.sum(axis=1)).reshape(-1) > 0
    denom = int((any_gt | any_pred).sum())
    giou = float(covered.sum() / denom) if denom else 0.0
    matched_pred = set(int(j) for j in matched_gt if j >= 0)
    per_object = []
    for i in range(n_gt):
        j = int(matched_gt[i])
        per_object.append({
            "gt_index": i, "class": None if gt_names is None else gt_names[i],
            "gt_voxels": int(g_size[i]), "segment": None if j < 0 else j,
            "segment_class": None if j < 0 or pred_names is None else pred_names[j],
            "iou": float(per_iou[i]),
            "reference": bool(j >= 0 and pred_is_reference is not None and pred_is_reference[j]),
        })
    return EvalResult(miou=miou, giou=giou, unmatched=int((matched_gt < 0).sum()),
                      orphans=int(n_pred - len(matched_pred)), n_gt=n_gt, n_pred=n_pred,
                      voxel_size=float(voxel_size), per_object=per_object, iou=iou)
