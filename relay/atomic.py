"""Crash-safe file writes: learned state is replaced whole or not at all."""

from __future__ import annotations

import os
import secrets
import threading
from pathlib import Path

# Temporary files of the writes in progress in this process: a process that must exit
# abruptly (an orphaned install worker past its grace) removes them first.
_unfinished: set[Path] = set()
_unfinished_lock = threading.Lock()


def write_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to a temp file beside ``path``, fsync it, then rename it over ``path``.

    A process killed mid-write leaves the previous file intact (and, killed with SIGKILL,
    at most a stray ``.<name>.*.tmp`` beside it, never a truncated ``path``); an
    exception or interrupt at any point, the temp file's creation included, removes it.
    """
    path = Path(path)
    # The name is chosen before the file exists (not by mkstemp, which returns it only
    # after creating it): an interrupt between the two would leave a file nobody knows.
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    ours = True  # a file at tmp is this write's to remove
    with _unfinished_lock:
        _unfinished.add(tmp)
    try:
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            # Not ours (a dead process's with this pid and 32 random bits): leave it be.
            ours = False
            raise
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if ours:
            tmp.unlink(missing_ok=True)
        raise
    finally:
        with _unfinished_lock:
            _unfinished.discard(tmp)
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def remove_unfinished() -> int:
    """Remove the temp files of this process's writes still in progress (their targets
    keep their previous content); for a process about to ``os._exit`` while another
    thread may be writing. Returns how many were removed."""
    with _unfinished_lock:
        pending = list(_unfinished)
    removed = 0
    for tmp in pending:
        try:
            tmp.unlink()
            removed += 1
        except FileNotFoundError:
            pass  # the write finished (renamed) or never created it
    return removed
