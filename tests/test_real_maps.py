"""Maps as open-vocabulary mapping makes them: words as a prior (synonyms, detector words,
generic names), one object in pieces (group candidates), the floor plane under furniture,
geometry-only safety, and a deterministic ICP."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conceptgraphs_refobj.domain import Reference, SceneObject
from conceptgraphs_refobj.geometry import point_to_plane_icp, rigid, transform_points
from conceptgraphs_refobj.match import Matcher
from conceptgraphs_refobj.synth import shapes
from conceptgraphs_refobj.synth.partial import sample_mesh
from conceptgraphs_refobj.vocab import concepts_of, is_generic, relation
from support import compose_app

pytestmark = pytest.mark.quick

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scannet_scenes"

# (what a person types, the class name a map or a detector gives); British and American
WORDINGS = [
    ("couch", "sofa"), ("settee", "sofa"), ("loveseat", "sofa"), ("sofa", "couch"),
    ("loo", "toilet"), ("wc", "toilet"), ("commode", "toilet"), ("lavatory", "toilet"),
    ("bedside table", "night stand"), ("nightstand", "night stand"), ("bedside cabinet", "nightstand"),
    ("side table", "side table"), ("end table", "table"), ("coffee table", "table"), ("small table", "side table"),
    ("dining chair", "chair"), ("office chair", "chair"), ("armchair", "chair"), ("seat", "chair"),
    ("bar stool", "stool"), ("footstool", "stool"),
    ("fridge", "refrigerator"), ("fridge freezer", "refrigerator"),
    ("telly", "television"), ("tv", "television"), ("flat screen", "tv"),
    ("wardrobe", "cabinet"), ("cupboard", "cabinet"), ("filing cabinet", "cabinet"),
    ("chest of drawers", "dresser"), ("bookcase", "bookshelf"), ("shelving unit", "bookshelf"),
    ("waste bin", "trash can"), ("rubbish bin", "trash can"), ("dustbin", "garbage bin"),
    ("worktop", "counter"), ("washbasin", "sink"), ("bath", "bathtub"), ("writing desk", "desk"),
    ("double bed", "bed"),
    # plurals of listed words, and a detector's "drawer" for a piece of a cabinet
    ("cabinets", "cabinet"), ("bookshelves", "bookshelf"), ("two-seater", "sofa"), ("cupboard", "drawer"),
    ("chest of drawers", "drawer"), ("shelving", "shelves"), ("bunk", "bed"), ("washstand", "sink"),
]
DISTRACTORS = ["lamp", "pillow", "bag", "box", "monitor", "piano", "radiator"]


def _pts(kind, n, seed, **variant):
    return sample_mesh(shapes.build(kind, **variant), n, seed=seed, with_color=False)[0]


def test_the_word_table_knows_every_wording():
    for label, cls in WORDINGS:
        assert relation(label, cls) in ("same", "related"), (label, cls, concepts_of(label), concepts_of(cls))
    assert relation("couch", "sofa") == "same" and relation("loo", "toilet") == "same"
    assert relation("bedside table", "side table") == "related"      # a detector's confusion, not the same
    assert relation("chair", "stool") == "related"
    assert relation("chair", "table") == "different" and relation("bed", "toilet") == "different"
    for generic in ("object", "Furniture", "item", "thing", "", "otherfurniture", "other_furniture"):
        assert is_generic(generic) and relation("sofa", generic) == "unknown"
    assert relation("potted plant", "plant") == "open"                # no listed concept: the embedding decides
    assert relation("glass", "glasses") == "open" and relation("chairs", "tables") == "different"


@pytest.mark.parametrize("label,cls", WORDINGS)
def test_a_wording_reaches_its_class_among_distractors(embedder, label, cls):
    """Every object has the same geometry, so only the words decide: the map's class is a
    candidate, ranked before every distractor; the distractors wait in reserve."""
    classes = [cls, *DISTRACTORS]
    pts = _pts("chair", 1500, 3)
    objs = [SceneObject(i, f"o{i}", c, [], pts, None, None) for i, c in enumerate(classes)]
    ref = Reference("r", label, None, _pts("chair", 3000, 1))
    res = Matcher().match(objs, [ref], embedder)
    cands = [c.object_index for c in res.candidates]
    assert 0 in cands, f"{label!r} did not reach {cls!r}: {[(classes[c.object_index], c.prior) for c in res.candidates]}"
    assert cands[0] == 0, f"{label!r}: {classes[cands[0]]!r} ranks above {cls!r}"
    assert len(set(cands) - {0}) <= 1, f"{label!r}: distractor candidates {[classes[c] for c in cands]}"


@pytest.mark.skipif(not SHARED.exists(), reason="../shared/data/scannet_scenes is absent (the real class list)")
def test_the_real_scans_class_list_meets_the_word_table(embedder):
    """ScanNet's NYU40 furniture classes, worded as people type them, reach their class."""
    names = json.loads((SHARED / "nyu40.json").read_text())["nyu40_names"]
    typed = {"sofa": "couch", "night stand": "bedside table", "toilet": "loo", "table": "coffee table",
             "chair": "dining chair", "bed": "double bed", "cabinet": "cupboard", "refrigerator": "fridge",
             "television": "telly", "bookshelf": "bookcase", "dresser": "chest of drawers", "desk": "writing desk",
             "sink": "washbasin", "bathtub": "bath", "counter": "worktop"}
    for cls, label in typed.items():
        assert cls in names
        assert relation(label, cls) == "same", (label, cls)
    assert is_generic("otherfurniture") and is_generic("otherprop")


def test_a_generic_name_is_unknown_not_a_mismatch(embedder):
    pts = _pts("chair", 1500, 3)
    objs = [SceneObject(0, "a", "furniture", [], pts, None, None), SceneObject(1, "b", "table", [], pts, None, None)]
    res = Matcher().match(objs, [Reference("r", "armchair", None, _pts("chair", 3000, 1))], embedder)
    priors = {c.object_index: c.prior for c in res.candidates}
    assert priors.get(0) == "unknown" and 1 not in priors
    assert [c.object_index for c in res.reserve] == [1]


def _floor(rng, hole=None):
    fx, fy = np.meshgrid(np.arange(-1.5, 3.5, 0.02), np.arange(-1.5, 2.5, 0.02))
    pts = np.c_[fx.ravel(), fy.ravel(), rng.normal(0, 0.002, fx.size)]
    if hole is not None:
        (x0, y0), (x1, y1) = hole
        pts = pts[~((pts[:, 0] > x0) & (pts[:, 0] < x1) & (pts[:, 1] > y0) & (pts[:, 1] < y1))]
    return pts


def test_the_floor_plane_supports_a_model_where_no_floor_was_seen():
    """A bed-sized box over a hole in the observed floor rests on the fitted plane; lifted
    30 cm it floats."""
    from conceptgraphs_refobj.context import SceneContext

    rng = np.random.default_rng(0)
    floor = SceneObject(0, "f", "floor", [], _floor(rng, hole=((0.0, 0.0), (2.0, 1.6))), None, None, is_background=True)
    box = np.c_[rng.uniform(0.1, 1.9, 4000), rng.uniform(0.1, 1.5, 4000), rng.uniform(0.0, 0.5, 4000)]
    bed = SceneObject(1, "b", "bed", [], box[box[:, 2] > 0.45], None, None)
    ctx = SceneContext([floor, bed], 0.02)
    assert ctx.floor is not None and abs(ctx.floor.height) < 0.01
    assert not ctx.support_tree.query(box[box[:, 2] < 0.02], distance_upper_bound=0.05)[0].min() < 0.05, \
        "the test's floor has a hole under the bed"
    on = ctx.support(box, {1}, contact=0.05, band=0.03)
    lifted = ctx.support(box + [0, 0, 0.3], {1}, contact=0.05, band=0.03)
    assert on > 0.9 and lifted == 0.0
    # outside the floor's footprint the plane holds nothing up
    assert ctx.support(box + [10.0, 0, 0], {1}, contact=0.05, band=0.03) == 0.0


