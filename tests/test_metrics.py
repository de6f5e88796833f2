"""The paper's metrics on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from conceptgraphs_refobj.eval.metrics import evaluate_segments
from conceptgraphs_refobj.vocab import is_structural

pytestmark = pytest.mark.quick

V = 0.1


def block(x0, nx, ny=1, nz=1, y0=0, z0=0):
    """Voxel centres of an nx*ny*nz block starting at voxel (x0, y0, z0)."""
    g = np.stack(np.meshgrid(np.arange(nx) + x0, np.arange(ny) + y0, np.arange(nz) + z0, indexing="ij"), -1)
    return (g.reshape(-1, 3) + 0.5) * V


def test_identical_prediction_is_perfect():
    gt = [block(0, 4), block(10, 3)]
    r = evaluate_segments(gt, [g.copy() for g in gt][::-1], V)
    assert r.miou == 1.0 and r.giou == 1.0 and r.unmatched == 0 and r.orphans == 0


def test_disjoint_prediction_scores_zero():
    r = evaluate_segments([block(0, 4)], [block(20, 4)], V)
    assert r.miou == 0.0 and r.giou == 0.0 and r.unmatched == 1 and r.orphans == 1


def test_split_segment_leaves_one_orphan():
    r = evaluate_segments([block(0, 4)], [block(0, 2), block(2, 2)], V)
    assert r.orphans == 1 and r.unmatched == 0
    assert r.miou == pytest.approx(0.5)           # 2 of 4 voxels
    assert r.giou == pytest.approx(2 / 4)         # matched intersection 2 over union 4


def test_missed_object_is_unmatched_and_lowers_miou():
    r = evaluate_segments([block(0, 4), block(10, 4)], [block(0, 4)], V)
    assert r.unmatched == 1 and r.orphans == 0
    assert r.miou == pytest.approx(0.5) and r.giou == pytest.approx(4 / 8)


def test_one_voxel_offset():
    # a 5-voxel bar shifted by one voxel: intersection 4, union 6
    r = evaluate_segments([block(0, 5)], [block(1, 5)], V)
    assert r.miou == pytest.approx(4 / 6) and r.giou == pytest.approx(4 / 6)


def test_hungarian_is_one_to_one():
    # one segment overlapping two GT objects can match only one of them
    r = evaluate_segments([block(0, 3), block(3, 3)], [block(0, 6)], V)
    assert r.unmatched == 1 and r.miou == pytest.approx((3 / 6) / 2)


def test_structural_classes():
    assert is_structural("wall") and is_structural("floor") and is_structural("wall-plug")
    assert not is_structural("chair") and not is_structural("sofa")
    # a compound is structure when its last word is ("sliding-door", "floor-vent"); furniture
    # named after where it stands is not ("wall-cabinet", "floor-lamp", "picture-frame")
    assert is_structural("sliding-door") and is_structural("floor_vent")
    assert not any(is_structural(n) for n in ("wall-cabinet", "floor-lamp", "ceiling-lamp", "picture-frame",
                                              "bed-frame", "window-seat", "base-cabinet"))


def test_one_class_vocabulary_for_the_evaluate_command_the_grid_and_the_stage():
    """The evaluate command used its own list of structural classes (without curtain-rod and
    wall-cabinet-frame), so it and the experiment grid scored the same map differently."""
    from hydra import compose, initialize_config_module

    from conceptgraphs_refobj import vocab

    with initialize_config_module(config_module="conceptgraphs_refobj.conf", version_base=None):
        cfg = compose(config_name="evaluate_app", overrides=["pred=p", "gt=g"])
    assert cfg.exclude_classes is None                      # -> vocab.STRUCTURAL_CLASSES, as the grid
    assert vocab.is_structural("curtain-rod") and vocab.is_structural("Wall_Plug") and not vocab.is_structural("chair")
