"""Small geometric helpers, checked on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from conceptgraphs_refobj.geometry import (bbox_is_axis_aligned, box_corners, pca_extents,
                                           random_rotation, rotation_angle_deg, voxel_downsample)
from conceptgraphs_refobj.registration.base import Scorer

pytestmark = pytest.mark.quick


def test_voxel_downsample_averages_per_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.15, 0.0, 0.0]])
    cols = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0]], float)
    out, oc = voxel_downsample(pts, 0.1, cols)
    assert len(out) == 2
    assert np.allclose(out[0], [0.02, 0.02, 0.02]) and np.allclose(oc[0], [0.5, 0, 0.5])


def test_pca_extents_are_rotation_invariant():
    rng = np.random.default_rng(0)
    box = rng.uniform([0, 0, 0], [2.0, 1.0, 0.5], (5000, 3))
    R = random_rotation(rng)
    assert np.allclose(pca_extents(box), pca_extents(box @ R.T), atol=1e-6)
    assert np.allclose(pca_extents(box), [2.0, 1.0, 0.5], atol=0.06)


def test_box_kind_is_preserved():
    rng = np.random.default_rng(1)
    pts = rng.uniform(size=(500, 3)) @ random_rotation(rng).T
    aabb = box_corners(pts, axis_aligned=True)
    obb = box_corners(pts, axis_aligned=False)
    assert bbox_is_axis_aligned(aabb) and not bbox_is_axis_aligned(obb)


def test_rotation_angle():
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    assert rotation_angle_deg(np.eye(3), Rz) == pytest.approx(90.0)


def test_scorer_direction_is_observed_to_model():
    model = np.random.default_rng(0).uniform(size=(4000, 3))
    observed = model[model[:, 0] < 0.5][:1000]              # a half view: fully explained by the model
    s = Scorer(min_distance=0.05).score(model, observed, np.eye(4))
    assert s.fitness == pytest.approx(1.0)
    assert 0.3 < s.coverage < 0.7                            # only half of the model is supported
    moved = np.eye(4)
    moved[0, 3] = 5.0
    assert Scorer(min_distance=0.05).score(model, observed, moved).fitness == 0.0


def test_the_icp_cross_product_is_numpys_bit_for_bit():
    """The ICP's row-wise cross product (`geometry._cross`) does numpy's products and
    differences without its overhead: the same bits, so the same poses."""
    from conceptgraphs_refobj.geometry import _cross

    rng = np.random.default_rng(3)
    for n in (1, 5, 2000):
        a, b = rng.normal(size=(n, 3)) * 10.0, rng.normal(size=(n, 3))
        assert np.array_equal(_cross(a, b, np.empty_like(a)), np.cross(a, b))


def test_point_spacing_sees_through_duplicated_points():
    """A cloud saved with every point twice has the spacing of the cloud once, not 0 (which
    would leave the scorer no tolerance and no normals)."""
    from conceptgraphs_refobj.geometry import point_spacing

    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (3000, 3))
    once = point_spacing(pts)
    twice = point_spacing(np.vstack([pts, pts]))
    assert once > 0 and abs(twice - once) < 0.1 * once, (once, twice)
    assert point_spacing(np.zeros((50, 3))) == 0.0


def test_a_sparse_wall_is_no_horizontal_support():
    """A vertical wall sampled more sparsely than the normal radius: its points have no
    neighbours to fit a plane to, so none is horizontal (Open3D's default normal is +z, which
    counted them as support in a z-up map); a dense floor patch still is."""
    from conceptgraphs_refobj.context import horizontal_mask

    g = np.arange(0.0, 1.0, 0.05)
    wall = np.array([[0.0, y, z] for y in g for z in g])               # x = 0, 5 cm apart
    floor = np.array([[x, y, 0.0] for x in np.arange(0, 0.5, 0.01) for y in np.arange(0, 0.5, 0.01)])
    up = np.array([0.0, 0.0, 1.0])
    assert not horizontal_mask(wall, up, 0.03).any()
    assert horizontal_mask(floor, up, 0.03).mean() > 0.95
