"""RefineStage: the in-memory orchestrator that the CLI driver and the host pipeline both call.

match (semantic + size) -> registration attempts (strategy) -> verification
(fitness, coverage, collisions with other objects, duplicates) -> placements.

The stage never mutates its inputs: it returns a `RefineReport` holding every
accepted placement (with the resampled, placed reference cloud) and every
rejection with its reason. Applying the report to a map is the caller's job
(`io.mapfile.apply_report` for saved maps).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .geometry import transform_points, voxel_downsample
from .io.mapfile import SceneObject
from .io.references import Reference, ReferenceLibrary
from .match import Matcher, MatchResult
from .registration.base import Scorer
from .strategy import Outcome, Strategy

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
    registrar: str | None = None
    voxel_size: float | None = None
    attempts: int = 0
    runtime_s: float = 0.0
    points: np.ndarray | None = None   # placed reference, resampled at the map's voxel
    colors: np.ndarray | None = None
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
            "similarity": float(self.similarity),
            "description": self.ref.description,
            "affordances": list(self.ref.affordances),
        }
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
        return {"version": 1, "match_rule": self.rule,
                "placements": [d.record() for d in self.placements],
                "rejected": [d.record() for d in self.rejected]}


class RefineStage:
    def __init__(self, embedder, matcher: Matcher, registrars: list, strategy: Strategy,
                 scorer: Scorer, seed: int = 0, collision_max: float = 0.2,
                 duplicate_max: float = 0.5, output_voxel_size: float | None = None,
                 progress: bool = True, workers: int = 1):
        if not registrars:
            raise ValueError("RefineStage needs at least one registrar")
        if int(workers) < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self._outcomes: dict = {}
        self._extents: dict[str, float] = {}   # largest extent per reference (points digest)
        self.embedder = embedder
        self.matcher = matcher
        self.registrars = list(registrars)
        self.strategy = strategy
        self.scorer = scorer
        self.seed = int(seed)
        self.collision_max = float(collision_max)
        self.duplicate_max = float(duplicate_max)
        self.output_voxel_size = output_voxel_size
        self.progress = progress

    # ------------------------------------------------------------------------------
    def run(self, objects: list[SceneObject], library: ReferenceLibrary | list[Reference],
            map_voxel: float = 0.01) -> RefineReport:
        t0 = time.perf_counter()
        refs = list(library)
        voxel = float(self.output_voxel_size or map_voxel)
        match = self.matcher.match(objects, refs, self.embedder)
        report = RefineReport(rule=match.rule, match=match,
                              skipped_objects=[(o.index, o.skip_reason) for o in objects if not o.usable])
        labels = [r.label.strip().lower() for r in refs]
        same_label_objects: dict[str, set[int]] = {}
        for c in match.candidates:
            same_label_objects.setdefault(labels[c.ref_index], set()).add(c.object_index)
        owners, tree = self._scene_index(objects)
        pairs = sorted(match.candidates, key=lambda c: (-c.similarity, c.ref_index, c.object_index))
        placed_by_object: dict[int, Decision] = {}
        # registration outcomes are pure functions of (pair, seed): with workers they are all
        # computed up front in parallel, then every decision is taken in the same order as
        # with one worker, so the map does not depend on the worker count
        self._outcomes = self._parallel_outcomes(pairs, refs, objects) if self.workers > 1 and len(pairs) > 1 else {}
        iterator = pairs
        if self.progress and pairs:
            from tqdm import tqdm

            iterator = tqdm(pairs, desc="registering", unit="pair", leave=False)
        for cand in iterator:
            ref, obj = refs[cand.ref_index], objects[cand.object_index]
            if cand.object_index in placed_by_object:
                holder = placed_by_object[cand.object_index].ref.id
                report.decisions.append(Decision(obj.index, obj.object_id, ref, cand.similarity, False,
                                                 reason=f"object already holds reference '{holder}'"))
                continue
            decision = self._register_pair(cand, ref, obj, voxel, owners, tree,
                                           same_label_objects.get(labels[cand.ref_index], set()),
                                           report.placements)
            report.decisions.append(decision)
            if decision.accepted:
                placed_by_object[cand.object_index] = decision
        matched = {c.ref_index for c in match.candidates}
        report.unmatched_refs = [r for i, r in enumerate(refs) if i not in matched]
        report.runtime_s = time.perf_counter() - t0
        return report

    def _parallel_outcomes(self, pairs, refs, objects) -> dict:
        """Outcome per (ref_index, object_index), from `workers` processes (spawned: Open3D
        holds the GIL, so threads would not run in parallel, and fork is unsafe with OpenMP)."""
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ref_ids = sorted({c.ref_index for c in pairs})
        obj_ids = sorted({c.object_index for c in pairs})
        payload = {"registrars": self.registrars, "strategy": self.strategy, "scorer": self.scorer,
                   "seed": self.seed, "refs": {i: refs[i].points for i in ref_ids},
                   "objects": {j: objects[j].points for j in obj_ids},
                   "extents": {i: self._extent(refs[i]) for i in ref_ids}}
        # biggest observations first, so the pool does not end on one long pair
        order = sorted(pairs, key=lambda c: -len(objects[c.object_index].points))
        keys = [(c.ref_index, c.object_index) for c in order]
        from concurrent.futures.process import BrokenProcessPool

        try:
            with ProcessPoolExecutor(max_workers=min(self.workers, len(keys)), mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init, initargs=(payload,)) as pool:
                results = list(pool.map(_worker_pair, keys, chunksize=1))
        except BrokenProcessPool as exc:
            raise RuntimeError(
                f"a registration worker process died ({exc}); with workers > 1 a script that runs the stage "
                "must guard its entry point with `if __name__ == \"__main__\":` (Python's spawn start method "
                "imports the main module in every worker), or use workers=1") from exc
        return dict(zip(keys, results))

    def _extent(self, ref: Reference) -> float:
        from .geometry import pca_extents, points_digest

        key = points_digest(ref.points)
        if key not in self._extents:
            self._extents[key] = float(pca_extents(ref.points)[0])
        return self._extents[key]

    # ------------------------------------------------------------------------------
    @staticmethod
    def _scene_index(objects):
        """KD-tree over the points of every solid object; background (floor, walls) is exempt:
        a model standing on the floor touches it without colliding."""
        solid = [o for o in objects if o.usable and len(o.points) and not o.is_background]
        if not solid:
            return np.zeros(0, int), None
        pts = [o.points for o in solid]
        owners = np.concatenate([np.full(len(o.points), o.index) for o in solid])
        return owners, cKDTree(np.concatenate(pts))

    def _register_pair(self, cand, ref: Reference, obj: SceneObject, voxel, owners, tree,
                       same_label: set[int], accepted: list[Decision]) -> Decision:
        t0 = time.perf_counter()
        thr = self.scorer.threshold(obj.points, ref.points)
        outcome = self._outcomes.get((cand.ref_index, cand.object_index))
        if outcome is None:
            outcome = self.strategy.run(self.registrars, ref.points, obj.points, self.scorer,
                                        self.seed, (cand.ref_index, cand.object_index), threshold=thr,
                                        extent=self._extent(ref))
        best = outcome.chosen
        d = Decision(obj.index, obj.object_id, ref, cand.similarity, False, attempts=len(outcome.attempts))
        if best is None:
            d.reason = "no registration attempt was made"
            d.runtime_s = time.perf_counter() - t0
            return d
        d.T_map_ref = best.result.transformation
        d.fitness, d.inlier_rmse, d.coverage = best.score.fitness, best.score.inlier_rmse, best.score.coverage
        d.registrar, d.voxel_size = best.registrar, best.voxel_size
        if not outcome.accepted:
            d.reason = f"no attempt passed: best {best.reason}"
            d.runtime_s = time.perf_counter() - t0
            return d
        placed_full = transform_points(d.T_map_ref, ref.points)
        points, colors = voxel_downsample(placed_full, voxel, ref.colors)
        why = self._verify(points, obj, owners, tree, same_label, accepted, thr[0])
        if why:
            d.reason = why
        else:
            d.accepted = True
            d.points = points
            d.colors = colors if colors is not None else self._transfer_colors(points, obj)
        d.runtime_s = time.perf_counter() - t0
        return d

    def _verify(self, placed, obj, owners, tree, same_label, accepted, thr) -> str:
        if tree is not None and len(placed):
            k = min(8, len(owners))
            dist, idx = tree.query(placed, k=k, distance_upper_bound=thr)
            dist, idx = dist.reshape(len(placed), k), idx.reshape(len(placed), k)
            valid = np.isfinite(dist)
            own = owners[np.where(valid, idx, 0)]
            exclude = np.array(sorted(set(same_label) | {obj.index}))
            foreign = valid & ~np.isin(own, exclude)
            frac = float(foreign.any(axis=1).mean())
            if frac > self.collision_max:
                return (f"placed model collides with other map objects ({frac:.0%} of its points, "
                        f"> {self.collision_max:.0%})")
        for other in accepted:
            d, _ = other.tree().query(placed, k=1, distance_upper_bound=thr)
            frac = float(np.isfinite(d).mean())
            if frac > self.duplicate_max:
                return (f"duplicates the placement of '{other.ref.id}' on object {other.object_index} "
                        f"({frac:.0%} overlap)")
        return ""

    @staticmethod
    def _transfer_colors(points, obj: SceneObject) -> np.ndarray:
        if obj.colors is None or len(obj.colors) == 0:
            return np.full((len(points), 3), 0.5)
        _, idx = cKDTree(obj.points).query(points, k=1)
        return obj.colors[idx]


# -- worker processes ------------------------------------------------------------------------
_WORKER: dict = {}


def _worker_init(payload: dict) -> None:
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    _WORKER.clear()
    _WORKER.update(payload)


def _worker_pair(key: tuple[int, int]) -> Outcome:
    w = _WORKER
    ref, obs = w["refs"][key[0]], w["objects"][key[1]]
    thr = w["scorer"].threshold(obs, ref)
    return w["strategy"].run(w["registrars"], ref, obs, w["scorer"], w["seed"], key, threshold=thr,
                             extent=w["extents"][key[0]])
