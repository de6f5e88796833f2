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
from ..vocab import is_mounted
from .report import Pair
from .state import Run

log = logging.getLogger("conceptgraphs_refobj.stage")


def search(run: Run, pool: "Pool | None" = None) -> None:
    """`run.outcomes` and `run.full` of the candidates, then of the reserve pairs whose
    reference no candidate explained. With `workers` > 1 one pool of processes serves the
    whole run (first look, full schedule, reserve): each worker receives the run's prepared
    data once, and keeps its reference features from one pair to the next. `pool`: one the
    runner started before the pairs were known (a number of workers given; the runner closes
    it); else one is started here when the run's size asks for it (`workers: auto`)."""
    import contextlib

    stage = run.stage
    payload = {"strategy": stage.strategy, "registrars": stage.registrars, "scorer": stage.scorer,
               "verifier": stage.verifier, "context": run.context, "seed": stage.seed, "jobs": run.jobs}
    with contextlib.ExitStack() as own:
        if pool is None:
            pool = own.enter_context(Pool(min(stage.pool_size(len(run.jobs)), max(len(run.jobs), 1))))
        pool.load(payload)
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
    run.report.pair_times = sorted(pool.pair_times, key=lambda t: t[2])


def _outcomes(stage, pool: "Pool", jobs: dict, keys: list) -> tuple[dict, set]:
    """Outcomes of `keys`: a first look at every pair, then, in the same task, the full
    schedule (resumed from the first look) for every pair `promising` keeps: which pairs get it
    does not depend on any pose, so no step waits for the whole first look, and the measure is
    computed where the pair is (a pool's workers, not this process before them). (outcomes,
    keys that got the full schedule)."""
    if stage.strategy.screens and stage.verifier.policy.first_look:
        done = pool.compute(keys, budget=1, desc="registering", progress=stage.progress, screen=True)
        full = {k for k, (_, whole) in done.items() if whole}
        log.info("first look at %d pair(s); the full schedule for %d", len(keys), len(full))
        return {k: out for k, (out, _) in done.items()}, full
    done = pool.compute(keys, budget=None, desc="registering", progress=stage.progress)
    return {k: out for k, (out, _) in done.items()}, set(keys)


def promising(scorer, verifier, pair: Pair) -> bool:
    """Whether a pair is worth the full schedule after the first look: all are but those no
    pose can make plausible, by a measure independent of any pose: the observation covers at
    most `coverage_bound` of the model, under half the minimum coverage (a fragment far too
    small a part of the model). A poor first pose never prunes a pair."""
    return coverage_bound(scorer, pair.ref.points, pair.obj.points) >= verifier.min_coverage * 0.5