def _upright(kind, seed, at, yaw, **variant):
    from conceptgraphs_refobj.geometry import axis_angle as _axis_angle

    mesh = shapes.build(kind, **variant)
    ref = sample_mesh(mesh, 20000, seed=2 * seed + 1, with_color=False)[0]
    full = sample_mesh(mesh, 30000, seed=2 * seed + 2, with_color=False)[0]
    T = rigid(_axis_angle(np.array([0.0, 0.0, 1.0]), yaw), np.asarray(at, float))
    return ref, transform_points(T, full), T


def _seen(world, view, rng, keep=0.6):
    from conceptgraphs_refobj.synth.partial import observe_partial

    return observe_partial(world, None, rng, keep_fraction=keep, noise=0.004, voxel=0.01, direction=view)[0]


def _table_and_chair(rng):
    """A dining table and the chair pushed up to it, a few centimetres apart, seen from one
    side: (table model, its pose, chair model, its pose, the table's seen points, the chair's)."""
    t_ref, t_world, T_t = _upright("table", 1, (1.0, 0.5, 0.0), 0.3)
    c_ref, c_world, T_c = _upright("chair", 2, (1.0 + 1.0 * np.cos(0.3), 0.5 + 1.0 * np.sin(0.3), 0.0), 0.3 + np.pi)
    view = np.array([np.cos(2.0), np.sin(2.0), 0.7])
    return t_ref, T_t, c_ref, T_c, _seen(t_world, view, rng, keep=0.7), _seen(c_world, view, rng, keep=0.7)


