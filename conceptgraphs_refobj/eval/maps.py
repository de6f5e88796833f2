"""A saved map scored against ground truth: the paper's metrics on the map's own objects
(`metrics.evaluate_segments`), with refined objects marked. Used by the evaluate command, the
experiment grid, the Scan2CAD case and the benchmarks."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def evaluate_map(pred_path: Path, gt_path: Path, voxel_size: float = 0.02, exclude_classes=None,
                 exclude_pred_background: bool = True, min_frame_overlap: float = 0.1, seed: int = 0) -> dict:
    from ..io.gt import load_gt
    from ..io.mapfile import load_map, placed_labels
    from ..vocab import STRUCTURAL_CLASSES, is_structural
    from .metrics import evaluate_segments

    exclude = tuple(exclude_classes) if exclude_classes is not None else STRUCTURAL_CLASSES
    mapfile = load_map(pred_path)
    gt = load_gt(gt_path, voxel_size=voxel_size, seed=seed, exclude=exclude)
    gt_groups, gt_ids, gt_names = gt.groups(exclude)
    if not gt_groups:
        raise InputError(gt_path, "no GT objects are left after removing structural classes")
    try:
        refined = set(placed_labels(mapfile.data.get("refobj") or {}, output=True))
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise InputError(pred_path, f"its refobj record is malformed ({type(exc).__name__}: {exc}); "
                                    "remove the 'refobj' key or refine the map again") from exc
    pred_groups, pred_names, pred_ref, pred_idx = [], [], [], []
    for obj_view in mapfile.scene_objects():
        if not obj_view.usable:
            continue
        if exclude_pred_background and (obj_view.is_background or is_structural(obj_view.class_name, exclude)):
            continue
        pred_groups.append(obj_view.points)
        pred_names.append(obj_view.class_name)
        pred_ref.append(obj_view.index in refined)
        pred_idx.append(obj_view.index)
    if pred_groups:
        lo = np.min([g.min(0) for g in gt_groups], axis=0) - 0.5
        hi = np.max([g.max(0) for g in gt_groups], axis=0) + 0.5
        allp = np.concatenate(pred_groups)
        inside = float(np.all((allp >= lo) & (allp <= hi), axis=1).mean())
        if inside < min_frame_overlap:
            raise InputError(pred_path, f"only {inside:.0%} of the map's points lie within the GT's bounds: "
                                        "are the map and the GT in the same frame?")
    res = evaluate_segments(gt_groups, pred_groups, voxel_size, gt_names=gt_names, pred_names=pred_names,
                            pred_is_reference=pred_ref)
    out = res.to_dict()
    for row in out["per_object"]:
        row["gt_instance"] = gt_ids[row.pop("gt_index")]
        if row["segment"] is not None:
            row["segment"] = pred_idx[row["segment"]]
    out.update({"pred": str(pred_path), "gt": str(gt_path), "refined_objects": sorted(refined)})
    return out
