"""Step 3, decide: a `Decision` per pair from its outcome (the rules of verify.py): no
plausible pose (rules 1-8), an ambiguous pose (rule 9: a different pose explains it about as
well), a pose far worse than what this reference reaches on its best object (rule 10), or
colours far from the reference's where another object matches them (rule 11). What passes is
ranked for the assignment (`run.ranked`)."""

from __future__ import annotations

from ..geometry import rotation_angle_deg
from ..verify import colour_disagreement
from .report import Decision
from .state import Run


def decide(run: Run) -> None:
    v = run.verifier
    decisions: dict[tuple, Decision] = {}
    plausible: list[tuple] = []
    for key in sorted(run.outcomes):
        pair = run.jobs[key]
        ref, obj = pair.ref, pair.obj
        out = run.outcomes[key]
        d = Decision(obj.index, obj.object_id, ref, pair.similarity, False, attempts=len(out.attempts),
                     runtime_s=sum(a.result.runtime_s for a in out.attempts), prior=pair.prior,
                     members=pair.members)
        decisions[key] = d
        best = out.chosen
        if best is None:
            d.reason = "no registration attempt was made"
            continue
        d.T_map_ref = best.result.transformation
        d.fitness, d.inlier_rmse, d.coverage = best.score.fitness, best.score.inlier_rmse, best.score.coverage
        d.quality = best.score.quality
        d.evidence = best.evidence.record() if best.evidence is not None else None
        d.registrar, d.voxel_size = best.registrar, best.voxel_size
        if not out.accepted:
            d.reason = f"no plausible pose: best {best.reason}"
            if key not in run.full:
                d.reason += " (first look only: no pose changes that)"
            continue
        if v.policy.ambiguity and v.ambiguous(best.evidence, out.rival.evidence if out.rival else None):
            d.reason = _ambiguity(out)
            continue
        plausible.append(key)
    run.decisions = decisions
    run.ranked = _colour_best(run, _within_best(run, plausible))


def _ambiguity(out) -> str:
    best, rv = out.chosen, out.rival
    turn = rotation_angle_deg(best.result.transformation[:3, :3], rv.result.transformation[:3, :3])
    reason = (f"ambiguous pose: a different pose (turned {turn:.0f} deg) explains it about as well "
              f"(quality {rv.score.quality:.2f} vs {best.score.quality:.2f})")
    top = max(out.attempts, key=lambda a: a.score.quality)
    if not top.passed and top.score.quality > best.score.quality:
        reason += f"; the best-fitting pose (quality {top.score.quality:.2f}) was refused: {top.reason}"
    return reason


def _within_best(run: Run, plausible: list) -> list:
    """Rule 10: an exact reference does not also sit on look-alikes: a pair that leaves far more
    unexplained than its reference's best pair is a different object. A group is not measured
    against its own single pieces, nor a piece against a group holding it: they are one
    candidate (a piece alone is easily explained better than the whole object it is part of),
    and the assignment chooses between them. A group is still measured against a smaller group
    inside it (chair and legs against chair, legs and a box left on the seat). The best counts
    a pair whose pose the cameras rule out (free space) too: the views say the model is not
    there as placed, not that a worse-explained object is the reference's. A pair seen nearly
    whole (coverage >= `whole_cover`) is measured only against pairs covering at least
    `best_min_cover` of its coverage: a patch a third of the model's size is explained well by
    many models."""
    v = run.verifier
    by_ref: dict[int, list] = {}
    for key, out in run.outcomes.items():
        if out.accepted or (out.chosen.evidence is not None and v.seen_empty(out.chosen.evidence)):
            by_ref.setdefault(key[0], []).append(key)
    ranked = []
    for key in plausible:
        q = run.outcomes[key].chosen.score.quality
        cov = run.outcomes[key].chosen.score.coverage
        cover = v.best_min_cover * cov if cov >= v.whole_cover else 0.0
        bq, bo, empty = q, key[1], False
        for k in sorted(by_ref[key[0]]):
            if k == key or _piece_of(run.jobs[key], run.jobs[k]) or _piece_of(run.jobs[k], run.jobs[key]):
                continue
            if run.outcomes[k].chosen.score.coverage < cover:
                continue
            if run.outcomes[k].chosen.score.quality > bq:
                bq, bo, empty = run.outcomes[k].chosen.score.quality, k[1], not run.outcomes[k].accepted
        if v.policy.beyond_best and v.beyond_best(q, bq, strict=run.jobs[key].strict):
            run.decisions[key].reason = (f"a different object: leaves {1 - q:.0%} of it unexplained, where this "
                                         f"reference explains object {run.jobs[(key[0], bo)].name} up to {1 - bq:.0%}"
                                         + (" (refused there: the cameras saw that space empty)" if empty else ""))
            continue
        ranked.append(key)
    return ranked


def _piece_of(piece, group) -> bool:
    """`piece` is a single map object among `group`'s members."""
    return bool(group.members) and not piece.members and piece.obj.index in group.members


def _credible(run: Run, key) -> bool:
    """A pair whose best pose this reference could be: plausible, or refused only because the
    segment is larger than the model (rule 8: a fused or bled segment), upright and free of
    collisions, with words-free coverage (rule 7)."""
    out = run.outcomes[key]
    best = out.chosen
    if best is None or best.evidence is None:
        return False
    if out.accepted:
        return True
    v, ev = run.verifier, best.evidence
    return (v.continues(ev)
            and best.score.quality >= v.min_quality and best.score.coverage >= v.strict_min_coverage
            and (ev.tilt is None or ev.tilt <= v.max_tilt) and ev.collision <= v.collision_max)


def _colour_best(run: Run, ranked: list) -> list:
    """Rule 11: a placement whose colours differ from the reference's far more than those of
    another object the reference explains credibly, with at least half this pair's model
    coverage, is refused (that object is the more likely one; a colour match on a small patch
    is weak evidence). Only where the reference and the map carry colours; pairs sharing map
    objects (a group and its pieces) are one candidate."""
    v = run.verifier
    if not v.policy.colour or v.colour_ratio <= 0:
        return ranked
    memo: dict = {}

    def disagreement(key):
        if key not in memo:
            pair, best = run.jobs[key], run.outcomes[key].chosen
            if pair.ref.colors is None or pair.obj.colors is None:
                memo[key] = None
                return None
            memo[key] = colour_disagreement(pair.ref.points, pair.ref.colors, best.result.transformation,
                                            pair.obj.points, pair.obj.colors, best.score.threshold,
                                            tree=run.stage.scorer.model_tree(pair.ref.points))
        return memo[key]

    by_ref: dict[int, list] = {}
    for key in sorted(run.outcomes):
        by_ref.setdefault(key[0], []).append(key)
    kept = []
    for key in ranked:
        own = set(run.jobs[key].own)
        cover = 0.5 * (run.outcomes[key].chosen.score.coverage or 0.0)
        rivals = [k for k in by_ref[key[0]] if k != key and not own & set(run.jobs[k].own) and _credible(run, k)
                  and run.outcomes[k].chosen.score.coverage >= cover]
        d = disagreement(key) if rivals else None
        if d is not None:
            scored = [(disagreement(k), k) for k in rivals]
            scored = [(dk, k) for dk, k in scored if dk is not None]
            if scored:
                db, kb = min(scored)
                if v.colour_beyond_best(d, db):
                    run.decisions[key].reason = (
                        f"colours unlike the reference's: they differ by {d:.2f} here, by {db:.2f} on object "
                        f"{run.jobs[kb].name} (> {v.colour_ratio:g}x): that object is the likelier one")
                    continue
        kept.append(key)
    return kept
