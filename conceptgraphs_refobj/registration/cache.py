"""On-disk cache of reference preprocessing (downsampled cloud, normals, features).

Entries are `.npz` files named by a SHA-256 over the reference's points (so editing the
model file, or sampling it differently, gives a new key), the computation's parameters
and a format version; a changed input or parameter simply misses. Writes are atomic, so
parallel workers and interrupted runs never leave a half-written entry; an unreadable
entry is recomputed and replaced.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write

log = logging.getLogger(__name__)

FORMAT = 1


def cache_key(points: np.ndarray, kind: str, params: dict) -> str:
    h = hashlib.sha256()
    arr = np.ascontiguousarray(points, dtype=np.float64)
    h.update(str(arr.shape).encode())
    h.update(arr.tobytes())
    h.update(json.dumps({"kind": kind, "format": FORMAT, **params}, sort_keys=True, default=str).encode())
    return h.hexdigest()[:32]


class DiskCache:
    """The store registrars and the scorer are handed (`config.build_store`): `.npz` entries
    under `root`. A registrar never builds one itself."""

    def __init__(self, root: str | Path):
        self.root = Path(root).expanduser()

    def __repr__(self) -> str:
        return f"DiskCache({str(self.root)!r})"

    def path(self, key: str, kind: str) -> Path:
        return self.root / f"{kind}-{key}.npz"

    def get(self, key: str, kind: str, required: tuple[str, ...] = ()) -> dict | None:
        p = self.path(key, kind)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
            missing = [k for k in required if k not in out]
            if missing:
                raise KeyError(f"arrays {missing} missing")
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            log.warning("cache entry %s unreadable (%s): recomputing", p, exc)
            return None
        return out

    def put(self, key: str, kind: str, arrays: dict) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        with atomic_write(self.path(key, kind), "wb") as fh:
            np.savez(fh, **arrays)


def cached(disk: "DiskCache | None", points: np.ndarray, kind: str, params: dict, compute,
           required: tuple[str, ...] = ()) -> dict:
    """`compute()` -> dict of arrays, memoised on disk when `disk` is given; an entry lacking one
    of the `required` arrays (or unreadable) is recomputed and replaced."""
    if disk is None:
        return compute()
    key = cache_key(points, kind, params)
    hit = disk.get(key, kind, required)
    if hit is not None:
        return hit
    arrays = compute()
    disk.put(key, kind, arrays)
    return arrays
