"""Incremental object mapping in the manner of ConceptGraphs (its steps, our code).

Per processed frame (every `stride`-th):
  1. 2D instance masks from the injected segmenter: `synth.detector.SimulatedDetector` (the
     scene's semantic mesh rendered at the frame's pose, degraded like a real segmenter; some
     detections then given a wrong class name here) or the class-agnostic `DepthEdgeSegmenter`;
  2. back-projection of each mask's depth pixels with the pose -> a detection point cloud,
     voxel-downsampled and DBSCAN-denoised;
  3. association with the map objects: spatial overlap (fraction of detection points within
     `overlap_distance` of an object's points) plus semantic similarity of the class features,
     one to one by the Hungarian algorithm, new objects for the rest;
  4. fusion: point union + downsample, detection-weighted feature mean re-normalised, bookkeeping;
  5. every `denoise_interval` frames: DBSCAN denoise, filter and merge overlapping same-class objects.
The result is a ConceptGraphs map (ali-dev layout) whose objects are as partial as the views were.
The maps carry no real CLIP features (no CLIP weights offline): `clip_ft` is the configured
embedder's embedding of the detected class name (plus per-detection noise), or a fixed random
vector per class without an embedder; the refine stage matches such maps on class names.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from ..geometry import box_corners, voxel_downsample
from ..io.replica import ReplicaSequence
from ..vocab import BACKGROUND_CLASSES


@dataclass
class MapperConfig:
    stride: int = 10
    voxel_size: float = 0.02
    pixel_step: int = 2               # back-project every n-th pixel
    min_mask_pixels: int = 150        # smaller masks are missed (at 1200x680; scaled with resolution)
    erode_pixels: int = 2             # masks shrink by this many pixels ...
    bleed_probability: float = 0.1    # ... or, this often, grow by as many (bleeding into the background)
    miss_probability: float = 0.1     # detections dropped at random
    split_probability: float = 0.03   # over-segmentation: a mask cut in two along its long axis
    merge_probability: float = 0.03   # under-segmentation: a mask fused with a touching one
    wrong_class_rate: float = 0.03    # a detection labelled with another vocabulary class
    max_depth: float = 6.0
    dbscan_eps: float = 0.06
    dbscan_min_points: int = 8
    overlap_distance: float = 0.04
    match_threshold: float = 1.2      # spatial_weight*overlap + semantic_weight*cosine needed to merge
    semantic_weight: float = 1.0
    spatial_weight: float = 1.0
    denoise_interval: int = 10        # processed frames between denoise/filter/merge passes
    obj_min_points: int = 30
    obj_min_detections: int = 2
    merge_overlap: float = 0.5        # same-class objects overlapping this much are merged
    feature_noise: float = 0.2        # norm of the per-detection noise added to the class feature
    seed: int = 0


@dataclass
class MapObject:
    class_name: str
    points: np.ndarray
    colors: np.ndarray
    clip_ft: np.ndarray
    num_detections: int = 1
    image_idx: list = field(default_factory=list)
    tree: cKDTree | None = None
    votes: dict = field(default_factory=dict)   # class name -> detections; class_name is the majority

    def __post_init__(self):
        if not self.votes:
            self.votes = {self.class_name: self.num_detections}

    def kdtree(self) -> cKDTree:
        if self.tree is None:
            self.tree = cKDTree(self.points)
        return self.tree


def _class_features(names, embedder=None) -> dict[str, np.ndarray]:
    """One unit vector per class name: the configured embedder's embedding of the name, or (no
    embedder) a fixed random 1024-d vector, the size of the host's CLIP features."""
    names = sorted(set(names))
    if embedder is not None:
        return dict(zip(names, np.asarray(embedder.embed_texts(names), np.float64)))
    frng = np.random.default_rng(12345)
    out = {}
    for n in names:
        v = frng.normal(size=1024)
        out[n] = v / np.linalg.norm(v)
    return out


