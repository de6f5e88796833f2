"""What several test files share: plain helpers (the fixtures are in conftest.py, built from
these). A test file imports helpers from here, never from another test file (tests/test_layers.py
checks it)."""

from __future__ import annotations

import gzip
import os
import pickle
import stat
import uuid
from pathlib import Path

import numpy as np
import yaml
import open3d as o3d
from hydra import compose, initialize_config_dir, initialize_config_module

from conceptgraphs_refobj.geometry import transform_points

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
SHARED_DATA = SHARED / "data"
HOST_APP = Path(__file__).resolve().parent / "host_app"      # a stand-in host Hydra app


# -- ../shared stays read-only: the snapshot the session fixture compares -------------------------
def tree_snapshot(root: Path) -> dict[str, tuple]:
    """(kind, size, mtime, link target) of `root` and everything under it, by a stat walk that
    never follows a symlink: cheap, and it sees a file changed, added, removed or replaced by a link."""
    def entry(path: str) -> tuple:
        st = os.lstat(path)
        link = os.readlink(path) if stat.S_ISLNK(st.st_mode) else None
        return stat.S_IFMT(st.st_mode), st.st_size, st.st_mtime_ns, link

    out = {".": entry(str(root))}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            path = os.path.join(dirpath, name)
            out[os.path.relpath(path, root)] = entry(path)
    return out


def tree_changes(before: dict, after: dict) -> list[str]:
    """What differs between two `tree_snapshot`s, one line per path."""
    out = [f"added {p}" for p in sorted(set(after) - set(before))]
    out += [f"removed {p}" for p in sorted(set(before) - set(after))]
    out += [f"changed {p}" for p in sorted(set(before) & set(after)) if before[p] != after[p]]
    return out


# -- maps on disk ------------------------------------------------------------------------------------
def write_map(path: Path, data: dict) -> Path:
    with gzip.open(path, "wb") as fh:
        pickle.dump(data, fh, protocol=4)
    return path


def make_object(points, cls="chair", rng=None, **extra) -> dict:
    rng = rng or np.random.default_rng(0)
    pts = np.asarray(points, float)
    obj = {
        "id": uuid.UUID(int=int(rng.integers(0, 2**62)), version=4), "class_name": cls, "class_id": [1],
        "num_detections": 4, "n_points": len(pts), "num_obj_in_class": 1, "curr_obj_num": 0, "new_counter": 0,
        "image_idx": [3, 7], "mask_idx": [0, 1], "color_path": [Path("results/frame000003.jpg")],
        "mask": [np.zeros((4, 4), bool)], "xyxy": [np.array([1.0, 2.0, 3.0, 4.0])], "conf": [0.8],
        "captions": ["a wooden chair"], "inst_color": np.array([0.1, 0.2, 0.3]), "is_background": False,
        "pcd_np": pts, "pcd_color_np": np.full((len(pts), 3), 0.5),
        "bbox_np": np.asarray(o3d.geometry.AxisAlignedBoundingBox.create_from_points(
            o3d.utility.Vector3dVector(pts)).get_box_points()),
        "clip_ft": (v := rng.normal(size=1024).astype(np.float32)) / np.linalg.norm(v),
    }
    obj.update(extra)
    return obj


# -- composed configs and the refine job ---------------------------------------------------------------
def compose_app(overrides=()):
    """The refine app's config, composed by real Hydra."""
    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        return compose(config_name="refine_app", overrides=list(overrides))


def host_cfg(overrides):
    """The stand-in host app's config (tests/host_app), our groups found by the search-path plugin."""
    with initialize_config_dir(config_dir=str(HOST_APP / "conf"), version_base=None):
        return compose(config_name="rerun_realtime_mapping", overrides=list(overrides))


def refine_job(ex: Path, out_name="out.pkl.gz", extra=(), refs: Path | None = None):
    """The refine job run in-process on an example folder (map.pkl.gz, refs/, or the library
    `refs`): (record, output path)."""
    from conceptgraphs_refobj.refine import run

    cfg = compose_app([f"map={ex / 'map.pkl.gz'}", f"refs={refs or ex / 'refs'}", f"out={ex / out_name}",
                       "progress=false", *extra])
    return run(cfg), ex / out_name


