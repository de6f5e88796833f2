"""Maps built directly from placed meshes (no rendering, no mapper): the embedded example
(`example.py`) and the benchmark workloads (`workload.py`) are both a `DirectMap`.

A `DirectMap` collects map objects (serialised as the host's ali-dev layout), their ground
truth and the true pose of every instance of a reference model, then writes one folder:

* `map.pkl.gz`   the map (ali-dev layout, `cfg.downsample_voxel_size` set);
* `refs/`        `refs.yaml` and the reference models, each centred and randomly rotated;
* `truth.yaml`   the one truth schema (`TRUTH_KEYS`), also written by `replica.py` for
                 rendered scenes;
* `gt.npz`       ground-truth points, instance ids and labels.

Every random draw comes from the generator handed over, in call order, so a seed gives one folder.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import trimesh
import yaml

from ..geometry import box_corners, random_rotation, rigid
from ..io.atomic import atomic_write
from ..io.mapfile import MapFile, save_map

#: truth.yaml `placements` entries: `instance_id` (the ground-truth instance), `ref_id`,
#: `T_map_ref`; plus `object_index` when the map's objects are the scene's objects (direct maps)
TRUTH_KEYS = ("instance_id", "ref_id", "T_map_ref")


def write_truth(path: Path, placements: list[dict]) -> None:
    for t in placements:
        missing = [k for k in TRUTH_KEYS if k not in t]
        if missing:
            raise ValueError(f"truth entry {t} lacks {missing}")
    with atomic_write(path, "w") as fh:
        yaml.safe_dump({"placements": placements}, fh, sort_keys=False)


def _uuid(rng) -> uuid.UUID:
    return uuid.UUID(int=int(rng.integers(0, 2**63)) << 64 | int(rng.integers(0, 2**63)), version=4)


class DirectMap:
    """`class_names`: every class the map will hold; each gets a fixed random unit feature."""

    def __init__(self, class_names, rng: np.random.Generator, voxel: float):
        self.rng, self.voxel = rng, float(voxel)
        self.class_names = sorted(set(class_names))
        self.class_ids = {c: k for k, c in enumerate(self.class_names)}
        self.clip = {c: (v := rng.normal(size=1024)) / np.linalg.norm(v) for c in self.class_names}
        self.objects: list[dict] = []
        self._truth: list[tuple[dict, np.ndarray]] = []      # (entry, T_map_model)
        self._gt_pts: list[np.ndarray] = []
        self._gt_inst: list[np.ndarray] = []
        self._gt_lab: list[str] = []

    def __len__(self) -> int:
        return len(self.objects)

    def add(self, cls: str, points, colors, gt_points=None, ref_id: str | None = None, T_map_model=None,
            background: bool = False) -> int:
        """One map object (its observed `points`), its ground truth and, for an instance of a
        reference model placed by `T_map_model`, its truth entry. Returns its index."""
        i = len(self.objects)
        rng = self.rng
        self.objects.append({
            "id": _uuid(rng), "class_name": cls, "class_id": [self.class_ids[cls]],
            "num_detections": int(rng.integers(3, 30)),
            "n_points": int(len(points)), "num_obj_in_class": 1, "curr_obj_num": i, "new_counter": 0,
            "image_idx": [int(rng.integers(0, 200))], "mask_idx": [0], "color_path": [f"results/frame{i:06d}.jpg"],
            "mask": [], "xyxy": [], "conf": [float(rng.uniform(0.3, 0.9))], "captions": [f"a {cls}"],
            "inst_color": rng.uniform(0, 1, 3), "is_background": background,
            "pcd_np": np.asarray(points).astype(np.float64), "pcd_color_np": np.asarray(colors).astype(np.float64),
            "bbox_np": box_corners(points, axis_aligned=True), "clip_ft": self.clip[cls].astype(np.float32),
        })
        if gt_points is not None:
            self._gt_pts.append(gt_points)
            self._gt_inst.append(np.full(len(gt_points), i))
            self._gt_lab += [cls] * len(gt_points)
        if ref_id:
            self._truth.append(({"object_index": i, "instance_id": i, "ref_id": ref_id},
                                np.asarray(T_map_model, dtype=np.float64)))
        return i

    def write(self, out: str | Path, references: list[tuple[str, trimesh.Trimesh, dict]], cfg: dict) -> Path:
        """`references`: (id, model mesh in its own frame, manifest fields `label`, `description`,
        `affordances` and the file extension `ext`). Each model is centred and randomly rotated,
        as the paper prepares them; the truth gets its T_map_ref."""
        out = Path(out)
        (out / "refs" / "models").mkdir(parents=True, exist_ok=True)
        manifest, T_ref_model = [], {}
        for rid, model, spec in references:
            mesh = model.copy()
            R = random_rotation(self.rng)
            T_ref_model[rid] = rigid(R, -R @ mesh.bounding_box.centroid)
            mesh.apply_transform(T_ref_model[rid])
            rel = f"models/{rid}{spec.get('ext', '.ply')}"
            mesh.export(out / "refs" / rel)
            manifest.append({"id": rid, "label": spec["label"], "file": rel,
                             "description": spec.get("description", ""), "affordances": list(spec.get("affordances", [])),
                             "up": [round(float(v), 6) for v in R[:, 2]]})
        truth = [{**t, "T_map_ref": (T @ np.linalg.inv(T_ref_model[t["ref_id"]])).tolist()}
                 for t, T in self._truth if t["ref_id"] in T_ref_model]
        with atomic_write(out / "refs" / "refs.yaml", "w") as fh:
            yaml.safe_dump({"references": manifest}, fh, sort_keys=False)
        write_truth(out / "truth.yaml", truth)
        data = {"objects": self.objects, "cfg": {"downsample_voxel_size": self.voxel, **cfg},
                "class_names": self.class_names,
                "class_colors": {str(k): self.rng.uniform(0, 1, 3).tolist() for k in range(len(self.class_names))},
                "edges": None}
        save_map(MapFile(data, "ali-dev"), out / "map.pkl.gz")
        with atomic_write(out / "gt.npz", "wb") as fh:
            np.savez_compressed(fh, points=np.concatenate(self._gt_pts), instance=np.concatenate(self._gt_inst),
                                labels=np.array(self._gt_lab))
        return out
