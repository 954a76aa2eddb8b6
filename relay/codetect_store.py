"""Append-only co-detection log that survives a kill at any moment.

File layout: an 8-byte magic ``RRCODET1``, then records, each::

    length   uint32 little-endian, bytes of payload (1 .. MAX_RECORD)
    crc32    uint32 little-endian, zlib.crc32 of payload
    payload  a msgpack-encoded relay.messages.CoDetection

Each record is written with one ``write`` on an ``O_APPEND`` descriptor, so a process killed
at any moment leaves complete records followed by at most one torn one. :meth:`open` (the
writer) scans the file, keeps every complete record and truncates a torn or corrupt tail;
:func:`read_records` (a reader beside a live writer, e.g. the graph service) stops at the
first incomplete record and changes nothing. ``fsync_every`` additionally forces records to
disk for power loss (a killed process loses nothing already written either way).
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

from relay import messages
from relay.messages import CoDetection

MAGIC = b"RRCODET1"
HEADER = struct.Struct("<II")
MAX_RECORD = 64 * 1024  # a CoDetection is ~100 bytes; anything longer is corruption

log = logging.getLogger("relay.codetect_store")


class StoreError(OSError):
    """A file that is not a co-detection log, or one that cannot be read or written."""


def _scan(data: bytes, path: Path) -> tuple[list[CoDetection], int]:
    """(records, end offset of the last complete record)."""
    if not data.startswith(MAGIC):
        if MAGIC.startswith(data):  # killed while writing the magic itself
            return [], 0
        raise StoreError(f"{path} is not a co-detection log (bad magic {data[:8]!r})")
    out: list[CoDetection] = []
    offset = len(MAGIC)
    while offset + HEADER.size <= len(data):
        length, crc = HEADER.unpack_from(data, offset)
        start = offset + HEADER.size
        if not 0 < length <= MAX_RECORD or start + length > len(data):
            break
        payload = data[start:start + length]
        if zlib.crc32(payload) != crc:
            break
        try:
            out.append(messages.decode(payload, CoDetection))
        except messages.DecodeError:
            break
        offset = start + length
    return out, offset


def read_records(path: str | os.PathLike[str]) -> list[CoDetection]:
    """Every complete record of a log (empty if the file does not exist); read-only."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise StoreError(f"cannot read co-detection log {p}: {exc}") from None
    return _scan(data, p)[0]


class CodetectStore:
    """The writer of one log; use :meth:`open`."""

    def __init__(self, path: Path, fd: int, records: list[CoDetection], dropped: int,
                 fsync_every: int) -> None:
        self.path = path
        self._fd = fd
        self.recovered = records  # complete records found on open
        self.dropped_bytes = dropped  # torn tail truncated on open
        self.appended = 0
        self.fsync_every = fsync_every

    @classmethod
    def open(cls, path: str | os.PathLike[str], fsync_every: int = 0) -> CodetectStore:
        """Open (creating) a log for appending, truncating a torn tail first."""
        p = Path(path)
        if fsync_every < 0:
            raise ValueError(f"fsync_every must be >= 0, got {fsync_every}")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(p, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"cannot open co-detection log {p}: {exc}") from None
        try:
            data = b""
            while chunk := os.read(fd, 1 << 20):
                data += chunk
            records, end = _scan(data, p)
            dropped = len(data) - end
            if end == 0:
                os.ftruncate(fd, 0)
                os.lseek(fd, 0, os.SEEK_SET)
                os.write(fd, MAGIC)
                os.fsync(fd)
            elif dropped:
                os.ftruncate(fd, end)
                os.fsync(fd)
            os.close(fd)
            fd = os.open(p, os.O_WRONLY | os.O_APPEND)
        except BaseException:
            os.close(fd)
            raise
        if dropped and end:
            log.warning("co-detection log %s: truncated a torn tail of %d bytes after %d "
                        "complete records", p, dropped, len(records))
        return cls(p, fd, records, dropped if end else 0, fsync_every)

    def append(self, record: CoDetection) -> None:
        payload = messages.encode(record)
        if len(payload) > MAX_RECORD:
            raise StoreError(f"record of {len(payload)} bytes exceeds {MAX_RECORD}")
        buf = HEADER.pack(len(payload), zlib.crc32(payload)) + payload
        written = os.write(self._fd, buf)
        if written != len(buf):  # a full disk: the partial record is cut on the next open
            raise StoreError(f"co-detection log {self.path}: short write ({written} of "
                             f"{len(buf)} bytes)")
        self.appended += 1
        if self.fsync_every and self.appended % self.fsync_every == 0:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> CodetectStore:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[CoDetection]:
        return iter(read_records(self.path))
