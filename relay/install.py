"""``relay install``: learn each camera's robot detector on site (paper Sec. 3.1).

Simulator (the install runs in-process against :class:`edge.sim.world.World`, fast: the
robot's placement stands in for the installer driving it there, and the spin labels come
from the simulator as a person would draw them)::

    relay install camera C [--scenario S] [--dir DIR]    the whole install of one camera
    relay install all [--scenario S] [--dir DIR]         every camera of the scenario
    relay install spins --camera C                       labelled spins + frames without it
    relay install train --camera C                       position (+ orientation) training
    relay install walk --camera C                        random walks with the detector

Real cameras::

    relay install record-spin --camera C --connect EP    record one spin's frames
    relay install train --camera C --labels FILE         train from the recorded spins
    relay install walk --camera C --robot R --connect EP --mask FILE | --boundary FILE
                                                         walk the robot with the detector
    relay install train --camera C                       then train the orientation too

Installation directory ``DIR`` (default ``install``)::

    DIR/models/<cam>.pt                 the camera's detector: `relay run detector
                                        --model-dir DIR/models` serves it
    DIR/data/<cam>/manifest.json        the steps done, with settings, inputs, outputs
    DIR/data/<cam>/spins_NNN.npz        labelled spins (relay.detector.collect chunks)
    DIR/data/<cam>/negatives_000.npz    frames without the robot
    DIR/data/<cam>/position.pt          position detector + refiner (before the walks)
    DIR/data/<cam>/walk_NNN.npz         random-walk chunks (heading labels from motion)
    DIR/data/<cam>/recorded/spin_NNN.npz  frames recorded from a real camera

Steps: ``spins`` (spins and negatives), ``position`` (position net and refiner ->
position.pt), ``walk``, ``orientation`` (-> models/<cam>.pt); from a label file, ``labels``
(recordings + label file -> spin chunks) replaces ``spins``. ``train`` trains what the
data allows: the position step, then the orientation step if the walk is complete, else a
position-only ``models/<cam>.pt`` (its detections have no heading).

Resumable: every file is written atomically (whole or not at all) and the manifest records a
step as complete only after its outputs are written. A step is reused when the manifest
says it is complete, its settings and inputs are unchanged, and its outputs exist and
validate; an interrupted collection keeps its whole chunks and continues from them. Ctrl-C
stops with a one-line message and exit code 130; re-running the same command continues.
Changed training settings retrain (and a walk driven by an earlier position detector is
collected again); spins are never mixed with spins collected under other settings (refused:
use another ``--dir``).

Label files (format in :mod:`relay.detector.labels`): integer frames index all recorded
frames of the camera in recording order (``spin_000`` first; ``record-spin`` prints the
indices of each recording); a recording made with the robot out of view gives the
``negatives``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import threading
import time
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from relay.atomic import remove_unfinished, write_atomic
from relay.detector.collect import CollectSettings, WalkChunk, chunks, save_chunk
from relay.detector.train import TrainSettings, side_by_side, task_threads, torch_threads

MANIFEST_VERSION = 1
STAGES_POSITION = ["position", "refiner"]
STAGES_ALL = ["position", "refiner", "orientation"]


class InstallError(ValueError):
    """Something the installer cannot do; the message is one user-facing line."""


# -- progress --------------------------------------------------------------------------------

class ProgressBar:
    """A textual progress bar on a stream (stderr by default).

    On a terminal one line is redrawn with ``\\r``; otherwise plain lines are printed when a
    stage starts, at most every ``interval_s``, and when it completes. Callable both as a
    collection progress ``(stage, done, total)`` and a training callback
    ``(stage, step, total, info)``.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 28, interval_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width, self.interval_s, self.clock = width, interval_s, clock
        self.stage: str | None = None
        self.started = self.last = 0.0
        self.open_line = False

    def __call__(self, stage: str, done: int, total: int,
                 info: dict[str, float] | None = None) -> None:
        now = self.clock()
        if stage != self.stage:
            self.end()
            self.stage, self.started, self.last = stage, now, -math.inf
        complete = total > 0 and done >= total
        if not (self.tty or complete or now - self.last >= self.interval_s):
            return
        self.last = now
        frac = min(1.0, done / total) if total > 0 else 0.0
        fill = round(frac * self.width)
        text = (f"{stage:<12} [{'#' * fill}{'.' * (self.width - fill)}] {done}/{total} "
                f"{now - self.started:5.1f} s")
        if info:
            text += "  " + " ".join(f"{k}={v:.3g}" for k, v in info.items()
                                    if isinstance(v, int | float) and k != "loss")
        if self.tty:
            self.stream.write("\r" + text + "\033[K")
            self.open_line = True
            if complete:
                self.end()
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        """Close the current line (a stage that ended early, an interruption)."""
        if self.open_line:
            self.stream.write("\n")
            self.stream.flush()
            self.open_line = False
        self.stage = None


class CameraBar(ProgressBar):
    """A progress bar whose stages name the camera, in plain lines: several installs run in
    parallel processes and share one stream, where redrawn ``\r`` lines would garble."""

    def __init__(self, cam: str, stream: TextIO | None = None, interval_s: float = 10.0):
        super().__init__(stream, interval_s=interval_s)
        self.tty = False
        self.cam = cam

    def __call__(self, stage: str, done: int, total: int,
                 info: dict[str, float] | None = None) -> None:
        super().__call__(f"{self.cam}: {stage}", done, total, info)


WORKER_PARENT_POLL_S = 1.0  # s, how often a worker checks that its parent is alive
WORKER_ORPHAN_GRACE_S = 5.0  # s, an orphaned worker's step has this long to stop, then it exits
# This worker process's state: told to stop (it takes no more cameras), installing one now.
_worker_stopping = False
_worker_installing = False


def _init_worker(parent_pid: int) -> None:
    """Make an install worker stop as the parent does: SIGTERM (or SIGINT) interrupts the
    camera it installs like Ctrl-C (its completed steps and collected chunks are kept, as
    in one process), and it interrupts itself when its parent is gone (killed with
    SIGKILL, it cannot tell the workers) instead of installing on unwatched for minutes."""

    def stop(_signum: int, _frame: Any) -> None:
        global _worker_stopping
        if _worker_stopping:
            return  # one interrupt: Ctrl-C and the parent's SIGTERM must not cut clean-up
        _worker_stopping = True
        if _worker_installing:
            raise KeyboardInterrupt
        # Idle in the pool's queue: _install_one refuses the next camera, if any comes.

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(WORKER_PARENT_POLL_S)
        os.kill(os.getpid(), signal.SIGTERM)
        # Every chunk and step is written atomically, so a step still running when the
        # grace ends (stuck in a long native call) loses at most its unwritten part; the
        # pool's loop would otherwise wait for work from the dead parent forever.
        time.sleep(WORKER_ORPHAN_GRACE_S)
        remove_unfinished()  # a write cut by the exit leaves no temp file behind
        os._exit(130)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _stop_workers() -> None:
    """SIGTERM to each live worker process of this one: a SIGTERM to the parent alone
    (``kill``, a service manager) does not reach them, as Ctrl-C in a terminal does."""
    import multiprocessing

    for proc in multiprocessing.active_children():
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGTERM)


