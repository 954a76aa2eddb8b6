import itertools

import cv2
import numpy as np
import pytest

from edge.drivers.capture import (
    CaptureConfig,
    CaptureError,
    FrameSource,
    SourceKind,
    encode_jpeg,
    parse_source,
)

N_FRAMES = 12
W, H = 64, 48


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    assert writer.isOpened()
    for i in range(N_FRAMES):
        writer.write(np.full((H, W, 3), i * 20, np.uint8))
    writer.release()
    return path


def _level(frame) -> int:
    return round(float(frame.mean()) / 20)


def test_parse_source():
    assert parse_source(0) == (0, SourceKind.DEVICE)
    assert parse_source(" 2 ") == (2, SourceKind.DEVICE)
    assert parse_source("rtsp://cam/stream") == ("rtsp://cam/stream", SourceKind.STREAM)
    assert parse_source("http://cam/mjpg") == ("http://cam/mjpg", SourceKind.STREAM)
    assert parse_source("/data/clip.avi") == ("/data/clip.avi", SourceKind.FILE)
    for bad in (-1, "", True):
        with pytest.raises(ValueError):
            parse_source(bad)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="target_fps"):
        CaptureConfig(target_fps=0)
    with pytest.raises(ValueError, match="max_open_attempts"):
        CaptureConfig(max_open_attempts=0)
    with pytest.raises(ValueError, match="backoff_factor"):
        CaptureConfig(backoff_factor=0.5)


def test_reads_a_video_file(video):
    with FrameSource(str(video)) as src:
        assert src.kind is SourceKind.FILE
        frames, stamps = [], []
        while True:
            ok, frame, stamp = src.read()
            if not ok:
                break
            frames.append(frame)
            stamps.append(stamp)
        assert frame is None
        assert src.exhausted and src.frames == N_FRAMES
        assert src.read()[0] is False
    assert all(f.shape == (H, W, 3) and f.dtype == np.uint8 for f in frames)
    assert [_level(f) for f in frames] == list(range(N_FRAMES))
    assert all(b > a for a, b in itertools.pairwise(stamps))


def test_file_loops(video):
    with FrameSource(str(video), CaptureConfig(loop_file=True)) as src:
        levels = []
        for _ in range(2 * N_FRAMES + 3):
            ok, frame, _ = src.read()
            assert ok
            levels.append(_level(frame))
        assert src.loops == 2
    assert levels == (list(range(N_FRAMES)) * 3)[: 2 * N_FRAMES + 3]


def test_file_is_paced_at_target_rate_without_skipping(video, clock):
    cfg = CaptureConfig(target_fps=5.0)
    with FrameSource(
        str(video), cfg, clock_ns=clock.time_ns, monotonic=clock.monotonic, sleep=clock.sleep
    ) as src:
        got = [src.next_frame() for _ in range(4)]
    assert [_level(f) for f, _ in got] == [0, 1, 2, 3]
    assert clock.sleeps == pytest.approx([0.2, 0.2, 0.2])
    stamps = [s for _, s in got]
    assert np.diff(stamps) == pytest.approx([2e8] * 3, abs=1)


def test_next_frame_returns_none_after_file_end(video):
    with FrameSource(str(video)) as src:
        assert sum(1 for _ in iter(src.next_frame, None)) == N_FRAMES


def test_live_source_rate_limited_to_newest_frame(clock, fake_capture):
    # Binary-exact periods (1/32 s, 1/8 s) keep the fake timeline free of rounding.
    cam = fake_capture(clock=clock, fps=32.0)
    src = FrameSource(
        0,
        CaptureConfig(target_fps=8.0),
        capture_factory=lambda _: cam,
        clock_ns=clock.time_ns,
        monotonic=clock.monotonic,
        sleep=clock.sleep,
    )
    got = [src.next_frame() for _ in range(5)]
    indices = [int(f[0, 0, 0]) for f, _ in got]
    stamps = np.array([s for _, s in got])
    # Camera at 32 Hz, output at 8 Hz: every fourth frame, the newest one each time.
    assert indices == [0, 4, 8, 12, 16]
    assert np.diff(stamps) == pytest.approx([1.25e8] * 4, abs=1e3)
    assert clock.sleeps == []  # live reads pace themselves; no sleeping
    assert src.frames == 17


