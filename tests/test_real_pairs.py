"""PREDATOR's real training pairs: one object in two real scans of a room (`training.pairs.real_pairs`).
Needs the shared ScanNet scans (`../shared/data/scannet_scenes`); skips without them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conceptgraphs_refobj.geometry import axis_angle, rigid, transform_points
from conceptgraphs_refobj.synth.scannet import TIGHT, surface_distance
from conceptgraphs_refobj.training.pairs import (HELD_OUT_ROOMS, PairRecipe, RealPairRecipe, augment_real,
                                                 load_real_pairs, real_pairs, save_real_pairs, split_rooms)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scannet_scenes"
pytestmark = pytest.mark.skipif(not (DATA / "nyu40.json").exists(),
                                reason="the shared ScanNet scans (../shared/data/scannet_scenes) are absent")


def _median_surface(source, target, T, near=TIGHT["distance"]):
    """Median surface distance of the moved source's points that have a target point within `near`."""
    moved = transform_points(T, source)
    close = cKDTree(target).query(moved, k=1)[0] <= near
    return float(np.median(surface_distance(moved[close], target))), float(close.mean())


@pytest.fixture(scope="module")
def pairs():
    return real_pairs(DATA, rooms=["scene0005"], seed=0, recipe=RealPairRecipe(max_objects=1, draws=4))


def test_rooms_held_out_of_training():
    train, held = split_rooms(DATA)
    assert set(held) == set(HELD_OUT_ROOMS) and not set(train) & set(held)
    assert "scene0001" in train and "scene0004" not in train + held       # scanned once: no pair


def test_real_pairs_map_one_side_onto_the_other_within_the_fit_tolerance(pairs, tmp_path):
    assert len(pairs) >= 2
    assert {p["scans"] for p in pairs} <= {("scene0005_00", "scene0005_01"), ("scene0005_01", "scene0005_00")}
    for p in pairs:
        assert 0.2 <= p["overlap"] <= 0.9 and p["overlap"] == min(p["overlap_source"], p["overlap_target"])
        median, _ = _median_surface(p["source"], p["target"], p["T"])
        assert median < TIGHT["max_median"], (p["instances"], median)
        # the check can fail: the same pair 5 degrees and 2 + 2 cm off (about the object's vertical
        # axis, sideways and up; a table top slides onto itself under a yaw or a shift alone)
        c = transform_points(p["T"], p["source"]).mean(0)
        off = rigid(np.eye(3), c + [0.02, 0.0, 0.02]) @ rigid(axis_angle(np.array([0.0, 0.0, 1.0]), np.radians(5)),
                                                              -c) @ p["T"]
        assert _median_surface(p["source"], p["target"], off)[0] > TIGHT["max_median"]
    # augmented for training: yaw only (a few degrees of tilt), subsampled, still one onto the other
    rng = np.random.default_rng(0)
    recipe = PairRecipe(rotation="yaw", tilt_deg=3.0)
    for p in pairs:
        a = augment_real(p, rng, recipe)
        up = a["T"][:3, :3] @ np.array([0.0, 0.0, 1.0])
        assert np.degrees(np.arccos(np.clip(up[2], -1, 1))) <= 6.0 + 1e-6
        assert len(a["source"]) <= recipe.max_points and len(a["source"]) < len(p["source"])
        median, share = _median_surface(a["source"], a["target"], a["T"])
        assert median < TIGHT["max_median"] and share >= 0.5 * p["overlap_source"]
    save_real_pairs(pairs, tmp_path / "pairs.npz")
    back = load_real_pairs(tmp_path / "pairs.npz")
    assert len(back) == len(pairs)
    assert all(np.array_equal(x["source"], y["source"]) and np.array_equal(x["T"], y["T"])
               and x["overlap"] == y["overlap"] and x["scans"] == y["scans"] for x, y in zip(back, pairs))


def test_validation_takes_held_out_rooms_only_and_poses_each_pair_truly(pairs, tmp_path):
    """`val_real=`: the trainer validates on real pairs of the held-out rooms, each posed with a
    truth that maps the reference side onto the observed side; a file holding a training room
    is refused by name."""
    from conceptgraphs_refobj.cli import UsageError
    from conceptgraphs_refobj.training.predator import real_validation_trials

    save_real_pairs(pairs, tmp_path / "held.npz")
    trials = real_validation_trials(tmp_path / "held.npz", n=50, seed=0)
    assert len(trials) == len(pairs)
    for t in trials:
        median, _ = _median_surface(t.reference, t.observed, t.T_map_ref)
        assert median < TIGHT["max_median"]
        assert abs(np.linalg.det(t.T_map_ref[:3, :3]) - 1) < 1e-9
    again = real_validation_trials(tmp_path / "held.npz", n=50, seed=0)
    assert all(np.array_equal(a.T_map_ref, b.T_map_ref) for a, b in zip(trials, again))
    assert len(real_validation_trials(tmp_path / "held.npz", n=1, seed=0)) == 1
    leaked = [dict(p, room="scene0001") for p in pairs[:1]]
    save_real_pairs(leaked, tmp_path / "train.npz")
    with pytest.raises(UsageError, match="scene0001"):
        real_validation_trials(tmp_path / "train.npz", n=5)
