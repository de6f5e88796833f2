"""A Scan2CAD case (a real scan as a map, CAD models, their annotated poses) scored against truth.

`truth.json`, per reference: `T_map_ref` (map <- CAD), the CAD's symmetry `sym` about its up
(y) axis, and `object_index`, the map object it sits on. A reference placed on its own object
is right within 20 deg / 20 cm (Scan2CAD's rule). A reference placed on another object that
Scan2CAD aligned a CAD to is compared with *that* CAD's pose (ShapeNet models share one
canonical frame): a look-alike model in the right pose, but on a wrong object.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def score_case(data: Path, rec: dict, refined: Path) -> dict:
    """Per-reference rows against truth.json, counts, and the metrics before and after."""
    from ..io.references import Sampling, load_library
    from .maps import evaluate_map
    from .poses import centre_error, sym_rotation_error, symmetry_rotations

    truth = json.loads((data / "truth.json").read_text())
    lib = {r.id: r for r in load_library(data / "refs", seed=0, sampling=Sampling())}
    by_object = {t["object_index"]: rid for rid, t in truth.items()}
    rows = []
    for rid, t in truth.items():
        T_true = np.asarray(t["T_map_ref"])
        placed = [p for p in rec.get("placements", []) if p["ref_id"] == rid]
        rejected = [p for p in rec.get("rejected", []) if p["ref_id"] == rid and p["object_index"] == t["object_index"]]
        row = {"ref": rid, "object": t["object_index"], "placed_on": [p["object_index"] for p in placed],
               "status": "not placed", "rot": None, "trans": None, "fitness": None, "coverage": None,
               "quality": None, "note": rejected[0]["reason"] if rejected else "", "rejected_pose_right": None}
        if rejected and rejected[0].get("T_map_ref") is not None:     # was the refused pose right?
            Tr = np.asarray(rejected[0]["T_map_ref"])
            rr = sym_rotation_error(T_true[:3, :3], Tr[:3, :3], symmetry_rotations(t["sym"]))
            row["rejected_pose_right"] = bool(rr <= 20 and centre_error(T_true, Tr, lib[rid].points) <= 0.2)
        for p in placed:
            T = np.asarray(p["T_map_ref"])
            if p["object_index"] == t["object_index"]:
                rot = sym_rotation_error(T_true[:3, :3], T[:3, :3], symmetry_rotations(t["sym"]))
                trans = centre_error(T_true, T, lib[rid].points)
                row.update(rot=rot, trans=trans, fitness=p["fitness"], coverage=p["coverage"],
                           quality=p.get("quality"), status="right" if rot <= 20 and trans <= 0.2 else "WRONG POSE")
            else:
                other = by_object.get(p["object_index"])
                note = f"on object {p['object_index']}"
                if other is not None and not truth[other].get("exact"):
                    To = np.asarray(truth[other]["T_map_ref"])
                    r2 = sym_rotation_error(To[:3, :3], T[:3, :3], symmetry_rotations(truth[other]["sym"]))
                    c2 = float(np.linalg.norm(T[:3, :3] @ lib[rid].points.mean(0) + T[:3, 3]
                                              - (To[:3, :3] @ lib[other].points.mean(0) + To[:3, 3])))
                    note += f" ({other}'s; {r2:.0f} deg / {c2 * 100:.0f} cm from its pose)"
                row["wrong_objects"] = row.get("wrong_objects", []) + [note]
                if other is None:
                    row.setdefault("other_poses", []).append(None)
                elif not truth[other].get("exact"):
                    row.setdefault("other_poses", []).append({"object": p["object_index"], "rot": r2, "trans": c2})
        if row.get("wrong_objects"):
            row["status"] = "WRONG OBJECT" if row["status"] != "right" else "right + wrong object"
        rows.append(row)
    within = lambda r_tol, t_tol: sum(1 for r in rows if r["rot"] is not None and r["rot"] <= r_tol  # noqa: E731
                                      and r["trans"] <= t_tol)
    before = evaluate_map(data / "map.pkl.gz", data / "gt.npz")
    after = evaluate_map(refined, data / "gt.npz")
    return {"rows": rows, "n": len(rows), "within_20": within(20, 0.2), "within_10": within(10, 0.1),
            "wrong_pose": sum(r["status"] == "WRONG POSE" for r in rows),
            "wrong_object": sum(len(r.get("wrong_objects", [])) for r in rows),
            "placements": len(rec.get("placements", [])),
            "before": {k: before[k] for k in ("miou", "giou", "unmatched", "orphans", "n_gt", "n_pred")},
            "after": {k: after[k] for k in ("miou", "giou", "unmatched", "orphans", "n_gt", "n_pred")}}




# -- the exact-reference variant ------------------------------------------------------------
EXACT_LABELS = {"chair": "dining chair", "table": "dining table", "trash can": "waste bin"}


def exact_variant(data: Path, out: Path, seed: int = 0, keep: float = 0.6, declare_up: bool = False) -> Path:
    """A second data kind from the same real scan: *exact* references cut from it.

    Each Scan2CAD-annotated object of the scan (its map segments joined: the scan splits some
    chairs into an upper and a legs segment) becomes a reference: its real scan points, resampled
    at 1.5 cm and moved into a frame of their own (centred, randomly rotated), with the label a
    user would type (`EXACT_LABELS`: "dining chair", "waste bin"). The map keeps one segment per
    object: what a short camera sweep sees of it (the points facing a camera 2.5 m away at a
    random azimuth, `keep` of them nearest to it). Writes `out/{map.pkl.gz, refs/, truth.json,
    gt.npz}` in the layout of the approximate case, so `score_case` scores it. `declare_up`: each
    reference declares its `up` (the scan's +z in the reference's frame: a user knows which way
    up the object they scanned stood); the draws, and so the case, are otherwise the same."""
    import open3d as o3d
    import yaml

    from ..geometry import random_rotation, rigid, transform_points, voxel_downsample
    from ..io.atomic import atomic_write
    from ..io.mapfile import MapFile, load_map, save_map

    rng = np.random.default_rng(seed)
    truth = json.loads((data / "truth.json").read_text())
    src = load_map(data / "map.pkl.gz")
    objs = src.objects
    gt = np.load(data / "gt.npz")
    from scipy.spatial import cKDTree

    tree = cKDTree(gt["points"])
    inst_of = {}
    for i, o in enumerate(objs):
        if o.get("is_background"):
            continue
        d, idx = tree.query(np.asarray(o["pcd_np"]), k=1)
        if np.median(d) < 0.1:
            ids, counts = np.unique(gt["instance"][idx], return_counts=True)
            inst_of[i] = int(ids[np.argmax(counts)])
    # instance id -> reference id, through the truth's object index
    ref_of_inst = {inst_of[t["object_index"]]: rid for rid, t in truth.items() if t["object_index"] in inst_of}
    (out / "refs").mkdir(parents=True, exist_ok=True)
    new_objs, manifest, new_truth, used = [], [], {}, set()
    gt_pts, gt_inst, gt_lab = [], [], []
    for i, o in enumerate(objs):
        inst = inst_of.get(i)
        rid = ref_of_inst.get(inst) if inst is not None else None
        if rid is None:
            new_objs.append(o)
            continue
        if rid in used:
            continue                      # a fragment, joined to the first segment of its object
        used.add(rid)
        members = [j for j, k in inst_of.items() if k == inst]
        pts = np.concatenate([np.asarray(objs[j]["pcd_np"]) for j in members])
        cols = np.concatenate([np.asarray(objs[j]["pcd_color_np"]) for j in members])
        # the reference: the whole scanned object, resampled, in a frame of its own
        ref_pts, ref_cols = voxel_downsample(pts + rng.normal(scale=0.002, size=pts.shape), 0.015, cols)
        R = random_rotation(rng)
        c = ref_pts.mean(axis=0)
        T_ref_map = rigid(R, -R @ c)
        local = transform_points(T_ref_map, ref_pts)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(local))
        pcd.colors = o3d.utility.Vector3dVector(np.clip(ref_cols, 0, 1))
        o3d.io.write_point_cloud(str(out / "refs" / f"{rid}.ply"), pcd)
        cat = truth[rid]["category"]
        entry = {"id": rid, "label": EXACT_LABELS.get(cat, cat), "file": f"{rid}.ply"}
        if declare_up:
            entry["up"] = [round(float(x), 9) for x in R @ np.array([0.0, 0.0, 1.0])]
        floor = [np.asarray(o["pcd_np"]) for o in objs if o.get("class_name") == "floor"]
        if floor and pts[:, 2].min() > np.median(np.concatenate(floor)[:, 2]) + 0.15:
            entry["supported"] = False    # the scan kept no legs (a table top): it rests on nothing seen
        manifest.append(entry)
        # the observation: what a camera 2.5 m away at 1.4 m height sees, nearest `keep` of it
        az = rng.uniform(0, 2 * np.pi)
        centre = pts.mean(axis=0)
        cam = centre + np.array([2.5 * np.cos(az), 2.5 * np.sin(az), 0.0])
        cam[2] = 1.4
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        _, vis = cloud.hidden_point_removal(cam, 100.0 * np.linalg.norm(cam - centre))
        vis = np.asarray(vis)
        d = np.linalg.norm(pts[vis] - cam, axis=1)
        vis = vis[d <= np.quantile(d, keep)] if len(vis) > 50 else vis
        seen = dict(objs[members[0]])
        seen["pcd_np"], seen["pcd_color_np"] = pts[vis], cols[vis]
        seen["bbox_np"] = np.asarray(o3d.geometry.AxisAlignedBoundingBox.create_from_points(
            o3d.utility.Vector3dVector(pts[vis])).get_box_points())
        if "n_points" in seen:
            seen["n_points"] = int(len(vis))
        if cat == "trash can":
            seen["class_name"] = "trashcan"   # the map's class; the user types "waste bin"
        gt_pts.append(pts)
        gt_inst.append(np.full(len(pts), len(gt_lab)))
        gt_lab.append(cat)
        new_truth[rid] = {"T_map_ref": np.linalg.inv(T_ref_map).tolist(), "sym": "__SYM_NONE",
                          "category": cat, "object_index": len(new_objs), "object_class": seen["class_name"],
                          "exact": True}
        new_objs.append(seen)
    data_out = dict(src.data)
    data_out["objects"] = new_objs
    save_map(MapFile(data_out, src.layout), out / "map.pkl.gz")
    with atomic_write(out / "refs" / "refs.yaml", "w") as fh:
        yaml.safe_dump({"references": manifest}, fh, sort_keys=False)
    with atomic_write(out / "truth.json", "w") as fh:
        json.dump(new_truth, fh, indent=1)
    with atomic_write(out / "gt.npz", "wb") as fh:     # the complete scanned objects
        np.savez_compressed(fh, points=np.concatenate(gt_pts), instance=np.concatenate(gt_inst),
                            labels=np.array([gt_lab[i] for i in np.concatenate(gt_inst)]))
    return out
