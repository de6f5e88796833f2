"""`Run`: what one run of the stage knows, filled in step by step (candidates -> search ->
decide -> assign -> repair); every step reads the settings from `run.stage`."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..context import SceneContext
from ..domain import Reference, SceneObject
from ..match import MatchResult
from .report import Decision, Pair, RefineReport


@dataclass
class Run:
    stage: object                     # the RefineStage: matcher, strategy, verifier, scorer, settings
    objects: list[SceneObject]        # the map's objects, as given (never mutated)
    refs: list[Reference]
    voxel: float                      # placed references are resampled at it
    match: MatchResult
    context: SceneContext
    report: RefineReport
    jobs: dict[tuple[int, int], Pair] = field(default_factory=dict)           # (ref, object) -> pair
    outcomes: dict = field(default_factory=dict)                              # (ref, object) -> strategy.Outcome
    full: set = field(default_factory=set)          # pairs that got the full schedule (not just a first look)
    decisions: dict[tuple[int, int], Decision] = field(default_factory=dict)
    ranked: list = field(default_factory=list)      # plausible, unambiguous pairs for the assignment
    accepted: list[Decision] = field(default_factory=list)

    @property
    def verifier(self):
        return self.stage.verifier
