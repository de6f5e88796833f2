"""Optional rerun-sdk logging of a refinement: the map before and after, each placed reference
with its label and fitness. Off by default (`refine.rerun.enabled=true` turns it on).

Entities: `world/before/<i>` and `world/after/<i>` (points, coloured by instance),
`world/references/<i>` (the placed reference's box, labelled "label (fitness 0.97)").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import ConfigError

HINT = ("refine.rerun.enabled=true needs the rerun SDK: pip install 'conceptgraphs_refobj[viz]' "
        "(or pip install rerun-sdk), or set refine.rerun.enabled=false")


def _rerun():
    try:
        import rerun as rr
    except ImportError as exc:
        raise ConfigError(HINT) from exc
    return rr


def _colour(i: int) -> np.ndarray:
    rng = np.random.default_rng(1000 + i)
    return (rng.uniform(0.25, 1.0, 3) * 255).astype(np.uint8)


def log_refinement(before: list[dict], after: list[dict], report, save: str | Path | None = None,
                   spawn: bool = False, app_id: str = "conceptgraphs_refobj", max_points: int = 20000) -> Path | None:
    """Log to a new recording; `save` writes an .rrd file (returned), `spawn` opens a viewer."""
    rr = _rerun()
    rec = rr.RecordingStream(app_id)
    path = None
    if save:
        path = Path(save)
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(path))
    if spawn:
        rec.spawn()
    placed = {d.object_index: d for d in report.placements if d.rest_of is None}
    absorbed = {o for o, _ in getattr(report, "absorbed", [])}
    if absorbed and len(after) < len(before):   # the refined map lost its absorbed fragments
        index_map, k = {}, 0
        for i in range(len(before)):
            if i not in absorbed:
                index_map[i] = k
                k += 1
        placed_after = {index_map[i]: d for i, d in placed.items()}
    else:
        placed_after = placed
    for stage, objects in (("before", before), ("after", after)):
        for i, obj in enumerate(objects):
            pts = np.asarray(obj.get("pcd_np", np.zeros((0, 3))), np.float32)
            if len(pts) == 0:
                continue
            if len(pts) > max_points:
                pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
            label = obj.get("class_name", "")
            if stage == "after" and i in placed_after:
                label = f"{placed_after[i].ref.label} (reference {placed_after[i].ref.id})"
            rec.log(f"world/{stage}/{i}", rr.Points3D(pts, colors=np.tile(_colour(i), (len(pts), 1)), radii=0.01,
                                                      labels=[label] if label else None))
    boxes = [(str(i), d) for i, d in placed.items()]
    boxes += [(f"rest_of_{d.rest_of}", d) for d in report.placements if d.rest_of is not None]
    for i, d in boxes:
        pts = np.asarray(d.points, float)
        lo, hi = pts.min(0), pts.max(0)
        rec.log(f"world/references/{i}", rr.Boxes3D(centers=[(lo + hi) / 2], half_sizes=[(hi - lo) / 2],
                                                    labels=[f"{d.ref.label} (fitness {d.fitness:.2f})"]))
    rec.flush()
    if path is not None:
        rec.disconnect()
    return path
