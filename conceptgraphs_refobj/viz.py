"""Before/after pictures of a map (matplotlib, headless): top view and a perspective view."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io.atomic import atomic_write


def _scatter_inputs(objects: list[dict], highlight: set[int], max_points: int, seed: int = 0):
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    pts, cols = [], []
    from .io.mapfile import object_fault

    for i, o in enumerate(objects):
        if object_fault(o):
            continue  # a malformed object (left as it is in the map) is not drawn
        if o.get("is_background") and i not in highlight:
            continue  # floor, walls and ceiling would hide the objects
        p = np.asarray(o.get("pcd_np", np.zeros((0, 3))), float)
        if len(p) == 0 or not np.isfinite(p).all():
            continue
        c = np.array(cmap(i % 20)[:3]) * (1.0 if i in highlight else 0.55) + (0 if i in highlight else 0.35)
        pts.append(p)
        cols.append(np.tile(c, (len(p), 1)))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    pts, cols = np.concatenate(pts), np.concatenate(cols)
    if len(pts) > max_points:
        idx = np.random.default_rng(seed).choice(len(pts), max_points, replace=False)
        pts, cols = pts[idx], cols[idx]
    return pts, cols


def render_before_after(before: list[dict], after: list[dict], refined: dict[int, str], path: str | Path,
                        max_points: int = 30000, after_refined: dict[int, str] | None = None) -> Path:
    """PNG with 2x2 panels: before/after x top/perspective. `refined` maps object index -> label
    in `before`; `after_refined` the same in `after` (default: the same indices; they differ when
    fragments were absorbed and removed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    after_refined = refined if after_refined is None else after_refined
    fig = plt.figure(figsize=(13, 11))
    try:
        return _draw_before_after(fig, before, after, refined, after_refined, path, max_points)
    finally:
        plt.close(fig)              # also when drawing or writing fails (a host process lives on)


def _draw_before_after(fig, before, after, refined, after_refined, path, max_points) -> Path:
    from .io.mapfile import object_fault

    allp = np.concatenate([np.asarray(o["pcd_np"], float).reshape(-1, 3) for o in before + after
                           if not object_fault(o) and np.asarray(o["pcd_np"]).size and not o.get("is_background")]
                          or [np.zeros((1, 3))])
    lo, hi = np.percentile(allp, 0.5, axis=0), np.percentile(allp, 99.5, axis=0)
    for col, (objs, title, labels) in enumerate(((before, "before", refined),
                                                 (after, "after refinement", after_refined))):
        pts, cols = _scatter_inputs(objs, set(labels), max_points)
        ax = fig.add_subplot(2, 2, 1 + col)
        order = np.argsort(pts[:, 2])
        ax.scatter(pts[order, 0], pts[order, 1], c=cols[order], s=0.6, linewidths=0)
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_title(f"{title}: top view")
        for idx, label in labels.items():
            p = np.asarray(objs[idx]["pcd_np"], float)
            if len(p):
                ax.annotate(label, p[:, :2].mean(axis=0), fontsize=8, ha="center",
                            bbox={"boxstyle": "round", "fc": "white", "alpha": 0.7})
        ax3 = fig.add_subplot(2, 2, 3 + col, projection="3d")
        ax3.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=cols, s=0.4, linewidths=0)
        ax3.set_xlim(lo[0], hi[0])
        ax3.set_ylim(lo[1], hi[1])
        ax3.set_zlim(lo[2], hi[2])
        ax3.view_init(elev=30, azim=-60)
        ax3.set_box_aspect(np.maximum(hi - lo, 1e-3))
        ax3.set_title(f"{title}: perspective")
    fig.suptitle("objects coloured by instance (background hidden); refined objects bright and labelled")
    fig.tight_layout()
    path = Path(path)
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=90)
    return path