def test_a_chair_in_two_pieces_is_registered_as_one_group(embedder):
    """The upper part named "chair", the legs named "object": neither piece is the chair's
    size, their union is; the reference is placed on the group, in the true pose, and the
    other piece is absorbed."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.eval.poses import placement_error, shape_symmetries

    rng = np.random.default_rng(5)
    ref, world, T = _upright("chair", 0, (1.0, 0.5, 0.0), 0.7)
    obs = _seen(world, np.array([np.cos(1.0), np.sin(1.0), 0.6]), rng)
    z = obs[:, 2]
    floor = SceneObject(2, "f", "floor", [], _floor(rng), None, None, is_background=True)
    objs = [SceneObject(0, "a", "chair", [], obs[z >= 0.45], None, None),
            SceneObject(1, "b", "object", [], obs[z < 0.45], None, None), floor]
    m = Matcher().match(objs, [Reference("c", "dining chair", None, ref)], embedder)
    assert [g.members for g in m.groups] == [(0, 1)]
    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    report = stage.run(objs, [Reference("c", "dining chair", None, ref)], map_voxel=0.01)
    [p] = report.placements
    assert p.members == (0, 1) and p.object_index == max((0, 1), key=lambda i: len(objs[i].points))
    other = 1 - p.object_index
    assert (other, p.object_index) in report.absorbed
    err = placement_error(p.T_map_ref, T, ref, shape_symmetries(ref), 5.0, 0.05)
    assert not err["wrong"], err
    assert p.record()["group"] == [0, 1]


def test_geometry_only_refuses_a_large_model_on_a_small_object(embedder):
    """No words (matcher.feature=none): a 1.6 m table model does not claim a 40 cm stool-like
    box whose width it cannot account for, however well its corner explains the box."""
    from conceptgraphs_refobj.config import build_stage

    rng = np.random.default_rng(1)
    table = sample_mesh(shapes.build("table", width=1.6, depth=0.8), 20000, seed=1, with_color=False)[0]
    small = sample_mesh(shapes.build("table", width=0.4, depth=0.4, height=0.45), 8000, seed=2, with_color=False)[0]
    small = _seen(small + [1.0, 0.5, 0.0], np.array([1.0, 0.3, 0.7]), rng)
    floor = SceneObject(1, "f", "floor", [], _floor(rng), None, None, is_background=True)
    objs = [SceneObject(0, "a", "", [], small, None, None), floor]
    stage = build_stage(compose_app(["progress=false", "matcher.feature=none"]), embedder=embedder)
    report = stage.run(objs, [Reference("t", "table", None, table)], map_voxel=0.01)
    assert not report.placements
    reasons = " ".join(d.reason for d in report.rejected) + " ".join(r.reason for r in report.match.rejected)
    assert "spans only" in reasons or "too small a part" in reasons or "coverage" in reasons, reasons


def test_icp_is_deterministic_and_finds_the_pose():
    """The same input gives the same bits, every time (Open3D's parallel ICP does not)."""
    import open3d as o3d

    rng = np.random.default_rng(0)
    tgt = _pts("chair", 6000, 1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    from conceptgraphs_refobj.geometry import axis_angle as _axis_angle

    T_true = rigid(_axis_angle(np.array([0.2, 0.1, 1.0]), 0.08), np.array([0.03, -0.02, 0.01]))
    src = transform_points(np.linalg.inv(T_true), tgt[rng.permutation(len(tgt))[:3000]])
    runs = {point_to_plane_icp(src, tgt, np.asarray(pcd.normals), np.eye(4), 0.1, 50).transformation.tobytes()
            for _ in range(5)}
    assert len(runs) == 1
    T = np.frombuffer(runs.pop()).reshape(4, 4)
    assert np.abs(T - T_true).max() < 1e-3


def test_a_table_fused_with_a_chair_is_placed_and_the_chair_split_off(embedder):
    """One segment named "table" holds a table and the chair pushed up to it, a few centimetres
    apart (a real mask fused them): the table reference is placed on the part it explains, in its
    true pose, and the chair's points are split off as an object of their own. (A chair that
    *touches* the table continues the claimed part and the pair is refused: README, Limits.)"""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.eval.poses import placement_error, shape_symmetries

    rng = np.random.default_rng(3)
    t_ref, T_t, _, _, table_seen, chair_seen = _table_and_chair(rng)
    fused = np.concatenate([table_seen, chair_seen])
    floor = SceneObject(1, "f", "floor", [], _floor(rng), None, None, is_background=True)
    objs = [SceneObject(0, "a", "table", [], fused, None, None), floor]
    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    report = stage.run(objs, [Reference("t", "dining table", None, t_ref)], map_voxel=0.01)
    [p] = report.placements
    err = placement_error(p.T_map_ref, T_t, t_ref, shape_symmetries(t_ref), 5.0, 0.05)
    assert not err["wrong"], err
    assert p.split is not None and p.split["new_object_points"] > 0.5 * len(chair_seen), p.split
    rest = fused[p.rest_index]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(chair_seen).query(rest)
    assert np.mean(d < 0.01) > 0.9, "the split-off rest is the chair"


def test_a_captioners_article_does_not_hide_a_generic_name(embedder):
    """ "a furniture", "an object": a caption with its article is as generic as the bare name,
    so an object named only that way is a candidate of unknown kind, not ranked out."""
    assert is_generic("a furniture") and is_generic("An object") and is_generic("the thing")
    assert not is_generic("a chair") and relation("desk", "a furniture") == "unknown"
    assert relation("desk", "a desk") == "same"
    pts = _pts("table", 1500, 3)
    objs = [SceneObject(0, "a", "furniture", ["a furniture"], pts, None, None),
            SceneObject(1, "b", "desk", ["a desk"], pts + [3.0, 0, 0], None, None)]
    res = Matcher().match(objs, [Reference("r", "desk", None, _pts("table", 3000, 1))], embedder)
    priors = {c.object_index: c.prior for c in res.candidates}
    assert priors == {0: "unknown", 1: "words"}, priors


def test_unknown_candidates_are_the_best_sized_few(embedder):
    """Twelve objects named "object" (a map's otherprop): a reference registers against the
    `unknown_k` (4) of them closest to its size, not against all twelve; in geometry-only
    mode against the `geometry_k` (8) closest."""
    rng = np.random.default_rng(0)
    ref = _pts("chair", 3000, 1)
    objs = []
    for k in range(12):
        scale = 0.5 + 0.05 * k              # object 10 is the chair's size (scale 1.0)
        objs.append(SceneObject(k, str(k), "object", [], ref[rng.choice(len(ref), 800)] * scale + [2.0 * k, 0, 0],
                                None, None))
    res = Matcher().match(objs, [Reference("r", "chair", None, ref)], embedder)
    kept = sorted(c.object_index for c in res.candidates)
    assert len(kept) == 4 and 10 in kept, kept          # unknown_k: 4 by default
    dropped = {r.object_index for r in res.rejected if "objects fit the reference's size better" in r.reason}
    assert dropped and not dropped & set(kept)
    assert len(Matcher(unknown_k=6).match(objs, [Reference("r", "chair", None, ref)], embedder).candidates) == 6
    # geometry-only mode: every object is one no words name; its own budget (geometry_k: 8)
    geo = Matcher(feature="none").match(objs, [Reference("r", "chair", None, ref)], embedder)
    assert geo.rule == "none" and len(geo.candidates) == 8 and 10 in {c.object_index for c in geo.candidates}
    for bad in ({"unknown_k": 0}, {"geometry_k": 0}):
        with pytest.raises(ValueError):
            Matcher(**bad)


def _legless_chair(rng):
    """A chair as a real scan has it: seat and back, the thin legs never reconstructed."""
    pts = _pts("chair", 20000, 7)
    return pts[pts[:, 2] > 0.4]


def test_a_model_without_legs_rests_where_its_observation_rests():
    """Reference and map both miss a chair's legs (real scans do): upright at its observed
    height it is supported (its base is where the observation's base is); lifted 30 cm above
    what was seen, it floats and is refused."""
    from conceptgraphs_refobj.context import SceneContext
    from conceptgraphs_refobj.registration.base import Scorer
    from conceptgraphs_refobj.verify import Verifier

    rng = np.random.default_rng(2)
    ref = _legless_chair(rng)
    T = rigid(np.eye(3), [1.0, 0.5, 0.0])
    seen = _seen(transform_points(T, ref), np.array([1.0, 0.2, 0.6]), rng, keep=0.7)
    floor = SceneObject(1, "f", "floor", [], _floor(rng), None, None, is_background=True)
    ctx = SceneContext([SceneObject(0, "a", "chair", [], seen, None, None), floor], 0.01)
    judge = Verifier().judge(Scorer(), ref, seen, ctx, 0, up=np.array([0.0, 0.0, 1.0]))
    v = judge(T)
    assert v.evidence.support == 0.0 and v.evidence.base_gap is not None and abs(v.evidence.base_gap) < 0.03
    assert v.passed, v.reason
    lifted = rigid(np.eye(3), [1.0, 0.5, 0.3])
    judge_up = Verifier().judge(Scorer(), ref, seen + [0, 0, 0.3], ctx, 0, up=np.array([0.0, 0.0, 1.0]))
    assert judge_up(lifted).passed, "the same pair 30 cm up, observation and all, is as supported as what was seen"
    v_float = judge(lifted)
    assert not v_float.passed
    # without a declared up axis (a turned model could explain a floating observation) the
    # exception does not apply
    judge_free = Verifier().judge(Scorer(), ref, seen, ctx, 0)
    assert not judge_free(T).passed and "not supported" in judge_free(T).reason
    # nor for a reserve pair (the words name another kind of object: a cabinet model on a
    # television on the wall): its model must rest on a surface
    judge_reserve = Verifier().judge(Scorer(), ref, seen, ctx, 0, up=np.array([0.0, 0.0, 1.0]), reserve=True)
    v_reserve = judge_reserve(T)
    assert not v_reserve.passed and "not supported" in v_reserve.reason, v_reserve.reason


def _decision(ref, index, quality, coverage):
    from conceptgraphs_refobj.stage import Decision

    return Decision(index, str(index), ref, 0.9, True, quality=quality, coverage=coverage)


def test_every_placement_of_a_reference_is_judged_against_its_best(embedder):
    """The assignment places a reference where it explains the most points (a chair model on a
    large, partly explained sofa); its own chair, explained far better, came second as a copy.
    Judged against the best placement, the sofa is no copy of it and is withdrawn; a copy
    explained about as well stays. A reference that explains its best object only as a
    look-alike (quality < copy_min_quality) keeps one placement."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.stage import copies_against_best, poor_copy

    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    ref = Reference("c", "chair", None, _pts("chair", 500, 1))
    sofa, own, twin = _decision(ref, 0, 0.63, 0.55), _decision(ref, 1, 0.95, 0.8), _decision(ref, 2, 0.93, 0.7)
    accepted = [sofa, own, twin]
    holder = {0: sofa, 1: own, 2: twin}
    copies_against_best(stage.verifier, accepted, holder)
    assert accepted == [own, twin] and not sofa.accepted and 0 not in holder
    assert "not a copy" in sofa.reason and "best placement" in sofa.reason
    assert not own.copy and twin.copy
    # a look-alike has no copies
    look = _decision(ref, 3, 0.65, 0.7)
    assert "look-alike" in poor_copy(stage.verifier, _decision(ref, 4, 0.64, 0.7), look)


def test_a_cabinet_bled_into_the_floor_is_placed_and_the_floor_stays_floor(embedder):
    """A real mask bleeds into the floor: the cabinet's segment also holds a 1.6 x 1.2 m patch
    of the floor around it. Sized without its floor points, the segment is the cabinet's size;
    the reference is placed on the part it claims, in its true pose, and the floor points are
    not made an object of their own."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.eval.poses import placement_error, shape_symmetries

    rng = np.random.default_rng(6)
    c_ref, c_world, T = _upright("cabinet", 3, (1.0, 0.5, 0.0), 0.4)
    seen = _seen(c_world, np.array([np.cos(0.6), np.sin(0.6), 0.7]), rng, keep=0.7)
    floor_pts = _floor(rng)
    near = (np.abs(floor_pts[:, 0] - 1.0) < 0.8) & (np.abs(floor_pts[:, 1] - 0.5) < 0.6)
    segment = np.concatenate([seen, floor_pts[near]])
    objs = [SceneObject(0, "a", "cabinet", [], segment, None, None),
            SceneObject(1, "f", "floor", [], floor_pts[~near], None, None, is_background=True)]
    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    report = stage.run(objs, [Reference("c", "cupboard", None, c_ref, up=np.array([0.0, 0.0, 1.0]))], map_voxel=0.01)
    [p] = report.placements
    err = placement_error(p.T_map_ref, T, c_ref, shape_symmetries(c_ref), 5.0, 0.05)
    assert not err["wrong"], err
    # the floor patch is left to the floor (what lies under the cabinet, inside its box, goes with it)
    assert p.split is not None and p.split["elsewhere_points"] > 0.5 * near.sum(), p.split
    assert p.split["new_object_points"] == 0, p.split


def _fabric(points_model, scheme):
    """Colours by height in the model's frame: `scheme` (low, high) RGB, a stripe pattern."""
    low, high = np.asarray(scheme[0], float), np.asarray(scheme[1], float)
    z = points_model[:, 2]
    stripe = (np.floor(z / 0.08) % 2)[:, None]
    return np.clip(low * (1 - stripe) + high * stripe, 0, 1)


def test_colour_disagreement_ignores_exposure_and_sees_another_fabric():
    from conceptgraphs_refobj.verify import colour_disagreement

    ref = _pts("chair", 3000, 1)
    seen = ref[::2]
    own = _fabric(ref, ((0.6, 0.2, 0.1), (0.2, 0.3, 0.6)))
    T = np.eye(4)
    same = colour_disagreement(ref, own, T, seen, 0.7 * own[::2], 0.01)      # darker exposure, same fabric
    other = colour_disagreement(ref, own, T, seen, _fabric(seen, ((0.2, 0.3, 0.6), (0.6, 0.2, 0.1))), 0.01)
    plain = colour_disagreement(ref, own, T, seen, np.full((len(seen), 3), 0.4), 0.01)
    assert same < 0.02 and other > 0.3 and plain > 0.2, (same, other, plain)
    assert colour_disagreement(ref, None, T, seen, own[::2], 0.01) is None
    assert colour_disagreement(ref, own, T + np.r_[np.c_[np.zeros((3, 3)), [5, 0, 0]], [[0, 0, 0, 0]]],
                               seen, own[::2], 0.01) is None          # nowhere near: too few pairs


def test_a_look_alike_of_another_colour_is_not_its_copy(embedder):
    """Two chairs of one shape in a room: one is the scanned reference (its fabric, another
    exposure), the other a chair of another fabric. The shape alone makes the second a copy;
    rule 11 refuses it, naming the object whose colours match."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.eval.poses import placement_error, shape_symmetries

    rng = np.random.default_rng(8)
    ref, world_a, T_a = _upright("chair", 4, (1.0, 0.5, 0.0), 0.4)
    _, world_b, T_b = _upright("chair", 5, (-0.6, 1.4, 0.0), 2.0)
    seen_a = _seen(world_a, np.array([np.cos(1.0), np.sin(1.0), 0.6]), rng)
    seen_b = _seen(world_b, np.array([np.cos(2.6), np.sin(2.6), 0.6]), rng)
    scheme = ((0.6, 0.2, 0.1), (0.2, 0.3, 0.6))
    col_a = 0.75 * _fabric(transform_points(np.linalg.inv(T_a), seen_a), scheme)
    col_b = _fabric(transform_points(np.linalg.inv(T_b), seen_b), scheme[::-1])
    floor_pts = _floor(rng)
    objs = [SceneObject(0, "a", "chair", [], seen_a, col_a, None), SceneObject(1, "b", "chair", [], seen_b, col_b, None),
            SceneObject(2, "f", "floor", [], floor_pts, np.full((len(floor_pts), 3), 0.5), None, is_background=True)]
    refs = [Reference("c", "chair", None, ref, colors=_fabric(ref, scheme), up=np.array([0.0, 0.0, 1.0]))]

    def placed(overrides):
        stage = build_stage(compose_app(["progress=false", *overrides]), embedder=embedder)
        return stage.run(objs, refs, map_voxel=0.01)

    shape_only = placed(["verify.colour_ratio=0"])
    assert sorted(p.object_index for p in shape_only.placements) == [0, 1]      # the shape makes it a copy
    report = placed([])
    [p] = report.placements
    assert p.object_index == 0
    assert not placement_error(p.T_map_ref, T_a, ref, shape_symmetries(ref), 5.0, 0.05)["wrong"]
    [why] = [r.reason for r in report.rejected if r.object_index == 1 and "colours" in r.reason]
    assert "object 0" in why, why


def test_a_colour_match_on_a_small_part_does_not_outweigh_the_chair_itself(embedder):
    """Rule 11 compares a placement's colours only with an object the reference covers at least
    half as much: the reference's own chair, seen well but in another light and fabric wear,
    is placed, although the colours of a second chair's back (a quarter of the model) match
    far better. A colour match on a small patch is weak evidence."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.verify import colour_disagreement

    rng = np.random.default_rng(8)
    ref, world_a, T_a = _upright("chair", 4, (1.0, 0.5, 0.0), 0.4)
    _, world_b, T_b = _upright("chair", 5, (-0.6, 1.4, 0.0), 2.0)
    seen_a = _seen(world_a, np.array([np.cos(1.0), np.sin(1.0), 0.6]), rng, keep=0.8)
    seen_b = _seen(world_b, np.array([np.cos(2.6), np.sin(2.6), 0.6]), rng)
    seen_b = seen_b[seen_b[:, 2] > 0.55]                                  # only its back is seen
    scheme = ((0.6, 0.2, 0.1), (0.2, 0.3, 0.6))
    col_a = _fabric(transform_points(np.linalg.inv(T_a), seen_a), scheme[::-1])
    col_b = _fabric(transform_points(np.linalg.inv(T_b), seen_b), scheme)
    floor_pts = _floor(rng)
    objs = [SceneObject(0, "a", "chair", [], seen_a, col_a, None), SceneObject(1, "b", "chair", [], seen_b, col_b, None),
            SceneObject(2, "f", "floor", [], floor_pts, np.full((len(floor_pts), 3), 0.5), None, is_background=True)]
    refs = [Reference("c", "chair", None, ref, colors=_fabric(ref, scheme), up=np.array([0.0, 0.0, 1.0]))]
    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    report = stage.run(objs, refs, map_voxel=0.01)
    decisions = {d.object_index: d for d in report.decisions}
    a, b = decisions[0], decisions[1]
    assert b.coverage is not None and a.coverage is not None and b.coverage < 0.5 * a.coverage, (a.coverage, b.coverage)
    tol = stage.scorer.threshold(ref, seen_a).fit
    d_a = colour_disagreement(ref, refs[0].colors, T_a, seen_a, col_a, tol)
    d_b = colour_disagreement(ref, refs[0].colors, T_b, seen_b, col_b, tol)
    assert d_a > 2.0 * d_b and d_a > d_b + 0.1, (d_a, d_b)           # the rule's bar, were B compared
    assert [p.object_index for p in report.placements] == [0], [(d.object_index, d.reason) for d in report.decisions]


def test_a_look_alike_does_not_keep_a_chair_its_own_reference_explains_better(embedder):
    """The matching counts each half of a split chair as an object: the chair's own model
    goes to one half (and is refused there as a fragment of what was placed on the other)
    while a look-alike model takes the other half. The own reference explains that half
    clearly better and is placed nowhere else, so it takes the object back (rule 12)."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.registration.base import RegistrationResult, Score
    from conceptgraphs_refobj.stage.assign import assign
    from conceptgraphs_refobj.stage.report import Decision, Pair, RefineReport
    from conceptgraphs_refobj.stage.state import Run
    from conceptgraphs_refobj.strategy import Attempt, Outcome
    from support import split_chair

    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    t, _, _ = split_chair(0)
    left = t.observed[:, 0] < np.percentile(t.observed[:, 0], 35)      # the segmentation cut the chair in two
    own = Reference("own", "chair", None, t.reference)
    alike = Reference("alike", "armchair", None, t.reference * np.array([1.05, 1.05, 1.0]))
    objs = [SceneObject(0, "a", "chair", [], t.observed[~left], None, None),
            SceneObject(1, "b", "chair", [], t.observed[left], None, None)]

    def outcome(quality):
        score = Score(quality, 0.005, 0.6, 0.01, quality, 0.004)
        chosen = Attempt("fpfh", 0.03, 0, 0, RegistrationResult(t.T_map_ref, quality, 0.005, True, 0.0), score, True)
        return Outcome([chosen], chosen)

    plan = {(0, 0): 0.95, (0, 1): 0.95, (1, 0): 0.80}      # (reference, object) -> quality
    refs = [own, alike]
    run = Run(stage, objs, refs, 0.01, None, None, RefineReport("text"))
    for (ri, oi), q in plan.items():
        run.jobs[(ri, oi)] = Pair(refs[ri], objs[oi], set())
        run.outcomes[(ri, oi)] = outcome(q)
        run.decisions[(ri, oi)] = Decision(oi, objs[oi].object_id, refs[ri], 0.9, False, quality=q, coverage=0.6,
                                           T_map_ref=t.T_map_ref)
    run.ranked = sorted(plan)
    assign(run)
    assert [(d.ref.id, d.object_index) for d in run.accepted] == [("own", 0)]
    withdrawn = run.decisions[(1, 0)]
    assert not withdrawn.accepted and "explained clearly better by 'own'" in withdrawn.reason, withdrawn.reason


def _planned_assignment(stage, objs, refs, T, plan):
    """The assignment alone (`stage.assign.assign`) over planned registrations: `plan` maps
    (reference index, object index) -> (quality, offset of the pose T); the Run after it."""
    from conceptgraphs_refobj.registration.base import RegistrationResult, Score
    from conceptgraphs_refobj.stage.assign import assign
    from conceptgraphs_refobj.stage.report import Decision, Pair, RefineReport
    from conceptgraphs_refobj.stage.state import Run
    from conceptgraphs_refobj.strategy import Attempt, Outcome

    run = Run(stage, objs, refs, 0.01, None, None, RefineReport("text"))
    for (ri, oi), (q, at) in plan.items():
        Tp = T.copy()
        Tp[:3, 3] += at
        score = Score(q, 0.005, 0.6, 0.01, q, 0.004)
        chosen = Attempt("fpfh", 0.03, 0, 0, RegistrationResult(Tp, q, 0.005, True, 0.0), score, True)
        run.jobs[(ri, oi)] = Pair(refs[ri], objs[oi], set())
        run.outcomes[(ri, oi)] = Outcome([chosen], chosen)
        run.decisions[(ri, oi)] = Decision(oi, objs[oi].object_id, refs[ri], 0.9, False, quality=q, coverage=0.6,
                                           T_map_ref=Tp)
    run.ranked = sorted(plan)
    assign(run)
    return run


def test_a_look_alike_does_not_keep_a_copy_the_placed_reference_explains_better(embedder):
    """Two identical chairs: the one-to-one round gives the chair's reference the first and a
    look-alike the second (together they explain the most points). The chair's reference
    explains the second clearly better, as a copy of its placement, so it takes it back and
    the look-alike's placement is withdrawn (rule 12). A copy that is a piece next to the
    placement does not: the look-alike stays."""
    from conceptgraphs_refobj.config import build_stage
    from support import split_chair

    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    t, _, _ = split_chair(0)
    own = Reference("own", "chair", None, t.reference)
    alike = Reference("alike", "armchair", None, t.reference * np.array([1.05, 1.05, 1.0]))
    refs = [own, alike]

    def run_with(shift):
        objs = [SceneObject(0, "a", "chair", [], t.observed, None, None),
                SceneObject(1, "b", "chair", [], t.observed + shift, None, None)]
        plan = {(0, 0): (0.92, 0 * shift), (0, 1): (0.90, shift), (1, 1): (0.65, shift)}
        return _planned_assignment(stage, objs, refs, t.T_map_ref, plan)

    run = run_with(np.array([3.0, 0.0, 0.0]))
    assert sorted((d.ref.id, d.object_index, d.copy) for d in run.accepted) == [("own", 0, False), ("own", 1, True)]
    withdrawn = run.decisions[(1, 1)]
    assert not withdrawn.accepted and "explained clearly better by 'own'" in withdrawn.reason, withdrawn.reason
    assert "a copy of its placement on object 0" in withdrawn.reason
    # the second chair within 25 cm of the first (`matcher.group_gap`): a piece of it, not a
    # copy; the look-alike keeps it
    near = run_with(np.array([0.6, 0.0, 0.0]))
    assert sorted((d.ref.id, d.object_index) for d in near.accepted) == [("alike", 1), ("own", 0)]


def test_a_withdrawn_placement_stands_when_the_better_explanation_cannot_be_placed(embedder):
    """Rule 12 takes a look-alike's chair back for the chair's own reference only if the own
    reference can be placed there: where its copy would duplicate another placement, the
    look-alike's placement stands (the object is not left with neither)."""
    from conceptgraphs_refobj.config import build_stage
    from support import split_chair

    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    t, _, _ = split_chair(0)
    own = Reference("own", "chair", None, t.reference)
    alike = Reference("alike", "armchair", None, t.reference * np.array([1.05, 1.05, 1.0]))
    twin = Reference("twin", "chair", None, t.reference.copy())
    refs = [own, alike, twin]
    shift = np.array([3.0, 0.0, 0.0])

    def run_with(twin_at):
        objs = [SceneObject(0, "a", "chair", [], t.observed, None, None),
                SceneObject(1, "b", "chair", [], t.observed + shift, None, None),
                SceneObject(2, "c", "chair", [], t.observed + np.array([0.0, 9.0, 0.0]), None, None)]
        # (reference, object) -> (quality, where its model goes): the look-alike's pose on
        # object 1 is a metre to the side of the own reference's copy; the twin's placement
        # (a pose given, not registered) lies at `twin_at`
        plan = {(0, 0): (0.92, 0.0), (0, 1): (0.90, shift), (1, 1): (0.65, shift + np.array([0.0, 1.0, 0.0])),
                (2, 2): (0.70, twin_at)}
        return _planned_assignment(stage, objs, refs, t.T_map_ref, plan)

    free = run_with(np.array([0.0, 9.0, 0.0]))       # the twin where its object is: the copy goes in
    assert sorted((d.ref.id, d.object_index) for d in free.accepted) == [("own", 0), ("own", 1), ("twin", 2)]
    blocked = run_with(shift)                        # the twin's placement where the copy would go
    assert sorted((d.ref.id, d.object_index) for d in blocked.accepted) == [("alike", 1), ("own", 0), ("twin", 2)]
    look_alike = blocked.decisions[(1, 1)]
    assert look_alike.accepted and look_alike.points is not None and not look_alike.reason
    assert "duplicates" in blocked.decisions[(0, 1)].reason, blocked.decisions[(0, 1)].reason


def test_without_split_a_bled_segment_that_fits_stays_a_plain_candidate():
    """`split=false`: a segment taken for oversize only because it bled into the floor, whose
    whole extent still fits the reference, is registered as it is; one larger than the
    reference is refused by the size gate, with the reason."""
    from conceptgraphs_refobj.match import Candidate, MatchResult
    from conceptgraphs_refobj.stage.candidates import drop_oversize

    ref_pts = _pts("chair", 3000, 1)
    refs = [Reference("c", "chair", None, ref_pts)]
    objs = [SceneObject(0, "a", "chair", [], ref_pts[::2] + 0.5, None, None),
            SceneObject(1, "b", "chair", [], np.concatenate([ref_pts, ref_pts * 2.0 + 3.0]), None, None)]
    match = MatchResult(rule="text", similarity=np.ones((2, 1)))
    match.candidates = [Candidate(0, 0, 1.0, "text", oversize=True), Candidate(0, 1, 1.0, "text", oversize=True)]
    drop_oversize(match, Matcher(), objs, refs)
    assert [(c.object_index, c.oversize) for c in match.candidates] == [(0, False)]
    [why] = [r.reason for r in match.rejected if r.object_index == 1]
    assert why.startswith("larger"), why


def test_a_sofa_seen_only_in_its_middle_is_ambiguous_along_its_length(embedder):
    """A view of a sofa's middle (no arm, no end) cannot tell where along its length the model
    sits: the best hypothesis slid a quarter of its length (`strategy.slides`) explains it as
    well, so the pose is ambiguous (rule 9), not placed. Turned about the vertical it is not
    (the back would be on the wrong side); without the slides the pose would be accepted. A
    chair is not long enough to slide."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.context import SceneContext

    rng = np.random.default_rng(3)
    ref = _pts("sofa", 6000, 3, arm_left=True, arm_right=True)
    T = rigid(np.eye(3), [0.8, 0.4, 0.0])
    world = transform_points(T, ref)
    lo, hi = np.percentile(world[:, 0], [30, 70])
    seen = world[(world[:, 0] > lo) & (world[:, 0] < hi)]
    seen = seen[rng.random(len(seen)) < 0.7]
    seen = seen + rng.normal(0, 0.003, seen.shape)
    floor = SceneObject(1, "f", "floor", [], _floor(rng), None, None, is_background=True)
    ctx = SceneContext([SceneObject(0, "a", "sofa", [], seen, None, None), floor], 0.01)
    up = np.array([0.0, 0.0, 1.0])
    verdicts = {}
    for slides in (0.25, 0.0):
        stage = build_stage(compose_app(["progress=false", f"strategy.slides={slides}"]), embedder=embedder)
        judge = stage.verifier.judge(stage.scorer, ref, seen, ctx, 0, up=up)
        assert len(judge.slides(T, slides)) == (2 if slides else 0)
        out = stage.strategy.run(stage.registrars, ref, seen, judge, 0, (0, 0))
        assert out.chosen is not None and out.chosen.passed, out.chosen and out.chosen.reason
        verdicts[slides] = stage.verifier.ambiguous(out.chosen.evidence, out.rival.evidence if out.rival else None)
    assert verdicts == {0.25: True, 0.0: False}, verdicts
    chair = _pts("chair", 3000, 1)
    judge = stage.verifier.judge(stage.scorer, chair, chair, ctx, 0, up=up)
    assert judge.slides(np.eye(4), 0.25) == []


def test_one_mesh_at_two_sizes_are_twins_and_other_chairs_are_not():
    """`scale_twins`: a chair model and the same model 13 % lower (Scan2CAD aligns one CAD to
    two chairs at two scales) are one shape at two sizes; another chair, and an identical
    copy at the same size, are not."""
    from conceptgraphs_refobj.stage.assign import scale_twins

    chair = _pts("chair", 4000, 1)
    refs = [Reference("tall", "chair", None, chair), Reference("low", "chair", None, chair * [1.0, 1.0, 0.87]),
            Reference("other", "chair", None, _pts("chair", 4000, 2, back_h=0.25, seat_h=0.55)),
            Reference("same", "chair", None, _pts("chair", 4000, 3))]
    assert scale_twins(refs, 0.02) == {0: {1}, 1: {0}}
    assert scale_twins(refs, 0.0) == {}


def test_of_one_mesh_at_two_sizes_the_one_whose_height_fits_takes_the_chair(embedder):
    """Two chairs of one model at two sizes, each seen from above its seat (the legs hidden
    under a table), the tall one's own pose ambiguous in yaw. On the low chair the tall model
    stands on the floor 12 cm too high; on the tall chair the low model reaches the top only
    by floating 12 cm above the floor. The matching alone
    would swap them (each pair explains its points well, and the low chair's weight is small
    against a floating low model's on the tall chair); the twin rule refuses both wrong
    sizes, and the low model takes its own chair."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.context import SceneContext
    from conceptgraphs_refobj.registration.base import RegistrationResult, Score
    from conceptgraphs_refobj.stage.assign import assign
    from conceptgraphs_refobj.stage.report import Decision, Pair, RefineReport
    from conceptgraphs_refobj.stage.state import Run
    from conceptgraphs_refobj.strategy import Attempt, Outcome

    rng = np.random.default_rng(0)
    tall = _pts("chair", 4000, 1)
    low = tall * [1.0, 1.0, 0.87]
    refs = [Reference("tall", "chair", None, tall), Reference("low", "chair", None, low)]
    at = {0: rigid(np.eye(3), [0.0, 0.0, 0.0]), 1: rigid(np.eye(3), [1.5, 0.0, 0.0])}
    seen = {0: transform_points(at[0], _pts("chair", 3000, 4)), 1: transform_points(at[1], _pts("chair", 3000, 5) * [1, 1, 0.87])}
    seen = {i: p[p[:, 2] > 0.4] for i, p in seen.items()}
    floor = SceneObject(2, "f", "floor", [], _floor(rng), None, None, is_background=True)
    objs = [SceneObject(0, "a", "chair", [], seen[0], None, None), SceneObject(1, "b", "chair", [], seen[1], None, None),
            floor]
    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    lift = 0.9 * 0.13
    poses = {(0, 1): at[1], (1, 0): rigid(np.eye(3), [0.0, 0.0, lift]), (1, 1): at[1], (0, 0): at[0]}
    quality = {(0, 1): 0.80, (1, 0): 0.72, (1, 1): 0.75, (0, 0): 0.79}

    def run_with(margin):
        stage.verifier.twin_margin = margin
        run = Run(stage, objs, refs, 0.01, None, SceneContext(objs, 0.01), RefineReport("text"))
        for (ri, oi), q in quality.items():
            score = Score(q, 0.005, 0.6, 0.01, q, 0.004)
            chosen = Attempt("fpfh", 0.03, 0, 0, RegistrationResult(poses[(ri, oi)], q, 0.005, True, 0.0), score, True)
            run.jobs[(ri, oi)] = Pair(refs[ri], objs[oi], set())
            run.outcomes[(ri, oi)] = Outcome([chosen], chosen)
            run.decisions[(ri, oi)] = Decision(oi, objs[oi].object_id, refs[ri], 0.9, False, quality=q,
                                               coverage=0.6, T_map_ref=poses[(ri, oi)])
        run.ranked = [(0, 1), (1, 0), (1, 1)]          # the tall model on its own chair: ambiguous in yaw
        assign(run)
        return run

    swapped = run_with(0.0)
    assert sorted((d.ref.id, d.object_index) for d in swapped.accepted) == [("low", 0), ("tall", 1)]
    run = run_with(0.05)
    assert [(d.ref.id, d.object_index) for d in run.accepted] == [("low", 1)]
    for key, twin in (((0, 1), "low"), ((1, 0), "tall")):
        assert f"another size fits its height: '{twin}'" in run.decisions[key].reason, run.decisions[key].reason


def _wall_basin(rng):
    """A wash basin hung on a wall (as in a real ScanNet bathroom): a 56 x 46 cm rim at 0.9 m,
    its bowl 20 cm deep, a tap, and a drain pipe under the bowl; nothing stands under it. The
    map saw the rim, the bowl and more of the pipe than the reference's scan holds (the pipe
    runs 15 cm lower): the observation's base lies below the model's, which rests on nothing."""
    import trimesh

    def box(size, c):
        return trimesh.creation.box(size, trimesh.transformations.translation_matrix(c))

    parts = [box((0.56, 0.46, 0.02), (0, 0, 0.91)), box((0.48, 0.01, 0.2), (0, 0.19, 0.8)),
             box((0.48, 0.01, 0.2), (0, -0.19, 0.8)), box((0.01, 0.38, 0.2), (0.24, 0, 0.8)),
             box((0.01, 0.38, 0.2), (-0.24, 0, 0.8)), box((0.48, 0.38, 0.01), (0, 0, 0.705)),
             box((0.04, 0.04, 0.25), (0.15, 0.19, 1.04))]
    ref = sample_mesh(trimesh.util.concatenate([*parts, box((0.05, 0.05, 0.1), (0, 0.1, 0.65))]), 12000, seed=1,
                      with_color=False)[0]
    seen = sample_mesh(trimesh.util.concatenate([*parts, box((0.05, 0.05, 0.25), (0, 0.1, 0.575))]), 12000, seed=2,
                       with_color=False)[0]
    T = rigid(np.eye(3), np.array([1.2, 0.6, 0.0]))
    keep = (seen[:, 2] > 0.8) | (np.abs(seen[:, 0]) < 0.03)          # the rim, the bowl's upper half, the pipe
    seen = transform_points(T, seen[keep])
    seen = seen[rng.permutation(len(seen))[: int(0.7 * len(seen))]]
    gx, gz = np.meshgrid(np.arange(0.6, 1.8, 0.01), np.arange(0.0, 1.6, 0.01))
    wall = np.c_[gx.ravel(), np.full(gx.size, 0.84), gz.ravel()] + rng.normal(0, 0.002, (gx.size, 3))
    return ref, seen, wall, T


def test_a_wall_hung_basin_needs_no_base_to_rest_on(embedder):
    """A wash basin hangs on the wall: its pipe's end rests on nothing, 15 cm above the lowest
    point the map saw of it. Rule 3 (support) refused its true pose as "turned over, or
    floating" (a real ScanNet basin so, 0.3 deg / 2 mm off); a reference of a mounted kind
    (`vocab.MOUNTED_CONCEPTS`) on an object the words name as that kind is placed, in its true
    pose. The same model under a table's label is still refused: only the mounted kind is excused."""
    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.eval.poses import placement_error, shape_symmetries

    rng = np.random.default_rng(4)
    ref, seen, wall, T = _wall_basin(rng)
    up = np.array([0.0, 0.0, 1.0])
    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    for name, label in (("sink", "wash basin"), ("table", "side table")):
        objs = [SceneObject(0, "s", name, [], seen, None, None),
                SceneObject(1, "w", "wall", [], wall, None, None, is_background=True),
                SceneObject(2, "f", "floor", [], _floor(rng), None, None, is_background=True)]
        report = stage.run(objs, [Reference("k", label, None, ref, up=up)], map_voxel=0.01)
        if label == "wash basin":
            assert [p.object_index for p in report.placements] == [0], [d.reason for d in report.rejected]
            err = placement_error(report.placements[0].T_map_ref, T, ref, shape_symmetries(ref), 5.0, 0.05)
            assert not err["wrong"], err
        else:
            assert not report.placements
            assert any("not supported" in d.reason for d in report.rejected), [d.reason for d in report.rejected]

def test_only_words_that_name_the_mounted_kind_excuse_support():
    """The judge of a sink reference skips rule 3 on an object named as a sink (`words`), and
    keeps it on a reserve pair (the words name another kind: a sink model on a television on the
    wall floats), on an object of unknown kind, and for a reference of any other kind."""
    from conceptgraphs_refobj.stage.report import Pair
    from conceptgraphs_refobj.stage.search import _judge
    from conceptgraphs_refobj.verify import Verifier
    from conceptgraphs_refobj.registration.base import Scorer
    from conceptgraphs_refobj.vocab import is_mounted

    assert is_mounted("kitchen sink") and is_mounted("wash basin") and is_mounted("washbasins")
    assert not is_mounted("bathtub") and not is_mounted("counter") and not is_mounted("")
    pts = _pts("table", 500, 1)
    w = {"verifier": Verifier(), "scorer": Scorer(), "context": None}
    obj = SceneObject(0, "o", "sink", [], pts, None, None)
    for label, prior, supported in (("kitchen sink", "words", False), ("kitchen sink", "reserve", True),
                                    ("kitchen sink", "unknown", True), ("side table", "words", True)):
        ref = Reference("r", label, None, pts)
        assert _judge(w, Pair(ref, obj, set(), prior=prior)).supported is supported, (label, prior)
    ref = Reference("r", "kitchen sink", None, pts, supported=False)      # a declaration stands
    assert _judge(w, Pair(ref, obj, set(), prior="reserve")).supported is False


def test_a_neighbour_split_off_a_placement_is_tried_for_the_other_references(tmp_path):
    """One segment named "table" holds a table and the chair pushed up to it (a fused mask). The
    table is placed on the part it explains and the chair split off as a new object; the chair
    reference, which no word offered that segment, is then tried on the rest (stage/rests.py) and
    placed there in its true pose: the saved map's appended object holds the chair model, and the
    record names it (`rest_of`: the segment, `output_index`: the new object; the scene graph gives
    it its reference). With `rest_pass=false` the rest keeps the chair's seen points."""
    import open3d as o3d
    import yaml

    from conceptgraphs_refobj.eval.poses import placement_error, shape_symmetries
    from conceptgraphs_refobj.io.mapfile import load_map
    from conceptgraphs_refobj.refine import run
    from support import make_object, write_map

    rng = np.random.default_rng(3)
    t_ref, T_t, c_ref, T_c, table_seen, chair_seen = _table_and_chair(rng)
    fused = np.concatenate([table_seen, chair_seen])
    refs = tmp_path / "refs"
    refs.mkdir()
    for name, pts in (("table", t_ref), ("chair", c_ref)):
        o3d.io.write_point_cloud(str(refs / f"{name}.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    (refs / "refs.yaml").write_text(yaml.safe_dump({"references": [
        {"id": "t", "label": "dining table", "file": "table.ply", "up": "z"},
        {"id": "c", "label": "dining chair", "file": "chair.ply", "up": "z"}]}))
    objs = [make_object(fused, "table", rng, captions=["a wooden table"]),
            make_object(_floor(rng), "floor", rng, is_background=True, captions=["the floor"])]
    m = write_map(tmp_path / "map.pkl.gz", {"objects": objs, "cfg": {"downsample_voxel_size": 0.01},
                                            "class_names": ["table", "floor"], "class_colors": {}, "edges": None})
    out, graph = tmp_path / "out.pkl.gz", tmp_path / "graph.json"
    rec = run(compose_app([f"map={m}", f"refs={refs}", f"out={out}", f"obj_json={graph}", "progress=false"]))
    placed = {p["ref_id"]: p for p in rec["placements"]}
    assert set(placed) == {"t", "c"}, [r["reason"] for r in rec["rejected"]]
    assert "rest_of" not in placed["t"] and placed["t"]["split"]["new_object_points"] > 0.5 * len(chair_seen)
    chair = placed["c"]
    [split] = rec["splits"]
    assert chair["object_index"] == chair["rest_of"] == 0 and chair["output_index"] == split["new_index"] == 2
    for p, T_true, ref in ((placed["t"], T_t, t_ref), (chair, T_c, c_ref)):
        err = placement_error(np.asarray(p["T_map_ref"]), T_true, ref, shape_symmetries(ref), 5.0, 0.05)
        assert not err["wrong"], (p["ref_id"], err)
    saved = load_map(out)
    assert len(saved.objects) == 3
    T = np.asarray(chair["T_map_ref"])
    from scipy.spatial import cKDTree

    d, _ = cKDTree(transform_points(T, c_ref)).query(np.asarray(saved.objects[2]["pcd_np"]))
    assert np.percentile(d, 95) < 0.02, "the new object is the placed chair model"
    entry = json.loads(graph.read_text())["object_3"]["reference"]
    assert entry["id"] == "c"
    rec = run(compose_app([f"map={m}", f"refs={refs}", f"out={out}", "progress=false", "overwrite=true",
                           "rest_pass=false"]))
    assert [p["ref_id"] for p in rec["placements"]] == ["t"]
    rest = np.asarray(load_map(out).objects[2]["pcd_np"])
    d, _ = cKDTree(chair_seen).query(rest)
    assert np.mean(d < 1e-9) > 0.9, "without the second look the rest is the chair's seen points"


def _table_with_chair_under(rng, keep, thin=1.0, from_room=True):
    """A dining table and a low-backed chair pushed in under it (inside the table's box), in one
    segment named "table"; a second chair of the same model stands free: (references folder
    entries, the map's objects, {name: (model, true pose)}). The chair is seen `keep` of it from
    the room's side (`from_room`) or from the table's view, then thinned to `thin` of its points."""
    t_ref, t_world, T_t = _upright("table", 1, (1.0, 0.5, 0.0), 0.3)
    at = T_t[:3, :3] @ np.array([-0.2, 0.1, 0.0]) + T_t[:3, 3]
    c_ref, c_world, T_c = _upright("chair", 2, at, 0.3, back_h=0.24)
    _, b_world, T_b = _upright("chair", 2, (2.6, 1.8, 0.0), 1.0, back_h=0.24)
    view = np.array([np.cos(2.0), np.sin(2.0), 0.7])
    room = np.array([np.cos(0.3 + np.pi / 2), np.sin(0.3 + np.pi / 2), 0.7])
    table_seen = _seen(t_world, view, rng, keep=0.7)
    chair_seen = _seen(c_world, room if from_room else view, rng, keep=keep)
    chair_seen = chair_seen[rng.random(len(chair_seen)) < thin]
    free_seen = _seen(b_world, view, rng, keep=0.7)
    return table_seen, chair_seen, free_seen, {"table": (t_ref, T_t), "chair": (c_ref, T_c), "free": (c_ref, T_b)}


def _refine_table_and_chairs(tmp_path, table_seen, chair_seen, free_seen, models, *overrides):
    import open3d as o3d
    import yaml

    from support import make_object, write_map

    rng = np.random.default_rng(0)
    refs = tmp_path / "refs"
    refs.mkdir(exist_ok=True)
    for name in ("table", "chair"):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(models[name][0]))
        o3d.io.write_point_cloud(str(refs / f"{name}.ply"), pcd)
    (refs / "refs.yaml").write_text(yaml.safe_dump({"references": [
        {"id": "t", "label": "dining table", "file": "table.ply", "up": "z"},
        {"id": "c", "label": "dining chair", "file": "chair.ply", "up": "z"},
        {"id": "c2", "label": "dining chair", "file": "chair.ply", "up": "z"}]}))
    objs = [make_object(np.concatenate([table_seen, chair_seen]), "table", rng, captions=["a wooden table"]),
            make_object(free_seen, "chair", rng, captions=["a chair"]),
            make_object(_floor(rng), "floor", rng, is_background=True, captions=["the floor"])]
    m = write_map(tmp_path / "map.pkl.gz", {"objects": objs, "cfg": {"downsample_voxel_size": 0.01},
                                            "class_names": ["table", "chair", "floor"], "class_colors": {},
                                            "edges": None})
    out = tmp_path / "out.pkl.gz"
    from conceptgraphs_refobj.refine import run

    return run(compose_app([f"map={m}", f"refs={refs}", f"out={out}", "progress=false", "overwrite=true",
                            *overrides])), out


