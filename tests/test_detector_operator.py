"""The detector operator: a Detection per frame, lazy (re)loading, bad checkpoints, staleness."""

from __future__ import annotations

import logging
import math
import threading

import cv2
import numpy as np
import pytest
import torch
from support import Signal

from operators.detector import DetectorOperator, DetectorOperatorSettings
from relay import config
from relay import messages as m
from relay.detector.model import DetectorConfig, DetectorModel, load_checkpoint, save_checkpoint
from relay.fakebus import FakeBus, OperatorHarness
from relay.keys import Keys
from relay.runtime import Runner

K = Keys()
W, H = 160, 120
CFG = DetectorConfig(frame_w=W, frame_h=H)


def make_model(seed: int = 0, seen: bool = True, cfg: DetectorConfig = CFG) -> DetectorModel:
    """An untrained model; ``seen`` biases it to report the robot in every frame."""
    torch.manual_seed(seed)
    model = DetectorModel(cfg).eval()
    if seen:
        with torch.no_grad():
            model.position.head.bias[0] = 6.0  # heatmap peak far above the threshold
            model.refiner.fc[-1].bias[6] = 6.0  # objectness ~1
    return model


def install(model_dir, cam: str, seed: int = 0, camera_id: str | None = None,
            stages: list[str] | None = None, cfg: DetectorConfig = CFG) -> str:
    summary = {} if stages is None else {"stages": stages}
    path = save_checkpoint(model_dir / f"{cam}.pt", make_model(seed, cfg=cfg), cfg,
                           camera_id or cam, summary, {})
    return load_checkpoint(path).version


def frame(cam: str, seq: int, w: int = W, h: int = H) -> m.Frame:
    rng = np.random.default_rng(seq)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return m.Frame(cam, seq, 1_000_000 * seq + 7, w, h, buf.tobytes())


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def harness(model_dir, cameras=("*",), clock=None, **kw) -> OperatorHarness:
    settings = config.load(DetectorOperatorSettings, cameras=cameras,
                           model_dir=str(model_dir), **kw)
    return OperatorHarness(DetectorOperator(settings, clock=clock or Clock()))


def errors(caplog, cam: str) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.levelno >= logging.ERROR and f"camera {cam}:" in r.getMessage()]


def test_every_frame_gets_a_detection_with_its_seq_and_stamp(tmp_path):
    version = install(tmp_path, "7")
    h = harness(tmp_path, cameras=("7",))
    assert [s.key_expr for s in h.ctx.subscriptions] == [K.frame("7")]
    for seq in range(5):
        out = h.send(K.frame("7"), frame("7", seq))
        assert len(out) == 1
        key, det = out[0]
        assert key == K.detection("7")
        assert (det.cam, det.seq, det.stamp_ns) == ("7", seq, 1_000_000 * seq + 7)
        assert det.seen and det.center is not None and det.heading is not None
        assert (det.width, det.height, det.detector) == (W, H, version)
        m.decode(m.encode(det), m.Detection)  # a valid wire message


def test_not_seen_frames_get_a_detection_too(tmp_path):
    save_checkpoint(tmp_path / "7.pt", make_model(seen=False), CFG, "7", {}, {})
    h = harness(tmp_path)
    out = h.send(K.frame("7"), frame("7", 3))
    assert [(d.seq, d.seen, d.bbox) for _, d in out] == [(3, False, None)]


def test_one_wildcard_subscription_serves_several_cameras(tmp_path):
    versions = {cam: install(tmp_path, cam, seed=i) for i, cam in enumerate(("7", "8"))}
    assert versions["7"] != versions["8"]
    h = harness(tmp_path)
    assert [s.key_expr for s in h.ctx.subscriptions] == [K.frame("*")]
    for seq in range(3):
        for cam in ("8", "7"):
            h.send(K.frame(cam), frame(cam, seq))
    got = [(k, d.cam, d.seq, d.detector) for k, d in h.outputs]
    assert got == [(K.detection(c), c, s, versions[c]) for s in range(3) for c in ("8", "7")]


def test_a_list_of_cameras_subscribes_to_each_and_only_those(tmp_path):
    install(tmp_path, "7")
    install(tmp_path, "9")
    h = harness(tmp_path, cameras=("7", "8"))
    assert sorted(s.key_expr for s in h.ctx.subscriptions) == [K.frame("7"), K.frame("8")]
    assert h.send(K.frame("9"), frame("9", 0)) == []  # not subscribed
    assert len(h.send(K.frame("7"), frame("7", 0))) == 1


