"""Step 4, assign (rule 12 of verify.py): one global assignment of the ranked pairs.

0. of references that are one shape at two sizes, a size is refused where the other stands
   clearly closer to the observed height (`scale_fits`);
1. one-to-one first (each reference is one physical object unless the map shows copies):
   the matching of references to objects that explains the most observed points (Hungarian,
   weight = quality x height fit x observed points);
2. then copies: an object left over takes the reference that explains it best, if that
   reference is already placed elsewhere (it passed rule 10 there: as good as its best), and
   every placement of a reference placed more than once is judged against its best;
3. in both rounds the best explanations are placed first, and a placement that duplicates an
   earlier one (the same physical object: a fragment) is refused;
4. last, a reference that explains a placed object clearly better takes it back: one placed
   nowhere, or one placed elsewhere as a copy (`_better_unplaced`: the matching counts the
   pieces of a split object separately, and gives a reference one object before copies).

A placement gets the reference resampled at the run's voxel and the observation's colours."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from ..domain import Reference, SceneObject
from ..geometry import transform_points, voxel_downsample
from ..strategy import Outcome
from .report import Decision, Pair, observation_name
from .state import Run


def assign(run: Run) -> None:
    """Accepts the assigned decisions (`run.accepted`); every other ranked pair gets its reason."""
    run.ranked = scale_fits(run)
    stage, jobs, outcomes, decisions, ranked = run.stage, run.jobs, run.outcomes, run.decisions, run.ranked
    judged_copies = stage.verifier.policy.judged_copies
    # qualities to 0.1 %: two references with the same geometry, registered from different
    # seeds, differ in the 6th digit; finer differences mean nothing, so they tie and the earlier reference wins
    weight = {k: round(outcomes[k].chosen.score.quality * height_fit(stage.scorer, outcomes[k], jobs[k], run.context),
                       3) * explained_points(outcomes[k], jobs[k].obj) for k in ranked}
    first = _one_to_one(ranked, weight)
    key_of = {id(decisions[k]): k for k in ranked}
    holder: dict[int, Decision] = {}          # map object -> the placement on it

    def held_by(h: Decision, key) -> str:
        """Why the pair `key` lost its object to the placement `h`: the assignment's weights."""
        return (f"object {h.name} holds reference '{h.ref.id}', the better explanation in the assignment "
                f"({_weights(weight.get(key_of.get(id(h))), weight[key], h.quality, decisions[key].quality)})")
    accepted: list[Decision] = []
    observed: dict[int, np.ndarray] = {}     # id(decision) -> the observation it was placed on
    outbid: set = set()                       # pairs refused because a placement held their object

    def place(key, copy: bool) -> None:
        d, pair = decisions[key], jobs[key]
        ref, obj = pair.ref, pair.obj
        held = [holder[m] for m in pair.own if m in holder]
        if held:
            outbid.add(key)
            d.reason = held_by(held[0], key)
            return
        if copy:
            why = piece_of(stage.matcher.group_gap, obj, ref, accepted, observed)
            if why:
                d.reason = why
                return
        points, colors = voxel_downsample(transform_points(d.T_map_ref, ref.points), run.voxel, ref.colors)
        why = duplicate(points, accepted, stage.scorer.model_extent(ref.points), run.voxel, stage.duplicate_max)
        if why:
            d.reason = why
            return
        d.accepted, d.points = True, points
        d.colors = colors if colors is not None else transfer_colors(points, obj)
        d.copy = copy
        observed[id(d)] = obj.points
        for m in pair.own:
            holder[m] = d
        accepted.append(d)

    for key in sorted(first, key=lambda k: (-weight[k], k)):
        place(key, copy=False)
    placed_refs = {d_key[0] for d_key in first if decisions[d_key].accepted}
    rest = [k for k in ranked if not any(m in holder for m in jobs[k].own) and not decisions[k].accepted]
    best_for: dict[int, tuple] = {}
    for k in sorted(rest, key=lambda k: (-round(outcomes[k].chosen.score.quality, 3), k)):
        best_for.setdefault(k[1], k)
    best_placed = {d.ref.id: d for d in accepted}
    for key in sorted(best_for.values(), key=lambda k: (-weight[k], k)):
        if key[0] in placed_refs and not decisions[key].reason:
            d = decisions[key]
            if judged_copies:
                why = poor_copy(stage.verifier, d, best_placed[d.ref.id])
                if why:
                    d.reason = why
                    continue
            place(key, copy=True)
    if judged_copies:
        copies_against_best(stage.verifier, accepted, holder)
        _better_unplaced(run, weight, accepted, holder, outbid, place, observed)
    for key in ranked:
        d = decisions[key]
        if d.accepted or d.reason:
            continue
        h = next((holder[m] for m in jobs[key].own if m in holder), None)     # (a group: any of its pieces)
        if h is not None:
            d.reason = held_by(h, key)
        elif key[0] in placed_refs:
            d.reason = "the reference explains another object better and this one not as a copy"
        else:
            d.reason = "the assignment placed this reference elsewhere or not at all"
    run.accepted = accepted


