"""`python -m conceptgraphs_refobj.aggregate work_dir=experiments [out=DIR] [renders=true]`

Reads every `<work_dir>/results/*.json` the experiment jobs wrote and writes, into `out`
(default `<work_dir>/report`):

    table1.md / table1.csv   the paper's Table 1: methods x (scene, stride), mIoU / gIoU
    table2.md / table2.csv   the paper's Table 2: one row per configuration, every metric
    fig8_<scene>.png         each metric against the stride, one line per method (Figure 8)
    overlap_<scene>_s<stride>_<method>.png
                             baseline vs refined, top view, points coloured by GT overlap
                             (green: inside their matched GT object, red: outside it,
                             orange: orphan segment, grey: GT not covered) (Figures 6 and 7)
"""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

import numpy as np

from .errors import InputError

METHOD_ORDER = ["baseline", "fpfh_0.02", "fpfh_0.10", "predator_0.025", "predator_0.08", "combined", "ours"]
T2_COLS = ["scene", "stride", "method", "miou", "giou", "unmatched", "orphans", "n_gt", "n_pred", "placed",
           "wrong", "attempts", "refine_s", "mapping_s"]


def load_results(work: Path) -> list[dict]:
    files = sorted((work / "results").glob("*.json"))
    if not files:
        raise InputError(work / "results", "no experiment results here: run `python -m conceptgraphs_refobj.experiment -m ...` first")
    latest: dict[tuple, tuple[float, Path, dict]] = {}
    for f in files:
        try:
            row = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f, f"not valid JSON ({exc})") from exc
        cell = (row["scene"], row["stride"], row["method"])
        if cell in latest:
            older, newer = sorted([latest[cell][:2], (f.stat().st_mtime, f)])
            print(f"aggregate: {cell[0]} stride {cell[1]} {cell[2]} has several configurations; using the "
                  f"latest, {newer[1].name} (not {older[1].name}); use a separate work_dir per setting to keep both",
                  file=sys.stderr)
            if f.stat().st_mtime < latest[cell][0]:
                continue
        latest[cell] = (f.stat().st_mtime, f, row)
    return [v[2] for v in latest.values()]


def _method_key(m: str):
    return (METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER), m)


def _fmt(v, nd=3):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def table1(rows: list[dict]) -> tuple[str, str]:
    """Markdown and CSV: rows = methods, columns = (scene, stride), cells = mIoU / gIoU."""
    scenes = sorted({r["scene"] for r in rows})
    strides = sorted({r["stride"] for r in rows})
    methods = sorted({r["method"] for r in rows}, key=_method_key)
    cell = {(r["method"], r["scene"], r["stride"]): r for r in rows}
    cols = [(s, k) for s in scenes for k in strides]
    md = ["| method | " + " | ".join(f"{s} stride {k}" for s, k in cols) + " |",
          "|---|" + "---|" * len(cols)]
    for m in methods:
        vals = []
        for s, k in cols:
            r = cell.get((m, s, k))
            vals.append("" if r is None else f"{r['miou']:.3f} / {r['giou']:.3f}")
        md.append(f"| {m} | " + " | ".join(vals) + " |")
    md.append("")
    md.append('Cells: mean per-object IoU / global IoU (README, "Evaluation"); unmatched GT and orphans are in table2.')
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "scene", "stride", "miou", "giou"])
    for m in methods:
        for s, k in cols:
            r = cell.get((m, s, k))
            if r is not None:
                w.writerow([m, s, k, f"{r['miou']:.6f}", f"{r['giou']:.6f}"])
    return "\n".join(md) + "\n", buf.getvalue()


def table2(rows: list[dict]) -> tuple[str, str]:
    rows = sorted(rows, key=lambda r: (r["scene"], r["stride"], _method_key(r["method"])))
    md = ["| " + " | ".join(T2_COLS) + " |", "|" + "---|" * len(T2_COLS)]
    for r in rows:
        md.append("| " + " | ".join(_fmt(r.get(c), 2 if c.endswith("_s") else 3) for c in T2_COLS) + " |")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=T2_COLS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({c: r.get(c) for c in T2_COLS})
    return "\n".join(md) + "\n", buf.getvalue()


