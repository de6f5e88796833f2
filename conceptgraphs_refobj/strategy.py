"""The attempt schedule (registrar x voxel size x retry) and when to stop.

`first_accept` is the paper's procedure: try each configuration in turn, up to
`retries` times, and keep the first result that passes (with `acceptance=threshold`:
fitness >= `acceptance.fitness_threshold`).
`best_of` tries the whole schedule and keeps the best plausible hypothesis (`verify.py`:
highest quality among those that pass), stopping early once a plausible result reaches
`stop_quality` or two plausible attempts agree (consensus); then, when the map knows which
way is up, the best hypothesis turned by 90, 180 and 270 degrees about the vertical is
refined too (`alternates`), so that the rival a look-alike confuses most (front and back) is
always measured, and a long model's best hypothesis slid a quarter of its length both ways
(`slides`: a partial view of a sofa lets ICP settle with the model slid along itself): the
stage accepts a pose only when it clearly beats every *different* one.

Voxel sizes: `voxel_mode: fixed` uses the registrars' (or `voxel_sizes`) values in metres;
`voxel_mode: relative` reads them as fractions of the reference's largest extent
(0.04 -> 4 cm for a 1 m chair, 8 cm for a 2 m bed), clipped to [min_voxel, max_voxel], so
every object is registered at about the same number of points: small objects keep their
detail, large ones stop costing RANSAC seconds.
Every hypothesis is judged by the pair's `verify.PairJudge` (the shared `Scorer`'s scale), and
every registration is handed the judge's up axes (`up_map`: the map's floor, `up_ref`: the
reference's declared `up`): a registrar with `gravity: auto` registers with 4 degrees of freedom
when both are known.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .registration.base import RegistrationResult, Score
from .verify import Evidence, Verdict

MODES = ("first_accept", "best_of")
VOXEL_MODES = ("fixed", "relative")


@dataclass
class Attempt:
    registrar: str
    voxel_size: float
    retry: int                 # -1: an alternate (a turned copy of the best hypothesis, refined)
    seed: int
    result: RegistrationResult
    score: Score
    passed: bool
    reason: str = ""
    evidence: Evidence | None = None
    step: int = -1             # its registrar's place in the schedule (an alternate: the best's)


def explained(a: Attempt) -> float:
    """The share of the pair's observation the attempt explains: its quality, and on a segment
    larger than the model (split) its quality on the part it claims times that part's share,
    so that a pose does not rank higher by claiming less (a table turned to claim the half of
    its segment it explains best, leaving the other half "separable": rule 9 charges a rival so)."""
    claimed = a.evidence.claimed if a.evidence is not None else None
    return a.score.quality * (1.0 if claimed is None else claimed)


def _rank_quality(a: Attempt):
    return (a.passed, explained(a), a.score.quality, a.score.fitness)


def _rank_fitness(a: Attempt):
    return (a.passed, a.score.fitness, -a.score.inlier_rmse)


@dataclass
class Outcome:
    attempts: list[Attempt] = field(default_factory=list)
    chosen: Attempt | None = None
    rival: Attempt | None = None   # the best plausible attempt whose placed shape differs from `chosen`
    alternates_of: tuple | None = None   # (seed, T) of the attempt the alternates were turned from

    @property
    def accepted(self) -> bool:
        return self.chosen is not None and self.chosen.passed

    def best(self, key=_rank_quality) -> Attempt | None:
        return max(self.attempts, key=key) if self.attempts else None


def _settings(registrar) -> str:
    """A registrar's identity apart from its voxel size (public attributes only)."""
    skip = {"voxel_size", "icp_fine_voxel"}
    items = sorted((k, repr(v)) for k, v in vars(registrar).items() if not k.startswith("_") and k not in skip)
    return f"{type(registrar).__name__}:{items}"


def attempt_seed(base_seed: int, *keys: int) -> int:
    """A 31-bit seed derived from the config seed and the attempt's coordinates."""
    return int(np.random.SeedSequence([int(base_seed) & 0xFFFFFFFF, *[int(k) for k in keys]]).generate_state(1)[0] % (2**31 - 1))