def coverage_bound(scorer, reference: np.ndarray, observed: np.ndarray) -> float:
    """An upper bound on the coverage any pose can reach, from point counts alone: the
    observation's cells over the model's, both on a grid of the coverage distance, doubled
    (a cell of observation covers model points in its neighbours too)."""
    tol = scorer.threshold(reference, observed)
    cell = max(tol.coverage, 1e-3)
    n_obs = len(np.unique(np.floor(np.asarray(observed) / cell).astype(np.int64), axis=0))
    n_ref = len(np.unique(np.floor(scorer.model_sample(reference) / cell).astype(np.int64), axis=0))
    return float(min(1.0, 2.0 * n_obs / max(n_ref, 1)))


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; the machine's count elsewhere)."""
    import os

    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def threads_per_worker(workers: int) -> int:
    """Open3D's thread count for one of `workers` processes sharing this machine's cores."""
    return max(1, usable_cores() // max(1, int(workers)))


class Pool:
    """Where outcomes are computed: in this process, or in `workers` spawned processes started
    once per run (Open3D holds the GIL, so threads would not run in parallel, and fork is
    unsafe with OpenMP). `start` spawns the processes, which import what a registration
    needs while this process is still preparing the pairs; `load` hands them the run's data
    (`payload`: settings, context, every pair), pickled once to a private file that each
    worker reads before its first pair (not sent down the start pipe: a worker that dies
    starting up would leave the parent blocked writing a large payload to it); a task is the
    file's name, a pair's key, its budget and whether the whole schedule may follow. A pool
    whose worker dies (a script without the `__main__` guard, a worker killed) is given up,
    with a warning, and its pairs are computed here: outcomes are pure functions of (pair,
    seed), so the map is the same."""

    def __init__(self, workers: int):
        self.workers, self.executor, self.payload = int(workers), None, None
        self._dir = self._path = None
        self.pair_times: list[tuple] = []          # (key, process id, start, end) per task
        self._prepared: dict = {}                  # reference index -> the worker processes that ran one of its pairs

    def __enter__(self) -> "Pool":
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

    def start(self) -> "Pool":
        """Spawn the worker processes now (a pool of one process spawns nothing)."""
        import multiprocessing as mp
        import tempfile
        from concurrent.futures import ProcessPoolExecutor

        if self.workers > 1 and self.executor is None:
            self._dir = tempfile.TemporaryDirectory(prefix="refobj-pool-")
            self.executor = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                                initializer=_worker_init,
                                                initargs=(threads_per_worker(self.workers),))
            for _ in range(self.workers):            # a process is spawned per task waiting for one
                self.executor.submit(_worker_ready)
        return self

    def load(self, payload: dict) -> None:
        """The run's data, for this process and (once `compute` needs them) the workers."""
        self.payload, self._path, self._prepared = payload, None, {}

    def _payload_file(self) -> str:
        import pickle
        import uuid

        if self._path is None:
            self._path = f"{self._dir.name}/payload-{uuid.uuid4().hex}.pkl"
            with open(self._path, "wb") as f:
                pickle.dump(self.payload, f, protocol=pickle.HIGHEST_PROTOCOL)
        return self._path

    def compute(self, keys: list, budget, desc: str, progress: bool, screen: bool = False) -> dict:
        """(outcome, whether it got the whole schedule) per (ref_index, object_index): `budget`
        registrations (None: the whole schedule), then, with `screen`, the whole schedule
        resumed from that for each pair `promising` keeps."""
        if not keys:
            return {}
        if self.workers > 1 and len(keys) > 1:
            done = self._parallel(keys, budget, screen, progress, desc)
            if done is not None:
                return done
        iterator = keys
        if progress and len(keys) > 1:
            from tqdm import tqdm

            iterator = tqdm(keys, desc=desc, unit="pair", leave=False)
        done = {}
        for k in iterator:
            out, whole, times = _timed(self.payload, k, budget, screen)
            done[k] = (out, whole)
            self.pair_times.append((k, *times))
        return done

    def _parallel(self, keys: list, budget, screen: bool, progress: bool = False,
                  desc: str = "registering") -> dict | None:
        """Outcomes from the pool, or None when the pool broke (then one process computes them).

        A worker prepares a reference once (its features per voxel, KD-trees, normals, ICP
        clouds: a second or more for a large model) and keeps it for the rest of the run, so
        pairs are sent where their reference is already prepared, as far as the pool allows:
        one task per idle worker at a time, the largest pending pair of a reference that
        worker has prepared or that no worker has prepared or been sent (`_next_pair`),
        another's only when nothing else is left. The pool's queue is shared, so a task meant
        for one worker can reach another (two finish together; a worker still starting): then
        a reference is prepared twice, and only time is lost. Which worker prepared what is
        read from the results, never assumed. The order changes nothing else: an outcome is a
        pure function of (pair, seed)."""
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        jobs = self.payload["jobs"]
        # largest observations first, so the pool does not end on one long pair
        pending = sorted(keys, key=lambda k: (-len(jobs[k].obj.points), k))
        running: dict = {}
        done: dict = {}
        times: list = []
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(keys), desc=desc, unit="pair", leave=False)
        try:
            self.start()
            path = self._payload_file()

            def submit(pid) -> None:
                sent = {k[0] for k in running.values()}
                k = _next_pair(pending, self._prepared, sent, pid)
                pending.remove(k)
                running[self.executor.submit(_worker_pair, path, k, budget, screen)] = k

            for _ in range(min(self.workers, len(pending))):     # the workers are idle: one task each
                submit(None)
            while running:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in finished:
                    k = running.pop(f)
                    out, whole, t = f.result()
                    done[k] = (out, whole)
                    times.append((k, *t))
                    self._prepared.setdefault(k[0], set()).add(t[0])   # that process now holds the reference
                    if bar is not None:
                        bar.update(1)
                    if pending:
                        submit(t[0])                             # usually the idle one: it just finished
        except BrokenProcessPool as exc:
            log.warning(
                "a registration worker process died (%s); computing in this process instead (same map, "
                "slower). A script that runs the stage with workers > 1 must guard its entry point with "
                "`if __name__ == \"__main__\":` (Python's spawn start method imports the main module in "
                "every worker); else set workers=1", exc)
            self._close()
            self.workers = 1
            return None
        finally:
            if bar is not None:
                bar.close()
        self.pair_times += times                          # (`search` orders the run's by start)
        return {k: done[k] for k in keys}