def figure8(rows: list[dict], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for scene in sorted({r["scene"] for r in rows}):
        sub = [r for r in rows if r["scene"] == scene]
        fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
        for ax, (metric, label) in zip(axes, [("miou", "mean per-object IoU"), ("giou", "global IoU"),
                                              ("unmatched", "unmatched GT objects"), ("orphans", "orphan segments")]):
            for m in sorted({r["method"] for r in sub}, key=_method_key):
                pts = sorted((r["stride"], r[metric]) for r in sub if r["method"] == m)
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=m)
            ax.set_xlabel("frame stride")
            ax.set_title(label)
            ax.set_xticks(sorted({r["stride"] for r in sub}))
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{scene}: metrics against frame subsampling")
        fig.tight_layout()
        path = out / f"fig8_{scene}.png"
        from .io.atomic import atomic_write

        with atomic_write(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _overlap_colours(pred_path: Path, gt_path: Path, voxel: float):
    """Points (N,3) and colours per predicted point, plus uncovered GT points."""
    from .eval.metrics import evaluate_segments
    from .vocab import STRUCTURAL_CLASSES, is_structural
    from .io.gt import load_gt
    from .io.mapfile import load_map

    mapfile = load_map(pred_path)
    gt = load_gt(gt_path, voxel_size=voxel, exclude=STRUCTURAL_CLASSES)
    gt_groups, _, _ = gt.groups(STRUCTURAL_CLASSES)
    preds = [o for o in mapfile.scene_objects() if o.usable and not o.is_background
             and not is_structural(o.class_name, STRUCTURAL_CLASSES)]
    res = evaluate_segments(gt_groups, [o.points for o in preds], voxel)
    match = {row["segment"]: row["gt_index"] for row in res.per_object if row["segment"] is not None}

    def keys(p):
        return set(map(tuple, np.floor(p / voxel).astype(np.int64)))

    gt_keys = [keys(g) for g in gt_groups]
    covered: set = set()
    pts, cols = [], []
    for j, o in enumerate(preds):
        v = np.floor(o.points / voxel).astype(np.int64)
        if j in match:
            inside = np.array([tuple(x) in gt_keys[match[j]] for x in v])
            c = np.where(inside[:, None], [[0.1, 0.7, 0.2]], [[0.85, 0.1, 0.1]])
            covered |= gt_keys[match[j]] & set(map(tuple, v))
        else:
            c = np.tile([[1.0, 0.6, 0.0]], (len(v), 1))
        pts.append(o.points)
        cols.append(c)
    missing = [g[[tuple(x) not in covered for x in np.floor(g / voxel).astype(np.int64)]] for g in gt_groups]
    missing = np.concatenate(missing) if missing else np.zeros((0, 3))
    return (np.concatenate(pts) if pts else np.zeros((0, 3)), np.concatenate(cols) if cols else np.zeros((0, 3)),
            missing, res)


def overlap_render(before: Path, after: Path, gt: Path, title: str, out: Path, voxel: float = 0.02) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 6.5))
    for ax, (name, path) in zip(axes, [("baseline", before), ("refined", after)]):
        pts, cols, missing, res = _overlap_colours(path, gt, voxel)
        if len(missing):
            ax.scatter(missing[:, 0], missing[:, 1], s=0.3, c=[[0.75, 0.75, 0.75]], linewidths=0)
        order = np.argsort(pts[:, 2]) if len(pts) else []
        if len(pts):
            ax.scatter(pts[order, 0], pts[order, 1], s=0.5, c=cols[order], linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(f"{name}: mIoU {res.miou:.3f}, gIoU {res.giou:.3f}")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{title} — green: inside matched GT object, red: outside it, orange: orphan, grey: GT missed")
    fig.tight_layout()
    from .io.atomic import atomic_write

    with atomic_write(out, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return out


def aggregate(work: Path, out: Path, renders: bool = True) -> dict:
    from .io.atomic import atomic_write

    rows = load_results(work)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, (md, csv_text) in {"table1": table1(rows), "table2": table2(rows)}.items():
        for ext, text in (("md", md), ("csv", csv_text)):
            with atomic_write(out / f"{name}.{ext}", "w") as fh:
                fh.write(text)
            written[f"{name}.{ext}"] = out / f"{name}.{ext}"
    written["figures"] = figure8(rows, out)
    if renders:
        # for each scene at its smallest stride: baseline vs every refining method
        pngs = []
        for scene in sorted({r["scene"] for r in rows}):
            sub = [r for r in rows if r["scene"] == scene]
            stride = min(r["stride"] for r in sub)
            base = next((r for r in sub if r["stride"] == stride and r["method"] == "baseline"), None)
            for r in sub:
                if base is None or r["stride"] != stride or r["method"] == "baseline":
                    continue
                pngs.append(overlap_render(Path(base["pred"]), Path(r["pred"]), Path(r["gt"]),
                                           f"{scene}, stride {stride}, {r['method']}",
                                           out / f"overlap_{scene}_s{stride}_{r['method']}.png"))
        written["renders"] = pngs
    return written


USAGE = "python -m conceptgraphs_refobj.aggregate [work_dir=experiments] [out=WORK/report] [renders=true]"


def main(argv: list[str] | None = None) -> int:
    from .cli import as_bool, parse_kv, run_command

    def body():
        args = parse_kv(argv, {"work_dir": "experiments", "out": None, "renders": "true"})
        work = Path(args["work_dir"])
        out = Path(args.get("out") or work / "report")
        written = aggregate(work, out, renders=as_bool(args, "renders"))
        print((out / "table1.md").read_text())
        for k, v in written.items():
            for p in (v if isinstance(v, list) else [v]):
                print(f"wrote {p}")
        return 0

    return run_command("aggregate", USAGE, body)


if __name__ == "__main__":
    sys.exit(main())
