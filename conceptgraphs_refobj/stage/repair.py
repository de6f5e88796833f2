"""Step 5, repair: what the placements do to the map's segmentation.

* split: an oversize segment placed on the part the model claims; its rest on the floor or
  on another object is already held there, what is left becomes a new object;
* ungroup: a group's decision is written on its largest piece, an accepted group absorbs the
  others;
* absorb: map objects that are fragments or duplicates of a completed object go into it."""

from __future__ import annotations

import numpy as np

from ..vocab import is_generic, relation
from .report import Decision, Pair
from .state import Run


def split_all(run: Run) -> None:
    """Every accepted placement on an oversize segment gets its split."""
    for key, d in run.decisions.items():
        if d.accepted and run.jobs[key].oversize:
            split(run, d, run.jobs[key])


def split(run: Run, d: Decision, pair: Pair) -> None:
    """An oversize segment placed on the part the model claims: the rest on the floor or on
    another object is already held there; what is left is a new object (if it has at least
    `matcher.min_points` points; fewer are dropped as noise)."""
    stage, context, voxel = run.stage, run.context, run.voxel
    ref, obj = pair.ref, pair.obj
    judge = stage.verifier.judge(stage.scorer, ref.points, obj.points, context, obj.index, split=True)
    claimed = judge.claimed_mask(d.T_map_ref)
    rest = np.flatnonzero(~claimed)
    elsewhere = context.elsewhere(obj.points[rest], obj.index, max(2.0 * voxel, judge.tol.fit))
    new = rest[~elsewhere]
    dropped = 0
    if len(new) < stage.matcher.min_points:
        dropped, new = len(new), new[:0]
    d.rest_index = new
    d.split = {"claimed_points": int(claimed.sum()), "elsewhere_points": int(elsewhere.sum()),
               "new_object_points": int(len(new)), "dropped_points": int(dropped)}


def ungroup(run: Run, decisions: list) -> None:
    """A group's decision is written on its largest piece; an accepted group absorbs the
    others (unless `absorb` is off: then they stay as they are)."""
    objects, report = run.objects, run.report
    for d in decisions:
        if not d.members:
            continue
        main = max(d.members, key=lambda m: (len(objects[m].points), -m))
        d.object_index, d.object_id = main, objects[main].object_id
        if d.accepted and run.stage.absorb:        # absorb=false (and live host maps): every piece stays
            for m in d.members:
                if m != main:
                    report.absorbed.append((m, main))
    absorbed = {m for m, _ in report.absorbed}
    for d in decisions:
        if not d.accepted and not d.members and d.object_index in absorbed:
            into = next(p for m, p in report.absorbed if m == d.object_index)
            d.reason = f"absorbed into the group placement on object {into} (a piece of it; was: {d.reason})"


def absorb(run: Run) -> list[tuple[int, int]]:
    """Map objects that are fragments or duplicates of a completed object: at least
    `absorb_min` of their points lie on the placed model, and their class is the placed
    object's or the reference's label (within a tenth of the model's size, as for
    duplicates), or none (a generic name: within twice the fitness distance of the model's
    surface, so that the things on a desk named "object" stay where they are while a piece
    of the desk goes into it). They go into the placement (the caller removes them from the
    map and remaps indices and edges); each absorbed object's own decision says so.
    (object, into) pairs."""
    stage, objects, report, voxel = run.stage, run.objects, run.report, run.voxel
    placed = {d.object_index: d for d in report.placements}
    gone = {m for m, _ in report.absorbed}
    out = []
    for o in objects:
        if o.index in placed or o.index in gone or not o.usable or o.is_background or not len(o.points):
            continue
        name = o.class_name.strip().lower()
        fit = None          # the object's fitness distance (its point spacing): once per object
        for d in sorted(report.placements, key=lambda d: (-(d.quality or 0.0), d.object_index)):
            if d.prior == "reserve":
                continue            # no fragment goes into a placement the words speak against
            host = objects[d.object_index].class_name.strip().lower()
            alike = name in (host, d.ref.label.strip().lower()) or relation(d.ref.label, name) == "same"
            if not alike and not is_generic(name):
                continue
            if alike:
                thr = max(0.1 * stage.scorer.model_extent(d.ref.points), 2.0 * voxel)
                dist, _ = d.tree().query(o.points, k=1, distance_upper_bound=thr)
            else:           # a nameless thing on a desk is not the desk: it must lie on the model's surface
                if fit is None:
                    fit = stage.scorer.threshold(d.ref.points, o.points).fit
                thr = 2.0 * fit
                T = np.asarray(d.T_map_ref, dtype=np.float64)
                dist, _ = stage.scorer.model_tree(d.ref.points).query((o.points - T[:3, 3]) @ T[:3, :3], k=1,
                                                                      distance_upper_bound=thr)
            if float(np.isfinite(dist).mean()) >= stage.absorb_min:
                out.append((o.index, d.object_index))
                for r in report.decisions:
                    if r.object_index == o.index and not r.accepted:
                        r.reason = (f"absorbed into the placement of '{d.ref.id}' on object {d.object_index} "
                                    f"(a fragment of it; was: {r.reason})")
                break
    return out