def _install_one(job: tuple) -> tuple[str, dict[str, Any] | None, str]:
    """One camera's whole install in a worker process: (camera, result, error)."""
    import torch

    global _worker_installing
    install_dir, cam, collect, train, scenario = job
    _worker_installing = True  # before the check: a stop from here on interrupts
    try:
        if _worker_stopping:
            raise KeyboardInterrupt  # queued before the stop: not started
        torch.set_num_threads(task_threads(train.threads))  # resolved by install_many: not 0
        inst = Installer(install_dir, collect, train, CameraBar(cam), scenario=scenario)
        return cam, inst.camera(cam), ""
    except InstallError as exc:
        return cam, None, str(exc)
    finally:
        _worker_installing = False


def default_jobs() -> int:
    """Parallel camera installs by default: one per core, at most 4 (each takes ~1.5 GB)."""
    return max(1, min(4, os.cpu_count() or 1))


def install_many(install_dir: Path, cams: list[str], collect: CollectSettings,
                 train: TrainSettings, scenario: str = "default", jobs: int = 1,
                 say: Callable[[str], None] | None = None,
                 bar: ProgressBar | None = None) -> dict[str, dict[str, Any] | str]:
    """The whole install of several simulated cameras, ``jobs`` at a time in worker
    processes (each uses ``train.threads`` cores, by default the cores divided by ``jobs``,
    so ``jobs`` up to the number of cores divides the wall time). Every camera gets a world
    of its own, so its data do not depend on ``jobs`` or on the order; its networks do
    not either on one or two cores each (:func:`relay.detector.train.task_threads`), and
    do from four (torch's float sums differ with its thread count).
    Returns, per camera, its result or the error that stopped it; one camera's failure does
    not stop the others."""
    say = say or (lambda text: print(text, flush=True))
    results: dict[str, dict[str, Any] | str] = {}
    jobs = max(1, min(jobs, len(cams)))
    # Every core by default, shared out among the installs running side by side.
    train = dataclasses.replace(train, threads=torch_threads(train.threads, jobs))
    work = [(install_dir, cam, collect, train, scenario) for cam in cams]
    if jobs == 1:
        for cam in cams:
            inst = Installer(install_dir, collect, train, bar, say, scenario=scenario)
            try:
                results[cam] = inst.camera(cam)
            except InstallError as exc:
                inst.bar.end()
                results[cam] = str(exc)
        return results
    import concurrent.futures
    import multiprocessing

    # spawn, not fork: a forked torch (threads, allocator state) is not safe to use.
    ctx = multiprocessing.get_context("spawn")
    say(f"installing {len(cams)} cameras, {jobs} at a time")
    pool = concurrent.futures.ProcessPoolExecutor(jobs, mp_context=ctx,
                                                  initializer=_init_worker,
                                                  initargs=(os.getpid(),))
    try:
        for cam, result, error in pool.map(_install_one, work):
            results[cam] = result if result is not None else error
    except KeyboardInterrupt:
        _stop_workers()  # each stops its camera (as on Ctrl-C) and takes no other
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)  # the cameras running finish
        raise
    pool.shutdown()
    return results


# -- settings overrides ------------------------------------------------------------------------

T = typing.TypeVar("T")


