"""`python -m conceptgraphs_refobj.evaluate pred=MAP.pkl.gz gt=GT [voxel_size=0.02] [out=metrics.json]`

The paper's metrics (mIoU, gIoU, unmatched GT, orphan segments) of a saved map
against ground truth, with a per-object table. Exit 2 on bad or mismatched input.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from .errors import InputError, RefobjError
from .eval.maps import evaluate_map  # noqa: F401  (the command's scorer; also imported from here)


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
        out = _path(cfg, "out") if cfg.get("out") else None
        if out is not None:
            from .io.atomic import check_writable

            check_writable(out, "out")          # before the work, not after it
        m = evaluate_map(_path(cfg, "pred"), _path(cfg, "gt"), float(cfg.voxel_size),
                         None if cfg.exclude_classes is None else list(cfg.exclude_classes),
                         bool(cfg.exclude_pred_background), float(cfg.min_frame_overlap), int(cfg.seed))
        print_metrics(m)
        if out is not None:
            from .io.atomic import atomic_write

            try:
                with atomic_write(out, "w") as fh:
                    json.dump(m, fh, indent=2)
            except OSError as exc:
                raise InputError(out, f"out: cannot write ({exc.strerror or exc})") from None
            print(f"wrote {out}")
    except (RefobjError, ValueError) as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    from .hydra_cli import run_app

    run_app("evaluate", main, "evaluate_app")