def test_missing_checkpoint_is_reported_once_while_other_cameras_are_served(tmp_path, caplog):
    install(tmp_path, "7")
    clock = Clock()
    h = harness(tmp_path, clock=clock, error_log_period_s=30.0)
    with caplog.at_level(logging.INFO):
        for seq in range(5):
            assert h.send(K.frame("8"), frame("8", seq)) == []
            assert len(h.send(K.frame("7"), frame("7", seq))) == 1
    logged = errors(caplog, "8")
    assert len(logged) == 1, logged
    assert str(tmp_path / "8.pt") in logged[0] and "no checkpoint file" in logged[0]
    assert h.ctx.stats.get("checkpoint:8").handler_errors == 5
    assert h.ctx.stats.get("checkpoint:8").last_error == "no checkpoint file"
    assert not errors(caplog, "7")
    clock.now += 31.0  # the same problem is logged again only after the period
    with caplog.at_level(logging.INFO):
        h.send(K.frame("8"), frame("8", 5))
        h.send(K.frame("8"), frame("8", 6))
    assert len(errors(caplog, "8")) == 2


@pytest.mark.parametrize("case", ["garbage", "truncated", "other-camera", "resolution"])
def test_unusable_checkpoint_is_reported_and_nothing_is_published(tmp_path, caplog, case):
    install(tmp_path, "7")
    path = tmp_path / "8.pt"
    if case == "garbage":
        path.write_bytes(b"not a checkpoint at all")
        reason = "corrupt checkpoint"
    elif case == "truncated":
        install(tmp_path, "8")
        path.write_bytes(path.read_bytes()[:5000])
        reason = "corrupt checkpoint"
    elif case == "other-camera":
        install(tmp_path, "8", camera_id="3")
        reason = "for camera '3'"
    else:
        install(tmp_path, "8", cfg=DetectorConfig(frame_w=320, frame_h=240))
        reason = "trained for 320x240 px but the camera sends 160x120 px"
    h = harness(tmp_path)
    with caplog.at_level(logging.INFO):
        for seq in range(4):
            assert h.send(K.frame("8"), frame("8", seq)) == []
            assert len(h.send(K.frame("7"), frame("7", seq))) == 1
    logged = errors(caplog, "8")
    assert len(logged) == 1 and reason in logged[0] and str(path) in logged[0], logged
    assert h.ctx.stats.get("checkpoint:8").handler_errors == 4


def test_recovers_when_a_valid_checkpoint_appears_and_reloads_a_reinstall(tmp_path, caplog):
    h = harness(tmp_path)
    with caplog.at_level(logging.INFO):
        assert h.send(K.frame("7"), frame("7", 0)) == []
        first = install(tmp_path, "7", seed=1)
        out = h.send(K.frame("7"), frame("7", 1))
        assert [(d.seq, d.detector) for _, d in out] == [(1, first)]
        second = install(tmp_path, "7", seed=2)  # a re-install replaces the file
        out = h.send(K.frame("7"), frame("7", 2))
        assert [(d.seq, d.detector) for _, d in out] == [(2, second)]
    assert first != second
    infos = [r.getMessage() for r in caplog.records if "camera 7: " in r.getMessage()
             and r.levelno == logging.INFO]
    assert any("loaded" in t and "recovered" in t for t in infos), infos
    assert any("reloaded" in t for t in infos), infos
    assert h.ctx.stats.get("checkpoint:7").handled == 2
    (tmp_path / "7.pt").unlink()  # taken away: reported again, nothing published
    assert h.send(K.frame("7"), frame("7", 3)) == []


def test_position_only_checkpoint_gives_no_heading(tmp_path):
    install(tmp_path, "7", stages=["position", "refiner"])
    out = harness(tmp_path).send(K.frame("7"), frame("7", 0))
    assert len(out) == 1 and out[0][1].seen and out[0][1].heading is None


def test_bad_frames_are_counted_and_the_camera_keeps_being_served(tmp_path):
    install(tmp_path, "7")
    h = harness(tmp_path)
    bad = m.Frame("7", 0, 0, W, H, b"\xff\xd8 not a jpeg")
    assert h.send(K.frame("7"), bad) == []
    wrong_size = frame("7", 1, w=2 * W, h=2 * H)
    lying = m.Frame("7", 1, 0, W, H, wrong_size.jpeg)  # header and JPEG disagree
    assert h.send(K.frame("7"), lying) == []
    assert h.ctx.stats.get(K.frame("7")).handler_errors == 2
    assert len(h.send(K.frame("7"), frame("7", 2))) == 1


def test_settings_are_validated():
    with pytest.raises(config.ConfigError, match="cameras"):
        config.load(DetectorOperatorSettings, cameras=("*", "7"))
    with pytest.raises(config.ConfigError, match="threads"):
        config.load(DetectorOperatorSettings, threads=0)
    with pytest.raises(config.ConfigError, match="camera id"):
        config.load(DetectorOperatorSettings, cameras=("a/b",))
    with pytest.raises(config.ConfigError, match="error_log_period_s"):
        config.load(DetectorOperatorSettings, error_log_period_s=0.0)