def _better_unplaced(run: Run, weight: dict, accepted: list, holder: dict, outbid: set, place,
                     observed: dict) -> None:
    """Rule 12, once the rounds are done: no placement holds an object that another reference
    explains clearly better (``ambiguity_ratio`` x less unexplained) on the same map objects,
    with at least its weight: a reference placed nowhere, or one placed elsewhere whose copy
    this object would be (`poor_copy` against its best placement, and no piece next to it).
    The matching counts each piece of a split object as an object of its own, so a look-alike
    could win a chair while the chair's own reference was sent to one of its pieces and then
    refused there as a fragment; and the one-to-one round gives each reference one object, so a
    look-alike could hold the second of two identical chairs that the first chair's reference
    explains far better. The better explanation then takes the object back (a reference placed
    nowhere first), and the look-alike's placement is withdrawn. `outbid`: the pairs refused
    because a placement held their object."""
    v, jobs, decisions, outcomes = run.verifier, run.jobs, run.decisions, run.outcomes
    key_of = {id(decisions[k]): k for k in run.ranked}
    for d in sorted(accepted, key=lambda d: (d.quality or 0.0, d.object_index)):
        held = key_of.get(id(d))
        if held is None or not d.accepted:
            continue
        best = _best_placements(accepted, v.ambiguity_margin)
        own = set(jobs[held].own)
        rivals = [k for k in run.ranked if k != held and set(jobs[k].own) == own
                  and (jobs[k].ref.id not in best or not (
                      poor_copy(v, decisions[k], best[jobs[k].ref.id])
                      or piece_of(run.stage.matcher.group_gap, jobs[k].obj, jobs[k].ref, accepted, observed)))
                  and not decisions[k].accepted and (k in outbid or not decisions[k].reason)
                  and weight[k] >= weight[held]
                  and (1.0 - outcomes[k].chosen.score.quality) * v.ambiguity_ratio <= 1.0 - (d.quality or 0.0)]
        if not rivals:
            continue
        k = max(rivals, key=lambda k: (jobs[k].ref.id not in best, outcomes[k].chosen.score.quality, weight[k], -k[0]))
        better = decisions[k]
        copy = better.ref.id in best
        where = (f"a copy of its placement on object {best[better.ref.id].name}" if copy
                 else "placed nowhere else")
        at, held_objects = accepted.index(d), [m for m, h in holder.items() if h is d]
        was = d.withdraw(f"object {observation_name(sorted(own))} is explained clearly better by "
                         f"'{better.ref.id}' (quality {better.quality:.2f} vs {d.quality:.2f}), {where}")
        accepted[:] = [a for a in accepted if a is not d]
        for m in held_objects:
            del holder[m]
        better.reason = ""
        outbid.discard(k)
        place(k, copy=copy)
        if not better.accepted:
            # the better explanation cannot be placed there after all (it duplicates another
            # placement): the withdrawn one stands, and the object is not left with nothing
            d.reinstate(was)
            accepted.insert(at, d)
            for m in held_objects:
                holder[m] = d


