"""Training pairs for PREDATOR from a reference library and generic furniture (seeded, numpy only).

A pair is (source, target, T_target_source): the source is the complete
reference model (or, sometimes, a large partial view of it), the target an
independent partial view of the same model cropped to a target overlap, with
sensor noise, a different sampling density and a random pose. Both are grid-
subsampled at the network's first voxel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..geometry import random_rotation, rigid, transform_points, voxel_downsample
from ..synth import shapes
from ..registration.predator.neighbors import grid_subsample

GENERIC_KINDS = ("chair", "table", "sofa", "cabinet", "shelf", "stool", "lamp", "bed", "desk")


def scene_references(scene: str = "room0_like", seed: int = 0, classes=("chair", "table", "sofa")) -> dict:
    """{model name: mesh centred on its box centre} for the distinct models of `classes`
    in a synthetic scene (the same models `synth.replica.extract_references` writes)."""
    from ..synth.scene import build_scene

    out = {}
    for inst in build_scene(scene, seed=seed).instances:
        if inst.structural or inst.class_name not in classes or inst.model in out:
            continue
        mesh = inst.mesh.copy()
        mesh.apply_translation(-mesh.bounding_box.centroid)
        out[inst.model] = mesh
    return out


def load_reference_meshes(refs_dir) -> dict:
    """{id: mesh in metres, centred} from a reference library folder (`refs.yaml`).

    Training renders views from surfaces, so every entry must be a mesh; a point-cloud
    entry is an error naming the file."""
    from pathlib import Path

    import yaml

    from ..errors import InputError

    refs_dir = Path(refs_dir)
    manifest = refs_dir / "refs.yaml"
    if not manifest.is_file():
        raise InputError(manifest, "reference library manifest not found")
    out = {}
    for entry in (yaml.safe_load(manifest.read_text()) or {}).get("references", []):
        path = refs_dir / entry["file"]
        mesh = trimesh.load(path, force="mesh")
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise InputError(path, "PREDATOR training needs a mesh (faces), not a point cloud")
        mesh.apply_scale(float(entry.get("scale", 1.0)))
        mesh.apply_translation(-mesh.bounding_box.centroid)
        out[str(entry["id"])] = mesh
    return out


def generic_shape(rng: np.random.Generator) -> trimesh.Trimesh:
    """A built-in furniture shape, stretched by 0.75-1.3 per axis."""
    mesh = shapes.build(GENERIC_KINDS[rng.integers(len(GENERIC_KINDS))])
    mesh.apply_transform(np.diag([*rng.uniform(0.75, 1.3, 3), 1.0]))
    mesh.apply_translation(-mesh.bounding_box.centroid)
    return mesh


@dataclass(frozen=True)
class PairRecipe:
    dl: float = 0.025                     # the network's first voxel
    low_overlap: tuple = (0.1, 0.3)       # target keep fraction, drawn from here with p_low
    high_overlap: tuple = (0.3, 0.9)
    p_low: float = 0.5
    p_partial_source: float = 0.3         # source is itself a partial view (keep 0.5-0.9)
    noise: tuple = (0.0, 0.01)            # Gaussian sigma, metres
    density: tuple = (4000.0, 20000.0)    # surface samples per m^2 before the 1 cm map voxel
    map_voxel: float = 0.01
    max_points: int = 3000                # cap per cloud (seeded random subset)


def view_direction(rng: np.random.Generator) -> np.ndarray:
    """A viewing direction from a random azimuth, -10 to 60 degrees above the horizon (z up)."""
    az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(-10, 60))
    return np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])


def partial_view(points: np.ndarray, keep: float, direction: np.ndarray) -> np.ndarray:
    h = (points - points.mean(axis=0)) @ direction
    return points[h >= np.quantile(h, 1.0 - keep)]


def _sample(mesh: trimesh.Trimesh, rng, recipe: PairRecipe) -> np.ndarray:
    n = max(int(mesh.area * rng.uniform(*recipe.density)), 500)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    return np.asarray(pts, float)


def _finish(points: np.ndarray, rng, recipe: PairRecipe) -> np.ndarray:
    sigma = rng.uniform(*recipe.noise)
    if sigma > 0:
        points = points + rng.normal(scale=sigma, size=points.shape)
    points, _ = voxel_downsample(points, recipe.map_voxel)
    sub = grid_subsample(points, recipe.dl)
    if len(sub) > recipe.max_points:
        sub = sub[np.sort(rng.choice(len(sub), recipe.max_points, replace=False))]
    return sub


def make_pair(mesh: trimesh.Trimesh, rng: np.random.Generator, recipe: PairRecipe = PairRecipe()) -> dict:
    """{"source", "target", "T" (target <- source), "keep"} for one model."""
    src = _sample(mesh, rng, recipe)
    if rng.random() < recipe.p_partial_source:
        src = partial_view(src, rng.uniform(0.5, 0.9), view_direction(rng))
    lo, hi = recipe.low_overlap if rng.random() < recipe.p_low else recipe.high_overlap
    keep = rng.uniform(lo, hi)
    tgt = partial_view(_sample(mesh, rng, recipe), keep, view_direction(rng))
    R_s, R_t = random_rotation(rng), random_rotation(rng)
    t_s, t_t = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    T_s, T_t = rigid(R_s, t_s), rigid(R_t, t_t)
    source = _finish(transform_points(T_s, src), rng, recipe)
    target = _finish(transform_points(T_t, tgt), rng, recipe)
    return {"source": source, "target": target, "T": T_t @ np.linalg.inv(T_s), "keep": keep}
