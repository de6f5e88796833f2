"""RefineStage verification guards, with real registrations on in-memory objects."""

from __future__ import annotations

import numpy as np
import pytest

from conceptgraphs_refobj.config import build_stage
from conceptgraphs_refobj.geometry import transform_points, voxel_downsample
from conceptgraphs_refobj.domain import SceneObject
from conceptgraphs_refobj.domain import Reference
from conceptgraphs_refobj.synth.trials import make_trial
from support import compose_app

pytestmark = pytest.mark.quick


@pytest.fixture(scope="module")
def stage(embedder):
    return build_stage(compose_app(["progress=false"]), embedder=embedder)


def _obj(i, name, pts):
    return SceneObject(i, f"id{i}", name, [], np.asarray(pts, float), None, None)


def _chair_split():
    """The observed half of a chair, and the rest of the same chair as another object."""
    trial = make_trial("chair", 0)
    seen = trial.observed
    full, _ = voxel_downsample(trial.full_observed, 0.01)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(seen).query(full)
    rest = full[d > 0.03]
    return trial, seen, rest


def test_collision_with_another_object_rejects(stage):
    trial, seen, rest = _chair_split()
    ref = Reference("c", "chair", None, trial.reference)
    report = stage.run([_obj(0, "chair", seen), _obj(1, "backpack", rest)], [ref], map_voxel=0.01)
    [d] = report.decisions
    assert not d.accepted and "collides with other map objects" in d.reason


def test_background_contact_is_not_a_collision(stage):
    trial, seen, rest = _chair_split()
    ref = Reference("c", "chair", None, trial.reference)
    bg = _obj(1, "floor", rest)
    bg.is_background = True
    report = stage.run([_obj(0, "chair", seen), bg], [ref], map_voxel=0.01)
    assert report.decisions[0].accepted


def test_two_segments_of_one_object_give_one_placement(stage):
    trial, seen, _ = _chair_split()
    rng = np.random.default_rng(0)
    twin = seen + rng.normal(scale=0.002, size=seen.shape)
    ref = Reference("c", "chair", None, trial.reference)
    report = stage.run([_obj(0, "chair", seen), _obj(1, "chair", twin)], [ref], map_voxel=0.01)
    assert len(report.placements) == 1
    [rej] = report.rejected
    # the twin is refused as a second object: a duplicate of the placement, or a piece next to it
    assert "duplicates the placement" in rej.reason or "a piece next to the placement" in rej.reason


def test_each_object_receives_at_most_one_reference(stage):
    trial, seen, _ = _chair_split()
    refs = [Reference("a", "chair", None, trial.reference), Reference("b", "chair", None, trial.reference.copy())]
    report = stage.run([_obj(0, "chair", seen)], refs, map_voxel=0.01)
    assert [d.ref.id for d in report.placements] == ["a"]
    assert "holds reference 'a'" in report.rejected[0].reason
    # one model twice: the assignment's weights tie, and the reason says so
    assert "a tie, the earlier reference wins" in report.rejected[0].reason, report.rejected[0].reason


def test_stage_does_not_mutate_its_inputs(stage):
    trial, seen, _ = _chair_split()
    before = seen.copy()
    ref_before = trial.reference.copy()
    report = stage.run([_obj(0, "chair", seen)], [Reference("c", "chair", None, trial.reference)], map_voxel=0.01)
    assert report.placements
    assert np.array_equal(seen, before) and np.array_equal(trial.reference, ref_before)
    placed = report.placements[0]
    assert np.allclose(placed.points.mean(0), transform_points(trial.T_map_ref, trial.reference).mean(0), atol=0.02)


LOOKALIKE = dict(arms=True, back_h=0.25, seat_h=0.5, seat=0.5)


def _apart(*clouds, step=2.5):
    """The clouds side by side along x, `step` metres apart (no two touch)."""
    return [c - c.mean(axis=0) + np.array([k * step, 0.0, 0.0]) for k, c in enumerate(clouds)]


def test_global_assignment_copies_and_a_lookalike(stage):
    """One exact reference, two identical chairs and a look-alike: the reference sits on both
    copies (an object holds one reference, a reference may sit on several copies of it) and
    not on the look-alike."""
    a1, a2 = make_trial("chair", 1), make_trial("chair", 11)
    b = make_trial("chair", 1, observed_variant=LOOKALIKE)
    objs = [_obj(i, "chair", p) for i, p in enumerate(_apart(a1.observed, a2.observed, b.observed))]
    ref = Reference("a", "chair", None, a1.reference)
    report = stage.run(objs, [ref], map_voxel=0.01)
    placed = sorted(d.object_index for d in report.placements)
    assert placed == [0, 1], [(d.object_index, d.accepted, d.reason) for d in report.decisions]
    assert sorted(d.copy for d in report.placements) == [False, True]     # the second is a copy
    [rej] = report.rejected
    assert rej.object_index == 2 and ("a different object" in rej.reason or "ambiguous" in rej.reason)


