"""Candidate matching with the real offline text embedder."""

from __future__ import annotations

import numpy as np
import pytest

from conceptgraphs_refobj.errors import EmbeddingSpaceError
from conceptgraphs_refobj.domain import SceneObject
from conceptgraphs_refobj.domain import Reference
from conceptgraphs_refobj.match import Matcher
from conceptgraphs_refobj.synth import shapes
from conceptgraphs_refobj.synth.partial import sample_mesh

pytestmark = pytest.mark.quick


def _ref(rid, label, kind, **variant):
    pts, _ = sample_mesh(shapes.build(kind, **variant), 3000, seed=0, with_color=False)
    return Reference(id=rid, label=label, file=None, points=pts)


def _obj(i, name, kind, captions=(), **variant):
    pts, _ = sample_mesh(shapes.build(kind, **variant), 2000, seed=i + 10, with_color=False)
    half = pts[pts[:, 0] > np.median(pts[:, 0])]
    return SceneObject(i, f"id{i}", name, list(captions), half, None, None)


def test_text_rule_synonyms_and_exclusions(embedder):
    refs = [_ref("c", "chair", "chair"), _ref("s", "couch", "sofa")]
    objs = [_obj(0, "chair", "chair"), _obj(1, "sofa", "sofa"), _obj(2, "table", "table"),
            _obj(3, "", "chair", captions=["a wooden chair"])]
    res = Matcher().match(objs, refs, embedder)
    assert res.rule == "text"
    pairs = {(c.ref_index, c.object_index) for c in res.candidates}
    assert pairs == {(0, 0), (1, 1), (0, 3)}


def test_size_gate_rejects_objects_larger_than_the_reference(embedder):
    refs = [_ref("c", "chair", "chair")]
    big = _obj(0, "chair", "sofa")   # a chair-labelled segment the size of a sofa
    tiny = SceneObject(1, "id1", "chair", [], np.random.default_rng(0).uniform(0, 0.05, (100, 3)), None, None)
    res = Matcher().match([big, tiny], refs, embedder)
    assert not res.candidates
    reasons = {r.object_index: r.reason for r in res.rejected}
    assert "larger than the reference" in reasons[0]
    assert "too small a part" in reasons[1]


def test_top_k_and_each_reference_several_candidates(embedder):
    refs = [_ref("c", "chair", "chair")]
    objs = [_obj(i, "chair", "chair") for i in range(4)]
    assert len(Matcher().match(objs, refs, embedder).candidates) == 4
    res = Matcher(top_k=2).match(objs, refs, embedder)
    assert len(res.candidates) == 2 and sum("top_k" in r.reason for r in res.rejected) == 2


def test_clip_rule_refuses_a_foreign_space(embedder):
    refs = [_ref("c", "chair", "chair")]
    obj = _obj(0, "chair", "chair")
    obj.clip_ft = np.ones(1024, np.float32)
    with pytest.raises(EmbeddingSpaceError, match="holds no image features"):
        Matcher(feature="clip").match([obj], refs, embedder)


def test_unusable_objects_are_never_candidates(embedder):
    refs = [_ref("c", "chair", "chair")]
    obj = _obj(0, "chair", "chair")
    obj.usable = False
    assert not Matcher().match([obj], refs, embedder).candidates


# what a user types, the class the map has, and distractor classes beside it
PARAPHRASES = [
    ("coffee table", "table"), ("side table", "table"), ("dining table", "table"), ("writing desk", "desk"),
    ("fridge", "refrigerator"), ("couch", "sofa"), ("tall cabinet", "cabinet"), ("trash can", "garbage bin"),
    ("bookcase", "bookshelf"), ("waste bin", "trashcan"), ("bedside table", "nightstand"), ("office chair", "chair"),
]
DISTRACTORS = ["bed", "lamp", "monitor", "toilet", "pillow", "plant", "door"]
SYNONYMS = [{"garbage bin", "trashcan"}]        # one map never calls one object both


