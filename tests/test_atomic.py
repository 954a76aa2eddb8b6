"""Atomic writes leave no temporary file behind, whenever they are interrupted."""

from __future__ import annotations

import os
import threading

import pytest

import relay.atomic as atomic


def test_write_replaces_the_file_whole(tmp_path):
    path = tmp_path / "state.json"
    atomic.write_atomic(path, b"one")
    atomic.write_atomic(path, b"two")
    assert path.read_bytes() == b"two" and os.listdir(tmp_path) == ["state.json"]


def test_an_interrupt_just_after_the_temp_file_is_created_removes_it(tmp_path, monkeypatch):
    """Ctrl-C (or a worker's SIGTERM) lands between creating the temp file and the code
    that would remove it: the file must still be known and removed."""
    path = tmp_path / "spins_000.npz"
    path.write_bytes(b"before")
    real_open = os.open

    def open_then_interrupt(name, flags, mode=0o777, **kw):
        fd = real_open(name, flags, mode, **kw)
        if str(name).endswith(".tmp"):
            os.close(fd)
            raise KeyboardInterrupt
        return fd

    monkeypatch.setattr(atomic.os, "open", open_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        atomic.write_atomic(path, b"after")
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["spins_000.npz"] and path.read_bytes() == b"before"


def test_remove_unfinished_takes_the_temp_file_of_a_write_still_in_progress(tmp_path,
                                                                           monkeypatch):
    """A process that must exit now (an orphaned install worker past its grace) removes
    what a write cut by the exit would leave; the target keeps its content."""
    path = tmp_path / "walk_003.npz"
    path.write_bytes(b"before")
    in_fsync, release = threading.Event(), threading.Event()
    real_fsync = os.fsync

    def slow_fsync(fd):
        in_fsync.set()
        assert release.wait(10)
        real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", slow_fsync)
    errors: list[BaseException] = []

    def write():
        try:
            atomic.write_atomic(path, b"after")
        except BaseException as exc:  # the rename finds its temp file gone
            errors.append(exc)

    writer = threading.Thread(target=write)
    writer.start()
    try:
        assert in_fsync.wait(10)
        assert len(list(tmp_path.glob(".walk_003.npz.*.tmp"))) == 1
        assert atomic.remove_unfinished() == 1
        assert os.listdir(tmp_path) == ["walk_003.npz"]
    finally:
        release.set()
        writer.join(10)
    assert path.read_bytes() == b"before"
    assert len(errors) == 1 and isinstance(errors[0], FileNotFoundError)
    assert atomic.remove_unfinished() == 0  # nothing left in progress


def test_a_temp_file_by_the_same_name_is_not_removed(tmp_path, monkeypatch):
    """The temp name (pid and 32 random bits) taken by a file this write did not make:
    a clear error, and that file and the target stay as they were."""
    path = tmp_path / "graph.json"
    path.write_bytes(b"before")
    monkeypatch.setattr(atomic.secrets, "token_hex", lambda _n: "cafe0001")
    other = tmp_path / f".graph.json.{os.getpid()}.cafe0001.tmp"
    other.write_bytes(b"someone else's")
    with pytest.raises(FileExistsError):
        atomic.write_atomic(path, b"after")
    assert other.read_bytes() == b"someone else's" and path.read_bytes() == b"before"
    assert atomic.remove_unfinished() == 0 and other.exists()