def test_a_slow_detector_skips_stale_frames_and_counts_them(tmp_path):
    install(tmp_path, "7")
    gate, entered = threading.Event(), threading.Event()

    def slow_load(path):
        ck = load_checkpoint(path)

        def hold(_module, _inputs):  # the first inference blocks until the test lets go
            entered.set()
            gate.wait(10)

        ck.model.position.register_forward_pre_hook(hold)
        return ck

    settings = config.load(DetectorOperatorSettings, model_dir=str(tmp_path))
    bus = FakeBus()
    runner = Runner(DetectorOperator(settings, load=slow_load), bus, keys=K, ident="t",
                    install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        assert runner.started.wait(10)
        bus.publish(K.frame("7"), m.encode(frame("7", 0)), latest_only=True)
        assert entered.wait(10)  # busy with frame 0
        for seq in range(1, 10):
            bus.publish(K.frame("7"), m.encode(frame("7", seq)), latest_only=True)
        gate.set()
        assert runner.stats.wait_for(lambda s: s.get(K.detection("7")).published >= 2, 10)
        assert runner.stats.get(K.frame("7")).stale_dropped == 8
        assert [d.seq for _, d in bus.decoded(K.detection("7"))] == [0, 9]
    finally:
        gate.set()
        runner.request_stop()
        thread.join(10)
    assert not thread.is_alive()


def test_over_a_real_router(tmp_path, make_bus):
    version = install(tmp_path, "7")
    settings = config.load(DetectorOperatorSettings, model_dir=str(tmp_path))
    runner = Runner(DetectorOperator(settings), make_bus(), keys=K, ident="det",
                    install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    client = make_bus()
    got: list[m.Detection] = []
    changed = Signal()

    def on_detection(_key, payload):
        got.append(m.decode(payload, m.Detection))
        changed.update()

    client.subscribe(K.detection("*"), on_detection)
    try:
        assert runner.started.wait(10)
        assert client.wait_for_subscribers(K.frame("7"), 10)
        for seq in range(3):
            for cam in ("7", "9"):  # camera 9 has no checkpoint
                client.publish(K.frame(cam), m.encode(frame(cam, seq)), latest_only=False)
                # One frame at a time: latest-only delivery may skip frames sent faster.
                if cam == "7":
                    assert changed.wait(lambda n=seq: len(got) > n)
        assert runner.stats.wait_for(lambda s: s.get("checkpoint:9").handler_errors >= 1, 10)
        assert [(d.cam, d.seq, d.detector) for d in got] == [("7", s, version)
                                                             for s in range(3)]
    finally:
        runner.request_stop()
        thread.join(10)
    assert not thread.is_alive()


class ScriptedOrientation(torch.nn.Module):
    """An orientation net whose answer is the next heading of a script: the crop's logits
    peak at it, the mirror crop's at its mirror image, so the detector reports it as is."""

    def __init__(self, headings: list[float], n_bins: int = CFG.n_bins) -> None:
        super().__init__()
        self.headings = list(headings)
        self.n = n_bins

    def _row(self, a: float) -> torch.Tensor:
        w = 2 * math.pi / self.n
        k = int((math.remainder(a, 2 * math.pi) + math.pi) // w) % self.n
        row = torch.zeros(2 * self.n)
        row[k] = 12.0
        row[self.n + k] = math.remainder(a - (-math.pi + w * (k + 0.5)), 2 * math.pi) / w
        return row

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.headings.pop(0)
        return torch.stack([self._row(a), self._row(math.pi - a)][:len(x)])


def scripted_load(headings: list[float]):
    def load(path):
        ck = load_checkpoint(path)
        ck.model.orientation = ScriptedOrientation(headings)
        return ck
    return load


def stamped_frame(cam: str, seq: int, stamp_s: float) -> m.Frame:
    """The same image every time: the robot stands still (no motion cue), only the
    scripted heading changes."""
    f = frame(cam, 0)
    return m.Frame(cam, seq, round(stamp_s * 1e9), f.width, f.height, f.jpeg)


TRUTH = [0.5 + 0.05 * k for k in range(12)]  # a slow turn, 10 fps
FLIPPED = {5, 6, 9}


def run_script(tmp_path, heading_track: bool, stamps=None) -> list[float]:
    install(tmp_path, "7")
    measured = [h + math.pi * (k in FLIPPED) for k, h in enumerate(TRUTH)]
    settings = config.load(DetectorOperatorSettings, cameras=("7",), model_dir=str(tmp_path),
                           heading_track=heading_track)
    h = OperatorHarness(DetectorOperator(settings, load=scripted_load(measured),
                                         clock=Clock()))
    stamps = stamps or [0.1 * k for k in range(len(TRUTH))]
    out = []
    for seq, stamp in enumerate(stamps):
        (_key, det), = h.send(K.frame("7"), stamped_frame("7", seq, stamp))
        out.append(det.heading)
    return out


def angle_err(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def test_published_heading_is_the_tracked_one(tmp_path):
    got = run_script(tmp_path, heading_track=True)
    assert max(angle_err(g, t) for g, t in zip(got, TRUTH, strict=True)) < 1e-3


def test_no_heading_track_publishes_the_raw_per_frame_heading(tmp_path):
    got = run_script(tmp_path, heading_track=False)
    errs = [angle_err(g, t) for g, t in zip(got, TRUTH, strict=True)]
    assert [k for k, e in enumerate(errs) if e > 3] == sorted(FLIPPED)
    assert all(e < 1e-3 for k, e in enumerate(errs) if k not in FLIPPED)


def test_heading_track_restarts_after_the_robot_was_away(tmp_path):
    # Frame 5 (flipped) comes 5 s after frame 4: a new track, so it is published as is.
    stamps = [0.1 * k + 5.0 * (k >= 5) for k in range(len(TRUTH))]
    got = run_script(tmp_path, heading_track=True, stamps=stamps)
    assert angle_err(got[5], TRUTH[5]) > 3
    assert angle_err(got[4], TRUTH[4]) < 1e-3


def test_heading_track_settings_are_flags_and_validated():
    s = config.load(DetectorOperatorSettings, max_turn_rate=2.0, heading_track_gap_s=0.5)
    assert (s.track_settings().max_turn_rate, s.track_settings().max_gap_s) == (2.0, 0.5)
    with pytest.raises(ValueError, match="max_turn_rate"):
        config.load(DetectorOperatorSettings, max_turn_rate=-1.0)


def _scene(seed: int) -> np.ndarray:
    """A smooth empty scene (gradients and a few soft-edged rectangles): at this small size
    the position net sees it at full resolution, where JPEG's colour subsampling would put
    tens of grey levels of error on sharp colour edges (a camera's frame, downscaled for
    the position net, averages them away)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    img = np.stack([60 + 0.5 * u, 80 + 0.4 * v, 120 + 0.2 * (u + v)], -1)
    for _ in range(4):
        x, y = rng.integers(0, W - 30), rng.integers(0, H - 30)
        img[y:y + 25, x:x + 25] = rng.integers(30, 220, 3)
    return cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (5, 5), 2.0)


def _jpeg_frame(img: np.ndarray, seq: int) -> m.Frame:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return m.Frame("7", seq, seq, W, H, buf.tobytes())


def test_frames_of_the_empty_scene_are_not_seen_without_running_the_networks(tmp_path):
    """With the empty scene in the checkpoint, a frame of that scene (sensor noise, another
    exposure, JPEG) is 'not seen' and its networks do not run; a frame with something in
    it runs them (this model sees a robot in every frame it looks at); 0 turns the gate
    off, so does an empty scene not made from negatives, and a negative threshold is
    refused."""
    empty = _scene(1)
    model = make_model()
    model.set_background(empty)
    save_checkpoint(tmp_path / "7.pt", model, CFG, "7", {"negatives": 120}, {})
    rng = np.random.default_rng(4)
    noisy = np.clip(empty * 1.06 + rng.normal(0, 2.0, empty.shape), 0, 255).astype(np.uint8)
    with_robot = noisy.copy()
    with_robot[50:64, 70:84] = (20, 20, 30)  # a dark robot of 14 px: 3 px at 1/4 scale
    h = harness(tmp_path)
    [(_, det)] = h.send(K.frame("7"), _jpeg_frame(noisy, 1))
    assert not det.seen and det.score == 0.0
    entry = h.operator.models["7"]

    def must_not_run(_x):
        raise AssertionError("the position net ran on the empty scene")

    position = entry.detector._position
    entry.detector._position = must_not_run
    [(_, det)] = h.send(K.frame("7"), _jpeg_frame(noisy, 2))
    assert not det.seen
    entry.detector._position = position
    [(_, det)] = h.send(K.frame("7"), _jpeg_frame(with_robot, 3))
    assert det.seen
    off = harness(tmp_path, empty_scene_levels=0.0)
    [(_, det)] = off.send(K.frame("7"), _jpeg_frame(noisy, 4))
    assert det.seen
    # An empty scene made from spin frames (too few negatives) may hold a faint robot:
    # no gate for it.
    spins_only = tmp_path / "spins"
    spins_only.mkdir()
    save_checkpoint(spins_only / "7.pt", model, CFG, "7", {"negatives": 3}, {})
    [(_, det)] = harness(spins_only).send(K.frame("7"), _jpeg_frame(noisy, 5))
    assert det.seen
    with pytest.raises(config.ConfigError, match="empty_scene_levels"):
        config.load(DetectorOperatorSettings, empty_scene_levels=-1.0)
