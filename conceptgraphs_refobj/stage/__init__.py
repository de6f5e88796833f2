"""The refine stage, one module per step in the order the data flows (runner.py lists them):
candidates -> search -> decide -> assign -> repair -> report."""

from .assign import copies_against_best, poor_copy
from .candidates import group_object as _group_object
from .report import Decision, Pair, RefineReport
from .runner import RefineStage
from .search import coverage_bound

__all__ = ["RefineStage", "Decision", "RefineReport", "Pair", "coverage_bound", "copies_against_best", "poor_copy",
           "_group_object"]
