"""`python -m conceptgraphs_refobj.evaluate pred=MAP.pkl.gz gt=GT [voxel_size=0.02] [out=metrics.json]`

The paper's metrics (mIoU, gIoU, unmatched GT, orphan segments) of a saved map
against ground truth, with a per-object table. Exit 2 on bad or mismatched input.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig

from .errors import InputError, RefobjError


def evaluate_map(pred_path: Path, gt_path: Path, voxel_size: float = 0.02, exclude_classes=None,
                 exclude_pred_background: bool = True, min_frame_overlap: float = 0.1, seed: int = 0) -> dict:
    from .eval.metrics import STRUCTURAL_CLASSES, evaluate_segments, is_structural
    from .io.gt import load_gt
    from .io.mapfile import load_map

    exclude = tuple(exclude_classes) if exclude_classes is not None else STRUCTURAL_CLASSES
    mapfile = load_map(pred_path)
    gt = load_gt(gt_path, voxel_size=voxel_size, seed=seed)
    gt_groups, gt_ids, gt_names = gt.groups(exclude)
    if not gt_groups:
        raise InputError(gt_path, "no GT objects are left after removing structural classes")
    from .io.mapfile import placed_labels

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


def print_metrics(m: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if sys.stdout.isatty() else 120)
    t = Table(title=f"per object (voxel {m['voxel_size']:g} m)")
    for c in ("GT instance", "class", "segment", "segment class", "IoU", "reference"):
        t.add_column(c, justify="right" if c in ("IoU", "segment", "GT instance") else "left")
    for r in sorted(m["per_object"], key=lambda r: -r["gt_voxels"]):
        t.add_row(str(r["gt_instance"]), r["class"] or "", "-" if r["segment"] is None else str(r["segment"]),
                  r["segment_class"] or "", f"{r['iou']:.2f}", "yes" if r["reference"] else "")
    console.print(t)
    console.print(f"mIoU {m['miou']:.3f}   gIoU {m['giou']:.3f}   unmatched GT {m['unmatched']}/{m['n_gt']}   "
                  f"orphans {m['orphans']}/{m['n_pred']}")


USAGE = "python -m conceptgraphs_refobj.evaluate pred=MAP.pkl.gz gt=GT [voxel_size=0.02] [out=metrics.json]"


def _path(cfg, key) -> Path:
    from .config import cli_path

    return cli_path(cfg, key, USAGE)


@hydra.main(version_base=None, config_path="pkg://conceptgraphs_refobj.conf", config_name="evaluate_app")
def main(cfg: DictConfig) -> None:
    try:
        m = evaluate_map(_path(cfg, "pred"), _path(cfg, "gt"), float(cfg.voxel_size),
                         None if cfg.exclude_classes is None else list(cfg.exclude_classes),
                         bool(cfg.exclude_pred_background), float(cfg.min_frame_overlap), int(cfg.seed))
        print_metrics(m)
        if cfg.get("out"):
            from .io.atomic import atomic_write

            out = _path(cfg, "out")
            with atomic_write(out, "w") as fh:
                json.dump(m, fh, indent=2)
            print(f"wrote {out}")
    except (RefobjError, ValueError) as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