class DepthEdgeSegmenter:
    """Class-agnostic masks: connected regions of the depth image between depth discontinuities.

    A pixel is an edge where the depth jumps by more than `jump` (relative) to a neighbour;
    the remaining valid pixels split into 4-connected components, and each component of at
    least `min_pixels` is one mask labelled `object`.
    """

    vocabulary = ["object"]
    mislabels = False
    description = "depth edges (class-agnostic)"

    def __init__(self, jump: float = 0.03, min_pixels: int = 400, max_depth: float = 4.0):
        self.jump, self.min_pixels, self.max_depth = jump, min_pixels, max_depth

    def __call__(self, depth: np.ndarray, color=None, pose=None, rng=None) -> list[tuple[str, np.ndarray]]:
        import cv2

        valid = (depth > 0) & (depth < self.max_depth)
        dz = np.zeros_like(depth, dtype=bool)
        rel = lambda a, b: np.abs(a - b) > self.jump * np.maximum(a, b)  # noqa: E731
        dz[:, 1:] |= rel(depth[:, 1:], depth[:, :-1])
        dz[1:, :] |= rel(depth[1:, :], depth[:-1, :])
        free = (valid & ~dz).astype(np.uint8)
        n, labels = cv2.connectedComponents(free, connectivity=4)
        out = []
        for k in range(1, n):
            m = (labels == k).astype(np.uint8)
            if m.sum() >= self.min_pixels:
                out.append(("object", m))
        return out


def _largest_cluster(points, colors, eps, min_points):
    import open3d as o3d

    if len(points) < min_points:
        return points, colors
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points))
    if labels.max() < 0:
        return points, colors
    keep = labels == np.bincount(labels[labels >= 0]).argmax()
    return points[keep], colors[keep]


