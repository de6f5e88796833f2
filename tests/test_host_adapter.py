"""The stage on live host objects (dicts with open3d geometry and torch features), in place."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import torch

from conceptgraphs_refobj.config import stage_node
from conceptgraphs_refobj.errors import ConfigError
from conceptgraphs_refobj.host import refine_objects
from conceptgraphs_refobj.io.mapfile import load_map
from support import chair_with_floor_and_blob, floor_grid, host_cfg, make_object, write_chair_refs


def live_objects(serialised):
    """What upstream's MapObjectList.load_serializable rebuilds: o3d geometry, torch clip_ft."""
    out = []
    for s in serialised:
        o = {k: v for k, v in s.items() if k not in ("pcd_np", "pcd_color_np", "bbox_np")}
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s["pcd_np"]))
        pcd.colors = o3d.utility.Vector3dVector(s["pcd_color_np"])
        o["pcd"] = pcd
        o["bbox"] = pcd.get_axis_aligned_bounding_box()
        o["clip_ft"] = torch.from_numpy(np.asarray(s["clip_ft"]))
        out.append(o)
    return out


def test_refine_live_objects_in_place(example_dir, furniture_refs):
    objects = live_objects(load_map(example_dir / "map.pkl.gz").objects)
    before_ids = [id(o) for o in objects]
    before_keys = [sorted(o) for o in objects]
    before_n = [len(o["pcd"].points) for o in objects]
    cfg = host_cfg(["+refine=on", f"refine.refs={furniture_refs}", "refine.progress=false"])
    report = refine_objects(objects, stage_node(cfg), map_voxel=0.02)
    placed = {d.object_index for d in report.placements}
    assert placed == {3, 4}                                     # the table and the sofa
    assert [id(o) for o in objects] == before_ids and [sorted(o) for o in objects] == before_keys
    for i, o in enumerate(objects):
        if i in placed:
            assert len(o["pcd"].points) > before_n[i] and o["n_points"] == len(o["pcd"].points)
            assert isinstance(o["bbox"], o3d.geometry.AxisAlignedBoundingBox)
        else:
            assert len(o["pcd"].points) == before_n[i]


def test_refine_off_and_missing_library(example_dir):
    objects = live_objects(load_map(example_dir / "map.pkl.gz").objects[:2])
    assert refine_objects(objects, stage_node(host_cfg(["+refine=off"]))) is None
    with pytest.raises(ConfigError, match="refine.refs"):
        refine_objects(objects, stage_node(host_cfg(["+refine=on"])))


def test_oriented_boxes_stay_oriented_even_when_axis_parallel(example_dir, table_refs):
    """Upstream's save_obj_json reads `bbox.extent`, which only an OrientedBoundingBox has: a
    refined object keeps the box type it came with, also when its edges happen to be axis-parallel."""
    objects = live_objects(load_map(example_dir / "map.pkl.gz").objects)
    for o in objects:
        o["bbox"] = o3d.geometry.OrientedBoundingBox.create_from_axis_aligned_bounding_box(o["bbox"])
    cfg = host_cfg(["+refine=on", f"refine.refs={table_refs}", "refine.progress=false"])
    report = refine_objects(objects, stage_node(cfg), map_voxel=0.02)
    assert report.placements
    for o in objects:
        assert isinstance(o["bbox"], o3d.geometry.OrientedBoundingBox)
        assert len(np.asarray(o["bbox"].extent)) == 3


def test_main_layout_lists_keep_their_type(example_dir, table_refs):
    """The batch (main) branch keeps `class_name` and `n_points` as per-detection lists."""
    objects = live_objects(load_map(example_dir / "map.pkl.gz").objects)
    for o in objects:
        o["class_name"] = [o["class_name"], o["class_name"], "object"]
        o["n_points"] = [10, 20]
    cfg = host_cfg(["+refine=on", f"refine.refs={table_refs}", "refine.progress=false"])
    report = refine_objects(objects, stage_node(cfg), map_voxel=0.02)
    assert report.rule == "text" and {d.object_index for d in report.placements} == {3}
    for d in report.placements:
        assert objects[d.object_index]["n_points"] == [len(objects[d.object_index]["pcd"].points)]
    assert objects[2]["n_points"] == [10, 20]                  # untouched


def test_a_split_segment_rest_is_appended_to_the_live_list(tmp_path):
    """The host path runs the same under-segmentation repair: the placed chair replaces its
    part of the segment, the separate cluster it carried is appended as a new live object
    (no index moves, so the host's edge map stays valid)."""
    t, patch, blob = chair_with_floor_and_blob()
    refs = write_chair_refs(tmp_path, t.reference)
    rng = np.random.default_rng(4)
    objects = live_objects([make_object(np.concatenate([t.observed, patch, blob]), "chair", rng),
                            make_object(floor_grid(rng), "floor", rng, is_background=True)])
    cfg = host_cfg(["+refine=on", f"refine.refs={refs}", "refine.progress=false", "refine.matcher.feature=none"])
    report = refine_objects(objects, stage_node(cfg), map_voxel=0.01)
    [d] = report.placements
    assert d.object_index == 0 and d.split["new_index"] == 2 and len(objects) == 3
    rest = np.asarray(objects[2]["pcd"].points)
    assert np.array_equal(np.sort(rest, axis=0), np.sort(blob, axis=0))
    assert isinstance(objects[2]["bbox"], o3d.geometry.AxisAlignedBoundingBox)
    assert objects[2]["class_name"] == objects[0]["class_name"]
    assert report.refobj_record()["splits"][0]["new_index"] == 2
    # the rest is a new object: its id is derived from the source's, as in a saved map (it used to
    # carry the source's own UUID, two live objects with one id)
    import uuid

    assert objects[2]["id"] == uuid.uuid5(objects[0]["id"], "refobj-rest") != objects[0]["id"]


def test_refine_live_registers_in_the_hosts_process_with_workers_auto(example_dir, furniture_refs, monkeypatch):
    """Inside a host, `workers: auto` does not spawn a pool (spawned processes import the
    host's main module): the live call registers in the host's process, and the setting is
    back to auto afterwards (a later `refine_map` on the session uses the cores)."""
    from conceptgraphs_refobj.session import RefineSession
    from conceptgraphs_refobj.stage import runner, search

    sizes = []
    real_init = search.Pool.__init__

    def recording_init(self, workers):
        sizes.append(workers)
        real_init(self, workers)

    monkeypatch.setattr(search.Pool, "__init__", recording_init)
    monkeypatch.setattr(runner, "AUTO_MIN_PAIRS", 1)           # two pairs count as a long run
    monkeypatch.setattr(runner, "usable_cores", lambda: 2)     # as on a 2-core machine
    monkeypatch.setattr(runner, "pool_safe", lambda: True)      # as under the package's own job
    cfg = stage_node(host_cfg(["+refine=on", f"refine.refs={furniture_refs}", "refine.progress=false"]))
    session = RefineSession.from_config(cfg, cfg.refs)
    assert session.stage.pool_size(10) == 2
    report = session.refine_live(live_objects(load_map(example_dir / "map.pkl.gz").objects), map_voxel=0.02)
    assert sizes == [1] and len(report.placements) == 2
    assert session.stage.workers == "auto" and session.stage.pool_size(10) == 2
