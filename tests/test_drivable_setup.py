"""One-shot drivable setup: frames of a camera + a prompt -> stored mask, or a clear failure."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from operators.drivable_setup import DrivableSetup, DrivableSetupSettings
from relay import messages as m
from relay.drivable import decode_mask_png, load_mask
from relay.fakebus import OperatorHarness
from relay.keys import Keys

K = Keys()
H, W = 120, 160


def scene(seed: int) -> np.ndarray:
    """A grey floor under blue-grey walls, with sensor noise that differs per frame."""
    img = np.full((H, W, 3), (150, 120, 90), np.uint8)
    img[50:, :] = (160, 165, 168)
    noise = np.random.default_rng(seed).normal(0, 2.0, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def frame(seq: int, cam: str = "7") -> m.Frame:
    ok, jpeg = cv2.imencode(".jpg", scene(seq), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return m.Frame(cam, seq, seq * 100, W, H, jpeg.tobytes())


def run(tmp_path, **kw) -> tuple[DrivableSetup, OperatorHarness, list[float]]:
    now = [0.0]
    settings = DrivableSetupSettings(**{"cam": "7", "prompt": (80, 100), "frames": 3,
                                        "mask_dir": str(tmp_path), **kw})
    op = DrivableSetup(settings, clock=lambda: now[0])
    return op, OperatorHarness(op), now


def test_stores_the_mask_of_the_median_frame_and_exits_0(tmp_path):
    _op, h, _now = run(tmp_path)
    h.send(K.frame("7"), frame(0))
    h.send(K.frame("7"), frame(0))  # the same frame again does not count twice
    h.send(K.frame("7"), frame(1))
    assert h.stop_code is None
    out = h.send(K.frame("7"), frame(2))
    assert h.stop_code == 0
    mask, meta = load_mask(tmp_path / "7.png")
    # Published too, for a camera-info service on another host.
    [(key, info)] = out
    assert key == K.info("7") and isinstance(info, m.CameraInfo)
    assert np.array_equal(decode_mask_png(info.drivable_png), mask)
    assert meta["cam"] == "7" and meta["prompt"] == [80, 100] and meta["frames"] == 3
    assert meta["backend"] == "region"
    truth = np.zeros((H, W), bool)
    truth[50:] = True
    assert np.count_nonzero((mask > 0) == truth) > 0.97 * mask.size


def test_bad_frame_is_counted_and_skipped(tmp_path):
    _op, h, _now = run(tmp_path, frames=1)
    h.send(K.frame("7"), m.Frame("7", 0, 0, W, H, b"not a jpeg"))
    assert h.stop_code is None and h.ctx.stats.total("handler_errors") == 1
    h.send(K.frame("7"), frame(1))
    assert h.stop_code == 0


def test_prompt_outside_the_image_fails_with_exit_1(tmp_path):
    _op, h, _now = run(tmp_path, frames=1, prompt=(80, 100, 400, 10))
    h.send(K.frame("7"), frame(0))
    assert h.stop_code == 1
    assert not (tmp_path / "7.png").exists()


def test_existing_mask_is_kept_unless_forced(tmp_path):
    _op, h, _now = run(tmp_path, frames=1)
    h.send(K.frame("7"), frame(0))
    before = (tmp_path / "7.png").read_bytes()
    _op, h, _now = run(tmp_path, frames=1, prompt=(10, 110))
    assert h.stop_code == 0  # nothing to do
    assert (tmp_path / "7.png").read_bytes() == before
    _op, h, _now = run(tmp_path, frames=1, prompt=(10, 110), force=True)
    assert h.stop_code is None
    h.send(K.frame("7"), frame(5))
    assert h.stop_code == 0 and load_mask(tmp_path / "7.png")[1]["prompt"] == [10, 110]


def test_no_frames_times_out_with_exit_1(tmp_path):
    _op, h, now = run(tmp_path, timeout_s=2.0)
    h.tick("check_timeout")
    assert h.stop_code is None
    now[0] = 2.5
    h.tick("check_timeout")
    assert h.stop_code == 1


def test_missing_camera_or_prompt_fails_at_once(tmp_path):
    h = OperatorHarness(DrivableSetup(DrivableSetupSettings(mask_dir=str(tmp_path))))
    assert h.stop_code == 1


def test_sam_without_checkpoint_fails_at_setup(tmp_path):
    _op, h, _now = run(tmp_path, backend="sam", sam_checkpoint=str(tmp_path / "none.pth"))
    assert h.stop_code == 1


@pytest.mark.parametrize("kw", [
    {"prompt": (1.0, 2.0, 3.0)}, {"prompt": (1.0, float("nan"))}, {"frames": 0},
    {"backend": "magic"}, {"backend": "sam"}, {"cam": "a b"}, {"timeout_s": 0},
])
def test_settings_are_validated(kw):
    base = {"cam": "7", "prompt": (80, 100)}
    with pytest.raises(ValueError):
        DrivableSetupSettings(**{**base, **kw})
