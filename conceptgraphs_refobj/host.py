"""Run the stage on a live ConceptGraphs object list, in place (the host pipeline's view).

Upstream's `MapObjectList` is a list of dicts whose `pcd` is an open3d PointCloud and
`bbox` an open3d bounding box. `refine_objects` reads them as `SceneObject`s, runs the
RefineStage and writes accepted placements back **into the same dicts**: `pcd`
(points and colours) and `bbox` are replaced, `n_points` updated when present; no key
is added (upstream's merge refuses unknown keys) and no object is removed or reordered,
so `MapEdgeMapping` indices stay valid. The report goes to the caller, who keeps it at
map level (e.g. beside `objects` when saving).

For a fork, the explicit call after the frame loop and before caption consolidation is::

    report = refine_objects(objects, cfg.refine, clip_model=clip_model, clip_tokenizer=clip_tokenizer)
"""

from __future__ import annotations

import numpy as np

from .io.mapfile import SceneObject, n_points_value, scene_object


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


def _rest_objects(objects, report) -> list[tuple[object, dict]]:
    """(decision, new live object) for the rest of every split segment: a copy of the live
    object holding only the rest's points (read before the placement replaces them)."""
    import copy

    import open3d as o3d

    out = []
    for d in report.placements:
        if d.rest_index is None or not len(d.rest_index):
            continue
        src = objects[d.object_index]
        pcd = src["pcd"]
        idx = np.asarray(d.rest_index, dtype=np.int64)
        rest = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(np.asarray(pcd.points)[idx]))
        if pcd.has_colors():
            rest.colors = o3d.utility.Vector3dVector(np.asarray(pcd.colors)[idx])
        new = {k: copy.deepcopy(v) for k, v in src.items() if k not in ("pcd", "bbox")}
        new["pcd"] = rest
        new["bbox"] = _box_like(src.get("bbox"), np.asarray(rest.points))
        if "n_points" in new:
            new["n_points"] = n_points_value(new["n_points"], len(idx))
        out.append((d, new))
    return out


def apply_in_place(objects, report) -> None:
    """Write accepted placements into the live object dicts (same keys, same order); the rest
    of a split segment is appended to the list as a new object (indices of the others do not
    change, so the host's edge map stays valid)."""
    import open3d as o3d

    rests = _rest_objects(objects, report)
    for d in report.placements:
        obj = objects[d.object_index]
        pcd = o3d.geometry.PointCloud(points=o3d.utility.Vector3dVector(np.asarray(d.points, np.float64)))
        pcd.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(d.colors, np.float64), 0, 1))
        obj["pcd"] = pcd
        obj["bbox"] = _box_like(obj.get("bbox"), np.asarray(d.points, np.float64))
        if "n_points" in obj:
            obj["n_points"] = n_points_value(obj["n_points"], len(d.points))
    for d, new in rests:
        d.split["new_index"] = len(objects)
        objects.append(new)


def model_device(model) -> str:
    """The device a torch model's weights are on ("cpu" when it has none)."""
    try:
        return str(next(iter(model.parameters())).device)
    except (AttributeError, StopIteration, TypeError):
        return "cpu"


def host_embedder(refine_cfg, clip_model, clip_tokenizer):
    """The host's already-loaded CLIP as the stage's embedder, on the device the host put it on
    (upstream moves it to `cfg.device`), when `refine.use_host_clip` (default) and the host
    hands one over; otherwise None: the configured `refine.embedder` is built."""
    import logging

    from .embed.openclip import OpenClipEmbedder

    log = logging.getLogger(__name__)
    if clip_model is None:
        return None
    if not refine_cfg.get("use_host_clip", True):
        log.info("refine.use_host_clip=false: the configured refine.embedder is used, not the host's CLIP")
        return None
    emb = refine_cfg.get("embedder", {}) or {}
    is_clip = str(emb.get("_target_", "")).endswith("OpenClipEmbedder")
    device = model_device(clip_model)
    log.info("the host's CLIP model (on %s) embeds the reference labels (refine.use_host_clip=true)", device)
    return OpenClipEmbedder(model_name=emb.get("model_name", "ViT-H-14") if is_clip else "ViT-H-14",
                            pretrained=emb.get("pretrained", "laion2b_s32b_b79k") if is_clip else "laion2b_s32b_b79k",
                            prompt=emb.get("prompt", "an image of {}") if is_clip else "an image of {}",
                            device=device, model=clip_model, tokenizer=clip_tokenizer)


def refine_objects(objects, refine_cfg, library=None, clip_model=None, clip_tokenizer=None,
                   map_voxel: float | None = None):
    """The host call: refine `objects` in place; returns the RefineReport.

    `refine_cfg` is the composed `cfg.refine` node; `library` defaults to
    `refine_cfg.refs`. With `clip_model`/`clip_tokenizer` (the host's open_clip
    objects) reference labels are embedded in the map's CLIP space.
    """
    from .config import build_stage, load_stage_library
    from .embed.openclip import OpenClipEmbedder

    if not refine_cfg.get("enabled", True):
        return None
    embedder = host_embedder(refine_cfg, clip_model, clip_tokenizer)
    stage = build_stage(refine_cfg, embedder=embedder)
    # the live list is edited in place and the host's own edge map points into it: fragments
    # are left where they are (absorbing them would remove objects the host still indexes);
    # the rest of a split segment is appended, which moves no index
    stage.absorb = False
    if library is None:
        if not refine_cfg.get("refs"):
            from .errors import ConfigError

            raise ConfigError("refine.refs is not set: pass refine.refs=/path/to/library (a folder with refs.yaml)")
        library = load_stage_library(refine_cfg, refine_cfg.refs)
    voxel = float(map_voxel or refine_cfg.get("output_voxel_size") or refine_cfg.get("fallback_voxel_size", 0.01))
    report = stage.run(scene_objects_from_live(objects), library, map_voxel=voxel)
    apply_in_place(objects, report)
    return report
