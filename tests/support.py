"""Test helpers: Zenoh routers on free loopback ports, waiting on conditions, child processes.

Every session opened here has multicast scouting off and connects only to the test's own
router, so parallel test runs (or other software on the host) never see each other.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from relay.bus import free_loopback_endpoint

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    return int(free_loopback_endpoint().rsplit(":", 1)[1])


class Router:
    """An in-process Zenoh router on a free loopback port."""

    def __init__(self) -> None:
        import zenoh

        for _attempt in range(5):
            self.endpoint = f"tcp/127.0.0.1:{free_port()}"
            conf = zenoh.Config()
            conf.insert_json5("mode", '"router"')
            conf.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
            conf.insert_json5("scouting/multicast/enabled", "false")
            try:
                self.session = zenoh.open(conf)
                return
            except zenoh.ZError:  # the port was taken between probe and bind; try another
                continue
        raise RuntimeError("could not start a test router")

    def close(self) -> None:
        self.session.close()


def eventually(probe: Callable[[], object], timeout: float = 10.0, interval: float = 0.2):
    """Call ``probe`` until it returns something truthy or ``timeout`` passes; return the last.

    For conditions that can only be asked, not awaited (a liveliness query answered by the
    router, say): each call is a bounded query of its own.
    """
    import time

    deadline = time.monotonic() + timeout
    while True:
        value = probe()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(interval)


class Signal:
    """A condition a test waits on: callbacks call ``update()``, the test ``wait(pred)``s."""

    def __init__(self) -> None:
        self._cond = threading.Condition()

    def update(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def wait(self, predicate: Callable[[], bool], timeout: float = 10.0) -> bool:
        with self._cond:
            return self._cond.wait_for(predicate, timeout)


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Children:
    """Child processes a test starts; their output is read in the background (so a test can
    wait for a line with a timeout), and all are killed and reaped at teardown."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []
        self._lines: dict[int, list[str]] = {}
        self._changed = threading.Condition()

    def relay(self, *args: str, **kwargs) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # Ctrl-C as from a terminal: a test run started in the background (`cmd &` in a
        # script) hands its children SIGINT ignored, and Python then keeps ignoring it.
        kwargs.setdefault("preexec_fn", _default_sigint)
        proc = subprocess.Popen([sys.executable, "-m", "relay", *args], cwd=REPO, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                **kwargs)
        self.procs.append(proc)
        self._lines[proc.pid] = []
        threading.Thread(target=self._pump, args=(proc,), daemon=True).start()
        return proc

    def _pump(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            with self._changed:
                self._lines[proc.pid].append(line)
                self._changed.notify_all()

    def wait_for(self, proc: subprocess.Popen, text: str, timeout: float = 30.0) -> bool:
        """Block until a line of ``proc``'s output contains ``text``."""
        with self._changed:
            return self._changed.wait_for(
                lambda: any(text in line for line in self._lines[proc.pid]), timeout)

    def output(self, proc: subprocess.Popen, timeout: float = 60.0) -> str:
        """Everything ``proc`` printed, once it has exited (killed after ``timeout``)."""
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        with self._changed:
            return "".join(self._lines[proc.pid])

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            if proc.stdout:
                proc.stdout.close()


def run_relay(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "relay", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)