class Mapper:
    """`segmenter(depth, color, pose=, rng=) -> [(class_name, mask), ...]`, injected:
    `synth.detector.SimulatedDetector` or `DepthEdgeSegmenter`. Its `vocabulary` names the
    classes it can return; `mislabels` asks the mapper to apply `wrong_class_rate`; `rng` is the
    mapper's own seeded generator, so one seed gives one map."""

    def __init__(self, seq: ReplicaSequence, cfg: MapperConfig | None = None, *, segmenter, embedder=None):
        self.seq = seq
        self.cfg = cfg or MapperConfig()
        self.rng = np.random.default_rng(self.cfg.seed)
        self.objects: list[MapObject] = []
        self.frames_done = 0
        self.segmenter = segmenter
        self.class_ft = _class_features(getattr(segmenter, "vocabulary", ["object"]), embedder)

    # -- perception ------------------------------------------------------------------------
    def detections(self, i: int) -> list[MapObject]:
        cfg, cam = self.cfg, self.seq.camera
        pose = self.seq.poses[i]
        depth = self.seq.depth(i)
        color = self.seq.color(i).astype(np.float64) / 255.0
        labelled = self.segmenter(depth, color, pose=pose, rng=self.rng)
        vv, uu = np.mgrid[0:cam.height:cfg.pixel_step, 0:cam.width:cfg.pixel_step]
        vocabulary = sorted(self.class_ft)
        out = []
        for name, mask in labelled:
            sel = mask[vv, uu].astype(bool) & (depth[vv, uu] > 0) & (depth[vv, uu] < cfg.max_depth)
            if sel.sum() < cfg.dbscan_min_points:
                continue
            z = depth[vv, uu][sel]
            x = (uu[sel] - cam.cx) / cam.fx * z
            y = (vv[sel] - cam.cy) / cam.fy * z
            pts = np.c_[x, y, z] @ pose[:3, :3].T + pose[:3, 3]
            cols = color[vv, uu][sel]
            pts, cols = voxel_downsample(pts, cfg.voxel_size, cols)
            pts, cols = _largest_cluster(pts, cols, cfg.dbscan_eps, cfg.dbscan_min_points)
            if len(pts) < 5:
                continue
            if getattr(self.segmenter, "mislabels", False) and self.rng.uniform() < cfg.wrong_class_rate:
                name = vocabulary[int(self.rng.integers(len(vocabulary)))]
            base = self.class_ft[name]
            ft = base + self.rng.normal(scale=cfg.feature_noise / np.sqrt(len(base)), size=len(base))
            out.append(MapObject(name, pts, cols, ft / np.linalg.norm(ft), 1, [int(i)]))
        return out

    # -- association and fusion -------------------------------------------------------------
    def similarity(self, dets: list[MapObject]) -> np.ndarray:
        cfg = self.cfg
        sims = np.full((len(dets), len(self.objects)), -np.inf)
        for j, obj in enumerate(self.objects):
            lo, hi = obj.points.min(0) - cfg.overlap_distance, obj.points.max(0) + cfg.overlap_distance
            for k, det in enumerate(dets):
                if np.any(det.points.max(0) < lo) or np.any(det.points.min(0) > hi):
                    continue
                d, _ = obj.kdtree().query(det.points, k=1, distance_upper_bound=cfg.overlap_distance)
                spatial = float(np.isfinite(d).mean())
                if spatial <= 0:
                    continue
                semantic = float(det.clip_ft @ obj.clip_ft)
                sims[k, j] = cfg.spatial_weight * spatial + cfg.semantic_weight * semantic
        return sims

    def fuse(self, obj: MapObject, det: MapObject) -> None:
        n1, n2 = obj.num_detections, det.num_detections
        pts = np.concatenate([obj.points, det.points])
        cols = np.concatenate([obj.colors, det.colors])
        obj.points, obj.colors = voxel_downsample(pts, self.cfg.voxel_size, cols)
        ft = obj.clip_ft * n1 + det.clip_ft * n2
        obj.clip_ft = ft / np.linalg.norm(ft)
        obj.num_detections = n1 + n2
        obj.image_idx += det.image_idx
        for name, n in det.votes.items():
            obj.votes[name] = obj.votes.get(name, 0) + n
        obj.class_name = max(sorted(obj.votes), key=lambda k: obj.votes[k])
        obj.tree = None

    def add_frame(self, i: int) -> None:
        dets = self.detections(i)
        if self.objects and dets:
            sims = self.similarity(dets)
            rows, cols = linear_sum_assignment(np.where(np.isfinite(sims), -sims, 1e6))
            matched = {r: c for r, c in zip(rows, cols) if sims[r, c] >= self.cfg.match_threshold}
            for k, det in enumerate(dets):
                if k in matched:
                    self.fuse(self.objects[matched[k]], det)
                else:
                    self.objects.append(det)
        else:
            self.objects.extend(dets)
        self.frames_done += 1
        if self.frames_done % self.cfg.denoise_interval == 0:
            self.maintain()

    def maintain(self, final: bool = False) -> None:
        cfg = self.cfg
        for obj in self.objects:
            obj.points, obj.colors = _largest_cluster(obj.points, obj.colors, cfg.dbscan_eps, cfg.dbscan_min_points)
            obj.tree = None
        keep = [o for o in self.objects if len(o.points) >= cfg.obj_min_points and
                (not final or o.num_detections >= cfg.obj_min_detections)]
        merged: list[MapObject] = []
        for obj in sorted(keep, key=lambda o: -len(o.points)):
            target = None
            for m in merged:
                # same class only: under-segmented detections leave other objects' points in an
                # object, and a class-blind merge would then swallow the sofa into the wall
                if m.class_name != obj.class_name:
                    continue
                d, _ = m.kdtree().query(obj.points, k=1, distance_upper_bound=cfg.overlap_distance)
                if np.isfinite(d).mean() >= cfg.merge_overlap:
                    target = m
                    break
            if target is not None:
                self.fuse(target, obj)
            else:
                merged.append(obj)
        self.objects = merged

    def run(self, progress: bool = True) -> list[MapObject]:
        frames = range(0, len(self.seq), self.cfg.stride)
        if progress:
            from tqdm import tqdm

            frames = tqdm(frames, desc="mapping", unit="frame")
        for i in frames:
            self.add_frame(i)
        self.maintain(final=True)
        return self.objects

    # -- output ----------------------------------------------------------------------------
    def to_map(self) -> dict:
        rng = np.random.default_rng(self.cfg.seed)
        names = sorted(self.class_ft)
        objs = []
        for k, o in enumerate(self.objects):
            objs.append({
                "id": uuid.UUID(int=int(rng.integers(0, 2**62)), version=4), "class_name": o.class_name,
                "class_id": [names.index(o.class_name)] * o.num_detections, "num_detections": o.num_detections,
                "n_points": len(o.points), "num_obj_in_class": 1, "curr_obj_num": k, "new_counter": 0,
                "image_idx": list(o.image_idx), "mask_idx": [0] * o.num_detections,
                "color_path": [str(self.seq.color_paths[i].relative_to(self.seq.root)) for i in o.image_idx],
                "mask": [], "xyxy": [], "conf": [1.0] * o.num_detections, "captions": [f"a {o.class_name}"],
                "inst_color": rng.uniform(0, 1, 3), "is_background": o.class_name in BACKGROUND_CLASSES,
                "pcd_np": o.points, "pcd_color_np": o.colors, "bbox_np": box_corners(o.points, True),
                "clip_ft": o.clip_ft.astype(np.float32),
            })
        cfg = {k: getattr(self.cfg, k) for k in self.cfg.__dataclass_fields__}
        cfg.update({"downsample_voxel_size": self.cfg.voxel_size, "dataset_root": str(self.seq.root.name),
                    "segmenter": getattr(self.segmenter, "description", type(self.segmenter).__name__)})
        return {"objects": objs, "cfg": cfg, "class_names": names,
                "class_colors": {str(k): rng.uniform(0, 1, 3).tolist() for k in range(len(names))}, "edges": None}
