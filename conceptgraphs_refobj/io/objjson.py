"""The scene-graph JSON that ConceptGraphs writes (`obj_json_<suffix>.json`), with reference metadata.

Upstream's entries are ``object_N``: ``id``, ``object_tag``, ``object_caption``,
``bbox_extent``, ``bbox_center``, ``bbox_volume``. A refined object's entry also
carries ``reference``: the reference's id, label, description, affordances, the
placement ``T_map_ref`` and its fitness, for downstream LLM planners.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import atomic_write


def _box(corners) -> tuple[list[float], list[float], float]:
    import open3d as o3d

    from ..geometry import bbox_is_axis_aligned

    c = np.asarray(corners, float).reshape(-1, 3)
    if len(c) < 4:
        return [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0
    vec = o3d.utility.Vector3dVector(c)
    box = (o3d.geometry.AxisAlignedBoundingBox.create_from_points(vec) if bbox_is_axis_aligned(c)
           else o3d.geometry.OrientedBoundingBox.create_from_points(vec))
    ext = np.asarray(box.get_extent(), float)
    return ext.round(6).tolist(), np.asarray(box.get_center(), float).round(6).tolist(), float(np.prod(ext))


def scene_graph_entries(objects: list[dict], refobj: dict | None = None) -> dict:
    placed = {p["object_index"]: p for p in (refobj or {}).get("placements", [])}
    out = {}
    for i, obj in enumerate(objects):
        caption = obj.get("consolidated_caption")
        if not isinstance(caption, str) or not caption:
            caps = obj.get("captions") or []
            caption = next((c for c in caps if isinstance(c, str) and c), "")
        ext, centre, vol = _box(obj.get("bbox_np", obj.get("pcd_np", np.zeros((0, 3)))))
        entry = {"id": str(obj.get("id", i)), "object_tag": obj.get("class_name", ""), "object_caption": caption,
                 "bbox_extent": ext, "bbox_center": centre, "bbox_volume": vol}
        p = placed.get(i)
        if p is not None:
            entry["reference"] = {"id": p["ref_id"], "label": p["ref_label"], "description": p.get("description", ""),
                                  "affordances": p.get("affordances", []), "T_map_ref": p["T_map_ref"],
                                  "fitness": p["fitness"]}
        out[f"object_{i + 1}"] = entry
    return out


def write_obj_json(path: str | Path, objects: list[dict], refobj: dict | None = None) -> Path:
    path = Path(path)
    with atomic_write(path, "w") as fh:
        json.dump(scene_graph_entries(objects, refobj), fh, indent=2)
    return path
