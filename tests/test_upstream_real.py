"""The stage against the REAL upstream ConceptGraphs code (not tests/upstream_standin/).

Upstream is imported from the unmodified snapshots in <repo>/../shared/upstream/ (ali-dev at
dc00a8a, main at 5c4da70) through tests/upstream_real.py; the tests skip when the snapshots or
a package upstream really calls (torch, open3d) are missing. Maps are built with upstream's own
classes and saved with upstream's own functions, refined with our CLI, and read back, merged and
exported again with upstream's functions. Geometry comes from the embedded example scene
(`conceptgraphs_refobj.synth.example`), whose reference library our stage really places.
"""

from __future__ import annotations

import gzip
import json
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest

if str(Path(__file__).resolve().parent) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
from upstream_real import REALTIME_MODULE, UPSTREAM_ROOT, snapshot_dir, upstream_session  # noqa: E402

pytestmark = [
    pytest.mark.skipif(not UPSTREAM_ROOT.is_dir(), reason=f"upstream ConceptGraphs snapshots not found at "
                                                          f"{UPSTREAM_ROOT} (<repo>/../shared/upstream)"),
    # supervision 0.18 (upstream's version) warns about its own ColorPalette.default()
    pytest.mark.filterwarnings("ignore:default is deprecated:DeprecationWarning"),
]

SUFFIX = "upstream_real"
BG_CLASSES = ["wall", "floor", "ceiling"]          # upstream's default background classes
# what ali-dev's main() puts into an object (make_detection_list_from_pcd_and_gobs in
# slam/utils.py, plus `consolidated_caption` after the frame loop in rerun_realtime_mapping.py)
ALI_DEV_KEYS = {"id", "image_idx", "mask_idx", "color_path", "class_name", "class_id", "captions",
                "num_detections", "mask", "xyxy", "conf", "n_points", "contain_number", "inst_color",
                "is_background", "pcd", "bbox", "clip_ft", "num_obj_in_class", "curr_obj_num", "new_counter",
                "consolidated_caption"}
# what main's gobs_to_detection_list (slam/utils.py) puts into an object
MAIN_KEYS = {"image_idx", "mask_idx", "color_path", "class_name", "class_id", "num_detections", "mask", "xyxy",
             "conf", "n_points", "pixel_area", "contain_number", "inst_color", "is_background", "pcd", "bbox",
             "clip_ft", "text_ft"}


def compose_app(overrides=()):
    from hydra import compose, initialize_config_module

    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        return compose(config_name="refine_app", overrides=list(overrides))


def compose_refine_node(refs: Path):
    """`cfg.refine` as `+refine=on` composes it into a host app."""
    from hydra import compose, initialize_config_module

    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        return compose(config_name="refine/on", overrides=[f"refine.refs={refs}", "refine.progress=false"]).refine


def host_cfg(tmp: Path, **extra):
    """The upstream config keys the saving / merging code reads (values of ali-dev's
    hydra_configs/base_mapping.yaml and rerun_realtime_mapping.yaml; the voxel of the example map)."""
    from omegaconf import OmegaConf

    return OmegaConf.create({
        "device": "cpu", "dataset_root": str(tmp), "scene_id": "room0", "exp_suffix": SUFFIX,
        "latest_pcd_filepath": str(tmp / "latest_pcd_save"), "downsample_voxel_size": 0.02,
        "dbscan_remove_noise": True, "dbscan_eps": 0.1, "dbscan_min_points": 10, "spatial_sim_type": "overlap",
        "obj_min_points": 0, "obj_min_detections": 1, "skip_bg": False, "bg_classes": BG_CLASSES,
        "save_pcd": True, "save_json": True, **extra})


def upstream_cfg(tmp: Path, *overrides):
    """ali-dev's OWN `rerun_realtime_mapping` config (the snapshot's hydra_configs) with `+refine=on`
    composed in by our search-path plugin, `repo_root` at the snapshot as upstream expects. Every
    path upstream writes to points into `tmp`: upstream's `latest_pcd_filepath` is
    `${repo_root}/latest_pcd_save`, and save_pointcloud would put its symlink into ../shared."""
    from hydra import compose, initialize_config_dir

    snapshot = snapshot_dir("ali-dev")
    with initialize_config_dir(config_dir=str(snapshot / "conceptgraph" / "hydra_configs"), version_base=None):
        return compose(config_name="rerun_realtime_mapping", overrides=[
            "+refine=on", f"repo_root={snapshot}", f"latest_pcd_filepath={tmp / 'latest_pcd_save'}",
            f"dataset_root={tmp}", "scene_id=room0", f"exp_suffix={SUFFIX}", *overrides])


def example_objects(example_dir: Path) -> tuple[list[dict], list[str]]:
    with gzip.open(example_dir / "map.pkl.gz", "rb") as fh:
        data = pickle.load(fh)
    return data["objects"], list(data["class_names"])


def caption(cls: str) -> str:
    return f"a {cls} in the room"


