"""The attempt schedule (registrar x voxel size x retry) and when to stop.

`first_accept` is the paper's procedure: try each configuration in turn, up to
`retries` times, and keep the first result whose fitness passes the threshold.
`best_of` tries the whole schedule and keeps the highest fitness, stopping early
once a result reaches `stop_fitness` (a placement that good is not improved on).

Voxel sizes: `voxel_mode: fixed` uses the registrars' (or `voxel_sizes`) values in metres;
`voxel_mode: relative` reads them as fractions of the reference's largest extent
(0.04 -> 4 cm for a 1 m chair, 8 cm for a 2 m bed), clipped to [min_voxel, max_voxel], so
every object is registered at about the same number of points: small objects keep their
detail, large ones stop costing RANSAC seconds.
Fitness is always the shared `Scorer`'s: observed -> placed reference, higher is better.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .registration.base import RegistrationResult, Score

MODES = ("first_accept", "best_of")
VOXEL_MODES = ("fixed", "relative")


@dataclass
class Attempt:
    registrar: str
    voxel_size: float
    retry: int
    seed: int
    result: RegistrationResult
    score: Score
    passed: bool
    reason: str = ""


@dataclass
class Outcome:
    attempts: list[Attempt] = field(default_factory=list)
    chosen: Attempt | None = None
    stopped: str = ""          # why the schedule ended early ("stop_fitness", "first_accept", "consensus")

    @property
    def accepted(self) -> bool:
        return self.chosen is not None and self.chosen.passed

    def best(self) -> Attempt | None:
        if not self.attempts:
            return None
        return max(self.attempts, key=lambda a: (a.passed, a.score.fitness, -a.score.inlier_rmse))


def _settings(registrar) -> str:
    """A registrar's identity apart from its voxel size (public attributes only)."""
    skip = {"voxel_size", "icp_fine_voxel"}
    items = sorted((k, repr(v)) for k, v in vars(registrar).items() if not k.startswith("_") and k not in skip)
    return f"{type(registrar).__name__}:{items}"


def attempt_seed(base_seed: int, *keys: int) -> int:
    """A 31-bit seed derived from the config seed and the attempt's coordinates."""
    return int(np.random.SeedSequence([int(base_seed) & 0xFFFFFFFF, *[int(k) for k in keys]]).generate_state(1)[0] % (2**31 - 1))


class Strategy:
    def __init__(self, mode: str = "best_of", retries: int = 3, fitness_threshold: float = 0.9,
                 stop_fitness: float | None = 0.95, voxel_sizes: list[float] | None = None,
                 min_coverage: float = 0.15, voxel_mode: str = "fixed", min_voxel: float = 0.015,
                 max_voxel: float = 0.12, consensus_stop: bool = False, consensus_rotation_deg: float = 2.0,
                 consensus_translation: float = 0.02):
        if mode not in MODES:
            raise ValueError(f"strategy.mode must be one of {MODES}, got '{mode}'")
        if voxel_mode not in VOXEL_MODES:
            raise ValueError(f"strategy.voxel_mode must be one of {VOXEL_MODES}, got '{voxel_mode}'")
        if not 0 < min_voxel <= max_voxel:
            raise ValueError("strategy needs 0 < min_voxel <= max_voxel")
        if retries < 1:
            raise ValueError("strategy.retries must be >= 1")
        if not 0 < fitness_threshold <= 1:
            raise ValueError("strategy.fitness_threshold must be in (0, 1]")
        self.mode = mode
        self.retries = int(retries)
        self.fitness_threshold = float(fitness_threshold)
        self.stop_fitness = None if stop_fitness is None else float(stop_fitness)
        self.voxel_sizes = None if voxel_sizes is None else [float(v) for v in voxel_sizes]
        self.min_coverage = float(min_coverage)
        self.voxel_mode = voxel_mode
        self.min_voxel = float(min_voxel)
        self.max_voxel = float(max_voxel)
        self.consensus_stop = bool(consensus_stop)
        self.consensus_rotation_deg = float(consensus_rotation_deg)
        self.consensus_translation = float(consensus_translation)

    def schedule(self, registrars: list, extent: float | None = None) -> list:
        """The registrar instances in the order they are tried (one per voxel size).

        `extent`: the reference's largest extent in metres (used by `voxel_mode: relative`)."""
        if self.voxel_sizes is None:
            plan = [(r, r.voxel_size) for r in registrars]
        else:
            families = list({r.name: r for r in reversed(registrars)}.values())[::-1]  # first of each kind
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

    def _same_pose(self, a: Attempt, b: Attempt, reference: np.ndarray) -> bool:
        Ta, Tb = a.result.transformation, b.result.transformation
        R = Ta[:3, :3].T @ Tb[:3, :3]
        angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
        c = reference.mean(axis=0)
        shift = np.linalg.norm((Ta[:3, :3] @ c + Ta[:3, 3]) - (Tb[:3, :3] @ c + Tb[:3, 3]))
        return angle <= self.consensus_rotation_deg and shift <= self.consensus_translation

    def judge(self, score: Score) -> tuple[bool, str]:
        if score.fitness < self.fitness_threshold:
            return False, f"fitness {score.fitness:.3f} < {self.fitness_threshold:.2f}"
        if score.coverage < self.min_coverage:
            return False, f"model coverage {score.coverage:.3f} < {self.min_coverage:.2f} (observation too small a part)"
        return True, ""

    def run(self, registrars: list, reference: np.ndarray, observed: np.ndarray, scorer,
            base_seed: int, pair_key: tuple[int, int], threshold=None, extent: float | None = None) -> Outcome:
        """Try the schedule on one pair; `threshold` is the scorer's (fitness, coverage) distances."""
        out = Outcome()
        if extent is None and self.voxel_mode == "relative":
            from .geometry import pca_extents

            extent = float(pca_extents(reference)[0])
        for k, reg in enumerate(self.schedule(registrars, extent)):
            for retry in range(self.retries):
                seed = attempt_seed(base_seed, *pair_key, k, retry)
                res = reg.register(reference, observed, seed=seed)
                impossible = not res.converged and bool(res.info.get("reason"))
                if impossible:
                    score = Score(0.0, float("inf"), 0.0, 0.0)
                    passed, why = False, res.info["reason"]
                else:
                    score = scorer.score(observed, reference, res.transformation, threshold=threshold)
                    passed, why = self.judge(score)
                att = Attempt(reg.name, reg.voxel_size, retry, seed, res, score, passed, why)
                out.attempts.append(att)
                if impossible:
                    break  # retrying an impossible voxel size is pointless
                if self.mode == "first_accept" and passed:
                    out.chosen = att
                    return out
                if self.mode == "best_of" and passed and self.stop_fitness is not None \
                        and score.fitness >= self.stop_fitness:
                    out.chosen = att
                    return out
                if self.mode == "best_of" and passed and self.consensus_stop:
                    agree = [a for a in out.attempts[:-1] if a.passed and self._same_pose(a, att, reference)]
                    if agree:  # two independent attempts found this placement: more tries repeat it
                        out.chosen = out.best()
                        out.stopped = "consensus"
                        return out
        out.chosen = out.best()
        return out
