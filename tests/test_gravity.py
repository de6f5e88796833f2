"""Gravity-aware (4-DoF) registration: the 2-point RANSAC, the upright ICP, the registrars'
`gravity` setting and the strategy passing the judge's up axes."""

from __future__ import annotations

import numpy as np
import pytest

from conceptgraphs_refobj.geometry import axis_angle, point_to_plane_icp, rigid, rotation_angle_deg, transform_points
from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar
from conceptgraphs_refobj.registration.gravity import make_upright, ransac_upright
from conceptgraphs_refobj.synth.trials import make_trial, pose_error, yaw_rotation

Z = np.array([0.0, 0.0, 1.0])


def _tilt(deg: float, axis=(1.0, 0.0, 0.0)) -> np.ndarray:
    return axis_angle(np.asarray(axis), np.radians(deg))


def test_upright_ransac_recovers_yaw_and_translation_exactly():
    rng = np.random.default_rng(3)
    model = rng.uniform(-0.5, 0.5, (400, 3)) * [1.0, 0.6, 1.2]
    # the source cloud in a tilted frame of its own (its up: R_s z); the target z-up
    R_s = _tilt(23.0, (1.0, 0.4, 0.0))
    source = model @ R_s.T
    truth = rigid(yaw_rotation(np.radians(137.0)), [1.5, -2.0, 0.3])       # target <- model
    target = transform_points(truth, model)
    T_true = truth @ rigid(R_s.T, np.zeros(3))                              # target <- source
    corr = np.stack([np.arange(400), np.arange(400)], axis=1)
    corr[::3, 1] = rng.integers(0, 400, len(corr[::3]))                    # a third of them wrong
    res = ransac_upright(source, target, corr, 0.02, seed=0, up_source=R_s @ Z, up_target=Z)
    assert np.allclose(res.transformation, T_true, atol=1e-9), res.transformation - T_true
    assert res.fitness == 1.0
    again = ransac_upright(source, target, corr, 0.02, seed=0, up_source=R_s @ Z, up_target=Z)
    assert np.array_equal(again.transformation, res.transformation)        # deterministic for a seed
    # a wrong up on one side cannot reach the truth: the solver really is restricted to yaw
    off = ransac_upright(source, target, corr, 0.02, seed=0, up_source=Z, up_target=Z)
    assert rotation_angle_deg(off.transformation[:3, :3], T_true[:3, :3]) > 20


def test_upright_ransac_and_a_gravity_on_registrar_refuse_without_an_up_axis():
    pts = np.random.default_rng(0).uniform(size=(50, 3))
    corr = np.stack([np.arange(50)] * 2, axis=1)
    with pytest.raises(ValueError, match="up_target"):
        ransac_upright(pts, pts, corr, 0.02, 0, up_source=Z, up_target=None)
    with pytest.raises(ValueError, match="up_source"):
        ransac_upright(pts, pts, corr, 0.02, 0, up_source=None, up_target=Z)
    trial = make_trial("chair", 0, upright=True)
    reg = FPFHRegistrar(voxel_size=0.04, gravity="on")
    with pytest.raises(ValueError, match="up_ref"):
        reg.register(trial.reference, trial.observed, up_map=Z)
    with pytest.raises(ValueError, match="up_map"):
        reg.register(trial.reference, trial.observed, up_ref=Z)
    with pytest.raises(ValueError, match="gravity must be one of"):
        FPFHRegistrar(gravity="sometimes")
    with pytest.raises(ValueError, match="gravity_max_tilt"):
        FPFHRegistrar(gravity="auto", gravity_max_tilt=-1)
    # auto without the reference's up: the 6-DoF path, as with gravity off
    auto = FPFHRegistrar(voxel_size=0.04, gravity="auto").register(trial.reference, trial.observed, up_map=Z)
    off = FPFHRegistrar(voxel_size=0.04).register(trial.reference, trial.observed, up_map=Z, up_ref=Z)
    assert "dof" not in auto.info and "dof" not in off.info
    assert np.array_equal(auto.transformation, off.transformation)


