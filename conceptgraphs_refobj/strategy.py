"""The attempt schedule (registrar x voxel size x retry) and when to stop.

`first_accept` is the paper's procedure: try each configuration in turn, up to
`retries` times, and keep the first result whose fitness passes the threshold.
`best_of` tries the whole schedule and keeps the highest fitness, stopping early
once a result reaches `stop_fitness` (a placement that good is not improved on).
Fitness is always the shared `Scorer`'s: observed -> placed reference, higher is better.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .registration.base import RegistrationResult, Score

MODES = ("first_accept", "best_of")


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

    @property
    def accepted(self) -> bool:
        return self.chosen is not None and self.chosen.passed

    def best(self) -> Attempt | None:
        if not self.attempts:
            return None
        return max(self.attempts, key=lambda a: (a.passed, a.score.fitness, -a.score.inlier_rmse))


def attempt_seed(base_seed: int, *keys: int) -> int:
    """A 31-bit seed derived from the config seed and the attempt's coordinates."""
    return int(np.random.SeedSequence([int(base_seed) & 0xFFFFFFFF, *[int(k) for k in keys]]).generate_state(1)[0] % (2**31 - 1))


class Strategy:
    def __init__(self, mode: str = "best_of", retries: int = 3, fitness_threshold: float = 0.9,
                 stop_fitness: float | None = 0.95, voxel_sizes: list[float] | None = None,
                 min_coverage: float = 0.15):
        if mode not in MODES:
            raise ValueError(f"strategy.mode must be one of {MODES}, got '{mode}'")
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

    def schedule(self, registrars: list) -> list:
        """The registrar instances in the order they are tried (one per voxel size)."""
        if self.voxel_sizes is None:
            return list(registrars)
        families = list({r.name: r for r in reversed(registrars)}.values())[::-1]  # first of each kind
        return [r.with_voxel_size(v) for r in families for v in self.voxel_sizes]

    def judge(self, score: Score) -> tuple[bool, str]:
        if score.fitness < self.fitness_threshold:
            return False, f"fitness {score.fitness:.3f} < {self.fitness_threshold:.2f}"
        if score.coverage < self.min_coverage:
            return False, f"model coverage {score.coverage:.3f} < {self.min_coverage:.2f} (observation too small a part)"
        return True, ""

    def run(self, registrars: list, reference: np.ndarray, observed: np.ndarray, scorer,
            base_seed: int, pair_key: tuple[int, int], threshold=None) -> Outcome:
        """Try the schedule on one pair; `threshold` is the scorer's (fitness, coverage) distances."""
        out = Outcome()
        for k, reg in enumerate(self.schedule(registrars)):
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
        out.chosen = out.best()
        return out
