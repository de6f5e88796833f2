"""Step 2, search: a `strategy.Outcome` per pair. A first look (one registration) at every
candidate pair and, in the same task, the full attempt schedule resumed from it for every pair
`coverage_bound` does not prune (a measure no pose changes), then the reserve for references
nothing explained. Outcomes are pure functions of (pair, seed), so `workers` processes
compute them in any order and the map does not change."""

from __future__ import annotations

import logging

import numpy as np

from ..geometry import digest_memo
from ..strategy import Outcome
from .report import Pair
from .state import Run

log = logging.getLogger("conceptgraphs_refobj.stage")


def search(run: Run) -> None:
    """`run.outcomes` and `run.full` of the candidates, then of the reserve pairs whose
    reference no candidate explained. With `workers` > 1 one pool of processes serves the
    whole run (first look, full schedule, reserve): each worker receives the run's prepared
    data once, and keeps its reference features from one pair to the next."""
    stage = run.stage
    payload = {"strategy": stage.strategy, "registrars": stage.registrars, "scorer": stage.scorer,
               "verifier": stage.verifier, "context": run.context, "seed": stage.seed, "jobs": run.jobs}
    with _Pool(stage.pool_size(len(run.jobs)), payload, len(run.jobs)) as pool:
        main_keys = sorted((c.ref_index, c.object_index) for c in run.match.candidates)
        outcomes, full = _outcomes(stage, pool, run.jobs, main_keys)
        # the reserve: objects the words name otherwise, for references nothing above explains
        explained = {k[0] for k, out in outcomes.items() if out.accepted}
        reserve_keys = sorted((c.ref_index, c.object_index) for c in run.match.reserve
                              if c.ref_index not in explained)
        if reserve_keys:
            log.info("reserve: %d pair(s) for %d reference(s) no candidate explained", len(reserve_keys),
                     len({k[0] for k in reserve_keys}))
            more, more_full = _outcomes(stage, pool, run.jobs, reserve_keys)
            outcomes.update(more)
            full |= more_full
    run.outcomes, run.full = outcomes, full
    run.report.full_pairs = len(full)


def _outcomes(stage, pool: "_Pool", jobs: dict, keys: list) -> tuple[dict, set]:
    """Outcomes of `keys`: a first look at every pair, the full schedule (resumed from the
    first look) for every pair `_promising` keeps, pair by pair: which pairs get it does not
    depend on any pose, so no step waits for the whole first look (a pool's workers never
    idle between the two). (outcomes, keys that got the full schedule)."""
    if stage.strategy.screens and stage.verifier.policy.first_look:
        full_keys = _promising(stage, keys, jobs)
        log.info("first look at %d pair(s); the full schedule for %d", len(keys), len(full_keys))
        return pool.compute(keys, budget=1, desc="registering", progress=stage.progress,
                            then_full=set(full_keys)), set(full_keys)
    return pool.compute(keys, budget=None, desc="registering", progress=stage.progress), set(keys)


def _promising(stage, keys: list, jobs: dict) -> list:
    """Pairs worth the full schedule after the first look: all but those no pose can make
    plausible, by a measure independent of any pose: the observation covers at most
    `coverage_bound` of the model, under half the minimum coverage (a fragment far too small a
    part of the model). A poor first pose never prunes a pair."""
    keep = []
    for key in keys:
        pair = jobs[key]
        if coverage_bound(stage.scorer, pair.ref.points, pair.obj.points) < stage.verifier.min_coverage * 0.5:
            continue
        keep.append(key)
    return sorted(keep)


def coverage_bound(scorer, reference: np.ndarray, observed: np.ndarray) -> float:
    """An upper bound on the coverage any pose can reach, from point counts alone: the
    observation's cells over the model's, both on a grid of the coverage distance, doubled
    (a cell of observation covers model points in its neighbours too)."""
    tol = scorer.threshold(reference, observed)
    cell = max(tol.coverage, 1e-3)
    n_obs = len(np.unique(np.floor(np.asarray(observed) / cell).astype(np.int64), axis=0))
    n_ref = len(np.unique(np.floor(scorer.model_sample(reference) / cell).astype(np.int64), axis=0))
    return float(min(1.0, 2.0 * n_obs / max(n_ref, 1)))


