"""What the refined map hands back to upstream ConceptGraphs must not break it.

Upstream facts (concept-graphs/concept-graphs, branch ali-dev,
conceptgraph/slam/utils.py `merge_obj2_into_obj1`): the merge raises ValueError for
any key of obj2 outside these lists. They are restated here as data so the test
fails if we ever add a per-object key.
"""

from __future__ import annotations

from conceptgraphs_refobj.io.mapfile import load_map

UPSTREAM_EXTEND = {"image_idx", "mask_idx", "color_path", "class_id", "mask", "xyxy", "conf", "contain_number", "captions"}
UPSTREAM_ADD = {"num_detections", "num_obj_in_class"}
UPSTREAM_SKIP = {"id", "class_name", "is_background", "new_counter", "curr_obj_num", "inst_color"}
UPSTREAM_CUSTOM = {"pcd", "bbox", "clip_ft", "text_ft", "n_points"}
# MapObjectList.load_serializable turns these back into `pcd` / `bbox`
SERIALISED_GEOMETRY = {"pcd_np": "pcd", "pcd_color_np": "pcd", "bbox_np": "bbox"}


def live_keys(serialised: dict) -> set[str]:
    return {SERIALISED_GEOMETRY.get(k, k) for k in serialised}


# upstream's own key after main()'s captioning: its merge rejects it too (the real-code test
# tests/test_upstream_real.py::test_ali_dev_merge_of_refined_objects), so a saved, captioned map
# cannot be merged by upstream as it is, refined or not; we neither add nor drop it
UPSTREAM_CAPTIONED = {"consolidated_caption"}


def test_refined_objects_only_carry_keys_upstream_merging_handles(refined_example):
    """(The default job on the example, run once for the session: `refined_example`.)"""
    record = refined_example.record
    handled = UPSTREAM_EXTEND | UPSTREAM_ADD | UPSTREAM_SKIP | UPSTREAM_CUSTOM
    refined = load_map(refined_example.out)
    source = load_map(refined_example.dir / "map.pkl.gz")
    assert record["placements"]
    for p in record["placements"]:
        obj = refined.objects[p["object_index"]]
        assert live_keys(obj) == live_keys(source.objects[p["object_index"]])      # no key added or dropped
        assert live_keys(obj) - UPSTREAM_CAPTIONED <= handled, live_keys(obj) - handled
    # our metadata lives at map level, keyed by object id and index
    ids = {str(o["id"]) for o in refined.objects}
    assert {p["object_id"] for p in refined.data["refobj"]["placements"]} <= ids


def test_object_order_and_count_are_kept_so_edges_stay_valid(refined_example):
    src, dst = load_map(refined_example.dir / "map.pkl.gz"), load_map(refined_example.out)
    assert dst.data["refobj"]["placements"]
    assert [o["id"] for o in src.objects] == [o["id"] for o in dst.objects]