def live_ali_dev_map(up, example_dir: Path, tmp: Path):
    """(objects, map_edges, obj_classes): a MapObjectList shaped like ali-dev main()'s after the
    frame loop and caption consolidation, with upstream's own boxes (get_bounding_box)."""
    import open3d as o3d
    import torch

    src, class_names = example_objects(example_dir)
    classes_file = tmp / "classes.txt"
    classes_file.write_text("\n".join(class_names) + "\n")
    obj_classes = up.general_utils.ObjectClasses(classes_file, bg_classes=BG_CLASSES, skip_bg=False)
    rng = np.random.default_rng(1)
    objects = up.MapObjectList(device="cpu")
    counts: dict[str, int] = {}
    for i, s in enumerate(src):
        cls = s["class_name"]
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(s["pcd_np"], np.float64)))
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(s["pcd_color_np"], np.float64))
        bbox = up.slam_utils.get_bounding_box("overlap", pcd)
        bbox.color = [0, 1, 0]
        n_det = int(rng.integers(3, 12))
        objects.append({
            "id": s["id"],
            "image_idx": [int(v) for v in rng.integers(0, 200, n_det)],
            "mask_idx": list(range(n_det)),
            "color_path": [str(tmp / f"results/frame{k:06d}.jpg") for k in range(n_det)],
            "class_name": cls,
            "class_id": [obj_classes.get_classes_arr().index(cls)] * n_det,
            "captions": [{"id": k + 1, "name": cls, "caption": caption(cls)} for k in range(n_det)],
            "num_detections": n_det,
            "mask": [np.zeros((6, 8), bool) for _ in range(n_det)],
            "xyxy": [np.array([1.0, 2.0, 5.0, 6.0], np.float32) for _ in range(n_det)],
            "conf": [np.float32(rng.uniform(0.3, 0.9)) for _ in range(n_det)],
            "n_points": len(pcd.points),
            "contain_number": [None] * n_det,
            "inst_color": rng.random(3),
            "is_background": cls in BG_CLASSES,
            "pcd": pcd,
            "bbox": bbox,
            "clip_ft": torch.from_numpy(np.asarray(s["clip_ft"], np.float32)),
            "num_obj_in_class": counts.get(cls, 0),
            # a creation counter, not the list position (merged-away objects leave gaps)
            "curr_obj_num": 3 * i + 5,
            "new_counter": 2 * i,
            "consolidated_caption": caption(cls),
        })
        counts[cls] = counts.get(cls, 0) + 1
    map_edges = up.MapEdgeMapping(objects)
    for a, b, rel in [(7, 3, "on top of"), (0, 3, "next to"), (1, 3, "next to"), (4, 9, "on top of"),
                      (2, 6, "next to")]:
        map_edges.add_or_update_edge(a, b, rel)
    return objects, map_edges, obj_classes


def live_main_map(up, example_dir: Path):
    """(objects, bg_objects): main-branch MapObjectLists (class_name and n_points are lists)."""
    import open3d as o3d
    import torch

    src, class_names = example_objects(example_dir)
    rng = np.random.default_rng(2)
    objects, bg_objects = up.MapObjectList(device="cpu"), up.MapObjectList(device="cpu")
    for s in src:
        cls = s["class_name"]
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(s["pcd_np"], np.float64)))
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(s["pcd_color_np"], np.float64))
        bbox = pcd.get_axis_aligned_bounding_box()      # main's default spatial_sim_type is "iou"
        bbox.color = [0, 1, 0]
        n_det = int(rng.integers(2, 6))
        obj = {
            "image_idx": list(range(n_det)), "mask_idx": [0] * n_det,
            "color_path": [f"results/frame{k:06d}.jpg" for k in range(n_det)],
            "class_name": [cls] * (n_det - 1) + ["chair" if cls == "table" else cls],
            "class_id": [class_names.index(cls)] * n_det, "num_detections": n_det,
            "mask": [np.zeros((6, 8), bool)] * n_det, "xyxy": [np.array([1.0, 2.0, 5.0, 6.0])] * n_det,
            "conf": [0.7] * n_det, "n_points": [len(pcd.points)] * n_det, "pixel_area": [48] * n_det,
            "contain_number": [None] * n_det, "inst_color": rng.random(3), "is_background": cls in BG_CLASSES,
            "pcd": pcd, "bbox": bbox, "clip_ft": torch.from_numpy(np.asarray(s["clip_ft"], np.float32)),
            "text_ft": torch.from_numpy(np.asarray(s["clip_ft"], np.float32)),
        }
        (bg_objects if cls in BG_CLASSES else objects).append(obj)
    return objects, bg_objects, class_names


def load_like_upstream(up, path: Path):
    """ali-dev's scripts/visualize_cfslam_results.py load_result: gzip pickle, then load_serializable."""
    with gzip.open(path, "rb") as fh:
        data = pickle.load(fh)
    objects = up.MapObjectList()
    objects.load_serializable(data["objects"])
    return data, objects


