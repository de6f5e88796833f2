"""A host's live object list, read and written in place (the host pipeline's view).

Upstream's `MapObjectList` is a list of dicts whose `pcd` is an open3d PointCloud and `bbox`
an open3d bounding box (`clip_ft` a torch tensor). `scene_objects_from_live` reads them as
`SceneObject`s; `apply_in_place` writes accepted placements back **into the same dicts**:
`pcd` (points and colours) and `bbox` are replaced, `n_points` updated when present; no key
is added (upstream's merge refuses unknown keys) and no object is removed or reordered, so
`MapEdgeMapping` indices stay valid; a split rest is appended at the end.
"""

from __future__ import annotations

import numpy as np

from ..domain import SceneObject
from .mapfile import n_points_value, scene_object


def scene_objects_from_live(objects) -> list[SceneObject]:
    """Views of live objects (open3d `pcd`, torch `clip_ft`), read like serialised ones."""
    out = []
    for i, obj in enumerate(objects):
        pcd = obj.get("pcd")
        clip = obj.get("clip_ft")
        if clip is not None and hasattr(clip, "detach"):
            clip = clip.detach().cpu().numpy()
        view = dict(obj, clip_ft=clip,
                    pcd_np=np.asarray(pcd.points) if pcd is not None else np.zeros((0, 3)),
                    pcd_color_np=np.asarray(pcd.colors) if pcd is not None and pcd.has_colors() else None)
        out.append(scene_object(i, view, None))
    return out


def _box_like(old, points: np.ndarray):
    """A box around `points` of the same *type* as `old` (upstream's save_obj_json reads
    `.extent`, which only an OrientedBoundingBox has), whatever the orientation of its edges;
    it keeps `old`'s colour."""
    import open3d as o3d

    pts = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    if old is None or isinstance(old, o3d.geometry.AxisAlignedBoundingBox):
        box = o3d.geometry.AxisAlignedBoundingBox.create_from_points(pts)
    else:
        try:
            box = o3d.geometry.OrientedBoundingBox.create_from_points(pts)
        except RuntimeError:   # degenerate (planar) points: an OBB of their axis-aligned box
            box = o3d.geometry.OrientedBoundingBox.create_from_axis_aligned_bounding_box(
                o3d.geometry.AxisAlignedBoundingBox.create_from_points(pts))
    if old is not None and hasattr(old, "color"):
        box.color = old.color
    return box


class _LiveEditor:
    """How a live object's geometry is written (`edits.Editor`): open3d `pcd` and `bbox`."""

    @staticmethod
    def place(obj: dict, points, colors) -> None:
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        pcd.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colors, np.float64), 0, 1))
        obj["pcd"] = pcd
        obj["bbox"] = _box_like(obj.get("bbox"), np.asarray(points, np.float64))
        if "n_points" in obj:
            obj["n_points"] = n_points_value(obj["n_points"], len(points))

    @staticmethod
    def cut(src: dict, index: np.ndarray) -> dict:
        """A copy of the live object holding only the points `index`, its id derived from the source's."""
        import copy

        import open3d as o3d

        from ..edits import derived_id

        pcd = src["pcd"]
        rest = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(np.asarray(pcd.points)[index]))
        if pcd.has_colors():
            rest.colors = o3d.utility.Vector3dVector(np.asarray(pcd.colors)[index])
        new = {k: copy.deepcopy(v) for k, v in src.items() if k not in ("pcd", "bbox")}
        new["pcd"] = rest
        new["bbox"] = _box_like(src.get("bbox"), np.asarray(rest.points))
        if "n_points" in new:
            new["n_points"] = n_points_value(new["n_points"], len(index))
        if "id" in new:
            new["id"] = derived_id(src["id"], "rest")
        return new


def apply_in_place(objects, report) -> None:
    """Write accepted placements into the live object dicts (same keys, same order); the rest
    of a split segment is appended to the list as a new object (indices of the others do not
    change, so the host's edge map stays valid). The edits are `edits.py`'s, as for saved maps."""
    from ..edits import append_rests, write_placements

    new_index = append_rests(objects, write_placements(objects, report, _LiveEditor()))
    for d in report.placements:
        if d.rest_of is None and d.object_index in new_index:
            d.split["new_index"] = new_index[d.object_index]