def apply_overrides(base: T, items: list[str], flag: str) -> T:
    """``KEY=VALUE`` strings applied to a frozen settings dataclass, type-checked."""
    hints = typing.get_type_hints(type(base))
    names = {f.name for f in dataclasses.fields(base)}  # type: ignore[arg-type]
    changes: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or not key:
            raise InstallError(f"{flag} {item!r}: expected KEY=VALUE")
        if key not in names:
            raise InstallError(f"{flag} {key}: unknown setting; known: {', '.join(sorted(names))}")
        tp = hints[key]
        try:
            if tp is bool:
                if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(text)
                value: Any = text.lower() in ("true", "1", "yes")
            else:
                value = tp(text)
        except ValueError:
            raise InstallError(f"{flag} {key}: expected {tp.__name__}, got {text!r}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise InstallError(f"{flag} {key}: must be finite, got {text!r}")
        changes[key] = value
    return dataclasses.replace(base, **changes)  # type: ignore[type-var]


#: Training settings only the orientation step uses: a change to one retrains the orientation
#: estimator, not the position detector.
ORIENTATION_ONLY = ("orientation_steps", "orient_ema")


#: Settings of how a step runs, not of what it makes: a change to one redoes nothing.
EXECUTION_ONLY = ("threads",)


def same_settings(recorded: Any, settings: dict[str, Any]) -> bool:
    """Whether a step's recorded settings are ``settings``, execution-only ones aside."""
    if not isinstance(recorded, dict):
        return False

    def model(d: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in d.items() if k not in EXECUTION_ONLY}

    return model(recorded) == model(settings)


def position_settings(train: TrainSettings) -> dict[str, Any]:
    """The training settings the position step records and is redone for."""
    return {k: v for k, v in dataclasses.asdict(train).items() if k not in ORIENTATION_ONLY}


def check_settings(collect: CollectSettings, train: TrainSettings) -> None:
    positive = {"collect": (collect, ("n_spins", "spin_turns", "spin_rate", "walk_frames",
                                      "walk_speed", "turn_rate", "chunk_frames",
                                      "walk_starts")),
                "train": (train, ("batch", "lr", "max_steps", "max_seconds", "eval_every",
                                  "patience", "patch"))}
    for flag, (obj, names) in positive.items():
        for name in names:
            if not getattr(obj, name) > 0:
                raise InstallError(f"--{flag} {name}: must be > 0, got {getattr(obj, name)}")
    if min(collect.n_negatives, collect.boundary_margin_px, collect.settle_frames,
           collect.walk_extra_legs) < 0:
        raise InstallError("--collect n_negatives, boundary_margin_px, settle_frames, "
                           "walk_extra_legs: must be >= 0")
    if not 0 <= collect.boundary_margin_widths < 5:  # NaN fails too
        raise InstallError(f"--collect boundary_margin_widths: must be in [0, 5) robot "
                           f"widths, got {collect.boundary_margin_widths}")
    if not 0 <= collect.coverage_bias <= 1:  # NaN fails too
        raise InstallError(f"--collect coverage_bias: must be in [0, 1] (a share of the "
                           f"turns), got {collect.coverage_bias}")
    if not 0 <= collect.coverage_by_direction <= 4:
        raise InstallError(f"--collect coverage_by_direction: must be in [0, 4] (0 = cells "
                           f"only), got {collect.coverage_by_direction}")
    if not 0 <= train.orient_ema < 1:  # NaN fails too
        raise InstallError(f"--train orient_ema: must be in [0, 1) (0 = off), got "
                           f"{train.orient_ema}")
    if train.threads < 0:
        raise InstallError(f"--train threads: must be >= 0 (0 = every core), got "
                           f"{train.threads}")
    for name in ("orientation_steps", "refiner_steps"):
        if getattr(train, name) < 0:
            raise InstallError(f"--train {name}: must be >= 0 (0 = max_steps), got "
                               f"{getattr(train, name)}")
    if not 0 <= train.val_fraction < 1 or not 0 <= train.neg_share < 1:
        raise InstallError("--train val_fraction and neg_share: must be in [0, 1)")


# -- the per-camera data directory and its manifest -----------------------------------------------

def fingerprint(paths: list[Path]) -> dict[str, int]:
    """name -> size of files (atomic writes: a name with its size identifies a chunk)."""
    return {p.name: p.stat().st_size for p in sorted(paths)}


def file_digest(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()[:16]


def validate_chunk(path: Path, required: tuple[str, ...]) -> int:
    """Frames in a chunk file; InstallError if it is unreadable or inconsistent."""
    try:
        with np.load(path) as z:
            missing = [k for k in ("jpeg", "jpeg_off", "stamp_ns", *required) if k not in z.files]
            if missing:
                raise InstallError(f"{path}: chunk lacks {', '.join(missing)}")
            off, n = z["jpeg_off"], len(z["stamp_ns"])
            if len(off) != n + 1 or (n and int(off[-1]) != len(z["jpeg"])):
                raise InstallError(f"{path}: chunk has inconsistent frame offsets")
            for k in required:
                if len(z[k]) != n and k not in ("floor_xy",):
                    raise InstallError(f"{path}: chunk's {k} has {len(z[k])} rows, not {n}")
            return n
    except InstallError:
        raise
    except Exception as exc:  # zip/npy errors come in many types
        raise InstallError(f"{path}: unreadable chunk ({type(exc).__name__}: {exc})") from None


class CameraData:
    """``DIR/data/<cam>`` with its manifest (written atomically after every change)."""

    def __init__(self, install_dir: Path, cam: str) -> None:
        self.install_dir = install_dir
        self.cam = cam
        self.root = install_dir / "data" / cam
        self.model_path = install_dir / "models" / f"{cam}.pt"
        self.position_path = self.root / "position.pt"
        self.manifest_path = self.root / "manifest.json"
        self.manifest = self._read()

    def _read(self) -> dict[str, Any]:
        if not self.manifest_path.exists():
            return {"version": MANIFEST_VERSION, "camera": self.cam, "source": None,
                    "steps": {}}
        try:
            data = json.loads(self.manifest_path.read_text())
        except (OSError, ValueError) as exc:
            raise InstallError(f"{self.manifest_path}: unreadable manifest ({exc}); move the "
                               "directory away to start this camera again") from None
        if not isinstance(data, dict) or data.get("version") != MANIFEST_VERSION \
                or data.get("camera") != self.cam or not isinstance(data.get("steps"), dict):
            raise InstallError(f"{self.manifest_path}: not an install manifest of camera "
                               f"{self.cam}")
        return data

    def save(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        write_atomic(self.manifest_path, (json.dumps(self.manifest, indent=1, sort_keys=True)
                                          + "\n").encode())

    def claim_source(self, source: dict[str, Any]) -> None:
        """Tie the data to one source (a scenario, or recordings); refuse mixing."""
        have = self.manifest.get("source")
        if have is None:
            self.manifest["source"] = source
            self.save()
        elif have != source:
            raise InstallError(f"{self.root} holds data from {describe(have)}, not "
                               f"{describe(source)}; use another --dir")

    def entry(self, step: str) -> dict[str, Any] | None:
        return self.manifest["steps"].get(step)

    def begin(self, step: str, settings: dict[str, Any], inputs: Any = None) -> None:
        self.manifest["steps"][step] = {"done": False, "settings": settings, "inputs": inputs}
        self.save()

    def finish(self, step: str, settings: dict[str, Any], inputs: Any, outputs: Any,
               summary: dict[str, Any], seconds: float) -> None:
        self.manifest["steps"][step] = {"done": True, "settings": settings, "inputs": inputs,
                                        "outputs": outputs, "summary": summary,
                                        "seconds": round(seconds, 1)}
        self.save()

    def is_complete(self, step: str, settings: dict[str, Any], inputs: Any,
                    outputs: Callable[[], Any]) -> bool:
        e = self.entry(step)
        if not e or not e.get("done") or not same_settings(e.get("settings"), settings) \
                or e.get("inputs") != inputs:
            return False
        try:
            return e.get("outputs") == outputs()
        except (InstallError, OSError):
            return False


def describe(source: dict[str, Any]) -> str:
    if source.get("kind") == "sim":
        return f"scenario {source.get('scenario')!r}"
    return "recordings of a real camera"


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=float))


def spin_outputs(data: CameraData) -> dict[str, Any]:
    spins = chunks(data.root, "spins")
    negs = chunks(data.root, "negatives")
    if not spins:
        raise InstallError(f"{data.root}: no spin chunks")
    for p in spins:
        validate_chunk(p, ("boxes", "centers"))
    for p in negs:
        validate_chunk(p, ())
    return fingerprint(spins + negs)


def walk_outputs(data: CameraData, walk_frames: int) -> dict[str, Any]:
    paths = chunks(data.root, "walk")
    n = sum(validate_chunk(p, ("det_center", "det_box", "straight")) for p in paths)
    if n < walk_frames:
        raise InstallError(f"{data.root}: {n} walk frames of {walk_frames}")
    return fingerprint(paths)


def checkpoint_output(path: Path, cam: str) -> dict[str, Any]:
    from relay.detector.model import DetectorError, load_checkpoint

    try:
        ck = load_checkpoint(path)
    except DetectorError as exc:
        raise InstallError(str(exc)) from None
    if ck.camera_id != cam:
        raise InstallError(f"{path}: checkpoint of camera {ck.camera_id!r}, not {cam!r}")
    return {"file": path.name, "version": ck.version}


# -- the steps ------------------------------------------------------------------------------------

class Installer:
    """The install steps of cameras under one directory, with shared settings."""

    def __init__(self, install_dir: Path, collect: CollectSettings, train: TrainSettings,
                 bar: ProgressBar | None = None, say: Callable[[str], None] | None = None,
                 scenario: str = "default") -> None:
        if install_dir.exists() and not install_dir.is_dir():
            raise InstallError(f"--dir {install_dir}: not a directory")
        self.dir = install_dir
        self.collect, self.train = collect, train
        self.bar = bar or ProgressBar()
        self.say = say or (lambda text: print(text, flush=True))
        self.scenario = scenario
        self._world: Any = None

    # simulator --------------------------------------------------------------------------
    def world(self) -> Any:
        """The scenario's world, for its cameras and geometry (one per installer)."""
        if self._world is None:
            self._world = self.step_world()
        return self._world

    def step_world(self) -> Any:
        """A fresh world for one collection step: its clock, sensor noise and actuation
        noise start afresh, so what a step collects does not depend on which steps ran
        before it in this process (a walk resumed after its spins is the walk an
        uninterrupted install makes)."""
        from edge.sim.scenario import load_scenario
        from edge.sim.world import World
        from edge.sim_node import resolve_scenario

        return World(load_scenario(resolve_scenario(self.scenario)))

    def cameras(self) -> list[str]:
        return list(self.world().camera_ids)

    def sim_camera(self, cam: str) -> CameraData:
        world = self.world()
        if cam not in world.camera_ids:
            raise InstallError(f"unknown camera {cam!r} in scenario {self.scenario!r} "
                               f"(cameras: {', '.join(world.camera_ids)})")
        data = CameraData(self.dir, cam)
        data.claim_source({"kind": "sim", "scenario": self.scenario})
        return data

    def spins(self, cam: str) -> dict[str, Any]:
        from relay.detector.collect import collect_negatives, collect_spins

        data = self.sim_camera(cam)
        keys = ("n_spins", "spin_turns", "spin_rate", "n_negatives", "seed")
        settings = {k: getattr(self.collect, k) for k in keys}
        inputs = {"scenario": self.scenario}
        if self.is_done(data, "spins", settings, inputs, lambda: spin_outputs(data)):
            return data.entry("spins")["summary"]
        self._refuse_other_settings(data, "spins", settings)
        data.begin("spins", settings)
        t0 = time.perf_counter()
        world = self.step_world()
        summary = collect_spins(world, cam, data.root, self.collect, progress=self.bar)
        summary.update(collect_negatives(world, cam, data.root, self.collect,
                                         progress=self.bar))
        self.bar.end()
        data.finish("spins", settings, inputs, spin_outputs(data), _jsonable(summary),
                    time.perf_counter() - t0)
        self.say(f"camera {cam}: spins: {summary['spin_locations']} spins "
                 f"({summary['spins_written']} new), {summary['negatives']} frames without "
                 f"the robot, in {time.perf_counter() - t0:.1f} s")
        return summary

    def walk(self, cam: str) -> dict[str, Any]:
        from relay.detector.collect import SIM_WALK_VERSION, collect_walk
        from relay.detector.model import Detector, load_checkpoint

        data = self.sim_camera(cam)
        settings = {**self._walk_settings(), "sim_walk_version": SIM_WALK_VERSION}
        self.require(data, "position", "relay install train --camera " + cam)
        inputs = {"position": data.entry("position")["outputs"]}
        if self.is_done(data, "walk", settings, inputs,
                        lambda: walk_outputs(data, self.collect.walk_frames)):
            return data.entry("walk")["summary"]
        self._start_walk(data, settings, inputs)
        self._threads()  # the walk's detector too: parallel installs must not oversubscribe
        t0 = time.perf_counter()
        ck = load_checkpoint(data.position_path)
        world = self.step_world()
        summary = collect_walk(world, cam, data.root, Detector(ck.model, cam), self.collect,
                               progress=self.bar, ahead=side_by_side(self.train.threads))
        self.bar.end()
        data.finish("walk", settings, inputs, walk_outputs(data, self.collect.walk_frames),
                    _jsonable(summary), time.perf_counter() - t0)
        self.say(f"camera {cam}: walk: {summary['walk_frames']} frames "
                 f"({summary['walk_new']} new; turned round {summary['walk_blocked_turns']} "
                 f"time(s) where the robot was blocked) in {time.perf_counter() - t0:.1f} s")
        return summary

    def _walk_settings(self) -> dict[str, Any]:
        keys = ("walk_frames", "walk_starts", "walk_extra_legs", "walk_speed", "turn_rate",
                "boundary_margin_px", "boundary_margin_widths", "coverage_bias",
                "coverage_by_floor", "coverage_by_direction", "settle_frames", "chunk_frames",
                "seed")
        return {k: getattr(self.collect, k) for k in keys}

    def _start_walk(self, data: CameraData, settings: dict[str, Any], inputs: Any) -> None:
        old = data.entry("walk")
        stale = chunks(data.root, "walk")
        if old and stale and (old.get("settings"), old.get("inputs")) != (settings, inputs):
            # Walk chunks are derived from the position detector that drove them: another
            # detector or other walk settings make a new walk, not a mixed one.
            for path in stale:
                path.unlink()
            self.say(f"camera {data.cam}: walk: the position detector or the walk settings "
                     f"changed, {len(stale)} old walk chunks removed")
        data.begin("walk", settings, inputs)

    def remote_walk(self, cam: str, bus: Any, keys: Any, robot: str, mask: Path | None,
                    polygon: Path | None, timeout_s: float) -> dict[str, Any]:
        """The walk of a real camera: live frames, the position detector, cmd_vel."""
        from relay.detector.model import Detector, load_checkpoint

        data = CameraData(self.dir, cam)
        data.claim_source({"kind": "recorded"})
        self.require(data, "position", f"relay install train --camera {cam} --labels FILE")
        settings = {**self._walk_settings(), "robot": robot}
        inputs = {"position": data.entry("position")["outputs"]}
        if self.is_done(data, "walk", settings, inputs,
                        lambda: walk_outputs(data, self.collect.walk_frames)):
            return data.entry("walk")["summary"]
        ck = load_checkpoint(data.position_path)
        boundary = walk_boundary(mask, polygon, (ck.config.frame_w, ck.config.frame_h),
                                 self.collect.boundary_margin_px)
        self._start_walk(data, settings, inputs)
        t0 = time.perf_counter()
        self._threads()
        summary = network_walk(bus, keys, cam, robot, data.root, Detector(ck.model, cam),
                               boundary, self.collect, timeout_s, self.bar, self.say)
        data.finish("walk", settings, inputs, walk_outputs(data, self.collect.walk_frames),
                    _jsonable(summary), time.perf_counter() - t0)
        self.say(f"camera {cam}: walk: {summary['walk_frames']} frames "
                 f"({summary['walk_new']} new, robot seen in {summary['walk_seen_share']:.0%})"
                 f" in {time.perf_counter() - t0:.1f} s")
        return summary

    def camera(self, cam: str) -> dict[str, Any]:
        """The whole install of one simulated camera."""
        t0 = time.perf_counter()
        self.spins(cam)
        self.position_step(CameraData(self.dir, cam), "spins")
        self.walk(cam)
        out = self.orientation_step(CameraData(self.dir, cam))
        self.say(f"camera {cam}: installed {out['model']} (version {out['version']}); this "
                 f"run {time.perf_counter() - t0:.1f} s, all its steps {out['install_s']} s")
        return out

    # training (simulated and recorded data alike) ---------------------------------------
    def train_camera(self, cam: str, labels: Path | None = None) -> dict[str, Any]:
        if labels is not None:
            data = CameraData(self.dir, cam)
            data.claim_source({"kind": "recorded"})
            self.labels_step(data, labels)
            first = "labels"
        else:
            data = CameraData(self.dir, cam)
            if data.manifest.get("source") is None:
                raise InstallError(f"camera {cam}: nothing collected in {data.root}; run "
                                   f"`relay install spins --camera {cam}` (simulator) or "
                                   f"`relay install train --camera {cam} --labels FILE`")
            first = "spins" if data.manifest["source"]["kind"] == "sim" else "labels"
            self.require(data, first, f"relay install {first} --camera {cam}"
                         if first == "spins" else
                         f"relay install train --camera {cam} --labels FILE")
        self.position_step(data, first)
        walk = data.entry("walk")
        if walk and walk.get("done"):
            if walk.get("inputs") == {"position": data.entry("position")["outputs"]}:
                return self.orientation_step(data)
            self.say(f"camera {cam}: the walk was driven by an earlier position detector; "
                     f"run `relay install walk --camera {cam}` and train again for headings")
        return self.position_only(data)

    def position_step(self, data: CameraData, first: str) -> None:
        import torch

        from relay.detector.model import (
            DetectorConfig,
            DetectorError,
            DetectorModel,
            save_checkpoint,
        )
        from relay.detector.train import (
            POSITION_VERSION,
            background_image,
            position_data,
            train_position_and_refiner,
        )

        settings = position_settings(self.train)
        inputs = {first: data.entry(first)["outputs"], "position_version": POSITION_VERSION}
        if self.is_done(data, "position", settings, inputs,
                        lambda: checkpoint_output(data.position_path, data.cam)):
            return
        data.begin("position", settings)
        t0 = time.perf_counter()
        self._threads()
        pdata = position_data(data.root, self.train.val_fraction, self.train.paste_frames,
                              self.train.seed)
        h, w = pdata.frames[0].shape[:2]
        try:
            cfg = DetectorConfig(frame_w=w, frame_h=h)
            torch.manual_seed(self.train.seed)  # the starting weights: a repeatable install
            model = DetectorModel(cfg)
        except DetectorError as exc:
            raise InstallError(f"camera {data.cam}: {w}x{h} px frames: {exc}") from None
        # As install_camera: the empty scene travels in the checkpoint (masked orientation).
        model.set_background(background_image(data.root))
        metrics = train_position_and_refiner(model, pdata, self.train, self.bar)
        self.bar.end()
        summary = {"camera": data.cam, "stages": STAGES_POSITION, "frames": len(pdata.frames),
                   "source": data.manifest["source"], **data.entry(first)["summary"]}
        save_checkpoint(data.position_path, model, cfg, data.cam, _jsonable(summary),
                        _jsonable(metrics))
        data.finish("position", settings, inputs,
                    checkpoint_output(data.position_path, data.cam), _jsonable(metrics),
                    time.perf_counter() - t0)
        self.say(f"camera {data.cam}: position detector trained on {len(pdata.frames)} frames "
                 f"in {time.perf_counter() - t0:.1f} s")

    def orientation_step(self, data: CameraData) -> dict[str, Any]:
        from relay.detector.model import load_checkpoint, save_checkpoint
        from relay.detector.train import (
            CALIBRATION_VERSION,
            calibrate_min_score,
            orient_data,
            train_orientation_stages,
        )

        settings = dataclasses.asdict(self.train)
        inputs = {"position": data.entry("position")["outputs"],
                  "walk": data.entry("walk")["outputs"], "calibration": CALIBRATION_VERSION}
        if self.is_done(data, "orientation", settings, inputs,
                        lambda: checkpoint_output(data.model_path, data.cam)):
            return self._result(data, "orientation")
        data.begin("orientation", settings)
        t0 = time.perf_counter()
        self._threads()
        ck = load_checkpoint(data.position_path)
        try:
            odata = orient_data(data.root, self.train.val_fraction,
                                ck.model.known_background())
            steps = self.train.steps_of("orientation")
            self.bar("orientation", 0, steps)

            def spin_stage_bar() -> None:
                self.bar.end()
                self.bar("orientation + spins", 0, max(steps // 2, 1))

            metrics = {**ck.metrics, **train_orientation_stages(
                ck.model, data.root, odata, self.train, self.bar, between=spin_stage_bar)}
        except RuntimeError as exc:  # too few heading labels for a training + held-out set
            reason = str(exc).removeprefix("orientation: ")
            raise InstallError(f"camera {data.cam}: orientation: {reason}: the position detector "
                               "followed too little of the walk; collect a longer walk "
                               "(--collect walk_frames=N) or train the position detector "
                               "longer (--train max_steps=N) and run again") from None
        self.bar.end()
        config, calibration = calibrate_min_score(ck.model, data.root, seed=self.train.seed)
        metrics.update(calibration)
        summary = {**ck.data_summary, **data.entry("walk")["summary"], "stages": STAGES_ALL,
                   "heading_labels": len(odata.heading),
                   "install_s": round(self._seconds(data) + time.perf_counter() - t0, 1)}
        save_checkpoint(data.model_path, ck.model, config, data.cam, _jsonable(summary),
                        _jsonable(metrics))
        data.finish("orientation", settings, inputs,
                    checkpoint_output(data.model_path, data.cam), _jsonable(metrics),
                    time.perf_counter() - t0)
        self.say(f"camera {data.cam}: orientation estimator trained on {len(odata.heading)} "
                 f"heading labels from the walk and {metrics['spin_heading_frames']} from the "
                 f"spins in {time.perf_counter() - t0:.1f} s; score threshold "
                 f"{config.min_score:.3f} ({calibration['score_neg_false']} of "
                 f"{calibration['score_neg_n']} frames without the robot fired, best "
                 f"{calibration['score_neg_max']:.3f}; robot's 2nd percentile "
                 f"{calibration['score_pos_p02']:.3f})")
        return self._result(data, "orientation")

    def position_only(self, data: CameraData) -> dict[str, Any]:
        """models/<cam>.pt from the position step (no walk yet: detections lack heading)."""
        data.model_path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(data.model_path, data.position_path.read_bytes())
        data.manifest["steps"].pop("orientation", None)
        data.save()
        self.say(f"camera {data.cam}: installed a position-only detector {data.model_path} "
                 "(no heading until a walk and `relay install train` again)")
        return self._result(data, "position")

    def _result(self, data: CameraData, step: str) -> dict[str, Any]:
        out = checkpoint_output(data.model_path, data.cam)
        return {"camera": data.cam, "model": str(data.model_path), "version": out["version"],
                "stage": step, "install_s": round(self._seconds(data), 1)}

    def _seconds(self, data: CameraData) -> float:
        return sum(e.get("seconds", 0.0) for e in data.manifest["steps"].values())

    # recorded spins + label file ----------------------------------------------------------
    def labels_step(self, data: CameraData, labels_path: Path) -> None:
        recordings = chunks(data.root / "recorded", "spin")
        if not recordings:
            raise InstallError(f"camera {data.cam}: no recorded spins in {data.root / 'recorded'}"
                               f"; run `relay install record-spin --camera {data.cam}` first")
        from relay.detector.labels import LabelError, load_labels

        try:
            labels = load_labels(labels_path)
        except LabelError as exc:
            raise InstallError(str(exc)) from None
        if labels.camera != data.cam:
            raise InstallError(f"{labels_path}: labels of camera {labels.camera!r}, not "
                               f"{data.cam!r}")
        settings = {"labels": str(labels_path.resolve())}
        inputs = {"labels": file_digest(labels_path), "recorded": fingerprint(recordings)}
        if self.is_done(data, "labels", settings, inputs, lambda: spin_outputs(data)):
            return
        data.begin("labels", settings)
        t0 = time.perf_counter()
        summary = write_label_chunks(data.root, labels, recordings, labels_path)
        data.finish("labels", settings, inputs, spin_outputs(data), summary,
                    time.perf_counter() - t0)
        self.say(f"camera {data.cam}: {summary['spin_locations']} labelled spins "
                 f"({summary['spin_frames']} frames), {summary['negatives']} without the robot")

    # shared helpers ---------------------------------------------------------------------
    def is_done(self, data: CameraData, step: str, settings: dict[str, Any], inputs: Any,
                outputs: Callable[[], Any]) -> bool:
        if data.is_complete(step, settings, inputs, outputs):
            self.say(f"camera {data.cam}: {step}: complete, reused")
            return True
        return False

    def require(self, data: CameraData, step: str, how: str) -> None:
        e = data.entry(step)
        if not e or not e.get("done"):
            raise InstallError(f"camera {data.cam}: step {step!r} is not complete; run `{how}`"
                               " first")

    def _refuse_other_settings(self, data: CameraData, step: str,
                               settings: dict[str, Any]) -> None:
        """Collected chunks are only resumed with the settings they were collected with."""
        e = data.entry(step)
        kind = "walk" if step == "walk" else "spins"
        if e and e.get("settings") != settings and chunks(data.root, kind):
            old = e.get("settings", {})
            diff = ", ".join(f"{k} {old.get(k)} -> {v}" for k, v in settings.items()
                             if old.get(k) != v)
            raise InstallError(f"camera {data.cam}: {data.root} holds {kind} collected with "
                               f"other settings ({diff}); use another --dir or the same "
                               "settings")

    def _threads(self) -> None:
        import torch

        torch.set_num_threads(task_threads(self.train.threads))


def _read_recordings(paths: list[Path]) -> tuple[list[bytes], list[int], tuple[int, int]]:
    """All recorded frames (JPEG bytes, stamps) in recording order, and their size (w, h)."""
    jpegs: list[bytes] = []
    stamps: list[int] = []
    size: tuple[int, int] | None = None
    for p in paths:
        validate_chunk(p, ("seq", "size"))
        with np.load(p) as z:
            data, off = z["jpeg"], z["jpeg_off"]
            w, h = (int(x) for x in z["size"][0])
            if size is not None and (w, h) != size:
                raise InstallError(f"{p}: {w}x{h} px frames, earlier recordings are "
                                   f"{size[0]}x{size[1]} px")
            size = (w, h)
            jpegs += [data[off[i]:off[i + 1]].tobytes() for i in range(len(off) - 1)]
            stamps += [int(s) for s in z["stamp_ns"]]
    assert size is not None
    return jpegs, stamps, size


def pack_raw_jpegs(blobs: list[bytes]) -> dict[str, np.ndarray]:
    """Encoded JPEGs into the chunk format of relay.detector.collect (no re-encoding)."""
    off = np.zeros(len(blobs) + 1, np.int64)
    off[1:] = np.cumsum([len(b) for b in blobs])
    data = np.frombuffer(b"".join(blobs), np.uint8) if blobs else np.zeros(0, np.uint8)
    return {"jpeg": data, "jpeg_off": off}


def write_label_chunks(root: Path, labels: Any, recordings: list[Path],
                       labels_path: Path) -> dict[str, Any]:
    """Spin and negative chunks from recorded frames and a label file.

    Integer frames in the label file index all recorded frames of the camera in recording
    order (spin_000 first); strings are image files relative to the label file.
    """
    jpegs, stamps, (w, h) = _read_recordings(recordings)
    if (labels.width, labels.height) != (w, h):
        raise InstallError(f"{labels_path}: labels for {labels.width}x{labels.height} px, "
                           f"the recordings are {w}x{h} px")

    def frame(ref: str | int, where: str) -> tuple[bytes, int]:
        if isinstance(ref, int):
            if ref >= len(jpegs):
                raise InstallError(f"{labels_path}: {where}: frame {ref} does not exist "
                                   f"({len(jpegs)} recorded frames)")
            return jpegs[ref], stamps[ref]
        path = labels.root / ref if labels.root else Path(ref)
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise InstallError(f"{labels_path}: {where}: cannot read image {path}")
        if img.shape[:2] != (h, w):
            raise InstallError(f"{labels_path}: {where}: {path} is {img.shape[1]}x"
                               f"{img.shape[0]} px, not {w}x{h}")
        blob = path.read_bytes()
        if blob[:2] != b"\xff\xd8":  # not a JPEG: store it as one
            blob = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        return blob, 0

    for old in chunks(root, "spins") + chunks(root, "negatives"):
        old.unlink()  # derived data: rebuilt whole from the recordings and labels
    n_frames = 0
    for k, spin in enumerate(labels.spins):
        got = [frame(ref, f"spins[{k}].frames[{i}]") for i, ref in enumerate(spin.frames)]
        blobs = [b for b, _ in got]
        for i, b in enumerate(blobs):  # every frame must decode at the labelled size
            img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
            if img is None or img.shape[:2] != (h, w):
                raise InstallError(f"{labels_path}: spins[{k}].frames[{i}]: not a {w}x{h} px "
                                   "image")
        save_chunk(root / f"spins_{k:03d}.npz", **pack_raw_jpegs(blobs),
                   stamp_ns=np.arange(len(got), dtype=np.int64) if not all(s for _, s in got)
                   else np.array([s for _, s in got], np.int64),
                   boxes=spin.boxes().astype(np.float32),
                   centers=spin.centers().astype(np.float32))
        n_frames += len(got)
    neg = [frame(ref, f"negatives[{i}]") for i, ref in enumerate(labels.negatives)]
    save_chunk(root / "negatives_000.npz", **pack_raw_jpegs([b for b, _ in neg]),
               stamp_ns=np.arange(len(neg), dtype=np.int64))
    return {"spin_locations": len(labels.spins), "spin_frames": n_frames,
            "negatives": len(neg), "labels": str(labels_path)}


# -- recording from a real camera -----------------------------------------------------------------

def record_spin(bus: Any, keys: Any, cam: str, install_dir: Path, frames: int,
                timeout_s: float, bar: ProgressBar | None = None) -> dict[str, Any]:
    """Record ``frames`` frames of camera ``cam`` from the bus into the next
    ``data/<cam>/recorded/spin_NNN.npz`` (JPEGs as received, stamps, seqs, size).

    Frames are latest-only on the network, so a slow link may lose some: the gaps in seq
    are counted and reported. InstallError when no frame comes for ``timeout_s``.
    """
    from relay.messages import DecodeError, Frame, decode

    bar = bar or ProgressBar()
    got: list[Frame] = []
    bad: list[str] = []
    cond = threading.Condition()

    def on_sample(_key: str, payload: bytes) -> None:
        try:
            f = decode(payload, Frame)
        except DecodeError as exc:
            with cond:
                bad.append(str(exc))
            return
        with cond:
            if len(got) < frames and (not got or f.seq > got[-1].seq):
                got.append(f)
                cond.notify_all()

    key = keys.frame(cam)
    handle = bus.subscribe(key, on_sample)
    try:
        seen = 0
        while True:
            with cond:
                arrived = cond.wait_for(lambda n=seen: len(got) > n, timeout_s)
                seen = len(got)
            if not arrived:
                if not got:
                    raise InstallError(f"no frame of camera {cam} on {key} within "
                                       f"{timeout_s:g} s (is its camera edge running, the "
                                       "router reachable?)")
                raise InstallError(f"camera {cam}: frames stopped after {len(got)} of "
                                   f"{frames} (nothing for {timeout_s:g} s); nothing saved")
            bar("record", seen, frames)
            if seen >= frames:
                break
    finally:
        handle.undeclare()
    bar.end()
    sizes = {(f.width, f.height) for f in got}
    if len(sizes) != 1:
        raise InstallError(f"camera {cam}: the frame size changed during the recording "
                           f"({sorted(sizes)}); nothing saved")
    w, h = sizes.pop()
    first = cv2.imdecode(np.frombuffer(got[0].jpeg, np.uint8), cv2.IMREAD_COLOR)
    if first is None or first.shape[:2] != (h, w):
        raise InstallError(f"camera {cam}: frames are not {w}x{h} px JPEGs; nothing saved")
    root = install_dir / "data" / cam / "recorded"
    done = chunks(root, "spin")
    start = 0
    for p in done:
        start += validate_chunk(p, ("seq", "size"))
    path = root / f"spin_{len(done):03d}.npz"
    save_chunk(path, **pack_raw_jpegs([f.jpeg for f in got]),
               stamp_ns=np.array([f.stamp_ns for f in got], np.int64),
               seq=np.array([f.seq for f in got], np.int64),
               size=np.array([[w, h]] * len(got), np.int64))
    lost = int(got[-1].seq - got[0].seq + 1 - len(got))
    return {"path": str(path), "frames": len(got), "first_index": start,
            "last_index": start + len(got) - 1, "lost": lost, "bad_payloads": len(bad),
            "duration_s": round((got[-1].stamp_ns - got[0].stamp_ns) / 1e9, 2),
            "width": w, "height": h}


# -- the random walk over the network (real cameras and robots) ------------------------------------

def walk_boundary(mask_path: Path | None, polygon_path: Path | None, size: tuple[int, int],
                  margin_px: int) -> np.ndarray:
    """HxW bool walk boundary: a polygon file (JSON ``[[u, v], ...]`` px), or a drivable mask
    (relay.drivable.save_mask) eroded by ``margin_px``; both given: their intersection."""
    w, h = size
    out = np.ones((h, w), bool)
    if polygon_path is not None:
        try:
            pts = np.array(json.loads(polygon_path.read_text()), np.float64)
        except (OSError, ValueError) as exc:
            raise InstallError(f"--boundary {polygon_path}: not a JSON list of [u, v] points "
                               f"({exc})") from None
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.isfinite(pts).all():
            raise InstallError(f"--boundary {polygon_path}: needs at least 3 [u, v] points")
        poly = np.zeros((h, w), np.uint8)
        cv2.fillPoly(poly, [np.round(pts).astype(np.int32)], 255)
        out &= poly > 0
    if mask_path is not None:
        from relay.drivable import DrivableError, load_mask

        try:
            mask, _meta = load_mask(mask_path)
        except DrivableError as exc:
            raise InstallError(str(exc)) from None
        if mask.shape != (h, w):
            raise InstallError(f"--mask {mask_path}: {mask.shape[1]}x{mask.shape[0]} px, the "
                               f"camera sends {w}x{h} px")
        k = 2 * margin_px + 1
        out &= cv2.erode((mask > 0).astype(np.uint8),
                         cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    if not out.any():
        raise InstallError("the walk boundary is empty")
    return out


class FrameSlot:
    """The newest frame of one camera (older ones not yet taken are skipped and counted)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.frame: Any = None
        self.skipped = 0
        self.bad = 0

    def put(self, _key: str, payload: bytes) -> None:
        from relay.messages import DecodeError, Frame, decode

        try:
            f = decode(payload, Frame)
        except DecodeError:
            with self.cond:
                self.bad += 1
            return
        with self.cond:
            if self.frame is not None:
                self.skipped += 1
            self.frame = f
            self.cond.notify_all()

    def take(self, timeout_s: float) -> Any:
        with self.cond:
            if not self.cond.wait_for(lambda: self.frame is not None, timeout_s):
                return None
            f, self.frame = self.frame, None
            return f


def network_walk(bus: Any, keys: Any, cam: str, robot: str, root: Path, detector: Any,
                 boundary: np.ndarray, s: CollectSettings, timeout_s: float,
                 bar: ProgressBar, say: Callable[[str], None]) -> dict[str, Any]:
    """The random walk of :func:`relay.detector.collect.collect_walk`, over the network:
    live frames of ``cam`` -> the position detector -> the same image-space walker ->
    ``CmdVel`` to ``robot`` (stamped with the frame's stamp), recorded into
    ``root/walk_NNN.npz`` chunks of the same format. Existing chunks count towards
    ``walk_frames``. The robot is stopped at the end, on errors and on Ctrl-C; while it is
    unseen for 10 s it is held still until the installer brings it back into view.
    """
    from relay.detector.collect import _Walker  # the walker collect_walk drives with
    from relay.messages import CmdVel, encode

    done = chunks(root, "walk")
    have = sum(validate_chunk(p, ("det_center", "det_box", "straight")) for p in done)
    k = len(done)
    n_new = max(0, s.walk_frames - have)
    rng = np.random.default_rng([s.seed, 14, k])
    slot = FrameSlot()
    cmd_key = keys.cmd_vel(robot)
    handle = bus.subscribe(keys.frame(cam), slot.put)
    seq = time.time_ns()  # above any earlier run's seq: the robot edge orders by (stamp, seq)
    last_stamp = 0

    def send(v: float, w: float, stamp_ns: int) -> None:
        nonlocal seq
        seq += 1
        bus.publish(cmd_key, encode(CmdVel(robot, float(v), float(w), stamp_ns, seq, cam)),
                    latest_only=False)

    jpegs: list[bytes] = []
    chunk = WalkChunk()
    lost_frames, held, stamps = 0, 0, []
    try:
        first = []  # five frames give the frame rate (from stamps); the robot waits
        for _ in range(5):
            f = slot.take(timeout_s)
            if f is None:
                raise InstallError(f"no frames of camera {cam} on {keys.frame(cam)} within "
                                   f"{timeout_s:g} s (is its camera edge running?)")
            first.append(f)
            last_stamp = max(last_stamp, f.stamp_ns)
            send(0.0, 0.0, last_stamp)
        dt = np.diff([f.stamp_ns for f in first])
        fps = 1e9 / float(np.median(dt)) if (dt > 0).all() else 10.0
        walker = _Walker(boundary, s, fps, rng)
        say(f"camera {cam}: walking robot {robot} for {n_new} frames at {fps:.1f} fps")
        for i in range(n_new):
            f = slot.take(timeout_s)
            if f is None:
                raise InstallError(f"camera {cam}: frames stopped ({timeout_s:g} s without "
                                   f"one); {k} walk chunks kept")
            img = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
            if img is None or img.shape[:2] != boundary.shape:
                raise InstallError(f"camera {cam}: frame {f.seq} is not a {boundary.shape[1]}x"
                                   f"{boundary.shape[0]} px JPEG")
            o = detector.detect(img, with_heading=False)
            v, w = walker.command(o.seen, o.center, o.bbox)
            if walker.unseen > 10 * fps:  # out of sight for long: hold it for the installer
                if held == 0:
                    say(f"camera {cam}: robot not seen for 10 s; bring it back into view")
                v, w, held = 0.0, 0.0, held + 1
            else:
                held = 0
            straight = w == 0.0 and v > 0 and walker.straight_for > s.settle_frames
            last_stamp = max(last_stamp, f.stamp_ns)
            send(v, w, last_stamp)
            stamps.append(f.stamp_ns)
            lost_frames += not o.seen
            jpegs.append(f.jpeg)
            chunk.add(f.stamp_ns, o.seen, o.center, o.bbox, v, w, straight)
            if len(chunk) >= s.chunk_frames or i == n_new - 1:
                chunk.save(root / f"walk_{k:03d}.npz", pack_raw_jpegs(jpegs))
                jpegs.clear()
                k += 1
            bar("walk", have + i + 1, s.walk_frames)
    finally:
        handle.undeclare()
        try:
            for _ in range(3):  # reliable, but said thrice: the robot must stop
                send(0.0, 0.0, last_stamp)
        except Exception as exc:  # the session may be gone; the robot edge's watchdog stops it
            say(f"camera {cam}: could not send the stop command ({exc})")
        bar.end()
    return {"walk_frames": int(s.walk_frames), "walk_new": n_new,
            "walk_seen_share": round(1 - lost_frames / max(n_new, 1), 3),
            "walk_skipped_frames": slot.skipped, "walk_bad_payloads": slot.bad,
            "walk_blocked_turns": walker.blocked_turns,
            "walk_s": round((stamps[-1] - stamps[0]) / 1e9, 1) if len(stamps) > 1 else 0.0}


# -- command line ---------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    from relay import runtime
    from relay.runtime import ArgumentParser

    common = ArgumentParser(add_help=False)
    common.add_argument("--dir", default="install", type=Path,
                        help="installation directory (default: ./install): data/<cam>/ and "
                             "models/<cam>.pt")
    common.add_argument("--collect", action="append", default=[], metavar="KEY=VALUE",
                        help="a data collection setting (relay.detector.collect."
                             "CollectSettings), e.g. n_spins=5 walk_frames=2400; repeatable")
    common.add_argument("--train", action="append", default=[], metavar="KEY=VALUE",
                        help="a training setting (relay.detector.train.TrainSettings), e.g. "
                             "max_steps=1500 threads=2; repeatable")
    sim = ArgumentParser(add_help=False)
    sim.add_argument("--scenario", default="default",
                     help="simulator scenario: a file or a shipped name (default: default)")

    parser = ArgumentParser(prog="relay install", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="step", metavar="STEP")
    cam = sub.add_parser("camera", parents=[common, sim], help="the whole install of one "
                         "simulated camera")
    cam.add_argument("camera", help="camera id")
    every = sub.add_parser("all", parents=[common, sim], help="the whole install of every "
                           "camera of the scenario")
    every.add_argument("--jobs", type=int, default=None, help="cameras installed at once, "
                       "each in its own process (default: one per core, at most 4)")
    spins = sub.add_parser("spins", parents=[common, sim], help="labelled spins and frames "
                           "without the robot (simulator)")
    spins.add_argument("--camera", required=True, help="camera id")
    walk = sub.add_parser("walk", parents=[common, sim], help="random walks driven by the "
                          "position detector (simulator; with --robot over the network)")
    walk.add_argument("--camera", required=True, help="camera id")
    walk.add_argument("--robot", help="robot id: walk a real robot over the network, with "
                      "the frames of --camera (after `train --labels`)")
    walk.add_argument("--mask", type=Path, help="with --robot: drivable mask of the camera "
                      "(relay.drivable PNG + sidecar), eroded by boundary_margin_px")
    walk.add_argument("--boundary", type=Path, help="with --robot: walk boundary polygon, a "
                      "JSON list of [u, v] px")
    walk.add_argument("--timeout-s", type=float, default=10.0,
                      help="with --robot: give up when no frame comes for this long (s)")
    runtime.add_network_arguments(walk)
    train = sub.add_parser("train", parents=[common], help="train from the collected data "
                           "(or from recorded spins and --labels)")
    train.add_argument("--camera", required=True, help="camera id")
    train.add_argument("--labels", type=Path, help="label file of the recorded spins "
                       "(format: relay/detector/labels.py)")
    rec = sub.add_parser("record-spin", parents=[common], help="record one spin of a real "
                         "camera from the network")
    rec.add_argument("--camera", required=True, help="camera id")
    rec.add_argument("--frames", type=int, default=200,
                     help="frames to record (default 200: three turns at 10 fps)")
    rec.add_argument("--timeout-s", type=float, default=10.0,
                     help="give up when no frame comes for this long (s)")
    runtime.add_network_arguments(rec)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    except SystemExit as exc:  # --help (0) or a one-line argument error (2), in-process too
        return exc.code if isinstance(exc.code, int) else 2
    if args.step is None:
        parser.print_usage(sys.stderr)
        return 2
    bar = ProgressBar()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return _run(args, bar)
    except KeyboardInterrupt:
        bar.end()
        print("relay install: interrupted; completed steps and collected chunks are kept, "
              "run the same command again to continue", file=sys.stderr, flush=True)
        return 130
    except (InstallError, ValueError, OSError, RuntimeError) as exc:
        # ValueError covers bad names, scenario and label errors; RuntimeError the
        # detector's (DetectorError) and the network's (BusError).
        bar.end()
        print(f"relay install {args.step}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


def _run(args: argparse.Namespace, bar: ProgressBar) -> int:
    from relay.keys import check_name

    collect = apply_overrides(CollectSettings(), args.collect, "--collect")
    train = apply_overrides(TrainSettings(), args.train, "--train")
    check_settings(collect, train)
    cam = getattr(args, "camera", None)
    if cam is not None:
        check_name(cam, "camera id")
    inst = Installer(args.dir, collect, train, bar, scenario=getattr(args, "scenario",
                                                                      "default"))
    if args.step == "camera":
        inst.camera(cam)
    elif args.step == "all":
        jobs = default_jobs() if args.jobs is None else args.jobs
        if jobs < 1:
            raise InstallError(f"--jobs must be >= 1, got {jobs}")
        failed = []
        results = install_many(args.dir, inst.cameras(), collect, train, inst.scenario, jobs,
                               bar=bar)
        for c, r in results.items():  # one camera's failure does not stop the others
            if isinstance(r, str):
                print(f"relay install all: camera {c} failed: {r}", file=sys.stderr)
                failed.append(c)
            else:
                print(f"{c}: {r['model']} version {r['version']}, {r['install_s']} s")
        if failed:
            print(f"relay install all: error: cameras {', '.join(failed)} failed; the others "
                  "are installed", file=sys.stderr)
            return 1
    elif args.step == "spins":
        inst.spins(cam)
    elif args.step == "walk" and args.robot is None:
        if args.mask or args.boundary:
            raise InstallError("--mask and --boundary are for the walk of a real robot "
                               "(--robot); the simulator's walk uses the drivable region")
        inst.walk(cam)
    elif args.step == "walk":
        return _remote_walk(args, inst)
    elif args.step == "train":
        if args.labels is not None and not args.labels.is_file():
            raise InstallError(f"--labels {args.labels}: no such label file")
        out = inst.train_camera(cam, args.labels)
        print(f"camera {cam}: {out['model']} version {out['version']} "
              f"({'position only' if out['stage'] == 'position' else 'position + heading'})")
    elif args.step == "record-spin":
        return _record(args, inst, bar)
    return 0


def _remote_walk(args: argparse.Namespace, inst: Installer) -> int:
    from relay import runtime
    from relay.bus import ZenohBus
    from relay.keys import Keys, check_name

    check_name(args.robot, "robot id")
    if args.mask is None and args.boundary is None:
        raise InstallError("--robot needs a walk boundary: --mask FILE and/or --boundary FILE")
    if not (math.isfinite(args.timeout_s) and args.timeout_s > 0):
        raise InstallError(f"--timeout-s: must be > 0 s, got {args.timeout_s}")
    bus = ZenohBus.open(runtime.network_options(args), "install")
    try:
        inst.remote_walk(args.camera, bus, Keys(args.prefix), args.robot, args.mask,
                         args.boundary, args.timeout_s)
    finally:
        bus.close()
    return 0


def _record(args: argparse.Namespace, inst: Installer, bar: ProgressBar) -> int:
    from relay import runtime
    from relay.bus import ZenohBus
    from relay.keys import Keys

    if args.frames < 2:
        raise InstallError(f"--frames: a spin needs at least 2 frames, got {args.frames}")
    if not (math.isfinite(args.timeout_s) and args.timeout_s > 0):
        raise InstallError(f"--timeout-s: must be > 0 s, got {args.timeout_s}")
    data = CameraData(inst.dir, args.camera)
    data.claim_source({"kind": "recorded"})
    bus = ZenohBus.open(runtime.network_options(args), "install")
    try:
        out = record_spin(bus, Keys(args.prefix), args.camera, inst.dir, args.frames,
                          args.timeout_s, bar)
    finally:
        bus.close()
    print(f"camera {args.camera}: recorded {out['frames']} frames ({out['width']}x"
          f"{out['height']} px, {out['duration_s']} s, {out['lost']} lost on the network) "
          f"into {out['path']}: label-file frame indices {out['first_index']}.."
          f"{out['last_index']}")
    return 0


__all__ = ["CameraBar", "InstallError", "Installer", "ProgressBar", "default_jobs",
           "install_many", "main", "record_spin"]
