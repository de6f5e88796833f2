"""Errors that name the file and the problem."""

from __future__ import annotations

from pathlib import Path


class RefobjError(Exception):
    """Base class of every error this package raises on bad input or config."""


class InputError(RefobjError):
    """A user-supplied file is missing, unreadable, unsafe or malformed."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        where = f"{self.path}: " if self.path is not None else ""
        super().__init__(f"{where}{problem}")


class UnsafeMapError(InputError):
    """A pickle asked for a type that a ConceptGraphs map never holds."""


class ConfigError(RefobjError):
    """The composed configuration cannot be used as it is."""


class EmbeddingSpaceError(RefobjError):
    """Two embeddings from different encoders were about to be compared."""
