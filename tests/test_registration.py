"""Registration accuracy against known transforms (real Open3D FPFH + RANSAC + ICP).

Trials: a reference sampled from the model, an *independent* sample of the same
model observed from one side (half its surface), 5 mm noise, 1 cm map voxel, a
uniformly random rotation and a translation of up to 3 m per axis.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from conceptgraphs_refobj.config import build_registrars, build_scorer, build_stage, build_strategy, build_verifier
from conceptgraphs_refobj.geometry import random_rotation, rigid, transform_points
from conceptgraphs_refobj.synth.partial import observe_partial, sample_mesh
from conceptgraphs_refobj.synth.trials import ASYMMETRIC, distractor_scene, make_trial, pose_error, surface_error
from support import compose_app

SEEDS = range(5)      # bench/pose_accuracy.py runs 8 and more


@pytest.fixture(scope="module")
def default_parts():
    cfg = compose_app()
    strat = build_strategy(cfg)
    return build_registrars(cfg), strat, build_scorer(cfg), build_verifier(cfg)


def _pair(parts, reference, observed, seed, key):
    regs, strat, scorer, verifier = parts
    return strat.run(regs, reference, observed, verifier.judge(scorer, reference, observed), seed, key)


def _run(parts, trial, seed=0):
    return _pair(parts, trial.reference, trial.observed, seed, (0, trial.seed))


def _placed(parts, out) -> bool:
    """Would the stage place this pair's pose (plausible, and no rival pose as good)?"""
    verifier = parts[3]
    return out.accepted and not verifier.ambiguous(out.chosen.evidence, out.rival.evidence if out.rival else None)


def test_partial_noisy_objects_register_within_2deg_2cm(default_parts):
    results = []
    for kind in ASYMMETRIC:
        for s in SEEDS:
            trial = make_trial(kind, s)
            out = _run(default_parts, trial)
            rot, trans = pose_error(out.chosen.result.transformation, trial.T_map_ref, trial.reference)
            results.append((kind, s, rot, trans, _placed(default_parts, out)))
    good = [r for r in results if r[2] < 2.0 and r[3] < 0.02]
    rate = len(good) / len(results)
    bad = [f"{k} seed {s}: {rot:.1f} deg, {t * 100:.1f} cm" for k, s, rot, t, _ in results if (k, s, rot, t, _) not in good]
    assert len({r[0] for r in results}) >= 5
    assert rate >= 0.95, f"only {rate:.0%} within 2 deg / 2 cm; failures: {bad}"
    # every correct placement passes the acceptance rules, and no wrong pose is placed
    assert all(r[4] for r in good)
    assert not [r for r in results if r[4] and r not in good], "a wrong pose would be placed"


def test_symmetric_shapes_land_on_the_true_surface(default_parts):
    """A cabinet or a three-legged stool has several poses that explain a view equally well;
    what the map needs is the surface in the right place."""
    errors = []
    for kind in ("cabinet", "stool"):
        for s in range(4):
            trial = make_trial(kind, s)
            out = _run(default_parts, trial)
            assert out.accepted
            errors.append(surface_error(out.chosen.result.transformation, trial))
    assert max(errors) < 0.01, errors


def test_same_seed_same_transform_and_seed_matters(default_parts):
    trial = make_trial("chair", 3)
    a = _run(default_parts, trial, seed=5).chosen.result.transformation
    b = _run(default_parts, trial, seed=5).chosen.result.transformation
    assert np.array_equal(a, b)
    # the seed reaches RANSAC: one registration with another seed draws other hypotheses
    reg = default_parts[0][0]
    one = reg.register(trial.reference, trial.observed, seed=5).transformation
    assert np.array_equal(one, reg.register(trial.reference, trial.observed, seed=5).transformation)
    assert not np.array_equal(one, reg.register(trial.reference, trial.observed, seed=6).transformation)


def test_too_coarse_voxel_is_reported_not_crashed(default_parts):
    regs = default_parts[0]
    trial = make_trial("chair", 0)
    coarse = regs[0].with_voxel_size(0.5)
    res = coarse.register(trial.reference, trial.observed, seed=0)
    assert not res.converged and "fewer than" in res.info["reason"]