# -- a split chair on a floor (repair, under-segmentation) ----------------------------------------
def split_chair(seed=0):
    """An upright chair on a floor, seen from the front and above, its segment split into the
    upper part and the legs (as the real scan's segmentation does); the reference model."""
    from types import SimpleNamespace

    from conceptgraphs_refobj.geometry import rigid
    from conceptgraphs_refobj.synth import shapes
    from conceptgraphs_refobj.synth.partial import observe_partial, sample_mesh
    from conceptgraphs_refobj.geometry import axis_angle as _axis_angle

    rng = np.random.default_rng(100 + seed)
    mesh = shapes.chair()
    reference, _ = sample_mesh(mesh, 20000, seed=2 * seed + 1, with_color=False)
    full, _ = sample_mesh(mesh, 40000, seed=2 * seed + 2, with_color=False)
    yaw = rng.uniform(0, 2 * np.pi)
    T = rigid(_axis_angle(np.array([0.0, 0.0, 1.0]), yaw), np.array([1.0, 0.5, 0.0]))
    world = transform_points(T, full)
    view = np.array([np.cos(yaw + 0.3), np.sin(yaw + 0.3), 0.6])
    observed, _ = observe_partial(world, None, rng, keep_fraction=0.6, noise=0.004, voxel=0.01, direction=view)
    z = observed[:, 2]
    legs, upper = observed[z < 0.2], observed[z >= 0.2]
    return SimpleNamespace(reference=reference, T_map_ref=T, observed=observed), upper, legs


def floor_grid(rng):
    fx, fy = np.meshgrid(np.arange(-1.5, 3.5, 0.02), np.arange(-1.5, 2.5, 0.02))
    return np.c_[fx.ravel(), fy.ravel(), rng.normal(0, 0.002, fx.size)]


def write_chair_refs(tmp_path, points) -> Path:
    """A one-chair reference library (chair.ply, refs.yaml) in tmp_path/refs."""
    import yaml

    d = tmp_path / "refs"
    d.mkdir()
    o3d.io.write_point_cloud(str(d / "chair.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    (d / "refs.yaml").write_text(yaml.safe_dump({"references": [{"id": "chair_ref", "label": "chair",
                                                                  "file": "chair.ply"}]}))
    return d


def chair_with_floor_and_blob(seed=0):
    """A chair segment that also carries a patch of the floor it stands on and a small separate
    cluster beside it (masks that bled); the map has its own floor object."""
    t, _, _ = split_chair(seed)
    rng = np.random.default_rng(30 + seed)
    centre = t.T_map_ref[:3, 3]
    g = np.arange(-0.4, 0.4, 0.015)
    fx, fy = np.meshgrid(g, g)
    patch = np.c_[fx.ravel() + centre[0], fy.ravel() + centre[1], rng.normal(0, 0.002, fx.size)]
    blob = transform_points(t.T_map_ref, rng.uniform(-0.03, 0.03, (80, 3)) + np.array([0.37, 0.0, 0.3]))
    return t, patch, blob


#: parts of the example's library (`library_part`): its dining table (one candidate, object 3), and
#: its table and sofa (objects 3 and 4)
TABLE = ("dining_table",)
FURNITURE = ("dining_table", "sofa_blue")


def library_part(refs: Path, out: Path, ids) -> Path:
    """A folder with the references `ids` of the library at `refs` (their files linked)."""
    manifest = yaml.safe_load((refs / "refs.yaml").read_text())
    manifest["references"] = [e for e in manifest["references"] if e["id"] in ids]
    out.mkdir(parents=True)
    for e in manifest["references"]:
        (out / e["file"]).parent.mkdir(parents=True, exist_ok=True)
        (out / e["file"]).symlink_to((refs / e["file"]).resolve())
    (out / "refs.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return out


def nudged_embedder(**kwargs):
    """The offline text embedder with every vector moved by about 1e-7 (a deterministic
    pattern, then renormalised): what another backend or device of one model gives. A Hydra
    `_target_` (`embedder._target_=support.nudged_embedder`)."""
    from conceptgraphs_refobj.embed.sentence import SentenceEmbedder

    class Nudged(SentenceEmbedder):
        def _encode(self, texts):
            vecs = np.asarray(super()._encode(texts), dtype=np.float64)
            return vecs + 2e-7 * np.sin(np.arange(vecs.size).reshape(vecs.shape))

    return Nudged(**kwargs)
