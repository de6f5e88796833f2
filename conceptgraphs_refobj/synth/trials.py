"""Seeded registration trials: a reference model and an independent, partial, noisy, moved view of it.

Used by the accuracy tests and `bench/pose_accuracy.py`, so both measure the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import random_rotation, rigid, rotation_angle_deg, transform_points
from . import shapes
from .partial import observe_partial, sample_mesh

#: shapes whose half views determine the pose (no rotational symmetry, no repetition)
ASYMMETRIC = ("chair", "table", "sofa", "desk", "bed")


@dataclass
class Trial:
    kind: str
    seed: int
    reference: np.ndarray      # model frame, sampled independently of the observation
    observed: np.ndarray       # map frame
    T_map_ref: np.ndarray      # ground truth
    full_observed: np.ndarray  # the complete object in the map frame (for surface errors)


def make_trial(kind: str, seed: int, keep_fraction: float = 0.5, noise: float = 0.005,
               map_voxel: float = 0.01, reference_points: int = 20000, variant: dict | None = None,
               observed_kind: str | None = None, observed_variant: dict | None = None,
               upright: bool = False) -> Trial:
    """A trial; `observed_kind/variant` make the observation a *different* model (a distractor).
    `upright`: the object stands in the map as furniture does (model z onto map z, a random yaw)
    instead of a uniformly random rotation, so both up axes are known: +z."""
    rng = np.random.default_rng(10_000 + seed)
    ref_mesh = shapes.build(kind, **(variant or {}))
    obs_mesh = shapes.build(observed_kind or kind, **(observed_variant if observed_variant is not None else (variant or {})))
    reference, _ = sample_mesh(ref_mesh, reference_points, seed=2 * seed + 1, with_color=False)
    full, _ = sample_mesh(obs_mesh, 2 * reference_points, seed=2 * seed + 2, with_color=False)
    R = yaw_rotation(rng.uniform(0.0, 2.0 * np.pi)) if upright else random_rotation(rng)
    T = rigid(R, rng.uniform(-3.0, 3.0, 3))
    # seen from a random azimuth, 20-50 degrees above the horizon (model z is up)
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(20), np.radians(50))
    view = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    world = transform_points(T, full)
    observed, _ = observe_partial(world, None, rng, keep_fraction=keep_fraction, noise=noise,
                                  voxel=map_voxel, direction=R @ view)
    return Trial(kind, seed, reference, observed, T, world)


def yaw_rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_error(T_est: np.ndarray, T_true: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres of the model's centroid)."""
    rot = rotation_angle_deg(T_est[:3, :3], T_true[:3, :3])
    c = reference.mean(axis=0)[None]
    trans = float(np.linalg.norm(transform_points(T_est, c) - transform_points(T_true, c)))
    return rot, trans


def surface_error(T_est: np.ndarray, trial: Trial) -> float:
    """Mean distance (m) from the placed model to the true complete object: pose-symmetry agnostic."""
    from scipy.spatial import cKDTree

    placed = transform_points(T_est, trial.reference)
    d, _ = cKDTree(trial.full_observed).query(placed, k=1)
    return float(d.mean())


def distractor_scene(kind: str, seed: int, observed_variant: dict, offset=(2.5, 0.0, 0.0)):
    """The reference's own instance and a look-alike (`observed_variant` of the same kind), both
    seen partially, side by side in one map: (scene objects, the reference as a library entry,
    index of the look-alike). The exact reference is given, so the look-alike must stay free."""
    from ..domain import Reference, SceneObject

    own = make_trial(kind, seed)
    other = make_trial(kind, seed, observed_variant=observed_variant)
    shift = np.asarray(offset, float) + own.observed.mean(axis=0) - other.observed.mean(axis=0)
    objs = [SceneObject(0, "own", "", [], own.observed, None, None),
            SceneObject(1, "look-alike", "", [], other.observed + shift, None, None)]
    ref = Reference(id=f"{kind}_ref", label=kind, file=None, points=own.reference)
    return objs, ref, 1