def test_upright_icp_turns_about_up_only():
    rng = np.random.default_rng(1)
    # a box corner: three planes, so every degree of freedom is constrained
    n = 600
    pts = np.concatenate([np.column_stack([rng.uniform(0, 1, n), rng.uniform(0, 1, n), np.zeros(n)]),
                          np.column_stack([np.zeros(n), rng.uniform(0, 1, n), rng.uniform(0, 1, n)]),
                          np.column_stack([rng.uniform(0, 1, n), np.zeros(n), rng.uniform(0, 1, n)])])
    normals = np.repeat(np.eye(3)[[2, 0, 1]], n, axis=0)
    truth = rigid(yaw_rotation(0.05), [0.03, -0.02, 0.01])
    source = transform_points(np.linalg.inv(truth), pts)
    res = point_to_plane_icp(source, pts, normals, np.eye(4), 0.2, 50, up=Z)
    assert np.allclose(res.transformation, truth, atol=1e-6)
    assert np.allclose(res.transformation[:3, :3] @ Z, Z, atol=1e-12)
    # from a tilted start the upright ICP keeps the tilt (it never turns about a horizontal axis)
    tilted = rigid(_tilt(3.0), np.zeros(3))
    kept = point_to_plane_icp(source, pts, normals, tilted, 0.2, 50, up=Z).transformation
    assert np.isclose(np.degrees(np.arccos((kept[:3, :3] @ Z) @ Z)), 3.0, atol=1e-6)
    up = make_upright(tilted, Z, Z, about=np.array([0.5, 0.5, 0.5]))
    assert np.allclose(up[:3, :3] @ Z, Z, atol=1e-12)
    assert np.allclose(transform_points(up, np.array([[0.5, 0.5, 0.5]])),
                       transform_points(tilted, np.array([[0.5, 0.5, 0.5]])))


def test_tilted_reference_with_declared_up_is_registered_upright():
    """The reference model stored tilted (its file's frame is not z-up), `up` declared: the 4-DoF
    registration places it exactly upright, at the right pose."""
    trial = make_trial("chair", 2, upright=True)
    R_file = _tilt(35.0, (0.3, 1.0, 0.0))
    reference = trial.reference @ R_file.T                     # the model as its file holds it
    up_ref = R_file @ Z
    T_true = trial.T_map_ref @ rigid(R_file.T, np.zeros(3))
    strict = FPFHRegistrar(voxel_size=0.04, gravity="auto", gravity_max_tilt=0.0)   # no final free ICP
    res = strict.register(reference, trial.observed, seed=0, up_map=Z, up_ref=up_ref)
    assert res.info.get("dof") == 4 and "free_icp_tilt" not in res.info
    T = res.transformation
    assert np.allclose(T[:3, :3] @ up_ref, Z, atol=1e-8)          # upright (the poses are rounded to 1e-10)
    rot, trans = pose_error(T, T_true, reference)
    assert rot < 2.0 and trans < 0.02, (rot, trans)
    # by default a final free ICP is kept within 5 degrees of upright
    free = FPFHRegistrar(voxel_size=0.04, gravity="auto").register(reference, trial.observed, seed=0,
                                                                   up_map=Z, up_ref=up_ref)
    tilt = np.degrees(np.arccos(np.clip((free.transformation[:3, :3] @ up_ref) @ Z, -1, 1)))
    assert free.info["free_icp_tilt"] <= 5.0 and tilt <= 5.0 + 1e-6
    assert max(pose_error(free.transformation, T_true, reference)[0] - 2.0, 0) == 0
    # an `init` is stood upright before the (upright) ICP
    start = trial.T_map_ref @ rigid(_tilt(8.0), np.zeros(3)) @ rigid(R_file.T, np.zeros(3))
    fixed = strict.register(reference, trial.observed, init=start, up_map=Z, up_ref=up_ref).transformation
    assert np.allclose(fixed[:3, :3] @ up_ref, Z, atol=1e-8)
