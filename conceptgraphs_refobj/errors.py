"""Errors that name the file and the problem."""

from __future__ import annotations

from pathlib import Path


def one_line(text: str) -> str:
    """Messages are one line (a parser's multi-line report folded), so a CLI prints one line."""
    return " ".join(str(text).split())


class RefobjError(Exception):
    """Base class of every error this package raises on bad input or config; its message is
    always one line."""

    def __init__(self, *args):
        super().__init__(*(one_line(a) if isinstance(a, str) else a for a in args))


class InputError(RefobjError):
    """A user-supplied file is missing, unreadable, unsafe or malformed."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = one_line(problem)
        where = f"{self.path}: " if self.path is not None else ""
        super().__init__(f"{where}{self.problem}")


class UnsafeMapError(InputError):
    """A pickle asked for a type that a ConceptGraphs map never holds."""


class ConfigError(RefobjError):
    """The composed configuration cannot be used as it is."""


class EmbeddingSpaceError(RefobjError):
    """Two embeddings from different encoders were about to be compared."""
