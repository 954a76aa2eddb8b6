"""`relay install`: argument errors, a resumable tiny simulated install, Ctrl-C, and the
real-camera path (record a spin from the network, train from a hand-made label file)."""

from __future__ import annotations

import json
import os
import signal
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from support import eventually

from edge.sim.scenario import SCENARIO_DIR, load_scenario
from edge.sim.world import World
from relay import cli, install
from relay import messages as m
from relay.detector.collect import chunks, load_kind
from relay.detector.model import DetectorOutput, load_checkpoint
from relay.install import ProgressBar
from relay.keys import Keys

K = Keys()
# Small enough for seconds, large enough that the walk's detector sees the robot.
TINY = ["--collect", "n_spins=3", "--collect", "spin_turns=0.4", "--collect", "n_negatives=20",
        "--collect", "walk_frames=300", "--collect", "chunk_frames=150",
        "--train", "max_steps=20", "--train", "batch=8", "--train", "eval_every=10",
        "--train", "patience=10"]


class TruthDetector:
    """Test double for the walk's detector: the simulator's truth (tests only), so that the
    orchestration is tested without the minutes of training a walk-worthy detector takes."""

    def __init__(self, world, cam):
        self.world, self.cam = world, cam

    def detect(self, frame, with_heading=True):
        t = self.world.truth(self.cam)
        if not t.visible:
            return DetectorOutput(False)
        return DetectorOutput(True, t.bbox, t.center, None, 1.0)


def walk_on_truth(monkeypatch, scenario="default") -> list[World]:
    """Walks driven by the truth of the world each step gets, instead of the tiny
    detector; returns the worlds the installers made, newest last."""
    import relay.detector.model as model

    worlds: list[World] = []

    def step_world(_self) -> World:
        worlds.append(World(load_scenario(SCENARIO_DIR / f"{scenario}.json5")))
        return worlds[-1]

    monkeypatch.setattr(install.Installer, "step_world", step_world)
    # The walk makes its detector right after its world: the newest is the walk's.
    monkeypatch.setattr(model, "Detector", lambda _model, cam: TruthDetector(worlds[-1], cam))
    # The truth detector reads the world, which a walk rendering ahead moves on meanwhile.
    monkeypatch.setattr(install, "side_by_side", lambda _threads: False)
    return worlds