class Strategy:
    """When to try what; whether an attempt passes is the judge's (`verify.py`, the acceptance
    policy chosen by the config's `acceptance` node)."""

    def __init__(self, mode: str = "best_of", retries: int = 3,
                 stop_quality: float | None = 0.95, voxel_sizes: list[float] | None = None,
                 voxel_mode: str = "fixed", min_voxel: float = 0.015,
                 max_voxel: float = 0.12, consensus_stop: bool = True, alternates: bool = True,
                 screen: bool = True, slides: float = 0.25):
        if mode not in MODES:
            raise ValueError(f"strategy.mode must be one of {MODES}, got '{mode}'")
        if voxel_mode not in VOXEL_MODES:
            raise ValueError(f"strategy.voxel_mode must be one of {VOXEL_MODES}, got '{voxel_mode}'")
        if not 0 < min_voxel <= max_voxel:
            raise ValueError("strategy needs 0 < min_voxel <= max_voxel")
        if retries < 1:
            raise ValueError("strategy.retries must be >= 1")
        if not 0.0 <= slides < 1.0:
            raise ValueError(f"strategy.slides must be in [0, 1) (a share of the model's length; 0: off), got {slides}")
        self.mode = mode
        self.retries = int(retries)
        self.stop_quality = None if stop_quality is None else float(stop_quality)
        self.voxel_sizes = None if voxel_sizes is None else [float(v) for v in voxel_sizes]
        self.voxel_mode = voxel_mode
        self.min_voxel = float(min_voxel)
        self.max_voxel = float(max_voxel)
        self.consensus_stop = bool(consensus_stop)
        self.alternates = bool(alternates)
        self.slides = float(slides)
        self.screen = bool(screen)

    @property
    def screens(self) -> bool:
        """A budgeted first look at every pair makes sense (`screen`, and `best_of`: the paper's
        `first_accept` stops at its first pass anyway)."""
        return self.screen and self.mode == "best_of"

    def schedule(self, registrars: list, extent: float | None = None) -> list:
        """The registrar instances in the order they are tried (one per voxel size).

        `extent`: the reference's largest extent in metres (used by `voxel_mode: relative`)."""
        if self.voxel_sizes is None:
            plan = [(r, r.voxel_size) for r in registrars]
        else:
            families, kinds = [], set()               # the first of each kind, in order (settings apart
            for r in registrars:                      # from the voxel: two kinds may share a name)
                kind = _settings(r)
                if kind not in kinds:
                    kinds.add(kind)
                    families.append(r)
            plan = [(r, v) for r in families for v in self.voxel_sizes]
        if self.voxel_mode == "relative":
            if extent is None:
                raise ValueError("voxel_mode 'relative' needs the reference's extent")
            plan = [(r, float(np.clip(round(v * extent, 4), self.min_voxel, self.max_voxel))) for r, v in plan]
        out, seen = [], set()
        for r, v in plan:
            key = (_settings(r), v)       # clipping can make two voxels of one registrar family equal
            if key in seen:
                continue
            seen.add(key)
            out.append(r if v == r.voxel_size else r.with_voxel_size(v))
        return out

    @staticmethod
    def _attempt(reg, retry, seed, res, judge, step: int = -1) -> tuple[Attempt, bool]:
        impossible = not res.converged and bool(res.info.get("reason"))
        if impossible:
            verdict = Verdict(Evidence(Score(0.0, float("inf"), 0.0, 0.0)), False, res.info["reason"])
        else:
            verdict = judge(res.transformation)
        return Attempt(reg.name, reg.voxel_size, retry, seed, res, verdict.evidence.score, verdict.passed,
                       verdict.reason, verdict.evidence, step), impossible

    def run(self, registrars: list, reference: np.ndarray, observed: np.ndarray, judge,
            base_seed: int, pair_key: tuple[int, int], extent: float | None = None,
            budget: int | None = None, resume: Outcome | None = None) -> Outcome:
        """Try the schedule on one pair; `judge` is its `verify.PairJudge`.

        `budget`: at most this many registrations from the schedule, and no alternates (the
        stage's first look at every pair uses 1). `resume`: an earlier (budgeted) outcome of the same pair, whose
        attempts are kept rather than recomputed (they are the same: seeds derive from the
        attempt's place in the schedule)."""
        out = Outcome()
        rank = _rank_fitness if judge.v.policy.rank_by_fitness else _rank_quality
        if extent is None and self.voxel_mode == "relative":
            extent = float(judge.extent)
        schedule = self.schedule(registrars, extent)
        # by place in the schedule: two registrar families of one name may share a voxel size
        previous = {} if resume is None else {(a.step, a.retry): a for a in resume.attempts if a.retry >= 0}
        alternates = [] if resume is None else [a for a in resume.attempts if a.retry < 0]
        done, steps = False, 0
        for k, reg in enumerate(schedule):
            for retry in range(self.retries):
                if budget is not None and steps >= budget:
                    done = True
                    break
                steps += 1
                seed = attempt_seed(base_seed, *pair_key, k, retry)
                att = previous.get((k, retry))
                if att is None:
                    att, impossible = self._attempt(reg, retry, seed, reg.register(
                        reference, observed, seed=seed, up_map=judge.up, up_ref=judge.ref_up), judge, k)
                else:
                    impossible = not att.result.converged and bool(att.result.info.get("reason"))
                out.attempts.append(att)
                if impossible:
                    break  # retrying an impossible voxel size is pointless
                if not att.passed:
                    continue
                if self.mode == "first_accept":
                    out.chosen = att
                    return out
                if self.stop_quality is not None and att.score.quality >= self.stop_quality:
                    done = True
                    break
                if self.consensus_stop and any(a.passed and judge.same(a.result.transformation, att.result.transformation)
                                               for a in out.attempts[:-1]):
                    done = True   # two independent attempts found this placement: more tries repeat it
                    break
            if done:
                break
        if self.mode == "best_of" and self.alternates and judge.v.policy.alternates and budget is None:
            out.attempts.extend(alternates)          # the first look's turned copies stay hypotheses
            out.alternates_of = None if resume is None else resume.alternates_of
            base = out.best(rank)
            seen = out.alternates_of is not None and base is not None and base.seed == out.alternates_of[0] \
                and np.array_equal(base.result.transformation, out.alternates_of[1])
            if base is not None and base.score.quality >= judge.v.min_quality and base.retry >= 0 and not seen:
                self._add_alternates(out, base, schedule, reference, observed, judge)
        out.chosen = out.best(rank)
        if out.chosen is not None and out.chosen.passed and self.mode == "best_of":
            T = out.chosen.result.transformation
            rivals = [a for a in out.attempts if a.passed and a is not out.chosen
                      and judge.differs(T, a.result.transformation)]
            out.rival = max(rivals, key=rank) if rivals else None
            if out.rival is None:        # (a plausible rival is over the bar: it outranks any under it)
                out.rival = self._near_bar_rival(out, judge)
        return out

    @staticmethod
    def _near_bar_rival(out: Outcome, judge) -> Attempt | None:
        """A pose just under the quality bar, plausible by every other rule, is as much a rival
        of a pose just over it (a look-alike model's turn at 0.49 against a chosen 0.51: the bar,
        not the data, would pick one): rule 9 counts it within 2x `ambiguity_margin`."""
        v, T = judge.v, out.chosen.result.transformation
        near = sorted((a for a in out.attempts if not a.passed and a.evidence is not None
                       and out.chosen.score.quality - 2.0 * v.ambiguity_margin <= a.score.quality < v.min_quality
                       and v.ambiguous(out.chosen.evidence, a.evidence)), key=lambda a: -a.score.quality)
        return next((a for a in near if judge.differs(T, a.result.transformation)
                     and judge(a.result.transformation, a.score, quality_bar=False).passed), None)

    def _add_alternates(self, out: Outcome, best: Attempt | None, schedule, reference, observed, judge) -> None:
        if best is None or best.evidence is None or best.score.threshold == 0.0:
            return
        reg = schedule[best.step] if 0 <= best.step < len(schedule) else None     # the one that found it
        if reg is None or (reg.name, reg.voxel_size) != (best.registrar, best.voxel_size):
            return
        T = best.result.transformation
        starts = [judge.recentre(T_alt) for T_alt in judge.alternates(T)]
        if best.passed:             # a slid start measures a plausible pose's rival along the model
            starts += judge.slides(T, self.slides)
        for T0 in starts:
            res = reg.register(reference, observed, init=T0, seed=best.seed, up_map=judge.up, up_ref=judge.ref_up)
            att, _ = self._attempt(reg, -1, best.seed, res, judge, best.step)
            out.attempts.append(att)
        out.alternates_of = (best.seed, best.result.transformation)