def test_global_assignment_gives_each_object_the_reference_that_explains_it(stage):
    """Two references (a chair and its look-alike), both chairs seen: each gets its own, whatever
    order the candidates come in."""
    a, b = make_trial("chair", 2), make_trial("chair", 2, observed_variant=LOOKALIKE)
    from conceptgraphs_refobj.synth import shapes
    from conceptgraphs_refobj.synth.partial import sample_mesh

    ref_b, _ = sample_mesh(shapes.build("chair", **LOOKALIKE), 20000, seed=7, with_color=False)
    objs = [_obj(i, "chair", p) for i, p in enumerate(_apart(b.observed, a.observed))]
    refs = [Reference("a", "chair", None, a.reference), Reference("b", "chair", None, ref_b)]
    report = stage.run(objs, refs, map_voxel=0.01)
    got = {d.object_index: d.ref.id for d in report.placements}
    assert got == {0: "b", 1: "a"}, [(d.ref.id, d.object_index, d.accepted, d.reason) for d in report.decisions]


def test_floor_is_found_in_a_floor_segment_that_also_holds_furniture_and_wall():
    """A floor mask that bled (room2_like's floor segment holds cabinet, wall, sofa and table
    points, 44 % of it) still gives the floor plane: its dominant plane, not the PCA of all."""
    from conceptgraphs_refobj.context import fit_floor

    rng = np.random.default_rng(3)
    floor = np.c_[rng.uniform(0, 4, (6000, 2)), rng.normal(0.0, 0.003, 6000)]
    wall = np.c_[rng.uniform(0, 4, 2500), np.full(2500, 4.0) + rng.normal(0, 0.003, 2500), rng.uniform(0, 2.5, 2500)]
    cabinet = rng.uniform([0.5, 0.5, 0.0], [1.3, 1.1, 0.9], (2300, 3))
    f = fit_floor(np.concatenate([floor, wall, cabinet]), other_points=cabinet)
    assert f is not None
    assert f.up @ np.array([0.0, 0.0, 1.0]) > 0.999 and abs(f.height) < 0.01 and f.noise < 0.01
    assert fit_floor(rng.uniform(0, 1, (3000, 3)), None) is None            # a blob is no floor


def test_an_object_seen_whole_is_not_refused_for_a_patch_explained_better(stage, embedder):
    """Rule 10 measures a pair seen nearly whole (coverage >= `verify.whole_cover`) only against
    pairs covering at least `verify.best_min_cover` of its coverage: a stool seen whole, with
    1.5 cm of noise (quality about 0.82, coverage 1.00), is its reference's object, though a third
    of an identical stool 3 m away is explained at 1.00 (a patch is easily explained better than
    a whole object). With the patch counted (`best_min_cover=0`, rule 10 as it was) the stool is
    refused as "a different object" and the reference sits nowhere."""
    trial = make_trial("stool", 3)
    ref = trial.reference
    full, _ = voxel_downsample(trial.full_observed, 0.01)
    whole = full + np.random.default_rng(0).normal(0.0, 0.015, full.shape)
    axis = np.linalg.svd(ref - ref.mean(axis=0), full_matrices=False)[2][0]
    along = (ref - ref.mean(axis=0)) @ axis
    third = ref[along > np.quantile(along, 2 / 3)]
    T = trial.T_map_ref.copy()
    T[:3, 3] += [3.0, 0.0, 0.0]
    patch, _ = voxel_downsample(transform_points(T, third), 0.01)
    objs = [_obj(0, "stool", whole), _obj(1, "stool", patch)]
    report = stage.run(objs, [Reference("s", "stool", None, ref)], map_voxel=0.01)
    by = {d.object_index: d for d in report.decisions}
    assert by[0].accepted and by[0].coverage >= 0.8 and by[0].quality < 0.9, (by[0].reason, by[0].coverage)
    assert by[1].quality > by[0].quality and by[1].coverage < 0.5 * by[0].coverage and not by[1].accepted
    old = build_stage(compose_app(["progress=false", "verify.best_min_cover=0"]), embedder=embedder)
    before = {d.object_index: d for d in old.run(objs, [Reference("s", "stool", None, ref)], map_voxel=0.01).decisions}
    assert not before[0].accepted and before[0].reason.startswith("a different object"), before[0].reason