def _best_placements(accepted: list, margin: float) -> dict:
    """Each placed reference's best placement (`best_placement`)."""
    by_ref: dict[str, list[Decision]] = {}
    for d in accepted:
        by_ref.setdefault(d.ref.id, []).append(d)
    return {rid: best_placement(group, margin) for rid, group in by_ref.items()}


def best_placement(group: list, margin: float) -> Decision:
    """The best of one reference's placements, the one its copies are judged against: the
    highest quality; within `margin` of it, the highest coverage."""
    top = max(d.quality for d in group)
    return max((d for d in group if d.quality >= top - margin),
               key=lambda d: (d.coverage or 0.0, d.quality, -d.object_index))


def _one_to_one(ranked: list, weight: dict) -> list:
    """The (ref, object) pairs of the Hungarian matching that explains the most points."""
    if not ranked:
        return []
    refs_ix = sorted({k[0] for k in ranked})
    objs_ix = sorted({k[1] for k in ranked})
    W = np.zeros((len(refs_ix), len(objs_ix)))
    for (ri, oi) in ranked:
        W[refs_ix.index(ri), objs_ix.index(oi)] = weight[(ri, oi)]
    rows, cols = linear_sum_assignment(-W)
    return [(refs_ix[r], objs_ix[c]) for r, c in zip(rows, cols) if W[r, c] > 0]


def copies_against_best(v, accepted: list, holder: dict) -> None:
    """Rule 12 once more, against the reference's best placement: the assignment's placement
    of a reference is the one that explains the most map points, which is not always the
    one it explains best (a chair model on a large partial sofa); every placement of a
    reference placed more than once must pass `poor_copy` against its best (the highest
    quality; within `ambiguity_margin` of it, the highest coverage), else it is withdrawn
    and its object stays as it was."""
    by_ref: dict[str, list[Decision]] = {}
    for d in accepted:
        by_ref.setdefault(d.ref.id, []).append(d)
    for group in by_ref.values():
        if len(group) < 2:
            continue
        best = best_placement(group, v.ambiguity_margin)
        for d in group:
            why = "" if d is best else poor_copy(v, d, best)
            if not why:
                continue
            d.withdraw(f"{why} (its best placement)")
            accepted.remove(d)
            for m, h in list(holder.items()):
                if h is d:
                    del holder[m]
        for d in group:
            if d.accepted:
                d.copy = d is not best       # the best is the placement, the rest its copies


def poor_copy(v, d: Decision, placed: Decision) -> str:
    """Rule 12's copies: a second object of a placed reference is identical furniture, so it
    is explained about as well as the placement (`verify.poor_copy`), with at least half its
    coverage: a neighbour of the same kind but another shape is not a copy."""
    if (placed.quality or 0.0) < v.copy_min_quality:
        return (f"not a copy: the placement of '{d.ref.id}' on object {placed.name} explains it only "
                f"{placed.quality:.0%} (< {v.copy_min_quality:.0%}): a look-alike, so no copies")
    if v.poor_copy(d.quality, placed.quality):
        return (f"not a copy: leaves {1 - d.quality:.0%} unexplained, the placement of '{d.ref.id}' on object "
                f"{placed.name} {1 - placed.quality:.0%}")
    need = max(v.strict_min_coverage, v.copy_coverage * (placed.coverage or 0.0))
    if (d.coverage or 0.0) < need:
        return (f"not a copy: model coverage {d.coverage:.2f} < {need:.2f} ({v.copy_coverage:g}x the placement's "
                f"{placed.coverage:.2f})")
    return ""