def _pose_wrong(p, model, T_true) -> dict:
    from conceptgraphs_refobj.eval.poses import placement_error, shape_symmetries

    return placement_error(np.asarray(p["T_map_ref"]), T_true, model, shape_symmetries(model), 5.0, 0.05)


def test_a_chair_under_a_table_in_its_mask_is_placed_on_the_part_the_table_leaves_unexplained(tmp_path):
    """One segment named "table" holds the table and a chair pushed in under it; the segment is
    no larger than the table model, so no split cuts it, and the table model would be written
    over the chair. Two identical chair references: one takes the free chair, the other (which
    no candidate was left for) is tried on the part of the segment the placed table leaves
    unexplained (`rest_unexplained`) and placed there in its true pose: that part becomes a new
    object holding the chair model, and the table's split entry says so. With
    `rest_unexplained=false` the chair's points are written over, as before."""
    from scipy.spatial import cKDTree

    from conceptgraphs_refobj.io.mapfile import load_map

    table_seen, chair_seen, free_seen, models = _table_with_chair_under(np.random.default_rng(3), 0.8, thin=0.35)
    rec, out = _refine_table_and_chairs(tmp_path, table_seen, chair_seen, free_seen, models)
    placed = {(p["ref_id"], p["object_index"]): p for p in rec["placements"]}
    assert set(placed) == {("t", 0), ("c", 1), ("c2", 0)}, [r["reason"] for r in rec["rejected"]]
    table, under, free = placed[("t", 0)], placed[("c2", 0)], placed[("c", 1)]
    assert not _pose_wrong(table, *models["table"])["wrong"]
    assert not _pose_wrong(free, *models["free"])["wrong"]
    assert not _pose_wrong(under, *models["chair"])["wrong"], _pose_wrong(under, *models["chair"])
    [split] = rec["splits"]
    assert split["unexplained"] and split["object_index"] == 0 and "rest_of" not in table
    assert under["rest_of"] == 0 and under["output_index"] == split["new_index"] == 3
    assert split["new_object_points"] > 0.7 * len(chair_seen)
    saved = load_map(out).objects
    assert len(saved) == 4
    d, _ = cKDTree(transform_points(np.asarray(under["T_map_ref"]), models["chair"][0])).query(
        np.asarray(saved[3]["pcd_np"]))
    assert np.percentile(d, 95) < 0.02, "the new object is the placed chair model"

    rec, out = _refine_table_and_chairs(tmp_path, table_seen, chair_seen, free_seen, models, "rest_unexplained=false")
    assert sorted((p["ref_id"], p["object_index"]) for p in rec["placements"]) == [("c", 1), ("t", 0)]
    assert len(load_map(out).objects) == 3 and not any(s.get("new_index") for s in rec.get("splits", []))


