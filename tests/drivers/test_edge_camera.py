"""The camera edge operator: frames from a real file, resizing, failures, settings, exits."""

import itertools
import logging

import cv2
import numpy as np
import pytest
from support import free_port, run_relay

from edge.camera import Camera, CameraSettings, output_size
from relay import config
from relay.fakebus import OperatorHarness
from relay.keys import Keys
from relay.messages import Frame

N_FRAMES = 20
W, H = 160, 120
SIDE = 20  # px, the moving square
K = Keys()


def square_x(i: int) -> int:
    return 10 + 6 * i  # left edge of the square in frame i, px


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    assert writer.isOpened()
    for i in range(N_FRAMES):
        img = np.full((H, W, 3), 40, np.uint8)
        img[50:50 + SIDE, square_x(i):square_x(i) + SIDE] = 255
        writer.write(img)
    writer.release()
    return path


def make(clock, source, capture_factory=None, **kw):
    settings = CameraSettings(cam="3", source=str(source), **kw)
    cam = Camera(settings, capture_factory=capture_factory, clock_ns=clock.time_ns,
                 monotonic=clock.monotonic, sleep=clock.sleep)
    return cam, OperatorHarness(cam)


def decode(frame: Frame) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img is not None, "not a decodable JPEG"
    return img


def square_centre_x(grey: np.ndarray) -> float:
    _ys, xs = np.nonzero(grey > 150)
    return float(xs.mean())


def test_file_frames_in_order_at_the_target_rate(clock, video):
    cam, harness = make(clock, video, fps=10.0)
    start = clock.t
    frames = []
    for _ in range(N_FRAMES):
        out = harness.tick()
        assert len(out) == 1
        key, frame = out[0]
        assert key == K.frame("3")
        assert frame.stamp_ns == clock.time_ns()  # the capture stamp, read after the pacing
        frames.append(frame)
    assert [f.seq for f in frames] == list(range(N_FRAMES))
    stamps = [f.stamp_ns for f in frames]
    assert all(b > a for a, b in itertools.pairwise(stamps))
    # The file is played at fps on the injected clock: 19 periods of 0.1 s between frames.
    assert clock.t - start == pytest.approx((N_FRAMES - 1) * 0.1, abs=1e-6)
    xs = []
    for i, f in enumerate(frames):
        assert (f.cam, f.width, f.height) == ("3", W, H)
        grey = decode(f)
        assert grey.shape == (H, W)
        xs.append(square_centre_x(grey))
        assert xs[-1] == pytest.approx(square_x(i) + SIDE / 2 - 0.5, abs=1.5)
    # End of a non-looping file: nothing published, a clean exit, and the source is closed.
    assert harness.tick() == []
    assert harness.stop_code == 0
    assert harness.tick() == []  # a stopped camera stays quiet
    cam.on_stop()
    assert cam.source.exhausted


@pytest.mark.parametrize(("width", "height", "expected"), [
    (80, 0, (80, 60)), (0, 240, (320, 240)), (100, 50, (100, 50)), (0, 0, (W, H))])
def test_resize_is_honoured(clock, video, width, height, expected):
    cam, harness = make(clock, video, width=width, height=height)
    (_key, frame), = harness.tick()
    assert (frame.width, frame.height) == expected
    assert decode(frame).shape == (expected[1], expected[0])
    cam.on_stop()


def test_output_size_keeps_aspect():
    assert output_size(640, 480, 320, 0) == (320, 240)
    assert output_size(640, 480, 0, 120) == (160, 120)
    assert output_size(640, 480, 0, 0) == (640, 480)


def test_loop_restarts_the_file_and_keeps_counting(clock, video):
    cam, harness = make(clock, video, fps=30.0, loop=True)
    frames = [harness.tick()[0][1] for _ in range(N_FRAMES + 5)]
    assert [f.seq for f in frames] == list(range(N_FRAMES + 5))
    assert cam.source.loops == 1
    # Frame 20 is the file's first frame again.
    assert square_centre_x(decode(frames[N_FRAMES])) == pytest.approx(
        square_centre_x(decode(frames[0])), abs=1.0)
    assert harness.stop_code is None
    cam.on_stop()