def piece_of(gap: float, obj: SceneObject, ref: Reference, accepted: list, observed: dict) -> str:
    """A copy whose observation lies within `gap` (`matcher.group_gap`) of an observation the
    same reference is already placed on is a piece of that object (a chair's legs under its
    seat), not a second one."""
    for other in accepted:
        if other.ref.id != ref.id or id(other) not in observed:
            continue
        d, _ = cKDTree(observed[id(other)]).query(obj.points, k=1, distance_upper_bound=gap)
        if np.isfinite(d).any():
            return (f"a piece next to the placement of '{ref.id}' on object {other.name} (within "
                    f"{gap:g} m): one object, not a copy")
    return ""


def duplicate(placed: np.ndarray, accepted: list[Decision], extent: float, voxel: float, duplicate_max: float) -> str:
    """The same physical object as an accepted placement: more than `duplicate_max` of this
    placement lies within a tenth of the model's size of it (so that two look-alike models
    at one place count as one object, and two chairs side by side do not)."""
    thr = max(0.1 * extent, 2.0 * voxel)
    for other in accepted:
        d, _ = other.tree().query(placed, k=1, distance_upper_bound=thr)
        frac = float(np.isfinite(d).mean())
        if frac > duplicate_max:
            return (f"duplicates the placement of '{other.ref.id}' on object {other.name} "
                    f"({frac:.0%} overlap): the same physical object, explained better there")
    return ""


def scale_fits(run: Run) -> list:
    """Rule 12, one shape at two sizes: of references that are one shape at different scales
    (`scale_twins`), a pair is refused where a twin stands on the same observation clearly
    closer to its height (`stand_error`, by more than `verify.twin_margin`): the height of
    furniture is seen, and a model 13 cm too tall or too short is the other size of it, however
    well its shape fits. The twin's pose on that observation must be plausible (it may be
    ambiguous in yaw: turning does not change the height). The ranked pairs that remain."""
    v = run.verifier
    if not v.policy.judged_copies or run.context is None or run.context.up is None or v.twin_margin <= 0:
        return run.ranked
    twins = scale_twins(run.refs, v.twin_tol)
    if not twins:
        return run.ranked
    err: dict = {}

    def error(key) -> float | None:
        out = run.outcomes.get(key)
        if out is None or out.chosen is None or not out.chosen.passed or run.jobs[key].oversize:
            return None
        if key not in err:
            err[key] = stand_error(run.stage.scorer, out, run.jobs[key], run.context)
        return err[key]

    keep = []
    for key in run.ranked:
        mine = error(key)
        better = [] if mine is None else [(e, run.refs[t].id) for t in twins.get(key[0], ())
                                          if (e := error((t, key[1]))) is not None and e + v.twin_margin < mine]
        if better:
            e, tid = min(better)
            run.decisions[key].reason = (f"one shape at another size fits its height: '{tid}' stands "
                                         f"{e * 100:.0f} cm from the observed height, this reference "
                                         f"{mine * 100:.0f} cm")
            continue
        keep.append(key)
    return keep


