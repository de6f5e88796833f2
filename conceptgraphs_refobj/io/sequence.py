"""A posed RGB-D sequence in either layout we read: Replica (`traj.txt`, `results/`) or
Redwood / Open3D (`trajectory.log`, `color/`, `depth/`)."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError


def load_sequence(root: str | Path):
    """The sequence at `root` (`io.replica.ReplicaSequence`); InputError naming what is missing."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "dataset folder does not exist")
    if (root / "traj.txt").exists():
        from .replica import load_replica_sequence

        return load_replica_sequence(root)
    if (root / "trajectory.log").exists():
        from .redwood import load_redwood_sequence

        return load_redwood_sequence(root)
    raise InputError(root, "not a posed RGB-D sequence: neither traj.txt (Replica layout) nor "
                           "trajectory.log (Redwood layout) is there")
