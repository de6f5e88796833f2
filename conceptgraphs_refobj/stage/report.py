"""What the stage hands back: a `Decision` per (reference, map object) pair, the `RefineReport`
of a run, and the map-level record (`refobj`) built from them; `Pair`, one candidate pair as
the steps work on it."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..domain import Reference, SceneObject
from ..match import MatchResult


@dataclass(frozen=True)
class Pair:
    """One candidate pair as the stage works on it."""

    ref: Reference
    obj: SceneObject              # a map object, or a group's union (virtual index)
    same: set                     # objects of references with the same label (no collision between them)
    oversize: bool = False        # larger than the reference: judged on the claimed part (split)
    strict: bool = False          # no words for it: rule 7 of verify.py
    members: tuple[int, ...] = ()  # a group's map objects
    prior: str = "text"
    similarity: float = 0.0

    @property
    def own(self) -> tuple[int, ...]:
        """The map objects this pair's observation is made of."""
        return self.members or (self.obj.index,)

    @property
    def name(self) -> str:
        """Its observation as a reason names it (`observation_name`)."""
        return observation_name(self.own)


def observation_name(own) -> str:
    """How a reason names an observation: `17`, or a group's pieces `17+21` (as the summary
    does; a group's index is a virtual one no map object has)."""
    return "+".join(str(m) for m in own)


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
    rest_of: int | None = None         # a decision on the rest split off this object (stage/rests.py)
    _tree: cKDTree | None = field(default=None, repr=False, compare=False)

    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    @property
    def name(self) -> str:
        """Its observation as a reason names it (`observation_name`)."""
        return observation_name(self.members or (self.object_index,))

    def withdraw(self, reason: str) -> tuple:
        """An accepted placement taken back: its object stays as it was. Returns what the
        placement was, for `reinstate`."""
        was = (self.copy, self.points, self.colors, self.split, self.rest_index, self.reason)
        self.accepted, self.copy, self.points, self.colors, self.split, self.rest_index = \
            False, False, None, None, None, None
        self.reason = reason
        return was

    def reinstate(self, was: tuple) -> None:
        """A withdrawn placement accepted again as it was (`withdraw`'s return)."""
        self.accepted = True
        self.copy, self.points, self.colors, self.split, self.rest_index, self.reason = was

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
        if self.rest_of is not None:
            rec["rest_of"] = int(self.rest_of)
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
    # when the pairs were computed, for benchmarks (never in the record): the run's start and, per
    # pair task, (key, process id, start, end), wall-clock seconds (`time.time()`, shared by processes)
    started_at: float = 0.0
    pair_times: list[tuple[tuple[int, int], int, float, float]] = field(default_factory=list)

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
