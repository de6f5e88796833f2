"""`RefineStage`: the settings of the stage, and `run`, the steps in the order the data flows.

    candidates  the matcher's pairs under the rules in force            (candidates.py)
    search      a first look at every pair, the full schedule where     (search.py)
                it can matter, the reserve; worker processes
    decide      per pair: plausible? unambiguous? as good as its best?  (decide.py)
    assign      one global assignment, then copies                      (assign.py)
    repair      split rests, groups written on a piece, absorbed        (repair.py)
                fragments
    rests       the unplaced references tried on the split rests        (rests.py)
    report      every decision, accepted or with its reason             (report.py)

The stage never mutates its inputs: applying the report to a map is the caller's job
(`io.mapfile.apply_report` for saved maps, `io.live.apply_in_place` for a host's list).
`verify.py` states the rules.
"""

from __future__ import annotations

import contextlib
import time

from ..domain import Reference, ReferenceLibrary, SceneObject
from ..geometry import digest_memo
from ..match import Matcher
from ..registration.base import Scorer
from ..strategy import Strategy
from ..verify import Verifier
from . import assign, candidates, decide, repair, rests, search
from .report import RefineReport
from .search import usable_cores  # noqa: F401  (the count `workers: auto` uses)


AUTO_MIN_PAIRS = 24       # `workers: auto` starts a pool only for a run with this many pairs ...
AUTO_MAX_WORKERS = 8      # ... of at most this many processes


def pool_safe() -> bool:
    """Whether `workers: auto` may start a pool here: spawned workers import the main module, and
    a script without an `if __name__ == "__main__":` guard would run again in each of them (and
    a worker that dies starting up can hang the pool's start). So only under this package's own
    command-line jobs (`python -m conceptgraphs_refobj.<job>`, which are guarded); anywhere else
    `auto` registers in this process, and a number of workers is the caller's choice."""
    import sys

    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return bool(spec is not None and (spec.name or "").startswith("conceptgraphs_refobj."))


def parse_workers(workers) -> int | str:
    """`workers`: a positive number of processes, or "auto" (`RefineStage.pool_size`)."""
    import numbers

    if isinstance(workers, str):
        word = workers.strip().lower()
        if word == "auto":
            return "auto"
        if word.isdigit() and int(word) >= 1:
            return int(word)
    elif isinstance(workers, numbers.Integral) and not isinstance(workers, bool) and workers >= 1:
        return int(workers)
    raise ValueError(f"workers must be a positive number of processes or 'auto', got {workers!r}")


class RefineStage:
    def __init__(self, embedder, matcher: Matcher, registrars: list, strategy: Strategy,
                 scorer: Scorer, verifier: Verifier | None = None, seed: int = 0,
                 duplicate_max: float = 0.5, output_voxel_size: float | None = None,
                 progress: bool = True, workers: int | str = 1, absorb: bool = True, absorb_min: float = 0.8,
                 split: bool = True, rest_pass: bool = True,
                 rest_unexplained: bool = True, rest_contact_max: float = 0.12):
        if not registrars:
            raise ValueError("RefineStage needs at least one registrar")
        self.workers = parse_workers(workers)
        self.embedder = embedder
        self.matcher = matcher
        self.registrars = list(registrars)
        self.strategy = strategy
        self.scorer = scorer
        self.verifier = verifier or Verifier()     # our rules at their defaults
        self.seed = int(seed)
        if self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        self.duplicate_max = float(duplicate_max)
        if not 0 < absorb_min <= 1:
            raise ValueError(f"absorb_min must be in (0, 1], got {absorb_min}")
        self.absorb = bool(absorb)
        self.split = bool(split)
        self.rest_pass = bool(rest_pass)
        self.rest_unexplained = bool(rest_unexplained)
        if not 0 <= rest_contact_max <= 1:
            raise ValueError(f"rest_contact_max must be in [0, 1], got {rest_contact_max}")
        self.rest_contact_max = float(rest_contact_max)
        self.absorb_min = float(absorb_min)
        self.output_voxel_size = output_voxel_size
        self.progress = progress

    def pool_size(self, n_pairs: int) -> int:
        """Processes for a run of `n_pairs` candidate pairs: the number given, or with `auto`
        the usable cores (at most `AUTO_MAX_WORKERS`) once the run has `AUTO_MIN_PAIRS` pairs
        (fewer finish before a pool of fresh processes has imported Open3D), under this
        package's command-line jobs only (`pool_safe`)."""
        if self.workers != "auto":
            return self.workers
        if n_pairs < AUTO_MIN_PAIRS or not pool_safe():
            return 1
        return max(1, min(usable_cores(), AUTO_MAX_WORKERS))

    def run(self, objects: list[SceneObject], library: ReferenceLibrary | list[Reference],
            map_voxel: float = 0.01, views=None) -> RefineReport:
        """`views`: optional `context.Views` (depth + poses) for the free-space check."""
        with digest_memo():
            return self._run(objects, library, map_voxel, views)

    def _run(self, objects, library, map_voxel, views) -> RefineReport:
        t0, started_at = time.perf_counter(), time.time()
        voxel = float(self.output_voxel_size or map_voxel)
        # a number of workers given: their processes start now, importing while the pairs are
        # prepared (with `auto` the pairs decide whether a pool starts at all)
        early = self.workers != "auto" and self.workers > 1
        with (search.Pool(self.workers).start() if early else contextlib.nullcontext()) as pool:
            run = candidates.prepare(self, objects, list(library), voxel, views)
            search.search(run, pool)
        decide.decide(run)
        assign.assign(run)
        repair.split_all(run)
        report = run.report
        report.started_at = started_at
        # the record lists decisions by similarity to 1e-4 (two embedders of one model differ in the 7th
        # digit: the same decisions must be listed in the same order), then by pair
        report.decisions = [run.decisions[k] for k in sorted(run.decisions,
                                                             key=lambda k: (-round(run.decisions[k].similarity, 4), k))]
        repair.ungroup(run, report.decisions)
        if self.absorb:
            report.absorbed += repair.absorb(run)
        if self.rest_pass:
            report.decisions += rests.second_look(run)
        matched = {k[0] for k in run.outcomes}
        tried = {id(d.ref) for d in report.decisions if d.rest_of is not None}     # a candidate only on a rest
        report.unmatched_refs = [r for i, r in enumerate(run.refs) if i not in matched and id(r) not in tried]
        report.runtime_s = time.perf_counter() - t0
        return report
