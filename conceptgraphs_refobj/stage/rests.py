"""Step 6, rests: a second look at what the splits left. A placement on a segment that a mask
fused with a neighbour splits the neighbour off as a new object; the references still unplaced
are tried on those rests, each rest an object of unknown kind (its name was the fused
segment's), in the map as the first pass left it (placed models where the segments were), so a
model on a rest is judged against its neighbour's completed model. A decision on a rest names
the rest's source object (`Decision.rest_of`); the rest is written as the model where it is
placed (`edits.write_placements`). No rest is split again or absorbs anything."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np

from ..domain import SceneObject
from . import assign, candidates, decide, search
from .report import Decision
from .state import Run


def rest_sources(run: Run) -> list[Decision]:
    """The placements that split off a rest of their segment, by object."""
    return sorted((d for d in run.report.placements if d.rest_index is not None and len(d.rest_index)),
                  key=lambda d: d.object_index)


def second_look(run: Run) -> list[Decision]:
    """Decisions of the unplaced references on the rests (empty when there are none)."""
    sources = rest_sources(run)
    placed = {id(d.ref) for d in run.report.placements}
    refs = [r for r in run.refs if id(r) not in placed]
    if not sources or not refs:
        return []
    objects = as_placed(run)
    n = len(objects)
    for k, d in enumerate(sources):
        src = run.objects[d.object_index]
        idx = np.asarray(d.rest_index, dtype=np.int64)
        colors = None if src.colors is None or len(src.colors) != len(src.points) else src.colors[idx]
        objects.append(SceneObject(n + k, f"{src.object_id}:rest", "", [], src.points[idx], colors, None))
    stage = copy.copy(run.stage)
    stage.split = False                          # a rest is not split again, and holds no group
    stage.workers = "auto"                       # a pool only for many pairs (the same decisions either way)
    again = candidates.prepare(stage, objects, refs, run.voxel, run.context.views)
    # the rests alone: a candidate's object index is a rest's (n and up), never a group's
    again.match.candidates = [c for c in again.match.candidates if c.object_index >= n and not c.members]
    again.match.reserve = [c for c in again.match.reserve if c.object_index >= n and not c.members]
    again.match.groups = []
    again.jobs = {key: p for key, p in again.jobs.items() if key[1] >= n and not p.members}
    if not again.jobs:
        return []
    search.search(again, None)
    decide.decide(again)
    assign.assign(again)
    out = []
    for key in sorted(again.decisions, key=lambda k: (-round(again.decisions[k].similarity, 4), k)):
        d = again.decisions[key]
        src = sources[d.object_index - n]
        d.reason = d.reason.replace(f"object {d.object_index}", f"the rest of object {src.object_index}")
        d.object_index, d.object_id, d.rest_of = src.object_index, src.object_id, src.object_index
        out.append(d)
    return out


def as_placed(run: Run) -> list[SceneObject]:
    """The map's objects as the first pass leaves them: each placement's model in place of its
    segment (the pieces it absorbed stay: they lie on the model)."""
    placed = {d.object_index: d for d in run.report.placements}
    return [replace(o, points=placed[o.index].points, colors=placed[o.index].colors) if o.index in placed else o
            for o in run.objects]