def test_failing_source_reconnects_then_gives_up_with_exit_1(clock, fake_capture, caplog):
    # A live camera that delivers 4 frames, comes back once for 2 more, then cannot be opened.
    made = []

    def factory(_source):
        n = len(made)
        cap = (fake_capture(fail_after=4, clock=clock) if n == 0 else
               fake_capture(fail_after=2, clock=clock) if n == 1 else
               fake_capture(opened=False))
        made.append(cap)
        return cap

    cam, harness = make(clock, "0", factory, fps=30.0, max_read_failures=2, open_attempts=3,
                        backoff_initial_s=0.1, backoff_factor=2.0, backoff_max_s=1.0)
    published = []
    with caplog.at_level(logging.WARNING, logger="relay.edge-camera"):
        for _ in range(50):  # bounded: the policy must give up well within this
            published += harness.tick()
            if harness.stop_code is not None:
                break
    assert harness.stop_code == 1
    assert cam.source.reconnects == 1
    seqs = [f.seq for _k, f in published]
    assert seqs == list(range(len(seqs))) and 2 <= len(seqs) <= 6
    # The second outage: 3 failed opens, each after an exponentially growing wait.
    assert len(made) == 2 + 3
    assert clock.sleeps[-3:] == pytest.approx([0.1, 0.2, 0.4])
    errors = [r for r in caplog.records if r.levelno == logging.ERROR]
    assert len(errors) == 1 and "giving up" in errors[0].getMessage()
    assert "\n" not in errors[0].getMessage()
    assert any("reconnects" in r.getMessage() for r in caplog.records
               if r.levelno == logging.WARNING)
    cam.on_stop()
    assert all(c.released for c in made)


def test_missing_device_gives_up_on_the_first_tick(clock, fake_capture):
    cam, harness = make(clock, "1", lambda _s: fake_capture(opened=False), open_attempts=2)
    assert harness.tick() == []
    assert harness.stop_code == 1
    assert cam.source is None
    cam.on_stop()  # nothing to close, must not fail


@pytest.mark.parametrize(("changes", "match"), [
    ({"fps": 0.0}, r"fps must be in \(0, 1000\] Hz"),
    ({"fps": float("nan")}, "fps"),
    ({"jpeg_quality": 0}, "jpeg_quality must be in 1..100"),
    ({"jpeg_quality": 101}, "jpeg_quality"),
    ({"cam": ""}, "cam must be set"),
    ({"cam": "a/b"}, "invalid camera id"),
    ({"source": " "}, "source must be set"),
    ({"width": -1}, "width must be 0"),
    ({"open_attempts": 0}, "open_attempts must be >= 1"),
    ({"backoff_factor": 0.5}, "backoff_factor"),
])
def test_settings_validation_is_clear(changes, match):
    base = {"cam": "3", "source": "0"}
    with pytest.raises(ValueError, match=match):
        CameraSettings(**{**base, **changes})
    with pytest.raises(config.ConfigError, match=f"CameraSettings: {match}"):
        config.load(CameraSettings, **{**base, **changes})


def test_valid_settings_map_to_the_capture_config():
    cfg = CameraSettings(cam="3", source="rtsp://cam/s", fps=12.5, loop=True,
                         open_attempts=7).capture_config()
    assert (cfg.target_fps, cfg.loop_file, cfg.max_open_attempts) == (12.5, True, 7)


def _one_line_error(proc) -> str:
    assert "Traceback" not in proc.stderr + proc.stdout
    # "relay run X: error: ..." from the CLI, or a log line at level E.
    errors = [ln for ln in proc.stderr.splitlines() if ": error: " in ln or " E relay." in ln]
    assert len(errors) == 1, proc.stderr
    return errors[0]


@pytest.mark.integration
def test_missing_file_is_a_one_line_startup_error():
    proc = run_relay("run", "edge-camera", "--cam", "3", "--source", "/nonexistent.avi",
                     timeout=60)
    assert proc.returncode == 2
    assert "/nonexistent.avi" in _one_line_error(proc)
    assert "does not exist" in proc.stderr


@pytest.mark.integration
def test_unreadable_file_exits_non_zero_with_one_line_error(tmp_path, children):
    # The file exists, so the camera starts (and needs a router to reach), then cannot read it.
    # The router is a child process: an in-process Zenoh session keeps runtime fds open after
    # close, which the leak checker of this directory would report.
    bad = tmp_path / "broken.avi"
    bad.write_bytes(b"this is not a video\n" * 50)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = children.relay("router", "--listen", endpoint)
    assert children.wait_for(router, "listening on", timeout=30)
    proc = run_relay("run", "edge-camera", "--cam", "3", "--source", str(bad),
                     "--open-attempts", "2", "--backoff-initial-s", "0.01",
                     "--connect", endpoint, timeout=60)
    assert proc.returncode == 1, proc.stderr
    line = _one_line_error(proc)
    assert "giving up" in line and "broken.avi" in line
