"""A stand-in for upstream's `conceptgraph/slam/rerun_realtime_mapping.py`, for tests only.

The real module needs upstream's source tree beside the checkout (tests/test_upstream_real.py
drives it where the unmodified snapshots exist, with its detector and CLIP imports stubbed); a
clean CI machine has neither, so this module reproduces the part our hooks rely on: `main()` holds a live object list in its local `objects` (open3d `pcd` and
`bbox`), calls `consolidate_captions(client, captions)` per object after the frame loop, then
`save_pointcloud(exp_suffix=..., exp_out_path=..., cfg=..., objects=..., ...)` and
`save_obj_json(exp_suffix, exp_out_path, objects)`, names looked up in this module's globals.
The frame loop is replaced by loading a saved map (`input_map`).
"""

import gzip
import json
import pickle
from pathlib import Path

import hydra
import numpy as np
import open3d as o3d
from omegaconf import DictConfig, OmegaConf

CALLS = []


def consolidate_captions(client, captions):
    CALLS.append("consolidate_captions")
    return captions[0] if captions else ""


def save_pointcloud(exp_suffix, exp_out_path, cfg, objects, obj_classes, latest_pcd_filepath=None,
                    create_symlink=True, edges=None):
    CALLS.append("save_pointcloud")
    serial = []
    for obj in objects:
        d = {k: v for k, v in obj.items() if k not in ("pcd", "bbox")}
        d["pcd_np"] = np.asarray(obj["pcd"].points)
        d["pcd_color_np"] = np.asarray(obj["pcd"].colors)
        d["bbox_np"] = np.asarray(obj["bbox"].get_box_points())
        serial.append(d)
    results = {"objects": serial, "cfg": OmegaConf.to_container(cfg, resolve=True), "class_names": obj_classes,
               "class_colors": {}, "edges": edges}
    Path(exp_out_path).mkdir(parents=True, exist_ok=True)
    with gzip.open(Path(exp_out_path) / f"pcd_{exp_suffix}.pkl.gz", "wb") as f:
        pickle.dump(results, f)


def save_obj_json(exp_suffix, exp_out_path, objects):
    CALLS.append("save_obj_json")
    out = {}
    for i, obj in enumerate(objects):
        box = obj["bbox"]
        out[f"object_{i + 1}"] = {"id": str(obj["id"]), "object_tag": obj["class_name"],
                                  "object_caption": obj.get("consolidated_caption", ""),
                                  "bbox_extent": [round(v, 2) for v in box.get_extent()],
                                  "bbox_center": [round(v, 2) for v in box.get_center()],
                                  "bbox_volume": round(float(np.prod(box.get_extent())), 2)}
    with open(Path(exp_out_path) / f"obj_json_{exp_suffix}.json", "w") as f:
        json.dump(out, f, indent=2)


def run(cfg: DictConfig):
    with gzip.open(cfg.input_map, "rb") as f:
        data = pickle.load(f)
    objects = []
    for d in data["objects"]:
        obj = {k: v for k, v in d.items() if k not in ("pcd_np", "pcd_color_np", "bbox_np")}
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(d["pcd_np"]))
        pcd.colors = o3d.utility.Vector3dVector(d["pcd_color_np"])
        obj["pcd"] = pcd
        obj["bbox"] = pcd.get_axis_aligned_bounding_box()
        objects.append(obj)
    CALLS.append("frame_loop_done")
    for obj in objects:
        obj["consolidated_caption"] = consolidate_captions(None, obj["captions"][:20])
    exp_out_path = Path(cfg.exp_out_path)
    if cfg.save_pcd:
        save_pointcloud(exp_suffix=cfg.exp_suffix, exp_out_path=exp_out_path, cfg=cfg, objects=objects,
                        obj_classes=data.get("class_names"), edges=None)
    if cfg.save_json:
        save_obj_json(cfg.exp_suffix, exp_out_path, objects)
    return objects


main = hydra.main(version_base=None, config_path="../hydra_configs", config_name="rerun_realtime_mapping")(run)

if __name__ == "__main__":
    main()