@pytest.mark.parametrize("label,cls", PARAPHRASES)
def test_paraphrased_labels_reach_their_class_among_distractors(embedder, label, cls):
    """Semantic similarity ranks; every object here has the same geometry, so the size gate
    passes all of them and only the text decides. The right class is a candidate and ranks first
    (the old fixed floor of 0.75 missed coffee table, writing desk, trash can, bookcase, ...)."""
    same = set().union(*[g for g in SYNONYMS if cls in g]) - {cls}
    classes = sorted(({c for _, c in PARAPHRASES} | set(DISTRACTORS)) - same)
    objs = [_obj(i, c, "chair") for i, c in enumerate(classes)]
    ref = _ref("r", label, "chair")
    res = Matcher().match(objs, [ref], embedder)
    cands = sorted(res.candidates, key=lambda c: -c.similarity)
    names = [classes[c.object_index] for c in cands]
    assert cls in names, f"{label!r} did not reach {cls!r}: candidates {names}"
    assert names[0] == cls, f"{label!r}: {names[0]!r} ranks above {cls!r}"
    # a near neighbour may stay a candidate (the window is there so geometry can decide), but
    # most distractors never are
    assert len(set(names) & set(DISTRACTORS)) <= 1, f"{label!r}: distractor candidates {names}"


def test_geometry_only_mode_tries_every_object_that_fits(embedder):
    refs = [_ref("c", "chair", "chair"), _ref("s", "couch", "sofa")]
    objs = [_obj(0, "lamp", "chair"), _obj(1, "", "sofa"), _obj(2, "", "table")]
    floor = SceneObject(3, "id3", "floor", [], np.random.default_rng(0).uniform(0, 3, (500, 3)) * [1, 1, 0], None, None,
                        is_background=True)
    res = Matcher(feature="none").match([*objs, floor], refs, embedder)
    assert res.rule == "none"
    pairs = {(c.ref_index, c.object_index) for c in res.candidates}
    assert (0, 0) in pairs and (1, 1) in pairs            # the class name says nothing in this mode
    assert not any(c.object_index == 3 for c in res.candidates), "background is never a candidate"
    rejected = {(r.ref_index, r.object_index): r.reason for r in res.rejected}
    assert "larger than the reference" in rejected[(0, 1)]   # geometry still decides: a sofa is no chair


def test_auto_falls_back_to_geometry_when_the_map_has_no_text_or_features(embedder):
    refs = [_ref("c", "chair", "chair")]
    objs = [_obj(0, "", "chair"), _obj(1, "", "chair")]
    res = Matcher(feature="auto").match(objs, refs, embedder)
    assert res.rule == "none" and len(res.candidates) == 2
    objs[0].class_name = "chair"                            # one class name: text again
    assert Matcher(feature="auto").match(objs, refs, embedder).rule == "text"


class _ImageTextSpace:
    """The text embedder declared multimodal in the map's feature space: map features made in
    the embedder's own space, as the embedded mapper makes them from class names. No CLIP
    weights exist offline; the matcher's CLIP rule (features, not names) is what is tested."""

    multimodal = True
    prompt = "{}"

    def __init__(self, text, space):
        self.text, self.space = text, space
        self.dim = text.dim

    def embed_texts(self, texts):
        return self.text.embed_texts(texts)

    def embed_labels(self, labels):
        return self.text.embed_texts(labels)


def test_clip_rule_matches_on_features_not_names(embedder):
    matcher = Matcher(feature="clip")
    space = _ImageTextSpace(embedder, matcher.map_feature_space)
    refs = [_ref("c", "chair", "chair"), _ref("s", "couch", "sofa")]
    rng = np.random.default_rng(0)

    def feature(name):
        v = embedder.embed_texts([name])[0] + rng.normal(scale=0.01, size=embedder.dim)
        return (v / np.linalg.norm(v)).astype(np.float32)

    objs = [_obj(0, "", "chair"), _obj(1, "table", "sofa"), _obj(2, "chair", "table"), _obj(3, "chair", "chair")]
    for o, seen in zip(objs, ("chair", "sofa", "table", None)):
        o.clip_ft = None if seen is None else feature(seen)
    res = matcher.match(objs, refs, space)
    assert res.rule == "clip"
    pairs = {(c.ref_index, c.object_index) for c in res.candidates}
    # the unnamed chair and the sofa mislabelled "table" are found by their features; the table
    # named "chair" is not (its features say table: it waits in reserve); the chair without
    # features is a candidate by its name (real maps lose features; words are then the prior)
    assert pairs == {(0, 0), (1, 1), (0, 3)}, pairs
    assert {c.prior for c in res.candidates if (c.ref_index, c.object_index) == (0, 3)} == {"words"}
    assert (0, 2) in {(c.ref_index, c.object_index) for c in res.reserve}
    assert res.similarity[0, 0] > res.similarity[0, 2] + matcher.clip_window
    # `auto` takes the same rule when the embedder shares the map's space, text otherwise
    assert Matcher(feature="auto").match(objs, refs, space).rule == "clip"
    assert Matcher(feature="auto").match(objs, refs, embedder).rule == "text"


