"""Candidate matching with the real offline text embedder."""

from __future__ import annotations

import numpy as np
import pytest

from conceptgraphs_refobj.errors import EmbeddingSpaceError
from conceptgraphs_refobj.io.mapfile import SceneObject
from conceptgraphs_refobj.io.references import Reference
from conceptgraphs_refobj.match import Matcher
from conceptgraphs_refobj.synth import shapes
from conceptgraphs_refobj.synth.partial import sample_mesh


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