def scale_twins(refs: list[Reference], tol: float, min_ratio: float = 1.05) -> dict:
    """Reference index -> indices of the references that are its shape at another size: in their
    own frames, each scaled to a unit box, their surfaces lie within `tol` of each other (mean
    nearest distance, both ways), and their boxes differ by more than `min_ratio` on some axis
    (one mesh at two sizes, as Scan2CAD aligns one CAD model to two chairs). Deterministic: an
    even stride, len // 2000 (2,000 to 4,000 points of a larger reference, all of a smaller one)."""
    if tol <= 0 or len(refs) < 2:
        return {}
    unit, size = [], []
    for r in refs:
        p = np.asarray(r.points, dtype=np.float64)
        p = p[:: max(1, len(p) // 2000)]
        lo, hi = p.min(axis=0), p.max(axis=0)
        ext = np.maximum(hi - lo, 1e-9)
        unit.append(cKDTree((p - (lo + hi) / 2) / ext))
        size.append(ext)
    twins: dict = {}
    for i in range(len(refs)):
        for j in range(i + 1, len(refs)):
            if np.max(np.maximum(size[i] / size[j], size[j] / size[i])) <= min_ratio:
                continue
            a, b = unit[i].data, unit[j].data
            d = 0.5 * (unit[j].query(a, k=1)[0].mean() + unit[i].query(b, k=1)[0].mean())
            if d <= tol:
                twins.setdefault(i, set()).add(j)
                twins.setdefault(j, set()).add(i)
    return twins


def stand_error(scorer, out: Outcome, pair: Pair, context, band: float = 0.15) -> float:
    """How far the placed model is from the observed height (m): its top against the
    observation's (99th percentiles along up), and, when its base lies within `band` of the
    floor plane (it stands on the floor), its base against the floor: a model too short
    for the observation reaches its top only by floating, one too tall only by sinking."""
    placed = _placed_heights(scorer, out, pair, context.up)
    top = float(np.percentile(placed, 99) - np.percentile(pair.obj.points @ context.up, 99))
    base = float(np.percentile(placed, 1) - context.floor.height)
    return float(np.hypot(top, base if abs(base) <= band else 0.0))


def _placed_heights(scorer, out: Outcome, pair: Pair, up: np.ndarray) -> np.ndarray:
    """The chosen pose's placed model sample, as heights along `up`."""
    return transform_points(out.chosen.result.transformation, scorer.model_sample(pair.ref.points)) @ up


def height_fit(scorer, out: Outcome, pair: Pair, context) -> float:
    """How well the placed model's height matches what was seen (maps with a floor): the
    tops of furniture are seen, so a model much taller or shorter than its observation is
    the wrong scale of it (one mesh at two scales: the one that fits wins the assignment).
    ``exp(-(dh / 0.1 m)^2)``, dh the difference of the tops above the floor; 1 without a floor."""
    if context is None or context.up is None or pair.oversize:
        return 1.0
    up = context.up
    dh = float(np.percentile(_placed_heights(scorer, out, pair, up), 99) - np.percentile(pair.obj.points @ up, 99))
    return float(np.exp(-(dh / 0.1) ** 2))


def explained_points(out: Outcome, obj: SceneObject) -> float:
    """Observed points a pair explains: the claimed part of an oversize segment, else all."""
    ev = out.chosen.evidence
    share = ev.claimed if ev is not None and ev.claimed is not None else 1.0
    return share * len(obj.points)


def transfer_colors(points, obj: SceneObject) -> np.ndarray:
    if obj.colors is None or len(obj.colors) == 0:
        return np.full((len(points), 3), 0.5)
    _, idx = cKDTree(obj.points).query(points, k=1)
    return obj.colors[idx]


def _apart(a: float, b: float, places=(2, 3, 4)) -> tuple[str, str]:
    """Two numbers written with the digits that tell them apart (at most the last of `places`);
    equal strings when they do not differ there."""
    for digits in places:
        sa, sb = f"{a:.{digits}f}", f"{b:.{digits}f}"
        if sa != sb:
            break
    return sa, sb


def _weights(held: float | None, own: float, held_quality, own_quality) -> str:
    """The assignment's measure of a holder against a pair it outbid: the weight (quality x
    height fit x the points it explains), which decides, and the quality, which alone may
    favour the pair."""
    quality = " vs ".join(_apart(held_quality or 0.0, own_quality or 0.0))     # never '0.99 vs 0.99'
    if held is None:
        return f"quality {quality}"
    a, b = _apart(held, own, (0, 1, 2))
    if a == b:
        return f"weight {a} each = quality x height fit x explained points: a tie, the earlier reference wins"
    return f"weight {a} vs {b} = quality x height fit x explained points; quality {quality}"