def refine_cli(map_path: Path, refs: Path, out: Path, obj_json: Path) -> dict:
    from conceptgraphs_refobj.refine import run

    return run(compose_app([f"map={map_path}", f"refs={refs}", f"out={out}", "progress=false",
                            f"obj_json={obj_json}"]))


def points(obj) -> np.ndarray:
    return np.asarray(obj["pcd"].points)


def same_cloud(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.allclose(a, b)


def output_index(p: dict) -> int:
    return int(p.get("output_index", p["object_index"]))


# --------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def ali_dev_run(example_dir, tmp_path_factory):
    """An ali-dev map saved by upstream's save_pointcloud, refined by our CLI."""
    tmp = tmp_path_factory.mktemp("ali_dev")
    with upstream_session("ali-dev") as up:
        objects, map_edges, obj_classes = live_ali_dev_map(up, example_dir, tmp)
        cfg = host_cfg(tmp)
        exp_out = tmp / "exps" / SUFFIX
        up.general_utils.save_pointcloud(exp_suffix=SUFFIX, exp_out_path=exp_out, cfg=cfg, objects=objects,
                                         obj_classes=obj_classes, latest_pcd_filepath=cfg.latest_pcd_filepath,
                                         create_symlink=True, edges=map_edges)
        # what main() writes next from the same live objects (the input map's scene graph)
        up.general_utils.save_obj_json(exp_suffix=SUFFIX, exp_out_path=exp_out, objects=objects)
        before = [points(o).copy() for o in objects]
        edges_before = sorted(map_edges.edges_by_index)
    saved = exp_out / f"pcd_{SUFFIX}.pkl.gz"
    live_obj_json = exp_out / f"obj_json_{SUFFIX}.json"
    out, obj_json = tmp / "refined.pkl.gz", tmp / "refined_obj.json"
    record = refine_cli(saved, example_dir / "refs", out, obj_json)
    return types.SimpleNamespace(tmp=tmp, saved=saved, out=out, obj_json=obj_json, record=record, before=before,
                                 edges_before=edges_before, live_obj_json=live_obj_json, cfg=cfg, latest=Path(cfg.latest_pcd_filepath))


@pytest.fixture(scope="module")
def main_run(example_dir, tmp_path_factory):
    """A main-branch map, in the layout cfslam_pipeline_batch.py saves, refined by our CLI."""
    from pathlib import PosixPath

    tmp = tmp_path_factory.mktemp("main")
    with upstream_session("main") as up:
        objects, bg_objects, class_names = live_main_map(up, example_dir)
        cfg = host_cfg(tmp, spatial_sim_type="iou", dbscan_eps=0.05)
        cfg.dataset_root = PosixPath(tmp)          # main's pipeline turns it into a Path before saving
        # the dict cfslam_pipeline_batch.py main() pickles (its save is inline code, not a function)
        results = {"objects": objects.to_serializable(), "bg_objects": bg_objects.to_serializable(), "cfg": cfg,
                   "class_names": class_names, "class_colors": {c: [0.5, 0.5, 0.5] for c in class_names}}
        before = [points(o).copy() for o in objects]
    saved = tmp / "pcd_saves" / "full_pcd_none_upstream_real.pkl.gz"
    saved.parent.mkdir()
    with gzip.open(saved, "wb") as fh:
        pickle.dump(results, fh)
    out, obj_json = tmp / "refined.pkl.gz", tmp / "refined_obj.json"
    record = refine_cli(saved, example_dir / "refs", out, obj_json)
    return types.SimpleNamespace(tmp=tmp, saved=saved, out=out, obj_json=obj_json, record=record, before=before,
                                 cfg=cfg)


# --------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("branch", ["ali-dev", "main"])
def test_list_classes_need_and_get_the_py311_fix(branch, caplog):
    import logging

    before = {n: m for n, m in sys.modules.items() if n == "conceptgraph" or n.startswith("conceptgraph.")}
    with caplog.at_level(logging.INFO, logger="conceptgraphs_refobj.upstream"), upstream_session(branch) as up:
        original = up.original_classes["MapObjectList"]
        if sys.version_info >= (3, 11):
            with pytest.raises(TypeError, match="keyword"):
                original(device="cpu")
        fixed = up.MapObjectList(device="cpu")
        assert isinstance(fixed, original) and fixed.device == "cpu" and len(fixed) == 0
        # every loaded upstream module sees the fixed classes
        assert up.slam_utils.MapObjectList is up.MapObjectList
        assert up.slam_utils.DetectionList is up.DetectionList
        assert isinstance(up.DetectionList(device="cpu"), up.original_classes["DetectionList"])
        if sys.version_info >= (3, 11):
            assert up.fixed_names == ["DetectionList", "MapObjectList"]
            assert "given an __init__ that accepts device=" in caplog.text     # the shim says so
    # the snapshot's modules are gone again (a stand-in imported earlier by another test is back)
    assert {n: m for n, m in sys.modules.items() if n == "conceptgraph" or n.startswith("conceptgraph.")} == before


def test_upstream_save_pointcloud_writes_a_map_our_loader_reads(ali_dev_run):
    from conceptgraphs_refobj.io.mapfile import load_map

    assert ali_dev_run.latest.is_symlink() and ali_dev_run.latest.resolve() == ali_dev_run.saved.resolve()
    mf = load_map(ali_dev_run.saved)
    assert mf.layout == "ali-dev"
    assert set(mf.data) == {"objects", "cfg", "class_names", "class_colors", "edges"}
    assert len(mf.objects) == len(ali_dev_run.before)
    serial_keys = (ALI_DEV_KEYS - {"pcd", "bbox"}) | {"pcd_np", "pcd_color_np", "bbox_np"}
    assert all(set(o) == serial_keys for o in mf.objects)
    assert set(mf.data["edges"]) == {"edges", "objects"} and len(mf.data["edges"]["edges"]) == 5
    # upstream's boxes are oriented boxes ("overlap"): 8 corners, not axis-aligned in general
    assert all(np.asarray(o["bbox_np"]).shape == (8, 3) for o in mf.objects)


def test_upstreams_own_config_saves_a_map_we_load_and_writes_nothing_beside_the_snapshot(example_dir, tmp_path):
    """Issue: composed with repo_root at the snapshot, upstream's latest_pcd_filepath put a symlink
    to a temporary file into ../shared/upstream/concept-graphs-ali-dev/. With that path in tmp, the
    snapshot is untouched, and the map upstream's save_pointcloud writes from its own config loads."""
    from support import tree_changes, tree_snapshot

    from conceptgraphs_refobj.io.mapfile import load_map

    before = tree_snapshot(UPSTREAM_ROOT)
    with upstream_session("ali-dev") as up:
        cfg = upstream_cfg(tmp_path)
        assert cfg.refine.seed == 0 and Path(cfg.latest_pcd_filepath).parent == tmp_path
        objects, map_edges, obj_classes = live_ali_dev_map(up, example_dir, tmp_path)
        exp_out = tmp_path / "exps" / SUFFIX
        up.general_utils.save_pointcloud(exp_suffix=cfg.exp_suffix, exp_out_path=exp_out, cfg=cfg, objects=objects,
                                         obj_classes=obj_classes, latest_pcd_filepath=cfg.latest_pcd_filepath,
                                         create_symlink=True, edges=map_edges)
    latest = tmp_path / "latest_pcd_save"
    assert latest.is_symlink() and latest.resolve() == (exp_out / f"pcd_{SUFFIX}.pkl.gz").resolve()
    mf = load_map(latest)
    assert len(mf.objects) == len(objects) and not mf.faults
    assert mf.data["cfg"]["repo_root"] == str(snapshot_dir("ali-dev"))
    assert tree_changes(before, tree_snapshot(UPSTREAM_ROOT)) == []


def test_upstreams_own_config_refuses_a_mistyped_override_with_the_nearest_key():
    """The card's command with upstream checks its command line against upstream's own config."""
    from conceptgraphs_refobj.hydra_cli import OverrideError, check_overrides

    configs = snapshot_dir("ali-dev") / "conceptgraph" / "hydra_configs"
    if not (configs / "rerun_realtime_mapping.yaml").is_file():
        pytest.skip(f"no upstream hydra_configs at {configs}")
    check_overrides("rerun_realtime_mapping", ["+refine=on", "stride=5"], config_dir=str(configs))
    with pytest.raises(OverrideError, match=r"strid=5: no key 'strid' in the configuration \(did you mean 'stride'\?\)"):
        check_overrides("rerun_realtime_mapping", ["+refine=on", "strid=5"], config_dir=str(configs))
    with pytest.raises(OverrideError, match=r"did you mean 'refine.seed'"):
        check_overrides("rerun_realtime_mapping", ["+refine=on", "refine.sed=1"], config_dir=str(configs))


def test_refine_cli_places_references_in_an_upstream_saved_map(ali_dev_run):
    placed = {output_index(p): p["ref_label"] for p in ali_dev_run.record["placements"]}
    assert sorted(set(placed.values())) == ["chair", "couch", "table"], ali_dev_run.record["placements"]
    assert len(placed) >= 3


def test_refined_map_loads_with_upstream_loader_and_edge_mapping_shows_refined_geometry(ali_dev_run):
    with upstream_session("ali-dev") as up:
        data, objects = load_like_upstream(up, ali_dev_run.out)
        edge_map = up.MapEdgeMapping(up.MapObjectList())
        edge_map.load_serializable(data["edges"])
        record = data["refobj"]
        index_map = record.get("index_map", list(range(len(ali_dev_run.before))))
        placed = {output_index(p) for p in record["placements"]}
        assert placed
        for old, new in enumerate(index_map):
            if new is None:
                continue
            moved = not same_cloud(points(objects[new]), ali_dev_run.before[old])
            assert moved == (new in placed), f"object {old} -> {new}: moved={moved}, placed={new in placed}"
        assert len(edge_map.objects) == len(objects)
        for a, b in zip(objects, edge_map.objects):
            assert same_cloud(points(a), points(b))
            assert np.allclose(a["bbox"].extent, b["bbox"].extent) and a["id"] == b["id"]
        remapped = sorted((index_map[a], index_map[b]) for a, b in ali_dev_run.edges_before)
        assert sorted(edge_map.edges_by_index) == remapped
        # upstream's load_serializable turns the saved corners into an OrientedBoundingBox: it
        # must enclose the refined points
        for i in placed:
            box, pts = objects[i]["bbox"], points(objects[i])
            inside = box.get_point_indices_within_bounding_box(objects[i]["pcd"].points)
            assert len(inside) >= 0.99 * len(pts)
            assert objects[i]["n_points"] == len(pts)


def pickle_globals(path: Path) -> set[tuple[str, str]]:
    """(module, name) of every global a gzip pickle refers to (it is loaded to find them)."""
    found = set()

    class Recorder(pickle.Unpickler):
        def find_class(self, module, name):
            found.add((module, name))
            return super().find_class(module, name)

    with gzip.open(path, "rb") as fh:
        Recorder(fh).load()
    return found


def test_refined_map_loads_in_upstreams_numpy_1_environment(ali_dev_run):
    """Upstream pins numpy 1.24 (Python 3.10), which has neither `numpy._core` nor `numpy.dtypes`:
    the refined map must name only modules that exist there, even though upstream's own
    save_pointcloud, run here under numpy 2, wrote `numpy._core` names into the input."""
    refined = {m for m, _ in pickle_globals(ali_dev_run.out)}
    assert not {m for m in refined if m.startswith(("numpy._core", "numpy.dtypes"))}, refined
    assert "numpy.core.multiarray" in refined
    if int(np.__version__.split(".")[0]) >= 2:
        assert any(m.startswith("numpy._core") for m, _ in pickle_globals(ali_dev_run.saved))


def test_ali_dev_merge_of_refined_objects(ali_dev_run):
    """Upstream's merge refuses `consolidated_caption` (which its own main() adds): the same
    error on the input map and on the refined one, and no other key. Without it, refined
    objects merge both ways."""
    with upstream_session("ali-dev") as up:
        merge = up.slam_utils.merge_obj2_into_obj1
        params = dict(downsample_voxel_size=0.02, dbscan_remove_noise=True, dbscan_eps=0.1, dbscan_min_points=10,
                      spatial_sim_type="overlap", device="cpu", run_dbscan=True)
        _, unrefined = load_like_upstream(up, ali_dev_run.saved)
        _, refined = load_like_upstream(up, ali_dev_run.out)
        i = output_index(ali_dev_run.record["placements"][0])
        j = next(k for k in range(len(refined)) if k != i and not refined[k]["is_background"]
                 and k not in {output_index(p) for p in ali_dev_run.record["placements"]})
        errors = []
        for objs in (unrefined, refined):
            with pytest.raises(ValueError, match="Unhandled keys") as exc:
                merge(objs[i], objs[j], **params)
            errors.append(str(exc.value))
        assert errors[0] == errors[1] == ("Unhandled keys detected in obj2: {'consolidated_caption'}. Please update "
                                          "the merge function to handle these attributes.")
        # the workaround a host needs for any saved, captioned map (refined or not)
        _, refined = load_like_upstream(up, ali_dev_run.out)
        for o in refined:
            o.pop("consolidated_caption")
        a, b = refined[i], refined[j]
        n_det = a["num_detections"] + b["num_detections"]
        merged = merge(a, b, **params)
        assert merged["num_detections"] == n_det
        assert merged["n_points"] == len(points(merged)) > 0
        assert len(merged["captions"]) == n_det and len(merged["class_id"]) == n_det
        _, again = load_like_upstream(up, ali_dev_run.out)
        for o in again:
            o.pop("consolidated_caption")
        merged = merge(again[j], again[i], **params)          # the refined object as obj2
        assert merged["n_points"] == len(points(merged)) > 0


def test_main_layout_refines_and_merges_with_main_branch(main_run):
    from conceptgraphs_refobj.io.mapfile import load_map

    assert load_map(main_run.saved).layout == "main"
    placed = {output_index(p) for p in main_run.record["placements"]}
    assert {p["ref_label"] for p in main_run.record["placements"]} == {"chair", "couch", "table"}
    with upstream_session("main") as up:
        data, objects = load_like_upstream(up, main_run.out)
        assert type(data["cfg"]).__name__ == "DictConfig"
        bg = up.MapObjectList()
        bg.load_serializable(data["bg_objects"])
        assert len(bg) == 1
        index_map = data["refobj"].get("index_map", list(range(len(main_run.before))))
        for old, new in enumerate(index_map):
            if new is not None:
                assert (not same_cloud(points(objects[new]), main_run.before[old])) == (new in placed)
        for i in placed:
            assert isinstance(objects[i]["class_name"], list)
            assert objects[i]["n_points"] == [len(points(objects[i]))]      # one-entry list, as documented
            assert set(objects[i]) == MAIN_KEYS
        i = min(placed)
        j = next(k for k in range(len(objects)) if k not in placed)
        n_i, n_j = list(objects[i]["n_points"]), list(objects[j]["n_points"])   # merge extends in place
        names = objects[i]["class_name"] + objects[j]["class_name"]
        merged = up.slam_utils.merge_obj2_into_obj1(main_run.cfg, objects[i], objects[j], run_dbscan=True)
        assert merged["n_points"] == n_i + n_j              # main concatenates the per-detection lists
        assert merged["class_name"] == names
        assert len(points(merged)) > 0
        _, again = load_like_upstream(up, main_run.out)
        merged = up.slam_utils.merge_obj2_into_obj1(main_run.cfg, again[j], again[i], run_dbscan=True)
        assert merged["n_points"] == n_j + n_i and merged["class_name"][-len(n_i):] == names[:len(n_i)]


def compare_obj_json(ours: dict, theirs: dict, axis_order: bool = True) -> list[str]:
    """Field-by-field differences (empty: compatible). Both sides round to 2 decimals, so values
    may differ by one unit in the last place. `axis_order=False` compares extents as sorted
    triples (see test_our_obj_json_matches_upstream_save_obj_json for why)."""
    problems = []
    if set(ours) != set(theirs):
        problems.append(f"keys: ours {sorted(set(ours) - set(theirs))} extra, theirs "
                        f"{sorted(set(theirs) - set(ours))} extra")
    for key in sorted(set(ours) & set(theirs)):
        a, b = ours[key], theirs[key]
        for f in ("id", "object_tag", "object_caption"):
            if a[f] != b[f]:
                problems.append(f"{key}.{f}: ours {a[f]!r}, upstream {b[f]!r}")
        if not np.allclose(a["bbox_center"], b["bbox_center"], atol=0.0101):
            problems.append(f"{key}.bbox_center: ours {a['bbox_center']}, upstream {b['bbox_center']}")
        ea, eb = (a["bbox_extent"], b["bbox_extent"]) if axis_order else (sorted(a["bbox_extent"]),
                                                                           sorted(b["bbox_extent"]))
        if not np.allclose(ea, eb, atol=0.0101):
            problems.append(f"{key}.bbox_extent: ours {a['bbox_extent']}, upstream {b['bbox_extent']}")
        # from the rounded extents on both sides: at most the effect of 0.01 on one extent
        if abs(a["bbox_volume"] - b["bbox_volume"]) > 0.0101 + 0.01 * sum(
                np.prod(a["bbox_extent"]) / max(e, 1e-9) for e in a["bbox_extent"]):
            problems.append(f"{key}.bbox_volume: ours {a['bbox_volume']}, upstream {b['bbox_volume']}")
    return problems


def test_our_obj_json_matches_upstream_save_obj_json(ali_dev_run):
    """Ours (refine CLI `obj_json=`) vs upstream's save_obj_json on the refined objects as
    upstream's loader rebuilds them. One justified difference: upstream's load_serializable
    re-fits an OrientedBoundingBox to the 8 saved corners (create_from_points), whose axes may come
    out in another order than the saved box's, so `bbox_extent` can be a permutation of ours; it
    does so for an object the stage never touched too (upstream's own round trip). Ours keeps the
    saved box's axis order, which is what upstream's save_obj_json writes from its live objects
    (checked exactly on the unrefined objects)."""
    ours = json.loads(ali_dev_run.obj_json.read_text())
    with upstream_session("ali-dev") as up:
        _, objects = load_like_upstream(up, ali_dev_run.out)
        up.general_utils.save_obj_json(exp_suffix="check", exp_out_path=ali_dev_run.tmp / "upstream_json",
                                       objects=objects)
        _, unrefined = load_like_upstream(up, ali_dev_run.saved)
        up.general_utils.save_obj_json(exp_suffix="unrefined", exp_out_path=ali_dev_run.tmp / "upstream_json",
                                       objects=unrefined)
    theirs = json.loads((ali_dev_run.tmp / "upstream_json" / "obj_json_check.json").read_text())
    round_trip = json.loads((ali_dev_run.tmp / "upstream_json" / "obj_json_unrefined.json").read_text())
    live = json.loads(ali_dev_run.live_obj_json.read_text())
    placed = {f"object_{output_index(p) + 1}" for p in ali_dev_run.record["placements"]}
    assert placed and all("reference" in ours[k] for k in placed)
    assert not any("reference" in v for k, v in ours.items() if k not in placed)
    for v in ours.values():
        v.pop("reference", None)
    assert compare_obj_json(ours, theirs, axis_order=False) == []
    # the axis order differences all come from upstream's loader, not from the stage: its own
    # round trip of the unrefined map permutes the same way wherever the stage left the object alone
    permuted = [k for k in ours if ours[k]["bbox_extent"] != theirs[k]["bbox_extent"]]
    for k in set(permuted) - placed:
        assert theirs[k]["bbox_extent"] == round_trip[k]["bbox_extent"] != live[k]["bbox_extent"]
    # unrefined objects: ours == upstream's save_obj_json on the live objects, axis order included
    unplaced = {k: v for k, v in ours.items() if k not in placed}
    assert compare_obj_json(unplaced, {k: live[k] for k in unplaced}) == []
    assert all(ours[k]["bbox_extent"] == live[k]["bbox_extent"] for k in unplaced)


class FakeOpenAI:
    """An OpenAI client object for upstream's consolidate_captions: answers with the first caption."""

    def __init__(self):
        self.calls = 0
        self.chat = types.SimpleNamespace(completions=types.SimpleNamespace(create=self.create))

    def create(self, model, messages, response_format):
        self.calls += 1
        first = messages[-1]["content"].split("\n")[1]
        msg = types.SimpleNamespace(content=json.dumps({"consolidated_caption": f"consolidated: {first}"}))
        return types.SimpleNamespace(choices=[types.SimpleNamespace(message=msg)])


def after_frame_loop(rt, cfg, objects, map_edges, obj_classes, openai_client, exp_out_path):
    """The calls ali-dev's main() makes after its frame loop (rerun_realtime_mapping.py, "LOOP OVER"
    to save_obj_json), through the module's globals, as main() looks them up; `objects` and
    `cfg` are locals here as they are there (the hook reads them from the calling frame)."""
    for obj in objects:
        obj["consolidated_caption"] = rt.consolidate_captions(openai_client, obj["captions"][:20])
    rt.save_pointcloud(exp_suffix=cfg.exp_suffix, exp_out_path=exp_out_path, cfg=cfg, objects=objects,
                       obj_classes=obj_classes, latest_pcd_filepath=cfg.latest_pcd_filepath, create_symlink=True,
                       edges=map_edges)
    rt.save_obj_json(exp_suffix=cfg.exp_suffix, exp_out_path=exp_out_path, objects=objects)


def test_hook_inside_upstream_realtime_module(example_dir, tmp_path):
    pytest.importorskip("supervision", reason="conceptgraph.slam.rerun_realtime_mapping calls supervision at "
                                              "import time (utils/vis.py: ColorPalette.default()); "
                                              "pip install supervision==0.18.0")
    from conceptgraphs_refobj.upstream import install_hooks

    with upstream_session("ali-dev", extra_modules=(REALTIME_MODULE,)) as up:
        rt = up.modules[REALTIME_MODULE]
        assert rt.MapObjectList is up.MapObjectList      # what main() constructs with device=
        objects, map_edges, obj_classes = live_ali_dev_map(up, example_dir, tmp_path)
        for o in objects:
            del o["consolidated_caption"]                  # main() adds it after the loop
        before = [points(o).copy() for o in objects]
        cfg = host_cfg(tmp_path, refine=compose_refine_node(example_dir / "refs"))
        hook = install_hooks(rt)
        client = FakeOpenAI()
        exp_out = tmp_path / "exps" / SUFFIX
        after_frame_loop(rt, cfg, objects, map_edges, obj_classes, client, exp_out)
        assert hook.calls == 1 and hook.trigger == "consolidate_captions"
        assert client.calls == len(objects)
        placed = {d.object_index for d in hook.report.placements}
        assert len(placed) >= 3
        assert len(objects) == len(before)        # nothing removed (absorb is off in a host)
        for i, o in enumerate(objects):
            assert (not same_cloud(points(o), before[i])) == (i in placed)
            assert set(o) == ALI_DEV_KEYS
        data, loaded = load_like_upstream(up, exp_out / f"pcd_{SUFFIX}.pkl.gz")
        assert "refobj" in data and len(data["refobj"]["placements"]) == len(placed)
        edge_map = up.MapEdgeMapping(up.MapObjectList())
        edge_map.load_serializable(data["edges"])
        for i in placed:
            assert same_cloud(points(loaded[i]), points(objects[i]))
            assert same_cloud(points(edge_map.objects[i]), points(objects[i]))
        entries = json.loads((exp_out / f"obj_json_{SUFFIX}.json").read_text())
        for i, o in enumerate(objects):
            e = entries[f"object_{i + 1}"]
            assert e["id"] == o["curr_obj_num"] and e["object_caption"] == f"consolidated: {caption(o['class_name'])}"
            assert ("reference" in e) == (i in placed)
            assert e["bbox_extent"] == [round(v, 2) for v in o["bbox"].extent]


def periodic_save(rt, cfg, objects, obj_classes, exp_out_path, frame_idx, dataset):
    """The save ali-dev's main() makes inside its frame loop with `periodically_save_pcd=true`
    (no `edges=`); `frame_idx` and `dataset` are locals there as here."""
    rt.save_pointcloud(exp_suffix=cfg.exp_suffix, exp_out_path=exp_out_path, cfg=cfg, objects=objects,
                       obj_classes=obj_classes, latest_pcd_filepath=cfg.latest_pcd_filepath, create_symlink=True)


def test_periodic_saves_in_the_frame_loop_do_not_run_the_stage(example_dir, tmp_path):
    """Issue: with periodically_save_pcd the first in-loop save ran the stage on a partial map,
    never again. Now the stage waits for the finished map (the captions after the loop)."""
    pytest.importorskip("supervision", reason="conceptgraph.slam.rerun_realtime_mapping needs supervision==0.18.0")
    from conceptgraphs_refobj.upstream import install_hooks

    with upstream_session("ali-dev", extra_modules=(REALTIME_MODULE,)) as up:
        rt = up.modules[REALTIME_MODULE]
        objects, map_edges, obj_classes = live_ali_dev_map(up, example_dir, tmp_path)
        for o in objects:
            del o["consolidated_caption"]
        before = [points(o).copy() for o in objects]
        cfg = host_cfg(tmp_path, refine=compose_refine_node(example_dir / "refs"))
        hook = install_hooks(rt)
        exp_out = tmp_path / "exps" / SUFFIX
        frames = range(10)
        for frame_idx in (0, 4, 8):
            periodic_save(rt, cfg, objects, obj_classes, exp_out, frame_idx, frames)
            assert hook.calls == 0
            data, _ = load_like_upstream(up, exp_out / f"pcd_{SUFFIX}.pkl.gz")
            assert "refobj" not in data
        assert all(same_cloud(points(o), b) for o, b in zip(objects, before))
        after_frame_loop(rt, cfg, objects, map_edges, obj_classes, FakeOpenAI(), exp_out)
        assert hook.calls == 1 and hook.trigger == "consolidate_captions" and hook.report.placements
        data, _ = load_like_upstream(up, exp_out / f"pcd_{SUFFIX}.pkl.gz")
        assert len(data["refobj"]["placements"]) == len(hook.report.placements)


def test_host_clip_is_used_on_its_own_device_or_not_at_all():
    """Issue: the stage built its CLIP embedder on the CPU while upstream moved the model to
    cfg.device, and ignored refine.embedder. The device now follows the model's weights, and
    refine.use_host_clip=false keeps the configured embedder."""
    import torch
    from omegaconf import OmegaConf

    from conceptgraphs_refobj.host import host_embedder

    model = torch.nn.Linear(4, 4, device="meta")          # weights on a device that is not the CPU
    node = OmegaConf.create({"use_host_clip": True, "embedder": {"_target_": "x.OpenClipEmbedder", "prompt": "a {}"}})
    emb = host_embedder(node, model, tokenizer := object())
    assert emb.device == "meta" and emb.prompt == "a {}" and emb._model is model and emb._tokenizer is tokenizer
    assert host_embedder(OmegaConf.create({"use_host_clip": False}), model, tokenizer) is None
    assert host_embedder(node, None, None) is None


def test_refine_off_saves_what_a_run_without_the_package_saves(example_dir, tmp_path):
    """Issue: upstream saves its whole cfg, which with `+refine=off` held our `refine` node, so
    the map differed from a run without the stage. The hook now saves the cfg without it."""
    pytest.importorskip("supervision", reason="conceptgraph.slam.rerun_realtime_mapping needs supervision==0.18.0")
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj.upstream import install_hooks

    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        off_node = compose(config_name="refine/off").refine
    saved = {}
    with upstream_session("ali-dev", extra_modules=(REALTIME_MODULE,)) as up:
        rt = up.modules[REALTIME_MODULE]
        install_hooks(rt)
        for name, extra in (("plain", {}), ("off", {"refine": off_node})):
            (tmp_path / name).mkdir()
            objects, map_edges, obj_classes = live_ali_dev_map(up, example_dir, tmp_path / name)
            cfg = host_cfg(tmp_path, **extra)
            exp_out = tmp_path / name / "exps" / SUFFIX
            after_frame_loop(rt, cfg, objects, map_edges, obj_classes, FakeOpenAI(), exp_out)
            assert ("refine" in cfg) == (name == "off")              # the host's own cfg is untouched
            saved[name], _ = load_like_upstream(up, exp_out / f"pcd_{SUFFIX}.pkl.gz")
    assert "refine" not in saved["off"]["cfg"] and "refobj" not in saved["off"]
    assert saved["off"]["cfg"] == saved["plain"]["cfg"]
    assert set(saved["off"]) == set(saved["plain"])
    for a, b in zip(saved["off"]["objects"], saved["plain"]["objects"]):
        assert np.array_equal(a["pcd_np"], b["pcd_np"])
