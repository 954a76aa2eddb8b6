"""Fakes for the driver tests: a Kobuki on a pseudo-terminal, a fake clock, fake captures."""

from __future__ import annotations

import os
import select
import struct
import threading
import tty
from collections.abc import Iterator

import numpy as np
import pytest


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else set()


@pytest.fixture(autouse=True)
def _no_leaked_threads_or_fds() -> Iterator[None]:
    """Every driver test must join the threads and close the fds it started."""
    threads = set(threading.enumerate())
    fds = _open_fds()
    yield
    leaked = [t.name for t in threading.enumerate() if t not in threads and t.is_alive()]
    assert not leaked, f"threads left running: {leaked}"
    assert _open_fds() <= fds, f"fds left open: {sorted(_open_fds() - fds)}"


class FakeKobuki:
    """The robot end of a pty: strictly checks every command packet the driver writes.

    Its parser is written from the protocol spec independently of ``edge.drivers.kobuki``,
    so a framing bug in the driver cannot be hidden by the same bug in the checker. Every
    byte must belong to a well-formed base-control packet; anything else lands in ``errors``.
    """

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.commands: list[tuple[int, int]] = []  # (speed mm/s, radius mm)
        self.errors: list[str] = []
        self._buf = bytearray()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-kobuki", daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def wait_for_commands(self, n: int, timeout_s: float = 5.0) -> list[tuple[int, int]]:
        with self._cond:
            ok = self._cond.wait_for(lambda: len(self.commands) >= n or self.errors, timeout_s)
            assert ok, f"fake Kobuki got {len(self.commands)} commands, wanted {n}"
            assert not self.errors, self.errors
            return list(self.commands)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        assert not self._thread.is_alive()
        os.close(self.master)
        os.close(self.slave)

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.02)
            if not ready:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            with self._cond:
                self._buf += data
                self._check()
                self._cond.notify_all()

    def _check(self) -> None:
        buf = self._buf
        while len(buf) >= 3:
            if buf[0] != 0xAA or buf[1] != 0x55:
                self.errors.append(f"bad header {bytes(buf[:2]).hex()}")
                buf.clear()
                return
            length = buf[2]
            if len(buf) < length + 4:
                return
            packet = bytes(buf[: length + 4])
            del buf[: length + 4]
            cs = 0
            for b in packet[2:-1]:
                cs ^= b
            if cs != packet[-1]:
                self.errors.append(f"bad checksum in {packet.hex()}")
            elif length != 6 or packet[3] != 0x01 or packet[4] != 0x04:
                self.errors.append(f"not a base-control packet: {packet.hex()}")
            else:
                self.commands.append(struct.unpack("<hh", packet[5:9]))


@pytest.fixture
def fake_kobuki() -> Iterator[FakeKobuki]:
    fake = FakeKobuki()
    try:
        yield fake
    finally:
        fake.close()


class FakeClock:
    """Monotonic seconds, wall-clock ns and sleep on one simulated timeline."""

    def __init__(self, start_s: float = 1000.0) -> None:
        self.t = start_s
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.t

    def time_ns(self) -> int:
        return round(self.t * 1e9)

    def sleep(self, dt: float) -> None:
        assert dt >= 0
        self.sleeps.append(dt)
        self.t += dt

    def advance(self, dt: float) -> None:
        self.t += dt


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


class FakeCapture:
    """A capture whose frames carry their index in pixel (0, 0); reads cost frame time.

    ``fail_after``: reads after that many frames fail. ``clock``/``fps``: each read advances
    the fake clock by one frame period, as a live camera's blocking read does.
    """

    def __init__(
        self,
        opened: bool = True,
        fail_after: int | None = None,
        clock: FakeClock | None = None,
        fps: float = 30.0,
    ) -> None:
        self.opened = opened
        self.fail_after = fail_after
        self.clock = clock
        self.fps = fps
        self.count = 0
        self.released = False

    def isOpened(self) -> bool:
        return self.opened and not self.released

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.clock is not None:
            self.clock.advance(1.0 / self.fps)
        if self.released or (self.fail_after is not None and self.count >= self.fail_after):
            return False, None
        frame = np.zeros((4, 6, 3), np.uint8)
        frame[0, 0, 0] = self.count % 256
        self.count += 1
        return True, frame

    def release(self) -> None:
        self.released = True


@pytest.fixture
def fake_capture() -> type[FakeCapture]:
    return FakeCapture
