"""RefineStage: the in-memory orchestrator that the CLI driver and the host pipeline both call.

    match (semantic ranking + size gate)
      -> a first look at every candidate pair (one registration)
      -> the full attempt schedule on every pair the first look did not rule out
      -> per pair: the best plausible hypothesis, and whether a different pose rivals it
      -> per reference: how well it explains its best match (exact or approximate model)
      -> one global assignment: the best explanations first; an object holds one reference,
         a reference may sit on several objects (copies); duplicates of a placement lose.

The stage never mutates its inputs: it returns a `RefineReport` holding every
accepted placement (with the resampled, placed reference cloud) and every
rejection with its reason. Applying the report to a map is the caller's job
(`io.mapfile.apply_report` for saved maps). `verify.py` states the rules.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .context import SceneContext
from .geometry import digest_memo, rotation_angle_deg, transform_points, voxel_downsample
from .domain import Reference, ReferenceLibrary, SceneObject
from .match import Matcher, MatchResult
from .registration.base import Scorer
from .strategy import Outcome, Strategy
from .verify import Verifier

log = logging.getLogger(__name__)


@dataclass
class Decision:
    """One (reference, map object) pair: accepted placement or rejection."""

    object_index: int
    object_id: str
    ref: Reference
    similarity: float
    accepted: bool
    reason: str = ""
    T_map_ref: np.ndarray | None = None
    fitness: float | None = None
    inlier_rmse: float | None = None
    coverage: float | None = None
    quality: float | None = None
    evidence: dict | None = None
    registrar: str | None = None
    voxel_size: float | None = None
    attempts: int = 0
    runtime_s: float = 0.0
    copy: bool = False                 # a second object of a reference already placed (copies)
    points: np.ndarray | None = None   # placed reference, resampled at the map's voxel
    colors: np.ndarray | None = None
    prior: str = "text"                # what the words said about the pair (match.PRIORS)
    members: tuple[int, ...] = ()      # a group candidate's map objects (the placement absorbs the others)
    split: dict | None = None          # an oversize segment placed on its claimed part: point counts
    rest_index: np.ndarray | None = None   # ... its points that become a new object (input order)
    _tree: cKDTree | None = field(default=None, repr=False, compare=False)

    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    def record(self) -> dict:
        rec = {
            "object_index": int(self.object_index),
            "object_id": self.object_id,
            "ref_id": self.ref.id,
            "ref_label": self.ref.label,
            "T_map_ref": None if self.T_map_ref is None else np.asarray(self.T_map_ref, float).tolist(),
            "fitness": None if self.fitness is None else float(self.fitness),
            "inlier_rmse": None if self.inlier_rmse is None or not np.isfinite(self.inlier_rmse) else float(self.inlier_rmse),
            "registrar": self.registrar,
            "voxel_size": None if self.voxel_size is None else float(self.voxel_size),
            "attempts": int(self.attempts),
            "coverage": None if self.coverage is None else float(self.coverage),
            "quality": None if self.quality is None else float(self.quality),
            "evidence": self.evidence,
            "similarity": float(self.similarity),
            "description": self.ref.description,
            "affordances": list(self.ref.affordances),
            "prior": self.prior,
        }
        if self.members:
            rec["group"] = [int(m) for m in self.members]
        if self.split is not None:
            rec["split"] = dict(self.split)
        if not self.accepted:
            rec["reason"] = self.reason
        return rec


@dataclass
class RefineReport:
    rule: str
    decisions: list[Decision] = field(default_factory=list)
    unmatched_refs: list[Reference] = field(default_factory=list)
    match: MatchResult | None = None
    runtime_s: float = 0.0
    skipped_objects: list[tuple[int, str]] = field(default_factory=list)
    full_pairs: int = 0        # pairs that got the full attempt schedule (the rest: the first look only)
    absorbed: list[tuple[int, int]] = field(default_factory=list)   # (object index, placement's object index)

    @property
    def placements(self) -> list[Decision]:
        return [d for d in self.decisions if d.accepted]

    @property
    def rejected(self) -> list[Decision]:
        return [d for d in self.decisions if not d.accepted]

    @property
    def n_attempts(self) -> int:
        return sum(d.attempts for d in self.decisions)

    def refobj_record(self) -> dict:
        """The map-level record, as plain JSON-like data. It is normalised through JSON so that
        the saved bytes do not depend on where its strings were made (a string that comes back
        from a worker process is a separate object, and pickle's memo would differ)."""
        import json

        rec = {"version": 1, "match_rule": self.rule,
               "placements": [d.record() for d in self.placements],
               "rejected": [d.record() for d in self.rejected]}
        if self.absorbed:
            rec["absorbed"] = [{"object_index": int(o), "into": int(p)} for o, p in self.absorbed]
        splits = [d for d in self.placements if d.split is not None]
        if splits:
            rec["splits"] = [{"object_index": int(d.object_index), "object_id": d.object_id, "ref_id": d.ref.id,
                              **d.split} for d in sorted(splits, key=lambda d: d.object_index)]
        return json.loads(json.dumps(rec))


class RefineStage:
    def __init__(self, embedder, matcher: Matcher, registrars: list, strategy: Strategy,
                 scorer: Scorer, verifier: Verifier | None = None, seed: int = 0,
                 duplicate_max: float = 0.5, output_voxel_size: float | None = None,
                 progress: bool = True, workers: int = 1, absorb: bool = True, absorb_min: float = 0.8,
                 split: bool = True):
        if not registrars:
            raise ValueError("RefineStage needs at least one registrar")
        if int(workers) < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.embedder = embedder
        self.matcher = matcher
        self.registrars = list(registrars)
        self.strategy = strategy
        self.scorer = scorer
        self.verifier = verifier or Verifier(mode=strategy.acceptance, fitness_threshold=strategy.fitness_threshold,
                                             min_coverage=strategy.min_coverage)
        self.seed = int(seed)
        if self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        self.duplicate_max = float(duplicate_max)
        if not 0 < absorb_min <= 1:
            raise ValueError(f"absorb_min must be in (0, 1], got {absorb_min}")
        self.absorb = bool(absorb)
        self.split = bool(split)
        self.absorb_min = float(absorb_min)
        self.output_voxel_size = output_voxel_size
        self.progress = progress

    # ------------------------------------------------------------------------------
    def run(self, objects: list[SceneObject], library: ReferenceLibrary | list[Reference],
            map_voxel: float = 0.01, views=None) -> RefineReport:
        """`views`: optional `context.Views` (depth + poses) for the free-space check."""
        with digest_memo():
            return self._run(objects, library, map_voxel, views)

    def _run(self, objects, library, map_voxel, views) -> RefineReport:
        t0 = time.perf_counter()
        refs = list(library)
        voxel = float(self.output_voxel_size or map_voxel)
        context = SceneContext(objects, voxel, views) if self.verifier.mode == "adaptive" else \
            SceneContext(objects, voxel)
        # ours sizes a segment without the floor it bled into; the paper's rule sizes it as it is
        match = self.matcher.match(objects, refs, self.embedder,
                                   ground=context.floor if self.verifier.mode == "adaptive" else None)
        if not (self.split and self.verifier.mode == "adaptive"):
            self._drop_oversize(match, objects, refs)
        if self.verifier.mode != "adaptive":       # the paper's rule: words gate, one object per candidate
            match.candidates = [c for c in match.candidates if not c.members]
            match.groups, match.reserve = [], []
        report = RefineReport(rule=match.rule, match=match,
                              skipped_objects=[(o.index, o.skip_reason) for o in objects if not o.usable])
        every = list(objects) + [_group_object(g, objects) for g in match.groups]
        labels = [r.label.strip().lower() for r in refs]
        same_label: dict[str, set[int]] = {}
        for c in match.candidates:
            same_label.setdefault(labels[c.ref_index], set()).update(c.members or (c.object_index,))
        jobs = {}
        for c in sorted(match.candidates + match.reserve, key=lambda c: (c.ref_index, c.object_index)):
            jobs[(c.ref_index, c.object_index)] = Pair(refs[c.ref_index], every[c.object_index],
                                                       same_label.get(labels[c.ref_index], set()), c.oversize,
                                                       c.strict, c.members, c.prior,
                                                       c.similarity)
        payload = {"strategy": self.strategy, "registrars": self.registrars, "scorer": self.scorer,
                   "verifier": self.verifier, "context": context, "seed": self.seed}
        main_keys = sorted((c.ref_index, c.object_index) for c in match.candidates)
        outcomes, full = self._outcomes(payload, jobs, main_keys)
        # the reserve: objects the words name otherwise, for references nothing above explains
        explained = {k[0] for k, out in outcomes.items() if out.accepted}
        reserve_keys = sorted((c.ref_index, c.object_index) for c in match.reserve if c.ref_index not in explained)
        if reserve_keys:
            log.info("reserve: %d pair(s) for %d reference(s) no candidate explained", len(reserve_keys),
                     len({k[0] for k in reserve_keys}))
            more, more_full = self._outcomes(payload, jobs, reserve_keys)
            outcomes.update(more)
            full |= more_full
        report.full_pairs = len(full)
        decisions = self._decide(outcomes, jobs, context, voxel, full)
        report.decisions = self._ungroup(decisions, jobs, objects, report)
        if self.absorb:
            report.absorbed += self._absorb(report, objects, voxel)
        matched = {k[0] for k in outcomes}
        report.unmatched_refs = [r for i, r in enumerate(refs) if i not in matched]
        report.runtime_s = time.perf_counter() - t0
        return report

    def _outcomes(self, payload: dict, jobs: dict, keys: list) -> tuple[dict, set]:
        """Outcomes of `keys`: a first look at every pair, the full schedule for every pair the
        first look does not rule out. (outcomes, keys that got the full schedule)."""
        if self.strategy.screen and self.strategy.mode == "best_of" and self.verifier.mode == "adaptive":
            first = self._compute(payload, jobs, keys, budget=1, desc="first look")
            full_keys = self._promising(first, jobs)
            log.info("first look at %d pair(s); the full schedule for %d", len(keys), len(full_keys))
        else:
            first, full_keys = {}, keys
        outcomes = dict(first)
        outcomes.update(self._compute(payload, jobs, full_keys, budget=None, desc="registering", resume=first))
        return outcomes, set(full_keys)

    def _ungroup(self, decisions: list, jobs: dict, objects, report: RefineReport) -> list:
        """A group's decision is written on its largest piece; an accepted group absorbs the
        others (unless `absorb` is off: then they stay as they are)."""
        for d in decisions:
            if not d.members:
                continue
            main = max(d.members, key=lambda m: (len(objects[m].points), -m))
            d.object_index, d.object_id = main, objects[main].object_id
            if d.accepted and self.absorb:        # absorb=false (and live host maps): every piece stays
                for m in d.members:
                    if m != main:
                        report.absorbed.append((m, main))
        absorbed = {m for m, _ in report.absorbed}
        for d in decisions:
            if not d.accepted and not d.members and d.object_index in absorbed:
                into = next(p for m, p in report.absorbed if m == d.object_index)
                d.reason = f"absorbed into the group placement on object {into} (a piece of it; was: {d.reason})"
        return decisions

    def _drop_oversize(self, match: MatchResult, objects, refs) -> None:
        """Without split (or with the paper's threshold acceptance), a segment larger than the
        reference is refused by the size gate, as before."""
        from .geometry import pca_extents
        from .match import Rejection

        keep = []
        for c in match.candidates:
            if c.oversize:
                why = self.matcher.size_check(objects[c.object_index].points, pca_extents(refs[c.ref_index].points))
                match.rejected.append(Rejection(c.ref_index, c.object_index, c.similarity, why))
            else:
                keep.append(c)
        match.candidates = keep

    # -- computing outcomes -------------------------------------------------------------
    def _compute(self, payload: dict, jobs: dict, keys: list, budget, desc: str, resume=None) -> dict:
        """Outcome per (ref_index, object_index). Outcomes are pure functions of (pair, seed),
        so `workers` processes compute them in any order and the map does not change."""
        if not keys:
            return {}
        resume = resume or {}
        if self.workers > 1 and len(keys) > 1:
            return self._parallel(payload, jobs, keys, budget, resume)
        iterator = keys
        if self.progress and len(keys) > 1:
            from tqdm import tqdm

            iterator = tqdm(keys, desc=desc, unit="pair", leave=False)
        return {k: _pair_outcome(payload, k, jobs[k], budget, resume.get(k)) for k in iterator}

    def _parallel(self, payload: dict, jobs: dict, keys: list, budget, resume: dict) -> dict:
        """Worker processes (spawned: Open3D holds the GIL, so threads would not run in
        parallel, and fork is unsafe with OpenMP)."""
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool

        data = {**payload, "jobs": {k: jobs[k] for k in keys}, "resume": {k: resume[k] for k in keys if k in resume}}
        # biggest observations first, so the pool does not end on one long pair
        order = sorted(keys, key=lambda k: -len(jobs[k].obj.points))
        try:
            with ProcessPoolExecutor(max_workers=min(self.workers, len(order)), mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init, initargs=(data,)) as pool:
                results = list(pool.map(_worker_pair, order, [budget] * len(order), chunksize=1))
        except BrokenProcessPool as exc:
            raise RuntimeError(
                f"a registration worker process died ({exc}); with workers > 1 a script that runs the stage "
                "must guard its entry point with `if __name__ == \"__main__\":` (Python's spawn start method "
                "imports the main module in every worker), or use workers=1") from exc
        return dict(zip(order, results))

    def _promising(self, first: dict, jobs: dict) -> list:
        """Pairs worth the full schedule after the first look: all but those no pose can make
        plausible, by a measure independent of the first draw's pose: the observation covers
        at most `coverage_bound` of the model, under half the minimum coverage (a fragment far
        too small a part of the model). A poor first pose never prunes a pair."""
        keep = []
        for (ri, oi), out in first.items():
            pair = jobs[(ri, oi)]
            if coverage_bound(self.scorer, pair.ref.points, pair.obj.points) < self.verifier.min_coverage * 0.5:
                continue
            keep.append((ri, oi))
        return sorted(keep)

    # -- deciding -----------------------------------------------------------------------
    def _decide(self, outcomes: dict, jobs: dict, context, voxel: float, full: set) -> list[Decision]:
        v = self.verifier
        decisions: dict[tuple, Decision] = {}
        plausible: list[tuple] = []
        for key in sorted(outcomes):
            pair = jobs[key]
            ref, obj = pair.ref, pair.obj
            out = outcomes[key]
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
                if key not in full:
                    d.reason += " (first look only: no pose changes that)"
                continue

            if v.mode == "adaptive" and v.ambiguous(best.evidence, out.rival.evidence if out.rival else None):
                rv = out.rival
                turn = rotation_angle_deg(best.result.transformation[:3, :3], rv.result.transformation[:3, :3])
                d.reason = (f"ambiguous pose: a different pose (turned {turn:.0f} deg) explains it about as well "
                            f"(quality {rv.score.quality:.2f} vs {best.score.quality:.2f})")
                top = max(out.attempts, key=lambda a: a.score.quality)
                if not top.passed and top.score.quality > best.score.quality:
                    d.reason += f"; the best-fitting pose (quality {top.score.quality:.2f}) was refused: {top.reason}"
                continue
            plausible.append(key)
        # rule 8: an exact reference does not also sit on look-alikes
        best_q: dict[int, tuple[float, int]] = {}
        for key, out in outcomes.items():
            if out.accepted:
                q = out.chosen.score.quality
                if q > best_q.get(key[0], (-1.0, -1))[0]:
                    best_q[key[0]] = (q, key[1])
        ranked = []
        for key in plausible:
            q = outcomes[key].chosen.score.quality
            bq, bo = best_q[key[0]]
            if v.mode == "adaptive" and v.beyond_best(q, bq, strict=jobs[key].strict):
                decisions[key].reason = (f"a different object: leaves {1 - q:.0%} of it unexplained, where this "
                                         f"reference explains object {bo} up to {1 - bq:.0%}")
                continue
            ranked.append(key)
        accepted = self._assign(ranked, outcomes, jobs, decisions, context, voxel)
        order = sorted(decisions, key=lambda k: (-decisions[k].similarity, k))
        return [decisions[k] for k in order]

    def _assign(self, ranked: list, outcomes: dict, jobs: dict, decisions: dict, context, voxel) -> list[Decision]:
        """One global assignment of the plausible, unambiguous pairs `ranked`.

        1. one-to-one first (each reference is one physical object unless the map shows
           copies): the matching of references to objects that explains the most observed
           points (Hungarian, weight = quality x observed points);
        2. then copies: an object left over takes the reference that explains it best, if that
           reference is already placed elsewhere (it passed rule 8 there: as good as its best);
        3. in both rounds the best explanations are placed first, and a placement that
           duplicates an earlier one (the same physical object: a fragment) is refused."""
        from scipy.optimize import linear_sum_assignment

        # qualities to 0.1 %: two references with the same geometry, registered from different
        # seeds, differ in the 6th digit; finer differences mean nothing, so they tie and the earlier reference wins
        weight = {k: round(outcomes[k].chosen.score.quality * self._height_fit(outcomes[k], jobs[k], context), 3)
                  * self._explained_points(outcomes[k], jobs[k].obj) for k in ranked}
        refs_ix = sorted({k[0] for k in ranked})
        objs_ix = sorted({k[1] for k in ranked})
        first: list = []
        if ranked:
            W = np.zeros((len(refs_ix), len(objs_ix)))
            for (ri, oi) in ranked:
                W[refs_ix.index(ri), objs_ix.index(oi)] = weight[(ri, oi)]
            rows, cols = linear_sum_assignment(-W)
            first = [(refs_ix[r], objs_ix[c]) for r, c in zip(rows, cols) if W[r, c] > 0]
        holder: dict[int, Decision] = {}
        accepted: list[Decision] = []
        observed: dict[int, np.ndarray] = {}     # id(decision) -> the observation it was placed on

        def place(key, copy: bool) -> None:
            d = decisions[key]
            pair = jobs[key]
            ref, obj, oversize = pair.ref, pair.obj, pair.oversize
            held = [holder[m] for m in pair.own if m in holder]
            if held:
                d.reason = (f"object {held[0].object_index if not held[0].members else held[0].members} holds "
                            f"reference '{held[0].ref.id}', the better explanation in the assignment "
                            f"(quality {held[0].quality:.2f} vs {d.quality:.2f})")
                return
            if copy:
                why = self._piece_of(obj, ref, accepted, observed)
                if why:
                    d.reason = why
                    return
            points, colors = voxel_downsample(transform_points(d.T_map_ref, ref.points), voxel, ref.colors)
            why = self._duplicate(points, accepted, self.scorer.model_extent(ref.points), voxel)
            if why:
                d.reason = why
                return
            if oversize:
                self._split(d, ref, obj, context, voxel)
            d.accepted, d.points = True, points
            d.colors = colors if colors is not None else self._transfer_colors(points, obj)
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
                if self.verifier.mode == "adaptive":
                    why = self._poor_copy(d, best_placed[d.ref.id])
                    if why:
                        d.reason = why
                        continue
                place(key, copy=True)
        if self.verifier.mode == "adaptive":
            self._copies_against_best(accepted, holder)
        for key in ranked:
            d = decisions[key]
            if d.accepted or d.reason:
                continue
            h = holder.get(key[1])
            if h is not None:
                d.reason = (f"object holds reference '{h.ref.id}', the better explanation in the assignment "
                            f"(quality {h.quality:.2f} vs {d.quality:.2f})")
            elif key[0] in placed_refs:
                d.reason = "the reference explains another object better and this one not as a copy"
            else:
                d.reason = "the assignment placed this reference elsewhere or not at all"
        return accepted

    def _copies_against_best(self, accepted: list, holder: dict) -> None:
        """Rule 9 once more, against the reference's best placement: the assignment's placement
        of a reference is the one that explains the most map points, which is not always the
        one it explains best (a chair model on a large partial sofa); every placement of a
        reference placed more than once must pass `_poor_copy` against its best (the highest
        quality; within `ambiguity_margin` of it, the highest coverage), else it is withdrawn
        and its object stays as it was."""
        margin = self.verifier.ambiguity_margin
        by_ref: dict[str, list[Decision]] = {}
        for d in accepted:
            by_ref.setdefault(d.ref.id, []).append(d)
        for group in by_ref.values():
            if len(group) < 2:
                continue
            top = max(d.quality for d in group)
            best = max((d for d in group if d.quality >= top - margin),
                       key=lambda d: (d.coverage or 0.0, d.quality, -d.object_index))
            for d in group:
                why = "" if d is best else self._poor_copy(d, best)
                if not why:
                    continue
                d.accepted, d.copy, d.points, d.colors, d.split, d.rest_index = False, False, None, None, None, None
                d.reason = f"{why} (its best placement)"
                accepted.remove(d)
                for m, h in list(holder.items()):
                    if h is d:
                        del holder[m]
            for d in group:
                if d.accepted:
                    d.copy = d is not best       # the best is the placement, the rest its copies

    def _poor_copy(self, d: Decision, placed: Decision) -> str:
        """Rule 9's copies: a second object of a placed reference is identical furniture, so it
        is explained about as well as the placement (`verify.poor_copy`), with at least half its
        coverage: a neighbour of the same kind but another shape is not a copy."""
        v = self.verifier
        if (placed.quality or 0.0) < v.copy_min_quality:
            return (f"not a copy: the placement of '{d.ref.id}' on object {placed.object_index} explains it only "
                    f"{placed.quality:.0%} (< {v.copy_min_quality:.0%}): a look-alike, so no copies")
        if v.poor_copy(d.quality, placed.quality):
            return (f"not a copy: leaves {1 - d.quality:.0%} unexplained, the placement of '{d.ref.id}' on object "
                    f"{placed.object_index} {1 - placed.quality:.0%}")
        need = max(v.strict_min_coverage, 0.5 * (placed.coverage or 0.0))
        if (d.coverage or 0.0) < need:
            return f"not a copy: model coverage {d.coverage:.2f} < {need:.2f} (half the placement's)"
        return ""

    def _piece_of(self, obj: SceneObject, ref: Reference, accepted: list, observed: dict) -> str:
        """A copy whose observation lies within `matcher.group_gap` of an observation the same
        reference is already placed on is a piece of that object (a chair's legs under its
        seat), not a second one."""
        gap = self.matcher.group_gap
        for other in accepted:
            if other.ref.id != ref.id or id(other) not in observed:
                continue
            d, _ = cKDTree(observed[id(other)]).query(obj.points, k=1, distance_upper_bound=gap)
            if np.isfinite(d).any():
                return (f"a piece next to the placement of '{ref.id}' on object {other.object_index} (within "
                        f"{gap:g} m): one object, not a copy")
        return ""

    def _height_fit(self, out: Outcome, pair: "Pair", context) -> float:
        """How well the placed model's height matches what was seen (maps with a floor): the
        tops of furniture are seen, so a model much taller or shorter than its observation is
        the wrong scale of it (one mesh at two scales: the one that fits wins the assignment).
        ``exp(-(dh / 0.1 m)^2)``, dh the difference of the tops above the floor; 1 without a floor."""
        if context is None or context.up is None or pair.oversize:
            return 1.0
        up = context.up
        placed = transform_points(out.chosen.result.transformation, self.scorer.model_sample(pair.ref.points))
        dh = float(np.percentile(placed @ up, 99) - np.percentile(pair.obj.points @ up, 99))
        return float(np.exp(-(dh / 0.1) ** 2))

    @staticmethod
    def _explained_points(out: Outcome, obj: SceneObject) -> float:
        """Observed points a pair explains: the claimed part of an oversize segment, else all."""
        ev = out.chosen.evidence
        share = ev.claimed if ev is not None and ev.claimed is not None else 1.0
        return share * len(obj.points)

    def _split(self, d: Decision, ref: Reference, obj: SceneObject, context, voxel: float) -> None:
        """An oversize segment placed on the part the model claims: the rest on the floor or on
        another object is already held there; what is left is a new object (if it has at least
        `matcher.min_points` points; fewer are dropped as noise)."""
        judge = self.verifier.judge(self.scorer, ref.points, obj.points, context, obj.index, split=True)
        claimed = judge.claimed_mask(d.T_map_ref)
        rest = np.flatnonzero(~claimed)
        elsewhere = context.elsewhere(obj.points[rest], obj.index, max(2.0 * voxel, judge.tol.fit))
        new = rest[~elsewhere]
        dropped = 0
        if len(new) < self.matcher.min_points:
            dropped, new = len(new), new[:0]
        d.rest_index = new
        d.split = {"claimed_points": int(claimed.sum()), "elsewhere_points": int(elsewhere.sum()),
                   "new_object_points": int(len(new)), "dropped_points": int(dropped)}

    def _absorb(self, report: RefineReport, objects: list[SceneObject], voxel: float) -> list[tuple[int, int]]:
        """Map objects that are fragments or duplicates of a completed object: at least
        `absorb_min` of their points lie on the placed model (within a tenth of the model's size,
        as for duplicates), and their class is the placed object's, the reference's label, or
        none. They go into the placement (the caller removes them from the map and remaps
        indices and edges); each absorbed object's own decision says so."""
        from .vocab import is_generic, relation

        placed = {d.object_index: d for d in report.placements}
        gone = {m for m, _ in report.absorbed}
        out = []
        for o in objects:
            if o.index in placed or o.index in gone or not o.usable or o.is_background or not len(o.points):
                continue
            name = o.class_name.strip().lower()
            for d in sorted(report.placements, key=lambda d: (-(d.quality or 0.0), d.object_index)):
                if d.prior == "reserve":
                    continue            # no fragment goes into a placement the words speak against
                host = objects[d.object_index].class_name.strip().lower()
                if not is_generic(name) and name not in (host, d.ref.label.strip().lower()) and \
                        relation(d.ref.label, name) != "same":
                    continue
                thr = max(0.1 * self.scorer.model_extent(d.ref.points), 2.0 * voxel)
                dist, _ = d.tree().query(o.points, k=1, distance_upper_bound=thr)
                if float(np.isfinite(dist).mean()) >= self.absorb_min:
                    out.append((o.index, d.object_index))
                    for r in report.decisions:
                        if r.object_index == o.index and not r.accepted:
                            r.reason = (f"absorbed into the placement of '{d.ref.id}' on object {d.object_index} "
                                        f"(a fragment of it; was: {r.reason})")
                    break
        return out

    def _duplicate(self, placed: np.ndarray, accepted: list[Decision], extent: float, voxel: float) -> str:
        """The same physical object as an accepted placement: more than `duplicate_max` of this
        placement lies within a tenth of the model's size of it (so that two look-alike models
        at one place count as one object, and two chairs side by side do not)."""
        thr = max(0.1 * extent, 2.0 * voxel)
        for other in accepted:
            d, _ = other.tree().query(placed, k=1, distance_upper_bound=thr)
            frac = float(np.isfinite(d).mean())
            if frac > self.duplicate_max:
                return (f"duplicates the placement of '{other.ref.id}' on object {other.object_index} "
                        f"({frac:.0%} overlap): the same physical object, explained better there")
        return ""

    @staticmethod
    def _transfer_colors(points, obj: SceneObject) -> np.ndarray:
        if obj.colors is None or len(obj.colors) == 0:
            return np.full((len(points), 3), 0.5)
        _, idx = cKDTree(obj.points).query(points, k=1)
        return obj.colors[idx]


@dataclass(frozen=True)
class Pair:
    """One candidate pair as the stage works on it."""

    ref: Reference
    obj: SceneObject              # a map object, or a group's union (virtual index)
    same: set                     # objects of references with the same label (no collision between them)
    oversize: bool = False        # larger than the reference: judged on the claimed part (split)
    strict: bool = False          # no words for it: rule 4' of verify.py
    members: tuple[int, ...] = ()  # a group's map objects
    prior: str = "text"
    similarity: float = 0.0

    @property
    def own(self) -> tuple[int, ...]:
        """The map objects this pair's observation is made of."""
        return self.members or (self.obj.index,)


def _group_object(group, objects: list[SceneObject]) -> SceneObject:
    """The union of a group's pieces, as one observation (its index is the group's virtual one)."""
    parts = [objects[m] for m in group.members]
    colors = None
    if all(p.colors is not None and len(p.colors) == len(p.points) for p in parts):
        colors = np.concatenate([p.colors for p in parts])
    names = [p.class_name for p in parts if p.class_name.strip()]
    return SceneObject(group.index, "group:" + "+".join(str(m) for m in group.members), names[0] if names else "",
                       [c for p in parts for c in p.captions], np.concatenate([p.points for p in parts]), colors, None)


def coverage_bound(scorer, reference: np.ndarray, observed: np.ndarray) -> float:
    """An upper bound on the coverage any pose can reach, from point counts alone: the
    observation's cells over the model's, both on a grid of the coverage distance, doubled
    (a cell of observation covers model points in its neighbours too)."""
    tol = scorer.threshold(reference, observed)
    cell = max(tol.coverage, 1e-3)
    n_obs = len(np.unique(np.floor(np.asarray(observed) / cell).astype(np.int64), axis=0))
    n_ref = len(np.unique(np.floor(scorer.model_sample(reference) / cell).astype(np.int64), axis=0))
    return float(min(1.0, 2.0 * n_obs / max(n_ref, 1)))


def _pair_outcome(w: dict, key: tuple[int, int], pair: Pair, budget, resume: Outcome | None = None) -> Outcome:
    with digest_memo():
        judge = w["verifier"].judge(w["scorer"], pair.ref.points, pair.obj.points, w["context"], pair.obj.index,
                                    exempt=pair.same, supported=pair.ref.supported, up=pair.ref.up,
                                    split=pair.oversize, strict=pair.strict, members=pair.members,
                                    reserve=pair.prior == "reserve")
        return w["strategy"].run(w["registrars"], pair.ref.points, pair.obj.points, judge, w["seed"], key,
                                 budget=budget, resume=resume)


# -- worker processes ------------------------------------------------------------------------
_WORKER: dict = {}


def _worker_init(payload: dict) -> None:
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    _WORKER.clear()
    _WORKER.update(payload)


def _worker_pair(key: tuple[int, int], budget) -> Outcome:
    return _pair_outcome(_WORKER, key, _WORKER["jobs"][key], budget, _WORKER["resume"].get(key))