def test_reconnects_after_the_source_drops(clock, fake_capture):
    caps = [fake_capture(fail_after=3), fake_capture(opened=False), fake_capture()]
    opened = []

    def factory(source):
        opened.append(source)
        return caps[len(opened) - 1]

    cfg = CaptureConfig(max_read_failures=2, backoff_initial_s=0.1, backoff_factor=2.0)
    src = FrameSource("rtsp://cam/stream", cfg, capture_factory=factory, sleep=clock.sleep)
    results = [src.read()[0] for _ in range(6)]
    assert results == [True, True, True, False, False, True]
    assert opened == ["rtsp://cam/stream"] * 3
    assert caps[0].released and caps[1].released
    assert clock.sleeps == pytest.approx([0.1, 0.2])  # waited before each reopen attempt
    assert (src.frames, src.failures, src.reconnects) == (4, 3, 1)


def test_bad_source_fails_clearly_after_bounded_retries(clock, fake_capture):
    calls = []

    def factory(source):
        calls.append(source)
        return fake_capture(opened=False)

    cfg = CaptureConfig(
        max_open_attempts=6, backoff_initial_s=0.5, backoff_factor=3.0, backoff_max_s=4.0
    )
    with pytest.raises(CaptureError, match=r"cannot open device source 3 after 6 attempts"):
        FrameSource("3", cfg, capture_factory=factory, sleep=clock.sleep)
    assert len(calls) == 6
    assert clock.sleeps == pytest.approx([0.5, 1.5, 4.0, 4.0, 4.0])


def test_source_that_opens_but_never_delivers_fails_after_bounded_retries(clock, fake_capture):
    cfg = CaptureConfig(max_read_failures=1, max_open_attempts=3)
    src = FrameSource(
        "http://cam/mjpg",
        cfg,
        capture_factory=lambda _: fake_capture(fail_after=0),
        sleep=clock.sleep,
    )
    assert [src.read()[0] for _ in range(3)] == [False] * 3
    with pytest.raises(CaptureError, match="delivered no frame over 3 reconnects"):
        src.read()
    assert clock.sleeps == pytest.approx([0.1, 0.2, 0.4])
    assert src.reconnects == 3
    src.close()


def test_missing_file_error_says_so(tmp_path, clock):
    missing = tmp_path / "nope.avi"
    with pytest.raises(CaptureError, match="file does not exist"):
        FrameSource(str(missing), CaptureConfig(max_open_attempts=2), sleep=clock.sleep)


def test_source_recovers_when_file_reappears(video, tmp_path, clock):
    """Open retries go through OpenCV: the file is missing at the first attempt, then back."""
    moved = tmp_path / "away.avi"
    video.rename(moved)
    attempts = []

    def factory(source):
        attempts.append(source)
        if len(attempts) == 2:
            moved.rename(video)
        return cv2.VideoCapture(source)

    src = FrameSource(str(video), capture_factory=factory, sleep=clock.sleep)
    ok, frame, _ = src.read()
    assert ok and _level(frame) == 0
    assert len(attempts) == 2 and clock.sleeps == pytest.approx([0.1])
    src.close()


def test_stamps_stay_monotonic_when_the_clock_steps_back(fake_capture):
    wall = iter([5_000, 4_000, 4_000, 6_000])
    src = FrameSource(0, capture_factory=lambda _: fake_capture(), clock_ns=lambda: next(wall))
    stamps = [src.read()[2] for _ in range(4)]
    assert stamps == [5_000, 5_001, 5_002, 6_000]


def test_encode_jpeg_round_trip():
    frame = np.zeros((H, W, 3), np.uint8)
    frame[:, W // 2 :] = (0, 0, 255)  # right half red in BGR
    data = encode_jpeg(frame, quality=95)
    assert data[:2] == b"\xff\xd8" and data[-2:] == b"\xff\xd9"
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == frame.shape
    assert np.abs(decoded.astype(int) - frame).mean() < 4
    assert len(encode_jpeg(frame, quality=10)) < len(data)


@pytest.mark.parametrize(
    ("frame", "quality"),
    [
        (np.zeros((4, 4, 3), np.uint8), 101),
        (np.zeros((4, 4, 3), np.uint8), 9.5),
        (np.zeros((4, 4, 3), np.float32), 90),
        (np.zeros((4, 4, 4), np.uint8), 90),
        (np.zeros((0, 4, 3), np.uint8), 90),
    ],
)
def test_encode_jpeg_rejects_bad_input(frame, quality):
    with pytest.raises(ValueError):
        encode_jpeg(frame, quality)
