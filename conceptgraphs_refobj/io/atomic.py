"""Atomic file writes: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import contextlib
import os
import secrets
import tempfile
from pathlib import Path

from ..errors import InputError


def _open_temp(path: Path) -> tuple[int, str]:
    """A new file beside `path` (a hidden random name), opened for writing. It takes an existing
    `path`'s permissions; otherwise open()'s 0666 less the umask, which the kernel applies (the
    umask is never changed, so another thread's files are not created under a cleared one)."""
    try:
        keep = path.stat().st_mode & 0o777
    except FileNotFoundError:
        keep = None
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
        except FileExistsError:
            continue
        if keep is not None:
            try:
                os.chmod(fd, keep)
            except BaseException:
                os.close(fd)
                os.unlink(tmp)
                raise
        return fd, str(tmp)
    raise FileExistsError(f"{path}: no free temporary name beside it")


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb"):
    """Open a temporary file beside `path`; on success fsync and rename it over `path`.

    On any exception the temporary file is removed and `path` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _open_temp(path)
    try:
        with os.fdopen(fd, mode) as fh:           # the descriptor is closed whatever fails below
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_writable(path: str | Path, key: str = "out") -> Path:
    """Refuse an output path that cannot be written, before any work is done: a directory, an
    existing file that is not a regular one (a device, a pipe), a missing folder or one that is a
    file, and a folder where no file can be created (read-only, or a virtual file system such as
    /proc), found by creating and removing a hidden probe file beside it."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, f"{key} is a directory; give a file name")
    if path.exists() and not path.is_file():
        raise InputError(path, f"{key} is not a regular file (a device, pipe or socket); give a file name")
    parent = path.parent
    if not parent.exists():
        raise InputError(path, f"{key}: the folder {parent} does not exist")
    if not parent.is_dir():
        raise InputError(path, f"{key}: {parent} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=parent)
    except OSError as exc:
        raise InputError(path, f"{key}: cannot create a file in {parent} ({exc.strerror or exc})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    return path
