"""``relay launch``: start a dataflow of processes from one json5 file, supervise, stop.

Dataflow file::

    {
      // Optional router that this launch starts first (on the host labelled "hub").
      router: { listen: ["tcp/127.0.0.1:7447"], host: "hub" },
      // Endpoints every process connects to (default: the router's listen endpoints).
      connect: ["tcp/127.0.0.1:7447"],
      restart: { max_restarts: 3, window_s: 60, backoff_s: 0.5 },   // bounded restart policy
      processes: [
        // run: any name `relay run` knows; args: its flags; host: a label for --only;
        // task: true = the launch is done when every task has exited 0 (services are then
        // stopped); restart: "on-failure" (default) | "always" | "never".
        { name: "camera", run: "edge-camera-synthetic", args: ["--count", "100"],
          host: "cam-1", task: true },
        { name: "detector", run: "blob-detector", host: "gpu-1" },
      ],
    }

Processes get ``--connect`` for every endpoint, ``--prefix`` and ``--id <name>``. With
``--only LABEL`` just the processes (and the router) labelled LABEL start: running the same
file with a different label on each host spreads one dataflow over several hosts.
Without any task, a launch runs until Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import json5

from relay.config import ConfigError
from relay.interrupts import interrupts_handled
from relay.keys import check_name
from relay.registry import PROCESSES

RESTART_MODES = ("on-failure", "always", "never")


@dataclass(frozen=True)
class RestartPolicy:
    max_restarts: int = 3  # restarts allowed per process within window_s
    window_s: float = 60.0  # s
    backoff_s: float = 0.5  # s before the first restart; doubles each time, at most 8 s

    def __post_init__(self) -> None:
        numbers = {"max_restarts": self.max_restarts, "window_s": self.window_s,
                   "backoff_s": self.backoff_s}
        for name, value in numbers.items():
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"restart.{name}: expected a number, got {value!r}")
        if self.max_restarts < 0 or self.window_s <= 0 or self.backoff_s < 0:
            raise ConfigError("restart: max_restarts >= 0, window_s > 0 and backoff_s >= 0")


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    run: str
    args: tuple[str, ...] = ()
    host: str | None = None
    task: bool = False
    restart: str = "on-failure"


@dataclass(frozen=True)
class RouterSpec:
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    host: str | None = None


@dataclass(frozen=True)
class Dataflow:
    processes: tuple[ProcessSpec, ...]
    router: RouterSpec | None = None
    connect: tuple[str, ...] = ()
    restart: RestartPolicy = RestartPolicy()

    @property
    def endpoints(self) -> tuple[str, ...]:
        if self.connect:
            return self.connect
        return self.router.listen if self.router else ()


def _check_keys(where: str, data: Any, allowed: set[str]) -> dict:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a map")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)}")
    return data


def _str_list(where: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: expected a list of strings")
    return tuple(value)


def parse_dataflow(text: str, source: str = "dataflow") -> Dataflow:
    try:
        data = json5.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{source}: not valid json5: {exc}") from None
    data = _check_keys(source, data, {"router", "connect", "restart", "processes"})
    router = None
    if data.get("router") is not None:
        r = _check_keys(f"{source}: router", data["router"], {"listen", "host"})
        router = RouterSpec(listen=_str_list(f"{source}: router.listen",
                                             r.get("listen", ["tcp/127.0.0.1:7447"])),
                            host=r.get("host"))
    restart = RestartPolicy(**_check_keys(f"{source}: restart", data.get("restart", {}),
                                          {f.name for f in dataclasses.fields(RestartPolicy)}))
    raw = data.get("processes")
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{source}: processes must be a non-empty list")
    specs = []
    for i, p in enumerate(raw):
        where = f"{source}: processes[{i}]"
        p = _check_keys(where, p, {f.name for f in dataclasses.fields(ProcessSpec)})
        for required in ("name", "run"):
            if not isinstance(p.get(required), str):
                raise ConfigError(f"{where}.{required}: required string")
        try:
            check_name(p["name"], "process name")
        except ValueError as exc:
            raise ConfigError(f"{where}.name: {exc}") from None
        if p["run"] not in PROCESSES:
            raise ConfigError(f"{where}.run: unknown process {p['run']!r}; known: "
                              f"{', '.join(sorted(PROCESSES))}")
        if p.get("restart", "on-failure") not in RESTART_MODES:
            raise ConfigError(f"{where}.restart: must be one of {', '.join(RESTART_MODES)}")
        if not isinstance(p.get("task", False), bool):
            raise ConfigError(f"{where}.task: must be true or false")
        specs.append(ProcessSpec(name=p["name"], run=p["run"],
                                 args=_str_list(f"{where}.args", p.get("args", [])),
                                 host=p.get("host"), task=p.get("task", False),
                                 restart=p.get("restart", "on-failure")))
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ConfigError(f"{source}: process names must be unique")
    return Dataflow(processes=tuple(specs), router=router,
                    connect=_str_list(f"{source}: connect", data.get("connect", [])),
                    restart=restart)


def load_dataflow(path: str | Path) -> Dataflow:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read dataflow {path}: {exc.strerror}") from None
    return parse_dataflow(text, str(path))


@dataclass
class _Child:
    name: str
    argv: list[str]
    spec: ProcessSpec | None  # None for the router
    proc: subprocess.Popen | None = None
    restarts: list[float] = dataclasses.field(default_factory=list)
    restart_at: float | None = None
    finished: bool = False
    ready: threading.Event = dataclasses.field(default_factory=threading.Event)


class Launcher:
    """Supervises the processes of one dataflow (one host's share of it with ``only``)."""

    def __init__(self, flow: Dataflow, *, only: str | None = None, prefix: str = "relay",
                 connect: tuple[str, ...] = (), log_level: str = "info",
                 out: Any = None) -> None:
        self.flow = flow
        self.out = out or sys.stdout
        self.policy = flow.restart
        self._events: queue.Queue[tuple[_Child, int]] = queue.Queue()
        self._stop = threading.Event()
        self._print_lock = threading.Lock()
        endpoints = connect or flow.endpoints
        common = ["--prefix", prefix, "--log-level", log_level]
        for ep in endpoints:
            common += ["--connect", ep]
        self.children: list[_Child] = []
        router = flow.router
        if router and (only is None or router.host == only):
            argv = [sys.executable, "-m", "relay", "router", "--prefix", prefix,
                    "--log-level", log_level, "--id", "router"]
            for ep in router.listen:
                argv += ["--listen", ep]
            self.router: _Child | None = _Child("router", argv, None)
        else:
            self.router = None
        for spec in flow.processes:
            if only is not None and spec.host != only:
                continue
            argv = [sys.executable, "-m", "relay", "run", spec.run, *spec.args, *common,
                    "--id", spec.name]
            self.children.append(_Child(spec.name, argv, spec))
        if not self.children and self.router is None:
            raise ConfigError(f"no process in this dataflow has host {only!r}")

    # --- process plumbing ----------------------------------------------------------------
    def _say(self, name: str, line: str) -> None:
        with self._print_lock:
            print(f"{name:>14} | {line}", file=self.out, flush=True)

    def _start(self, child: _Child) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        child.proc = subprocess.Popen(child.argv, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True, env=env,
                                      start_new_session=True)
        proc = child.proc

        def pump() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                line = line.rstrip("\n")
                if child.spec is None and "listening on" in line:
                    child.ready.set()
                self._say(child.name, line)
            self._events.put((child, proc.wait()))

        threading.Thread(target=pump, name=f"pump-{child.name}", daemon=True).start()

    def _terminate(self, children: list[_Child], grace_s: float = 5.0) -> None:
        live = [c.proc for c in children if c.proc and c.proc.poll() is None]
        for proc in live:
            proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for proc in live:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    # --- supervision ---------------------------------------------------------------------
    def request_stop(self) -> None:
        self._stop.set()
        self._events.put((None, 0))  # type: ignore[arg-type]

    def run(self) -> int:
        code = 1
        try:
            if self.router:
                self._start(self.router)
                if not self._wait_router_ready():
                    if self._stop.is_set():
                        self._say("launch", "stopped")
                        return 0
                    return 1
            for child in self.children:
                self._start(child)
            code = self._supervise()
        finally:
            self._terminate(self.children)
            if self.router:
                self._terminate([self.router])
        return code

    def _wait_router_ready(self, timeout_s: float = 20.0) -> bool:
        assert self.router is not None and self.router.proc is not None
        deadline = time.monotonic() + timeout_s
        while not self.router.ready.wait(0.1):
            if self._stop.is_set():
                return False
            if self.router.proc.poll() is not None or time.monotonic() > deadline:
                self._say("launch", "the router did not start; stopping")
                return False
        return True

    def _supervise(self) -> int:
        tasks = [c for c in self.children if c.spec and c.spec.task]
        while not self._stop.is_set():
            if tasks and all(c.finished for c in tasks):
                self._say("launch", "all tasks finished; stopping services")
                return 0
            due = [c.restart_at for c in self.children if c.restart_at is not None]
            timeout = max(0.0, min(due) - time.monotonic()) if due else None
            try:
                child, rc = self._events.get(timeout=timeout)
            except queue.Empty:
                self._restart_due()
                continue
            if child is None:
                break
            if child is self.router:
                if not self._stop.is_set():
                    self._say("launch", f"the router exited ({rc}); stopping")
                    return 1
                continue
            if self._stop.is_set():
                break
            verdict = self._on_exit(child, rc)
            if verdict is not None:
                return verdict
        self._say("launch", "stopping")
        return 0

    def _on_exit(self, child: _Child, rc: int) -> int | None:
        spec = child.spec
        assert spec is not None
        self._say("launch", f"{child.name} exited with code {rc}")
        if rc == 0 and spec.task:
            child.finished = True
            return None
        wants_restart = spec.restart == "always" or (spec.restart == "on-failure" and rc != 0)
        if not wants_restart:
            if rc != 0 and spec.task:
                self._say("launch", f"task {child.name} failed; stopping")
                return 1
            return None
        now = time.monotonic()
        child.restarts = [t for t in child.restarts if now - t < self.policy.window_s]
        if len(child.restarts) >= self.policy.max_restarts:
            self._say("launch", f"{child.name} failed {len(child.restarts) + 1} times within "
                                f"{self.policy.window_s:g} s; giving up")
            return 1
        child.restarts.append(now)
        delay = min(8.0, self.policy.backoff_s * 2 ** (len(child.restarts) - 1))
        child.restart_at = now + delay
        self._say("launch", f"restarting {child.name} in {delay:.1f} s "
                            f"({len(child.restarts)}/{self.policy.max_restarts})")
        return None

    def _restart_due(self) -> None:
        now = time.monotonic()
        for child in self.children:
            if child.restart_at is not None and child.restart_at <= now:
                child.restart_at = None
                self._start(child)


def main_launch(path: str, *, only: str | None, prefix: str, connect: tuple[str, ...],
                log_level: str) -> int:
    flow = load_dataflow(path)
    return run_until_signalled(
        Launcher(flow, only=only, prefix=prefix, connect=connect, log_level=log_level))


def run_until_signalled(launcher: Launcher) -> int:
    """Run ``launcher``; Ctrl-C / SIGTERM stop every process it started."""
    with interrupts_handled(launcher.request_stop):
        return launcher.run()