def test_a_pose_does_not_win_by_claiming_less_of_its_segment(tmp_path):
    """The table with a chair under it, seen sparsely: the table's pose turned 87 deg and 32 cm
    off explains the 61 % of the segment its box claims at quality 0.93, the true pose all of it
    at 0.81; ranked by quality on the claimed part, the turned pose won, and the table's other
    half was split off as a "fused neighbour" (it meets the claimed part along 2.7 % of it, under
    rule 8's 3 %). Hypotheses are ranked by the share of the segment they explain (quality x
    claimed share, as rule 9 charges a rival that claims less): the table is placed in its true
    pose."""
    table_seen, chair_seen, free_seen, models = _table_with_chair_under(np.random.default_rng(3), 0.3,
                                                                        from_room=False)
    rec, _ = _refine_table_and_chairs(tmp_path, table_seen, chair_seen, free_seen, models)
    [table] = [p for p in rec["placements"] if p["ref_id"] == "t"]
    err = _pose_wrong(table, *models["table"])
    assert not err["wrong"] and err["rot_deg"] < 2.0, err


def test_a_placement_on_a_rest_reaches_a_hosts_live_list_and_the_placement_check(embedder):
    """The same fused table and chair in a host's live list (open3d clouds): the chair model is
    written on the rest appended at the end, the table's object keeps the table model, the
    upstream hooks find the chair at the rest's index, and `eval.placements` judges the chair's
    pose against the chair's truth (no input object is the rest's own)."""
    import open3d as o3d

    from conceptgraphs_refobj.config import build_stage
    from conceptgraphs_refobj.eval.placements import check
    from conceptgraphs_refobj.io.live import apply_in_place, scene_objects_from_live
    from conceptgraphs_refobj.upstream import _live_index

    rng = np.random.default_rng(3)
    t_ref, T_t, c_ref, T_c, table_seen, chair_seen = _table_and_chair(rng)
    fused = np.concatenate([table_seen, chair_seen])

    def cloud(pts):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pcd.colors = o3d.utility.Vector3dVector(np.full((len(pts), 3), 0.5))
        return pcd

    live = [{"id": "a", "class_name": "table", "captions": ["a table"], "pcd": cloud(fused), "is_background": False},
            {"id": "f", "class_name": "floor", "captions": [], "pcd": cloud(_floor(rng)), "is_background": True}]
    refs = [Reference("t", "dining table", None, t_ref, up=np.array([0.0, 0, 1])),
            Reference("c", "dining chair", None, c_ref, up=np.array([0.0, 0, 1]))]
    stage = build_stage(compose_app(["progress=false"]), embedder=embedder)
    report = stage.run(scene_objects_from_live(live), refs, map_voxel=0.01)
    table, chair = sorted(report.placements, key=lambda d: d.ref.id != "t")
    assert (table.rest_of, chair.rest_of, chair.object_index) == (None, 0, 0)
    assert not report.unmatched_refs            # a reference tried (here placed) on a rest had a candidate
    apply_in_place(live, report)
    assert len(live) == 3 and table.split["new_index"] == 2 and _live_index(chair, report.placements) == 2
    assert np.array_equal(np.asarray(live[2]["pcd"].points), chair.points)
    assert np.array_equal(np.asarray(live[0]["pcd"].points), table.points)
    truth = [{"ref_id": "t", "object_index": 0, "T_map_ref": T_t.tolist()},
             {"ref_id": "c", "object_index": 7, "T_map_ref": T_c.tolist()}]
    rows = check(report.refobj_record(), truth, {"t": t_ref, "c": c_ref})
    assert [(r["reference"], r["wrong"]) for r in rows] == [("t", False), ("c", False)], rows