@pytest.mark.parametrize("fine", [0, -0.01])
def test_a_fine_icp_voxel_that_is_not_positive_is_a_config_error(fine):
    """A zero or negative `icp_fine_voxel` is refused when the stage is built (its ICP schedule,
    halving the voxel down to it, would never end)."""
    from conceptgraphs_refobj.errors import ConfigError

    with pytest.raises(ConfigError, match="icp_fine_voxel must be > 0"):
        build_stage(compose_app([f"registrar.icp_fine_voxel={fine}", "progress=false"]))


def test_a_registrar_moved_to_another_voxel_is_the_one_built_there():
    """`with_voxel_size` gives the registrar one built at that voxel would be: the fine ICP voxel
    comes from the configured one, not from the first voxel's clipped copy."""
    from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar

    direct = FPFHRegistrar(voxel_size=0.04, icp_fine_voxel=0.015)
    moved = FPFHRegistrar(voxel_size=0.01, icp_fine_voxel=0.015).with_voxel_size(0.04)
    assert moved.icp_fine_voxel == direct.icp_fine_voxel == 0.015
    assert FPFHRegistrar(voxel_size=0.04, icp_fine_voxel=0.015).with_voxel_size(0.01).icp_fine_voxel == 0.01


@pytest.mark.parametrize("gravity", ["off", "auto"])
@pytest.mark.parametrize("n", [0, 2])
def test_an_observation_too_small_to_align_is_a_failure_with_its_reason(n, gravity):
    """An empty or two-point observation gives a failed registration that says why, with or
    without an initial pose (it raised from Open3D, or returned a NaN pose, before)."""
    from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar

    rng = np.random.default_rng(0)
    ref, obs = rng.uniform(0, 1, (3000, 3)), rng.uniform(0, 1, (n, 3))
    up = np.array([0.0, 0.0, 1.0])
    reg = FPFHRegistrar(voxel_size=0.04, gravity=gravity)
    for init in (None, rigid(np.eye(3), [1.0, 2.0, 0.0])):
        res = reg.register(ref, obs, init=init, up_map=up, up_ref=up)
        assert not res.converged and np.isfinite(res.transformation).all()
        assert "fewer than 20 points" in res.info["reason"]


def test_distractor_of_the_same_class_is_rejected(embedder):
    """A different chair (armrests, low back, higher and wider seat) is not the reference chair
    when the reference is exact: it explains its own instance at noise level, not the look-alike."""
    stage = build_stage(compose_app(["progress=false", "matcher.feature=none"]), embedder=embedder)
    own_placed = 0
    for s in range(4):
        objs, ref, lookalike = distractor_scene("chair", s, dict(arms=True, back_h=0.25, seat_h=0.5, seat=0.5))
        report = stage.run(objs, [ref], map_voxel=0.01)
        placed = {d.object_index for d in report.placements}
        assert lookalike not in placed, f"seed {s}: the look-alike was given the reference"
        [rej] = [d for d in report.rejected if d.object_index == lookalike]
        assert "a different object" in rej.reason or "ambiguous pose" in rej.reason, rej.reason
        own_placed += 0 in placed
    assert own_placed >= 3


def test_real_modelnet_mesh(default_parts):
    """The ModelNet40 bathtub from the shared test data (skips in a user checkout)."""
    path = Path(__file__).resolve().parents[2] / "shared" / "data" / "modelnet40_bathtub_0154.ply"
    if not path.exists():
        pytest.skip(f"shared test data not present: {path}")
    mesh = trimesh.load(path, process=False)
    mesh.apply_scale(1.6 / mesh.extents.max())  # a 1.6 m bathtub
    ref, _ = sample_mesh(mesh, 20000, seed=1, with_color=False)
    errs = []
    for s in range(3):
        rng = np.random.default_rng(s)
        full, _ = sample_mesh(mesh, 40000, seed=100 + s, with_color=False)
        R = random_rotation(rng)
        T = rigid(R, rng.uniform(-2, 2, 3))
        world = transform_points(T, full)
        az, el = rng.uniform(0, 2 * np.pi), np.radians(35)  # seen from above, as a camera would
        view = R @ np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        obs, _ = observe_partial(world, None, rng, keep_fraction=0.6, noise=0.005, voxel=0.01, direction=view)
        out = _pair(default_parts, ref, obs, 0, (0, s))
        assert _placed(default_parts, out)
        from scipy.spatial import cKDTree

        d, _ = cKDTree(world).query(transform_points(out.chosen.result.transformation, ref))
        errs.append(d.mean())
    assert max(errs) < 0.01, errs