class _Pool:
    """Where outcomes are computed: in this process, or in `workers` spawned processes started
    once per run (Open3D holds the GIL, so threads would not run in parallel, and fork is
    unsafe with OpenMP). The run's data (`payload`: settings, context, every pair) is pickled
    once to a private file that each worker reads at its start (not sent down the start pipe:
    a worker that dies starting up would leave the parent blocked writing a large payload to
    it); a task is a pair's key, its budget and whether the whole schedule follows. A pool
    whose worker dies (a script without the `__main__` guard, a worker killed) is given up,
    with a warning, and its pairs are computed here: outcomes are pure functions of (pair,
    seed), so the map is the same."""

    def __init__(self, workers: int, payload: dict, n_pairs: int):
        self.payload, self.workers, self.executor = payload, min(int(workers), max(n_pairs, 1)), None
        self._dir = None

    def __enter__(self) -> "_Pool":
        return self

    def __exit__(self, *exc) -> None:
        self._close()

    def _close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(wait=True, cancel_futures=True)
            self.executor = None
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None

    def compute(self, keys: list, budget, desc: str, progress: bool, then_full: set | None = None) -> dict:
        """Outcome per (ref_index, object_index): `budget` registrations (None: the whole
        schedule), then, for the keys in `then_full`, the whole schedule resumed from that."""
        if not keys:
            return {}
        then_full = then_full or set()
        if self.workers > 1 and len(keys) > 1:
            done = self._parallel(keys, budget, then_full)
            if done is not None:
                return done
        iterator = keys
        if progress and len(keys) > 1:
            from tqdm import tqdm

            iterator = tqdm(keys, desc=desc, unit="pair", leave=False)
        return {k: _screened(self.payload, k, budget, k in then_full) for k in iterator}

    def _start(self) -> None:
        import multiprocessing as mp
        import pickle
        import tempfile
        from concurrent.futures import ProcessPoolExecutor

        self._dir = tempfile.TemporaryDirectory(prefix="refobj-pool-")
        path = f"{self._dir.name}/payload.pkl"
        with open(path, "wb") as f:
            pickle.dump(self.payload, f, protocol=pickle.HIGHEST_PROTOCOL)
        self.executor = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                            initializer=_worker_init, initargs=(path,))

    def _parallel(self, keys: list, budget, then_full: set) -> dict | None:
        """Outcomes from the pool, or None when the pool broke (then one process computes them)."""
        from concurrent.futures.process import BrokenProcessPool

        jobs = self.payload["jobs"]
        # biggest observations first, so the pool does not end on one long pair
        order = sorted(keys, key=lambda k: -len(jobs[k].obj.points))
        try:
            if self.executor is None:
                self._start()
            results = list(self.executor.map(_worker_pair, order, [budget] * len(order),
                                             [k in then_full for k in order], chunksize=1))
        except BrokenProcessPool as exc:
            log.warning(
                "a registration worker process died (%s); computing in this process instead (same map, "
                "slower). A script that runs the stage with workers > 1 must guard its entry point with "
                "`if __name__ == \"__main__\":` (Python's spawn start method imports the main module in "
                "every worker); else set workers=1", exc)
            self._close()
            self.workers = 1
            return None
        return dict(zip(order, results))


def _screened(w: dict, key: tuple[int, int], budget, full: bool) -> Outcome:
    """A pair's outcome with `budget` registrations, then (`full`) the whole schedule resumed
    from it: the same outcome as the two computed apart. One judge serves both (what it
    builds per pair, such as a split segment's graph, is built once)."""
    pair = w["jobs"][key]
    with digest_memo():
        judge = _judge(w, pair)
        out = _pair_outcome(w, key, pair, judge, budget)
        return _pair_outcome(w, key, pair, judge, None, out) if full and budget is not None else out


def _judge(w: dict, pair: Pair):
    """The pair's judge: the acceptance rules bound to the pair."""
    return w["verifier"].judge(w["scorer"], pair.ref.points, pair.obj.points, w["context"], pair.obj.index,
                               exempt=pair.same, supported=pair.ref.supported, up=pair.ref.up,
                               split=pair.oversize, strict=pair.strict, members=pair.members,
                               reserve=pair.prior == "reserve")


def _pair_outcome(w: dict, key: tuple[int, int], pair: Pair, judge, budget, resume: Outcome | None = None) -> Outcome:
    """One pair's outcome: the strategy under the pair's judge (`_screened` holds the digest memo)."""
    return w["strategy"].run(w["registrars"], pair.ref.points, pair.obj.points, judge, w["seed"], key,
                             budget=budget, resume=resume)


# -- worker processes (module level: the spawn context pickles them by qualified name) ----------
_WORKER: dict = {}


def _worker_init(path: str) -> None:
    import pickle

    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    with open(path, "rb") as f:
        payload = pickle.load(f)
    _WORKER.clear()
    _WORKER.update(payload)


def _worker_pair(key: tuple[int, int], budget, full: bool) -> Outcome:
    return _screened(_WORKER, key, budget, full)
