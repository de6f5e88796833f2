"""bench/icp_backends.py: its pairs start a few degrees / cm off the truth, and our ICP (and,
when installed, small_gicp's point-to-plane with one thread) brings them within 2 deg / 2 cm,
the same transform on a second run."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from conceptgraphs_refobj.registration.icp import icp_schedule
from conceptgraphs_refobj.synth.trials import pose_error

STAGES = icp_schedule(0.04, 0.015)


def _bench():
    spec = importlib.util.spec_from_file_location("icp_backends", Path(__file__).parents[1] / "bench" / "icp_backends.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module      # its dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bench_and_pairs():
    bench = _bench()
    return bench, bench.synthetic_pairs(1, deg=5.0, cm=4.0, kinds=("chair", "table", "sofa"))


def _errors(T_ref_obs, pair):
    return pose_error(np.linalg.inv(T_ref_obs), pair.T_map_ref, pair.reference)


def test_pairs_start_off_the_truth_by_the_perturbation(bench_and_pairs):
    _, pairs = bench_and_pairs
    assert len(pairs) == 3
    for p in pairs:
        rot, trans = _errors(p.init, p)
        assert 2.5 - 1e-6 <= rot <= 5.0 + 1e-6 and 0.02 - 1e-9 <= trans <= 0.04 + 1e-9, (p.name, rot, trans)


def test_our_icp_lands_on_the_truth_deterministically(bench_and_pairs):
    bench, pairs = bench_and_pairs
    for p in pairs:
        T = bench.run_ours(p.reference, p.observed, p.init, STAGES, 30)
        rot, trans = _errors(T, p)
        assert rot < 2 and trans < 0.02, (p.name, rot, trans)
        assert np.array_equal(T, bench.run_ours(p.reference, p.observed, p.init, STAGES, 30))


def test_small_gicp_point_to_plane_lands_on_the_truth_with_one_thread(bench_and_pairs):
    pytest.importorskip("small_gicp")
    bench, pairs = bench_and_pairs
    for p in pairs:
        T = bench.run_small_gicp(p.reference, p.observed, p.init, STAGES, 30, kind="PLANE_ICP", threads=1)
        rot, trans = _errors(T, p)
        assert rot < 2 and trans < 0.02, (p.name, rot, trans)
        again = bench.run_small_gicp(p.reference, p.observed, p.init, STAGES, 30, kind="PLANE_ICP", threads=1)
        assert np.array_equal(T, again)