def _chair_in_two_pieces(name: str) -> list[SceneObject]:
    """A chair seen whole, cut at seat height into two map objects both named `name`."""
    pts, _ = sample_mesh(shapes.build("chair"), 3000, seed=7, with_color=False)
    cut = pts[:, 2] < np.percentile(pts[:, 2], 40)
    return [SceneObject(0, "id0", name, [], pts[~cut], None, None), SceneObject(1, "id1", name, [], pts[cut], None, None)]


@pytest.mark.parametrize("label, closer", [("carver", "knife"), ("bentwood", "bed")])
def test_a_label_the_vocabulary_lacks_is_matched_on_geometry_not_held_in_reserve(embedder, label, closer):
    """A label that names no kind the vocabulary knows (regional and trade words for a chair)
    cannot speak against any object. Here the embedding ranks another object's name above the
    chair's ("carver"-"knife" 0.45 against "carver"-"chair" 0.27), so it does not pick the
    chair's pieces; they are of unknown kind, judged on geometry (strict rules), and form a
    group, as in geometry-only mode. Before, they were held in reserve (at most `reserve_k`,
    tried only when nothing else explained the reference, never grouped), and on the realistic
    ScanNet maps with such words the stage lost most chairs (0004-real: 9 right -> 3)."""
    refs = [_ref("c", label, "chair")]
    objs = [*_chair_in_two_pieces("chair"), _obj(2, closer, "table")]
    res = Matcher().match(objs, refs, embedder)
    assert res.rule == "text" and Matcher().unnamed(refs, res.rule) == {0}
    assert res.similarity[0, 2] > res.similarity[0, 0] + 0.05        # the embedding prefers the other name
    assert not {c.object_index for c in res.reserve} & {0, 1}
    priors = {c.object_index: c.prior for c in res.candidates if not c.members}
    assert (priors[0], priors[1]) == ("unknown", "unknown")
    assert [(c.members, c.prior) for c in res.candidates if c.members] == [((0, 1), "unknown")]


def test_a_known_word_still_decides_for_the_pieces_of_a_split_object(embedder):
    """The same pieces for a label the vocabulary knows: `chair` names them (words, grouped);
    `bed` names another kind, so they stay in reserve and form no group."""
    objs = _chair_in_two_pieces("chair")
    res = Matcher().match(objs, [_ref("c", "dining chair", "chair")], embedder)
    assert not Matcher().unnamed([_ref("c", "dining chair", "chair")], res.rule)
    assert {c.object_index: c.prior for c in res.candidates if not c.members} == {0: "words", 1: "words"}
    assert [(c.members, c.prior) for c in res.candidates if c.members] == [((0, 1), "words")]
    bed = Matcher().match(objs, [_ref("b", "bed", "bed")], embedder)
    assert not bed.candidates and {c.object_index for c in bed.reserve} == {0, 1}


def test_only_the_given_objects_are_candidates_and_ranked_against_each_other(embedder):
    """`only` (the rest pass's rests): objects outside it are neither candidates nor counted
    against them: two nameless chair-sized objects, one unknown-kind slot (`unknown_k=1`); the
    better-sized one takes it, unless only the other may be a candidate."""
    refs = [_ref("c", "dining chair", "chair")]
    objs = [_obj(0, "", "chair"), _obj(1, "object", "chair", seat=0.6, depth=0.6)]
    full = Matcher(unknown_k=1).match(objs, refs, embedder)
    [winner] = [c.object_index for c in full.candidates]
    loser = 1 - winner
    assert any(r.object_index == loser and "fit the reference's size better" in r.reason for r in full.rejected)
    only = Matcher(unknown_k=1).match(objs, refs, embedder, only={loser})
    assert [c.object_index for c in only.candidates] == [loser]
    assert not any(r.object_index == winner for r in only.rejected) and not only.reserve
