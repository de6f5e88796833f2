"""Step 6, rests: a second look at what the first pass left. A placement on a segment that a
mask fused with a neighbour splits the neighbour off as a new object; a placement on a segment no
larger than its model leaves the part of it the model does not explain (a chair under a desk,
in the desk's mask). The references still unplaced are tried on those rests, each an object of
unknown kind (its name was the fused segment's), in the map as the first pass left it (placed
models where the segments were), so a model on a rest is judged against its neighbour's
completed model. An unexplained part becomes an object of its own only where a reference is
placed on it; elsewhere the placed model is written over it, as before. A decision on a rest
names the rest's source object (`Decision.rest_of`); the rest is written as the model where it
is placed (`edits.write_placements`). No rest is split again or absorbs anything."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

from ..domain import SceneObject
from ..verify import components, connection_radius, contact_share
from . import assign, candidates, decide, search
from .report import Decision
from .state import Run


def rest_sources(run: Run) -> list[Decision]:
    """The placements that split off a rest of their segment, by object."""
    return sorted((d for d in run.report.placements if d.rest_index is not None and len(d.rest_index)),
                  key=lambda d: d.object_index)


def unexplained_parts(run: Run) -> list[tuple[Decision, np.ndarray]]:
    """(placement, point indices) for each placement on a single segment that no split cut:
    the largest connected part of its segment that the placed model leaves unexplained
    (farther than the coverage tolerance from its surface, neither on the floor nor on another
    object), when it holds at least `matcher.min_points` points and touches the explained part
    along a narrow contact (at most `rest_contact_max` of the explained points within rule 8's
    connection radius of it). A candidate rest only: it becomes an object of its own when a
    reference is placed on it (`second_look`), else the model is written over it as before.
    (The loose tolerance, an approximate model's reach, counts the back of a chair under a
    desk's top as the desk's.)"""
    out = []
    for d in sorted(run.report.placements, key=lambda d: d.object_index):
        cut = d.rest_index is not None and len(d.rest_index)
        if cut or d.members or d.rest_of is not None or d.points is None:
            continue
        pts = run.objects[d.object_index].points
        tol = run.stage.scorer.threshold(d.ref.points, pts)
        near = np.isfinite(d.tree().query(pts, k=1, distance_upper_bound=tol.coverage)[0])
        far = np.flatnonzero(~near)
        if len(far) < run.stage.matcher.min_points:
            continue
        far = far[~run.context.elsewhere(pts[far], d.object_index, max(2.0 * run.voxel, tol.fit))]
        if len(far) < run.stage.matcher.min_points:
            continue
        radius = connection_radius(run.voxel, tol)
        comp = components(pts[far], radius)
        sizes = np.bincount(comp)
        if sizes.max() < run.stage.matcher.min_points:
            continue
        part = far[comp == int(np.argmax(sizes))]
        # a neighbour meets the explained part along a narrow contact (a chair under a desk 1.6 %
        # of it, a table beside a cabinet 9 %); what a look-alike model leaves of its own object
        # lies all along it (17-54 % on Scan2CAD's CAD models): no reference is tried there
        if contact_share(pts[part], pts[near], radius) > run.stage.rest_contact_max:
            continue
        out.append((d, part))
    return out


def second_look(run: Run) -> list[Decision]:
    """Decisions of the unplaced references on the rests (empty when there are none)."""
    sources = rest_sources(run)
    placed = {id(d.ref) for d in run.report.placements}
    refs = [r for r in run.refs if id(r) not in placed]
    if not refs:
        return []
    parts = unexplained_parts(run) if run.stage.rest_unexplained else []
    rests = [(d, np.asarray(d.rest_index, dtype=np.int64)) for d in sources] + parts
    if not rests:
        return []
    objects = as_placed(run)
    n = len(objects)
    for k, (d, idx) in enumerate(rests):
        src = run.objects[d.object_index]
        colors = None if src.colors is None or len(src.colors) != len(src.points) else src.colors[idx]
        objects.append(SceneObject(n + k, f"{src.object_id}:rest", "", [], src.points[idx], colors, None))
    stage = copy.copy(run.stage)
    stage.split = False                          # a rest is not split again, and holds no group
    stage.workers = "auto"                       # a pool only for many pairs (the same decisions either way)
    # the rests alone are candidates (ranked among themselves), never a group
    again = candidates.prepare(stage, objects, refs, run.voxel, run.context.views, only=set(range(n, len(objects))))
    again.match.candidates = [c for c in again.match.candidates if not c.members]
    again.match.reserve = [c for c in again.match.reserve if not c.members]
    again.match.groups = []
    again.jobs = {key: p for key, p in again.jobs.items() if not p.members}
    if not again.jobs:
        return []
    search.search(again, None)
    decide.decide(again)
    assign.assign(again)
    out = []
    for key in sorted(again.decisions, key=lambda k: (-round(again.decisions[k].similarity, 4), k)):
        d = again.decisions[key]
        k = d.object_index - n
        src, idx = rests[k]
        where = "the rest of" if k < len(sources) else "the unexplained part of"
        if d.accepted and k >= len(sources):         # the part becomes an object (one per source)
            was = src.split or {"elsewhere_points": 0, "dropped_points": 0}
            kept = len(run.objects[src.object_index].points) - len(idx) - was["elsewhere_points"] - was["dropped_points"]
            src.rest_index = idx
            src.split = {"claimed_points": int(max(kept, 0)), "elsewhere_points": int(was["elsewhere_points"]),
                         "new_object_points": int(len(idx)), "dropped_points": int(was["dropped_points"]),
                         "unexplained": True}
        d.reason = d.reason.replace(f"object {d.object_index}", f"{where} object {src.object_index}")
        d.object_index, d.object_id, d.rest_of = src.object_index, src.object_id, src.object_index
        out.append(d)
    return out


def as_placed(run: Run) -> list[SceneObject]:
    """The map's objects as the first pass leaves them: each placement's model in place of its
    segment (the pieces it absorbed stay: they lie on the model)."""
    placed = {d.object_index: d for d in run.report.placements}
    return [replace(o, points=placed[o.index].points, colors=placed[o.index].colors) if o.index in placed else o
            for o in run.objects]