def _next_pair(pending: list, prepared: dict, sent: set, pid) -> tuple[int, int]:
    """The pair an idle worker `pid` computes next, from `pending` (largest first): the first
    whose reference `pid` has prepared (`prepared`: reference -> the processes that ran one of
    its pairs) or no process has prepared or been sent (`sent`: the references of the tasks in
    flight); else (it would idle) the first. `pid` None: a worker not known yet (the first tasks
    of each `compute` call), which prepares nothing yet."""
    for k in pending:
        have = prepared.get(k[0])
        if (pid is not None and have and pid in have) or (not have and k[0] not in sent):
            return k
    return pending[0]


def _timed(w: dict, key: tuple[int, int], budget, screen: bool) -> tuple[Outcome, bool, tuple]:
    """`_screened`, and (process id, start, end) of the task, wall-clock seconds."""
    import os
    import time

    start = time.time()
    out, whole = _screened(w, key, budget, screen)
    return out, whole, (os.getpid(), start, time.time())


def _screened(w: dict, key: tuple[int, int], budget, screen: bool) -> tuple[Outcome, bool]:
    """A pair's outcome with `budget` registrations, then (`screen`, for a pair `promising`
    keeps) the whole schedule resumed from it: the same outcome as the two computed apart.
    (outcome, whether it got the whole schedule). One judge serves both (what it builds per
    pair, such as a split segment's graph, is built once)."""
    pair = w["jobs"][key]
    with digest_memo():
        judge = _judge(w, pair)
        out = _pair_outcome(w, key, pair, judge, budget)
        if budget is None:
            return out, True
        if screen and promising(w["scorer"], w["verifier"], pair):
            return _pair_outcome(w, key, pair, judge, None, out), True
        return out, False


def _judge(w: dict, pair: Pair):
    """The pair's judge: the acceptance rules bound to the pair. A reference of a mounted kind
    (`vocab.MOUNTED_CONCEPTS`: a sink) on an object the words name as that kind is not held to
    rule 3 (support); on any other object it is."""
    supported = pair.ref.supported and not (pair.prior == "words" and is_mounted(pair.ref.label))
    return w["verifier"].judge(w["scorer"], pair.ref.points, pair.obj.points, w["context"], pair.obj.index,
                               exempt=pair.same, supported=supported, up=pair.ref.up,
                               split=pair.oversize, strict=pair.strict, members=pair.members,
                               reserve=pair.prior == "reserve")


def _pair_outcome(w: dict, key: tuple[int, int], pair: Pair, judge, budget, resume: Outcome | None = None) -> Outcome:
    """One pair's outcome: the strategy under the pair's judge (`_screened` holds the digest memo)."""
    return w["strategy"].run(w["registrars"], pair.ref.points, pair.obj.points, judge, w["seed"], key,
                             budget=budget, resume=resume)


# -- worker processes (module level: the spawn context pickles them by qualified name) ----------
_WORKER: dict = {}


def _worker_init(threads: int = 1) -> None:
    """A worker's start: what every registration imports, before the run's data exists.
    `threads`: Open3D's own thread count in this worker (its normals and FPFH run in parallel
    whatever OMP_NUM_THREADS says): the cores shared out among the workers, so that two
    workers on two cores do not run four threads; the results are the same bit for bit."""
    import open3d as o3d

    from .. import registration, strategy, verify  # noqa: F401

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    o3d.utility.set_max_threads(int(threads))


def _worker_ready() -> None:
    """A task that does nothing: submitted at `Pool.start`, so the processes spawn then."""


def _worker_pair(path: str, key: tuple[int, int], budget, screen: bool) -> tuple[Outcome, bool, tuple]:
    import pickle

    if _WORKER.get("path") != path:        # the run's data, read once per worker (and per run)
        with open(path, "rb") as f:
            payload = pickle.load(f)
        _WORKER.clear()
        _WORKER.update(payload, path=path)
    return _timed(_WORKER, key, budget, screen)
