"""The scene-graph JSON that ConceptGraphs writes (`obj_json_<suffix>.json`), with reference metadata.

Upstream's `save_obj_json` (ali-dev `utils/general_utils.py`) writes ``object_N`` entries:
``id`` (the object's ``curr_obj_num``, an int), ``object_tag`` (``class_name``),
``object_caption`` (``consolidated_caption``), ``bbox_extent`` and ``bbox_center`` (the
oriented box's ``.extent`` / ``.center``, each value rounded to 2 decimals) and
``bbox_volume`` (the product of the *rounded* extents, rounded to 2 decimals). We write the
same fields the same way, reading the box from the saved corners (Open3D's
``get_box_points`` order: corner 0, then its neighbours along the box's x, y, z axes, so
extents keep upstream's axis order). A refined object's entry also carries ``reference``:
the reference's id, label, description, affordances, the placement ``T_map_ref`` and its
fitness, for downstream LLM planners.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import atomic_write


def _box(corners) -> tuple[list[float], list[float], float]:
    """(extent, centre, volume) as upstream's save_obj_json rounds them, from 8 box corners in
    Open3D's `get_box_points` order (or from points, through their oriented box)."""
    try:
        c = np.asarray(corners, float).reshape(-1, 3)
    except (TypeError, ValueError):      # a malformed object's box (the object is left as it is)
        c = np.zeros((0, 3))
    if len(c) < 4 or not np.isfinite(c).all():
        return [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0
    if len(c) == 8:
        ext = np.linalg.norm(c[1:4] - c[0], axis=1)
        centre = c.mean(axis=0)
    else:
        import open3d as o3d

        try:
            box = o3d.geometry.OrientedBoundingBox.create_from_points(o3d.utility.Vector3dVector(c))
        except RuntimeError:      # degenerate (planar) points
            box = o3d.geometry.AxisAlignedBoundingBox.create_from_points(o3d.utility.Vector3dVector(c))
        corners8 = np.asarray(box.get_box_points(), float)
        ext, centre = np.linalg.norm(corners8[1:4] - corners8[0], axis=1), corners8.mean(axis=0)
    ext_r = [round(float(v), 2) for v in ext]
    return ext_r, [round(float(v), 2) for v in centre], round(ext_r[0] * ext_r[1] * ext_r[2], 2)


def _object_id(obj: dict, index: int):
    """Upstream's id: `curr_obj_num` (an int); the list position when a map has none."""
    num = obj.get("curr_obj_num")
    if isinstance(num, (int, np.integer)) and not isinstance(num, bool):
        return int(num)
    return index


def reference_entry(placement: dict) -> dict:
    """The `reference` entry of a refined object, from its placement record (`refobj.placements`)."""
    return {"id": placement["ref_id"], "label": placement["ref_label"],
            "description": placement.get("description", ""), "affordances": placement.get("affordances", []),
            "T_map_ref": placement["T_map_ref"], "fitness": placement["fitness"]}


def scene_graph_entries(objects: list[dict], refobj: dict | None = None) -> dict:
    placed = {int(p.get("output_index", p["object_index"])): p for p in (refobj or {}).get("placements", [])}
    out = {}
    for i, obj in enumerate(objects):
        if not isinstance(obj, dict):    # a malformed object, left as it is in the map
            obj = {}
        caption = obj.get("consolidated_caption")
        if not isinstance(caption, str) or not caption:
            caps = obj.get("captions")
            caps = caps if isinstance(caps, (list, tuple)) else []
            caption = next((c for c in caps if isinstance(c, str) and c), "")
        ext, centre, vol = _box(obj.get("bbox_np", obj.get("pcd_np", np.zeros((0, 3)))))
        tag = obj.get("class_name", "")
        if not (isinstance(tag, str) or (isinstance(tag, list) and all(isinstance(t, str) for t in tag))):
            tag = ""
        entry = {"id": _object_id(obj, i), "object_tag": tag, "object_caption": caption,
                 "bbox_extent": ext, "bbox_center": centre, "bbox_volume": vol}
        p = placed.get(i)
        if p is not None:
            entry["reference"] = reference_entry(p)
        out[f"object_{i + 1}"] = entry
    return out


def write_obj_json(path: str | Path, objects: list[dict], refobj: dict | None = None) -> Path:
    path = Path(path)
    with atomic_write(path, "w") as fh:
        json.dump(scene_graph_entries(objects, refobj), fh, indent=2)
    return path