def relay_install(capsys, *args: str) -> tuple[int, str, str]:
    code = cli.main(["install", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("args, text", [
    ([], "usage: relay install"),
    (["camera"], "the following arguments are required: camera"),
    (["spins"], "the following arguments are required: --camera"),
    (["camera", "99"], "unknown camera '99' in scenario 'default'"),
    (["camera", "a/b"], "invalid camera id 'a/b'"),
    (["camera", "7", "--scenario", "nowhere"], "scenario 'nowhere' is neither a file"),
    (["camera", "7", "--collect", "n_spins"], "--collect 'n_spins': expected KEY=VALUE"),
    (["camera", "7", "--collect", "bogus=1"], "--collect bogus: unknown setting"),
    (["camera", "7", "--train", "max_steps=many"], "--train max_steps: expected int"),
    (["camera", "7", "--collect", "n_spins=0"], "--collect n_spins: must be > 0"),
    (["train", "--camera", "7"], "camera 7: nothing collected"),
    (["train", "--camera", "7", "--labels", "missing.json"], "no such label file"),
    (["walk", "--camera", "7"], "step 'position' is not complete; run `relay install train"),
    (["record-spin", "--camera", "7", "--frames", "1"], "a spin needs at least 2 frames"),
    (["walk", "--camera", "7", "--robot", "r1"], "--robot needs a walk boundary"),
    (["walk", "--camera", "7", "--mask", "m.png"], "--mask and --boundary are for the walk"),
    (["walk", "--camera", "7", "--robot", "r/1", "--boundary", "b.json"], "invalid robot id"),
])
def test_argument_errors_are_one_line_and_non_zero(capsys, tmp_path, monkeypatch, args, text):
    monkeypatch.chdir(tmp_path)
    code, _out, err = relay_install(capsys, *args, *(["--dir", "d"] if len(args) > 1 else []))
    assert code == 2
    assert text in err and len(err.strip().splitlines()) == 1, err


def test_a_file_in_place_of_the_install_dir_is_refused(capsys, tmp_path):
    (tmp_path / "f").write_text("x")
    code, _, err = relay_install(capsys, "camera", "7", "--dir", str(tmp_path / "f"))
    assert code == 2 and "not a directory" in err


def _mtimes(paths):
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in paths}


def test_interrupted_install_keeps_its_data_and_the_rerun_reuses_completed_steps(
        capsys, tmp_path, monkeypatch):
    walk_on_truth(monkeypatch)
    d = str(tmp_path)
    root = tmp_path / "data" / "7"
    import relay.detector.train as train

    def interrupted(*_a, **_k):
        raise KeyboardInterrupt  # Ctrl-C while the refiner trains

    with monkeypatch.context() as patch:
        patch.setattr(train, "train_refiner", interrupted)
        code, out, err = relay_install(capsys, "camera", "7", "--dir", d, *TINY)
    assert code == 130
    assert err.strip().splitlines()[-1].startswith("relay install: interrupted;")
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["steps"]["spins"]["done"] and not manifest["steps"]["position"]["done"]
    spins = chunks(root, "spins") + chunks(root, "negatives")
    assert len(spins) == 4 and not (root / "position.pt").exists()
    before = _mtimes(spins)

    code, out, err = relay_install(capsys, "camera", "7", "--dir", d, *TINY)
    assert code == 0, err
    assert "camera 7: spins: complete, reused" in out
    assert _mtimes(chunks(root, "spins") + chunks(root, "negatives")) == before
    assert "position" in err and "walk" in err and "orientation" in err  # progress bars
    ck = load_checkpoint(tmp_path / "models" / "7.pt")
    assert ck.camera_id == "7" and ck.data_summary["stages"] == install.STAGES_ALL
    assert ck.data_summary["heading_labels"] > 0
    manifest = json.loads((root / "manifest.json").read_text())
    assert all(manifest["steps"][s]["done"] for s in ("spins", "position", "walk",
                                                      "orientation"))
    model = (tmp_path / "models" / "7.pt").read_bytes()

    code, out, _ = relay_install(capsys, "camera", "7", "--dir", d, *TINY)
    assert code == 0
    assert [line.split(": ")[1] for line in out.splitlines() if "reused" in line] == [
        "spins", "position", "walk", "orientation"]
    assert (tmp_path / "models" / "7.pt").read_bytes() == model
    # The thread count says how a step runs, not what it makes: nothing is redone.
    code, out, _ = relay_install(capsys, "camera", "7", "--dir", d, *TINY, "--train",
                                 "threads=2")
    assert code == 0 and out.count("complete, reused") == 4

    # Other collection settings would mix two datasets: refused, nothing touched.
    code, _, err = relay_install(capsys, "spins", "--camera", "7", "--dir", d, *TINY,
                                 "--collect", "n_spins=4")
    assert code == 2 and "other settings (n_spins 3 -> 4)" in err
    # Damaged outputs are not reused: a lost walk chunk is collected again.
    chunks(root, "walk")[-1].unlink()
    code, out, _ = relay_install(capsys, "walk", "--camera", "7", "--dir", d, *TINY)
    assert code == 0 and "walk: 300 frames (150 new;" in out
    # A walk the simulator made another way (an older release's leg places) is walked again.
    import relay.detector.collect as collect

    monkeypatch.setattr(collect, "SIM_WALK_VERSION", collect.SIM_WALK_VERSION + 1)
    code, out, _ = relay_install(capsys, "walk", "--camera", "7", "--dir", d, *TINY)
    assert code == 0 and "2 old walk chunks removed" in out
    assert "walk: 300 frames (300 new;" in out


def test_a_walk_resumed_after_the_spins_is_the_walk_of_an_uninterrupted_install(
        capsys, tmp_path, monkeypatch):
    """Each collection step gets a world of its own: the walk of an install stopped after
    its spins and run again is, frame for frame, that of an install run at once (and not
    another draw of the sensor noise, whose clock the spins had moved on)."""
    walk_on_truth(monkeypatch)
    at_once, resumed = tmp_path / "at_once", tmp_path / "resumed"
    assert relay_install(capsys, "camera", "7", "--dir", str(at_once), *TINY)[0] == 0
    assert relay_install(capsys, "spins", "--camera", "7", "--dir", str(resumed), *TINY)[0] == 0
    code, out, _ = relay_install(capsys, "camera", "7", "--dir", str(resumed), *TINY)
    assert code == 0 and "camera 7: spins: complete, reused" in out
    walks = [load_kind(d / "data" / "7", "walk") for d in (at_once, resumed)]
    assert len(walks[0]) == len(walks[1]) == 2
    for a, b in zip(*walks, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_install_all_installs_every_camera_of_the_scenario(capsys, tmp_path, monkeypatch):
    worlds = walk_on_truth(monkeypatch, "two_rooms")
    smaller = ["--collect", "n_spins=2", "--collect", "spin_turns=0.3", "--collect",
               "n_negatives=10", "--collect", "walk_frames=400", "--collect", "chunk_frames=400",
               "--train", "max_steps=10", "--train", "batch=8", "--train", "eval_every=10"]
    # --jobs 1: the truth-driven walk double lives in this process, not in workers.
    code, out, err = relay_install(capsys, "all", "--scenario", "two_rooms", "--dir",
                                   str(tmp_path), "--jobs", "1", *smaller)
    assert code == 0, err
    for cam in worlds[0].camera_ids:
        assert load_checkpoint(tmp_path / "models" / f"{cam}.pt").camera_id == cam
        assert f"camera {cam}: installed" in out


def test_parallel_installs_run_in_worker_processes_and_report_per_camera(tmp_path):
    """Two cameras at once: each worker collects and trains its camera; what stops one (a
    tiny position detector that follows too little of its walk to label headings) comes
    back naming that camera, and whatever it collected stays on disk for a re-run."""
    from relay.detector.collect import CollectSettings
    from relay.detector.train import TrainSettings

    def tiny(flag):
        return [TINY[i + 1] for i in range(0, len(TINY), 2) if TINY[i] == flag]

    collect = install.apply_overrides(CollectSettings(), tiny("--collect"), "--collect")
    train = install.apply_overrides(TrainSettings(), tiny("--train"), "--train")
    results = install.install_many(tmp_path, ["7", "8"], collect, train, "default", jobs=2,
                                   say=lambda _text: None)
    assert list(results) == ["7", "8"]
    for cam, result in results.items():
        root = tmp_path / "data" / cam
        assert (root / "position.pt").is_file() and chunks(root, "walk")
        if isinstance(result, str):
            assert result.startswith(f"camera {cam}: orientation:"), result
        else:
            assert load_checkpoint(result["model"]).camera_id == cam


def test_install_all_refuses_bad_jobs(capsys, tmp_path):
    code, _out, err = relay_install(capsys, "all", "--dir", str(tmp_path), "--jobs", "0")
    assert code == 2 and "--jobs must be >= 1" in err
    code, _out, err = relay_install(capsys, "all", "--dir", str(tmp_path), "--jobs", "x")
    assert code == 2 and "--jobs" in err


def test_ctrl_c_stops_a_collection_cleanly_and_the_rerun_continues(children, tmp_path,
                                                                    capsys):
    # Ten spins of three turns: ~6 s of collection left after the first (one turn each
    # left ~2 s, and a CI machine busy with another test run read the progress line late),
    # so the interrupt lands in the middle even on a loaded machine.
    args = ["spins", "--camera", "7", "--dir", str(tmp_path), "--collect", "n_spins=10",
            "--collect", "spin_turns=3.0", "--collect", "n_negatives=10"]
    proc = children.relay("install", *args)
    assert children.wait_for(proc, "] 1/10", timeout=60)  # the first spin is on disk
    proc.send_signal(signal.SIGINT)
    text = children.output(proc)
    assert proc.returncode == 130, text
    assert "relay install: interrupted;" in text and "Traceback" not in text
    root = tmp_path / "data" / "7"
    kept = chunks(root, "spins")
    assert 1 <= len(kept) < 10
    for p in kept:
        install.validate_chunk(p, ("boxes", "centers"))
    assert not list(root.glob(".*.tmp"))  # no half-written file left behind
    before = _mtimes(kept)
    code, out, _ = relay_install(capsys, *args)
    assert code == 0
    assert f"10 spins ({10 - len(kept)} new)" in out
    assert {k: v for k, v in _mtimes(chunks(root, "spins")).items() if k in before} == before


def _proc_state(pid: int) -> tuple[str, int, bytes] | None:
    """(state, parent pid, command line) of a process from /proc, None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    state, ppid = stat.rsplit(")", 1)[1].split()[:2]
    return state, int(ppid), cmdline


def _workers_of(parent: int) -> set[int]:
    """The install workers (spawned children) of ``parent``."""
    found = set()
    for entry in Path("/proc").iterdir():
        info = _proc_state(int(entry.name)) if entry.name.isdigit() else None
        if info and info[1] == parent and b"spawn_main" in info[2]:
            found.add(int(entry.name))
    return found


def _running(pids: set[int]) -> set[int]:
    return {p for p in pids if (info := _proc_state(p)) is not None and info[0] != "Z"}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_parallel_install_workers_stop_with_their_parent(children, tmp_path, sig):
    """A SIGTERM to `relay install all` alone (``kill``, a service manager; Ctrl-C in a
    terminal reaches the workers too) stops its workers at once and exits 130, and no
    camera queued behind them is started; killed with SIGKILL it cannot tell them, and
    they stop by themselves when they see their parent gone. Either way what was
    collected stays valid on disk."""
    proc = children.relay("install", "all", "--scenario", "two_rooms", "--dir",
                          str(tmp_path), "--jobs", "2", "--collect", "n_spins=10",
                          "--collect", "spin_turns=3.0", "--collect", "n_negatives=10")
    assert children.wait_for(proc, "] 1/10", timeout=120)  # a worker collects its spins
    workers = _workers_of(proc.pid)
    try:
        assert len(workers) == 2
        proc.send_signal(sig)
        text = children.output(proc, timeout=60)
        if sig == signal.SIGTERM:
            assert proc.returncode == 130, text
            assert "relay install: interrupted;" in text and "Traceback" not in text
        stopped = eventually(lambda: not _running(workers), timeout=60)
        assert stopped, f"workers still running after their parent stopped: {_running(workers)}"
    finally:
        for pid in _running(workers):  # a failed test leaves no worker installing on
            os.kill(pid, signal.SIGKILL)
    assert not (tmp_path / "models").exists() or not list((tmp_path / "models").glob("*.pt"))
    for cam in ("A", "B"):
        root = tmp_path / "data" / cam
        for p in chunks(root, "spins"):
            install.validate_chunk(p, ("boxes", "centers"))
        assert not list(root.glob(".*.tmp"))
    assert not (tmp_path / "data" / "C").exists()  # never started


def test_progress_bar_redraws_one_line_on_a_terminal_and_prints_lines_otherwise():
    class Stream:
        def __init__(self, tty):
            self.text, self.tty = "", tty

        def write(self, s):
            self.text += s

        def flush(self):
            pass

        def isatty(self):
            return self.tty

    now = [0.0]
    tty, plain = Stream(True), Stream(False)
    for stream in (tty, plain):
        bar = ProgressBar(stream, width=10, interval_s=2.0, clock=lambda: now[0])
        now[0] = 0.0
        for step in range(1, 11):
            now[0] += 0.5
            bar("walk", step, 10, {"loss": 1.0, "err": 0.25})
        bar.end()
    assert tty.text.count("\r") == 10 and tty.text.count("\n") == 1
    assert "[##########] 10/10" in tty.text and "err=0.25" in tty.text
    assert "loss" not in tty.text
    lines = plain.text.splitlines()
    assert "\r" not in plain.text and 2 <= len(lines) <= 4  # first, every 2 s, last
    assert lines[0].startswith("walk") and "10/10" in lines[-1]


# -- the real-camera path -------------------------------------------------------------------------

W, H = 160, 120
BACKGROUND = np.random.default_rng(5).integers(60, 110, (H, W, 3), dtype=np.uint8)


def robot_frame(center, heading):
    """The empty scene with a white disc and a dark nose: a stand-in robot."""
    img = BACKGROUND.copy()
    if center is not None:
        u, v = (round(c) for c in center)
        cv2.circle(img, (u, v), 9, (235, 235, 235), -1)
        nose = (round(u + 7 * np.cos(heading)), round(v + 7 * np.sin(heading)))
        cv2.circle(img, nose, 3, (20, 20, 120), -1)
    return img


def jpeg(img) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def record(make_bus, router, tmp_path, images, cam="c1"):
    """`relay install record-spin` in a thread while a camera publishes ``images``."""
    publisher = make_bus()
    result: list[int] = []
    worker = threading.Thread(target=lambda: result.append(install.main([
        "record-spin", "--camera", cam, "--dir", str(tmp_path), "--frames", str(len(images)),
        "--timeout-s", "10", "--connect", router.endpoint, "--mode", "client"])))
    worker.start()
    try:
        assert publisher.wait_for_subscribers(K.frame(cam), 20)
        for seq, img in enumerate(images):
            publisher.publish(K.frame(cam), m.encode(m.Frame(cam, seq, 10**8 * seq, W, H,
                                                             jpeg(img))), latest_only=False)
    finally:
        worker.join(30)
    assert result == [0]


SPINS = [((40.0, 40.0), 12), ((110.0, 80.0), 12), ((70.0, 95.0), 12)]


def box(c):
    return [c[0] - 9.5, c[1] - 9.5, c[0] + 9.5, c[1] + 9.5]


def record_and_label(make_bus, router, tmp_path):
    """Three recorded spins and an empty scene, and their hand-made label file."""
    for center, n in SPINS:
        record(make_bus, router, tmp_path, [robot_frame(center, 2 * np.pi * i / n)
                                            for i in range(n)])
    record(make_bus, router, tmp_path, [robot_frame(None, 0)] * 6)  # nobody in view
    doc = {"version": 1, "camera": "c1", "width": W, "height": H,
           "spins": [{"frames": list(range(12 * k, 12 * k + 12)), "first_box": box(c),
                      "last_box": box(c)} for k, (c, _) in enumerate(SPINS)],
           "negatives": list(range(36, 42))}
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps(doc))
    return labels, doc


TRAIN_TINY = ["--train", "max_steps=40", "--train", "eval_every=20", "--train", "batch=8"]


def test_record_spins_then_train_from_a_hand_made_label_file(make_bus, router, tmp_path,
                                                             capsys):
    spins = SPINS
    for center, n in spins:
        record(make_bus, router, tmp_path, [robot_frame(center, 2 * np.pi * i / n)
                                            for i in range(n)])
    record(make_bus, router, tmp_path, [robot_frame(None, 0)] * 6)  # nobody in view
    out = capsys.readouterr().out
    assert "recorded 12 frames" in out and "label-file frame indices 12..23" in out
    rec = chunks(tmp_path / "data" / "c1" / "recorded", "spin")
    assert len(rec) == 4
    # One more spin as image files beside the label file (the other way to give frames).
    files = []
    for i in range(8):
        name = f"extra_{i}.png"
        cv2.imwrite(str(tmp_path / name), robot_frame((120.0, 30.0), i))
        files.append(name)

    doc = {"version": 1, "camera": "c1", "width": W, "height": H,
           "spins": [{"frames": list(range(12 * k, 12 * k + 12)), "first_box": box(c),
                      "last_box": box(c)} for k, (c, _) in enumerate(spins)]
           + [{"frames": files, "first_box": box((120, 30)), "last_box": box((120, 30)),
               "first_center": [120, 30], "last_center": [120, 30]}],
           "negatives": list(range(36, 42))}
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps(doc))
    args = ["train", "--camera", "c1", "--labels", str(labels), "--dir", str(tmp_path),
            *TRAIN_TINY]
    code, out, err = relay_install(capsys, *args)
    assert code == 0, err
    assert "4 labelled spins (44 frames), 6 without the robot" in out and "position only" in out
    ck = load_checkpoint(tmp_path / "models" / "c1.pt")
    assert ck.camera_id == "c1" and (ck.config.frame_w, ck.config.frame_h) == (W, H)
    assert ck.data_summary["stages"] == install.STAGES_POSITION
    spin0 = np.load(tmp_path / "data" / "c1" / "spins_000.npz")
    np.testing.assert_allclose(spin0["centers"], np.tile([40.0, 40.0], (12, 1)))
    assert bytes(spin0["jpeg"][spin0["jpeg_off"][0]:spin0["jpeg_off"][1]]) == jpeg(
        robot_frame((40.0, 40.0), 0.0))  # frames kept as received, not re-encoded

    code, out, _ = relay_install(capsys, *args)
    assert code == 0 and "labels: complete, reused" in out and "position: complete, reused" in out


@pytest.mark.parametrize("change, text", [
    ({"camera": "c2"}, "labels of camera 'c2', not 'c1'"),
    ({"spins": [{"frames": [0, 99], "first_box": [1, 1, 9, 9], "last_box": [1, 1, 9, 9]}]},
     "spins[0].frames[1]: frame 99 does not exist (4 recorded frames)"),
    ({"width": 320, "height": 240}, "labels for 320x240 px, the recordings are 160x120 px"),
    ({"spins": [{"frames": [0, 1], "first_box": [5, 1, 2, 9], "last_box": [1, 1, 9, 9]}]},
     "spins[0].first_box: needs x0 < x1"),
])
def test_label_file_errors_name_the_field(make_bus, router, tmp_path, capsys, change, text):
    record(make_bus, router, tmp_path, [robot_frame((40.0, 40.0), i) for i in range(4)])
    doc = {"version": 1, "camera": "c1", "width": W, "height": H,
           "spins": [{"frames": [0, 3], "first_box": [30, 30, 50, 50],
                      "last_box": [30, 30, 50, 50]}], **change}
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps(doc))
    capsys.readouterr()
    code, _, err = relay_install(capsys, "train", "--camera", "c1", "--labels", str(labels),
                                 "--dir", str(tmp_path))
    assert code == 2 and text in err and len(err.strip().splitlines()) == 1, err


def test_record_spin_without_a_camera_times_out_with_one_line(router, tmp_path, capsys):
    code, _, err = relay_install(capsys, "record-spin", "--camera", "c9", "--dir",
                                 str(tmp_path), "--timeout-s", "0.3", "--connect",
                                 router.endpoint, "--mode", "client")
    assert code == 2 and "no frame of camera c9" in err and len(err.strip().splitlines()) == 1
    assert not chunks(tmp_path / "data" / "c9" / "recorded", "spin")


class DiscWorld:
    """A robot in image space for the network walk: frames out, commands in, in lockstep."""

    PX_PER_M = 30.0  # a robot 3 m away: 9 px/s at 0.3 m/s

    def __init__(self):
        self.u, self.v, self.heading = 80.0, 60.0, 0.3
        self.commands: list[m.CmdVel] = []
        self.track: list[tuple[float, float]] = []
        self.changed = threading.Condition()

    def on_cmd(self, _key, payload):
        with self.changed:
            self.commands.append(m.decode(payload, m.CmdVel))
            self.changed.notify_all()

    def detect(self, frame, with_heading=True):  # the walk's detector double (tests only)
        c = (self.u, self.v)
        return DetectorOutput(True, tuple(box(c)), c, None, 1.0)

    def step(self, cmd: m.CmdVel, dt: float) -> None:
        self.track.append((self.u, self.v))
        self.heading += cmd.w * dt  # image heading; the sign convention does not matter here
        self.u += cmd.v * dt * self.PX_PER_M * np.cos(self.heading)
        self.v += cmd.v * dt * self.PX_PER_M * np.sin(self.heading)


def test_walk_over_the_network_then_train_headings(make_bus, router, tmp_path, capsys,
                                                   monkeypatch):
    import relay.detector.model as model

    labels, _ = record_and_label(make_bus, router, tmp_path)
    assert install.main(["train", "--camera", "c1", "--labels", str(labels), "--dir",
                         str(tmp_path), *TRAIN_TINY]) == 0
    world = DiscWorld()
    monkeypatch.setattr(model, "Detector", lambda _model, _cam: world)
    boundary = tmp_path / "boundary.json"
    boundary.write_text(json.dumps([[25, 20], [135, 20], [135, 100], [25, 100]]))
    camera = make_bus()
    camera.subscribe(K.cmd_vel("r1"), world.on_cmd)
    result: list[int] = []
    finished = threading.Event()

    def walk():
        result.append(install.main([
            "walk", "--camera", "c1", "--robot", "r1", "--boundary", str(boundary), "--dir",
            str(tmp_path), "--connect", router.endpoint, "--mode", "client", "--collect",
            "walk_frames=400", "--collect", "chunk_frames=200"]))
        finished.set()
        with world.changed:
            world.changed.notify_all()

    walker = threading.Thread(target=walk)
    walker.start()
    try:
        assert camera.wait_for_subscribers(K.frame("c1"), 20)
        seq = 0
        while not finished.is_set():  # one frame, then wait for its command, then move
            stamp = 10**8 * (seq + 1)
            camera.publish(K.frame("c1"), m.encode(m.Frame("c1", seq, stamp, W, H, jpeg(
                robot_frame((world.u, world.v), world.heading)))), latest_only=False)
            with world.changed:
                world.changed.wait_for(lambda s=stamp: finished.is_set() or any(
                    c.stamp_ns == s for c in world.commands), 30)
            done = [c for c in world.commands if c.stamp_ns == stamp]
            if not done:
                break
            world.step(done[0], 0.1)
            seq += 1
    finally:
        walker.join(30)
    assert result == [0]
    assert seq == 405  # five frames for the frame rate, then the walk
    moving = [c for c in world.commands if c.v > 0]
    turning = [c for c in world.commands if c.w != 0]
    assert moving and turning  # it drove straight and turned at the boundary
    assert world.commands[-1].v == 0 and world.commands[-1].w == 0  # stopped at the end
    track = np.array(world.track)
    inside = (track[:, 0] >= 25) & (track[:, 0] <= 135) & (track[:, 1] >= 20) & (
        track[:, 1] <= 100)
    out_px = np.maximum.reduce([25 - track[:, 0], track[:, 0] - 135, 20 - track[:, 1],
                                track[:, 1] - 100, np.zeros(len(track))])
    # The walker turns when it finds itself outside (and tolerates a little after a turn).
    assert inside.mean() > 0.3 and out_px.max() < 30, (inside.mean(), out_px.max())
    root = tmp_path / "data" / "c1"
    assert [install.validate_chunk(p, ("straight",)) for p in chunks(root, "walk")] == [200,
                                                                                        200]
    monkeypatch.undo()
    capsys.readouterr()
    code, out, err = relay_install(capsys, "train", "--camera", "c1", "--dir", str(tmp_path),
                                   *TRAIN_TINY)
    assert code == 0, err
    assert "position: complete, reused" in out and "position + heading" in out
    ck = load_checkpoint(tmp_path / "models" / "c1.pt")
    assert ck.data_summary["stages"] == install.STAGES_ALL and ck.data_summary[
        "heading_labels"] > 0


def test_threads_default_to_every_core_shared_among_parallel_installs(monkeypatch):
    import os

    from relay.detector.train import TrainSettings, torch_threads

    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert torch_threads(0) == 8 and torch_threads(0, 2) == 4 and torch_threads(0, 16) == 1
    assert torch_threads(3) == 3 and torch_threads(3, 2) == 3  # given: as given
    with pytest.raises(install.InstallError, match="threads"):
        install.check_settings(install.CollectSettings(), TrainSettings(threads=-1))
    assert install.same_settings({"lr": 1.0, "threads": 1}, {"lr": 1.0, "threads": 0})
    assert not install.same_settings({"lr": 1.0, "threads": 1}, {"lr": 2.0, "threads": 1})
    assert not install.same_settings(None, {"lr": 1.0})
