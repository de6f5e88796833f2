"""Step 1, candidates: the matcher's candidate pairs (and groups, and the reserve) under the
acceptance rules in force, each as a `Pair`; the scene context the judges measure against."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..context import SceneContext
from ..domain import SceneObject
from ..geometry import pca_extents
from ..match import MatchResult, Rejection
from .report import Pair, RefineReport
from .state import Run


def prepare(stage, objects: list[SceneObject], refs: list, voxel: float, views, only=None) -> Run:
    """A new `Run` with its pairs (`run.jobs`): candidates and the reserve, keyed (ref, object).
    `only`: the object indices that may be candidates (None: every object)."""
    policy = stage.verifier.policy
    context = SceneContext(objects, voxel, views) if policy.free_space else SceneContext(objects, voxel)
    # ours sizes a segment without the floor it bled into (and judges it on the part the model
    # claims); the paper's rule sizes it as it is
    match = stage.matcher.match(objects, refs, stage.embedder, ground=context.floor if policy.split else None,
                                only=only)
    if not (stage.split and policy.split):
        drop_oversize(match, stage.matcher, objects, refs)
    if not policy.groups:       # the paper's rule: words gate, one object per candidate
        match.candidates = [c for c in match.candidates if not c.members]
        match.groups, match.reserve = [], []
    report = RefineReport(rule=match.rule, match=match,
                          skipped_objects=[(o.index, o.skip_reason) for o in objects if not o.usable])
    run = Run(stage, objects, refs, voxel, match, context, report)
    run.jobs = pairs(match, objects, refs)
    return run


def pairs(match: MatchResult, objects: list[SceneObject], refs: list) -> dict:
    """Every candidate and reserve pair, sorted by (ref, object); a group's observation is the
    union of its pieces; objects of references with the same label do not collide."""
    every = list(objects) + [group_object(g, objects) for g in match.groups]
    labels = [r.label.strip().lower() for r in refs]
    same_label: dict[str, set[int]] = {}
    for c in match.candidates:
        same_label.setdefault(labels[c.ref_index], set()).update(c.members or (c.object_index,))
    jobs = {}
    for c in sorted(match.candidates + match.reserve, key=lambda c: (c.ref_index, c.object_index)):
        jobs[(c.ref_index, c.object_index)] = Pair(refs[c.ref_index], every[c.object_index],
                                                   same_label.get(labels[c.ref_index], set()), c.oversize,
                                                   c.strict, c.members, c.prior, c.similarity)
    return jobs


def drop_oversize(match: MatchResult, matcher, objects, refs) -> None:
    """Without split (or with the paper's threshold acceptance), a segment larger than the
    reference is refused by the size gate, as before; one taken for oversize only because it
    bled into the floor, whose whole extent still fits the reference, stays a plain candidate.
    The reserve likewise (its oversize pairs were once judged, and split, under `split=false`);
    a reserve pair is dropped without a rejection, as it is no candidate."""
    def gate(c) -> str:
        return matcher.size_check(objects[c.object_index].points, pca_extents(refs[c.ref_index].points)) \
            if c.oversize else ""

    keep = []
    for c in match.candidates:
        why = gate(c)
        if why:
            match.rejected.append(Rejection(c.ref_index, c.object_index, c.similarity, why))
        else:
            keep.append(replace(c, oversize=False) if c.oversize else c)
    match.candidates = keep
    match.reserve = [replace(c, oversize=False) if c.oversize else c for c in match.reserve if not gate(c)]


def group_object(group, objects: list[SceneObject]) -> SceneObject:
    """The union of a group's pieces, as one observation (its index is the group's virtual one)."""
    parts = [objects[m] for m in group.members]
    colors = None
    if all(p.colors is not None and len(p.colors) == len(p.points) for p in parts):
        colors = np.concatenate([p.colors for p in parts])
    names = [p.class_name for p in parts if p.class_name.strip()]
    return SceneObject(group.index, "group:" + "+".join(str(m) for m in group.members), names[0] if names else "",
                       [c for p in parts for c in p.captions], np.concatenate([p.points for p in parts]), colors, None)