def test_the_summary_names_the_nearest_misses_first_and_counts_the_rest(stage, capsys):
    """A reference with several refused candidates: the printed row names the best explained
    refusals first (quality x coverage: the share of the model explained; `summary_refusals`, 3 by
    default) and counts the others; -1 names every one."""
    from conceptgraphs_refobj.report import print_summary, summary_rows

    a, b = make_trial("chair", 1), make_trial("chair", 1, observed_variant=LOOKALIKE)
    rng = np.random.default_rng(3)
    boxes = [rng.uniform(0.0, s, (600, 3)) for s in (0.5, 0.6)]
    objs = [_obj(i, "chair", p) for i, p in enumerate(_apart(a.observed, b.observed, *boxes))]
    ref = Reference("a", "chair", None, a.reference)
    report = stage.run(objs, [ref], map_voxel=0.01)
    assert [d.object_index for d in report.placements] == [0], [(d.object_index, d.reason) for d in report.decisions]
    refused = sorted(report.rejected, key=lambda d: 1.0 if d.quality is None or d.coverage is None
                     else -d.quality * d.coverage)
    assert len(refused) == 3, [(d.object_index, d.reason) for d in report.decisions]
    [row] = summary_rows(report, [ref], refusals=1)
    assert row["result"] == f"placed on obj 0; obj {refused[0].object_index} rejected: {refused[0].reason}; " \
                            "2 more candidates refused", row["result"]
    assert row["quality"] == f"{report.placements[0].quality:.2f}"
    [every] = summary_rows(report, [ref], refusals=-1)
    assert all(f"obj {d.object_index} rejected: {d.reason}" in every["result"] for d in refused)
    assert "more candidate" not in every["result"]
    print_summary(report, [ref])                               # the default names all three here
    assert "more candidate" not in capsys.readouterr().out


def test_an_idle_worker_takes_a_pair_of_a_reference_it_already_prepared():
    """`search._next_pair`: pending pairs are (reference, object) keys, largest first. A worker
    takes the largest pair of a reference it has prepared, or of one no worker has prepared or
    been sent (a large model's preparation, a second or more, is done once per run where the
    pool allows, not once per worker), another's only when nothing else is left (it would
    idle); a worker not known yet (the first tasks of a round) takes a reference nobody holds."""
    from conceptgraphs_refobj.stage.search import _next_pair

    pending = [(0, 5), (1, 7), (0, 3), (2, 9), (1, 2)]
    assert _next_pair(pending, {}, set(), None) == (0, 5)                  # nothing prepared: the largest
    assert _next_pair(pending, {}, {0}, None) == (1, 7)                    # reference 0 is on its way to a worker
    prepared = {0: {101}, 1: {202}}
    assert _next_pair(pending, prepared, set(), 202) == (1, 7)             # its own reference, though smaller
    assert _next_pair(pending, prepared, set(), 303) == (2, 9)             # a new worker: the free reference
    assert _next_pair(pending, prepared, {2}, 303) == (0, 5)               # ... unless it is on its way elsewhere
    assert _next_pair([(0, 5), (1, 7)], prepared, set(), 303) == (0, 5)    # only others' left: the largest
    assert _next_pair([(2, 9), (0, 3)], {0: {101}, 2: {202}}, set(), 101) == (0, 3)  # its own before another's
    assert _next_pair([(2, 9), (0, 3)], {0: {101}, 2: {202, 101}}, set(), 101) == (2, 9)  # a reference it stole: its own now


# -- the schedule with two registrar families of one name (a user's `registrar.members`) ------------
def _two_fpfh_families():
    """Two FPFH registrars at one voxel size, apart in one setting (so both stay in the schedule)."""
    from conceptgraphs_refobj.registration.fpfh import FPFHRegistrar

    return [FPFHRegistrar(voxel_size=0.04), FPFHRegistrar(voxel_size=0.04, feature_radius_factor=4.0)]


def test_a_first_look_resumed_equals_the_whole_schedule_with_two_families_of_one_name():
    """The first look's attempt is kept by its place in the schedule: the second family, of the
    same name at the same voxel, once picked up the first family's attempt when the schedule
    resumed (that copy then agreed with itself, and the consensus stop ended the pair early)."""
    from conceptgraphs_refobj.registration.base import Scorer
    from conceptgraphs_refobj.strategy import Strategy
    from conceptgraphs_refobj.verify import Verifier

    trial, regs = make_trial("chair", 0), _two_fpfh_families()
    strategy = Strategy(mode="best_of", retries=1, alternates=True)
    assert len(strategy.schedule(regs)) == 2

    def run(**kw):
        judge = Verifier().judge(Scorer(), trial.reference, trial.observed)
        return strategy.run(regs, trial.reference, trial.observed, judge, 0, (0, 0), **kw)

    def steps(out):
        return [(a.step, a.retry, a.registrar, a.result.transformation.tobytes()) for a in out.attempts]

    whole = run()
    resumed = run(resume=run(budget=1))
    assert steps(resumed) == steps(whole)
    assert sum(a.retry >= 0 and a.step == 1 for a in whole.attempts) >= 1     # the second family ran


def test_fixed_voxel_sizes_keep_each_registrar_family_in_its_order():
    """`voxel_sizes` tries each registrar family at every listed size: the first registrar of
    each kind, in the order given; two kinds of one name both stay (the second was dropped)."""
    from conceptgraphs_refobj.strategy import Strategy

    a, b = _two_fpfh_families()
    plan = Strategy(voxel_sizes=[0.05, 0.1]).schedule([b, a, b.with_voxel_size(0.2)])
    assert [(r.feature_radius_factor, r.voxel_size) for r in plan] == [(4.0, 0.05), (4.0, 0.1), (5.0, 0.05),
                                                                       (5.0, 0.1)]
