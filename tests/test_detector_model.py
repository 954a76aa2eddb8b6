"""Detector geometry helpers, inference contract and checkpoints."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
import torch

from relay.detector.model import (
    Detector,
    DetectorConfig,
    DetectorError,
    DetectorModel,
    bin_centres,
    crop_square,
    decode_heading,
    load_checkpoint,
    mask_crop,
    mask_crop_plain,
    mask_crops,
    orientation_crop,
    refiner_crop,
    save_checkpoint,
)

SMALL = DetectorConfig(frame_w=160, frame_h=128, in_w=80, in_h=64,
                       pos_channels=(8, 8, 8), crop_channels=(8, 8, 8, 8))


def _model(seed: int = 0, cfg: DetectorConfig = SMALL) -> DetectorModel:
    torch.manual_seed(seed)
    return DetectorModel(cfg).eval()


def test_crop_square_maps_pixel_centres() -> None:
    frame = np.zeros((128, 160, 3), np.uint8)
    frame[50, 70] = 200  # one bright pixel at (u, v) = (70, 50)
    # Crop pixel (i, j) samples u = cu + (j + 0.5 - 8) at 1 px per crop px.
    exact = crop_square(frame, 70.5, 50.5, 16.0, 16)
    assert exact[7, 7, 0] == 200 and exact[..., 0].sum() == 200
    half = crop_square(frame, 70.0, 50.0, 16.0, 16)  # pixel falls between crop pixels
    assert half[7:9, 7:9, 0].sum() == pytest.approx(200, abs=4)
    zoom = crop_square(frame, 70.5, 50.5, 32.0, 16)  # 2 px per crop px
    assert zoom[..., 0].max() > 0 and zoom[..., 0].argmax() // 16 in (7, 8)


def test_decode_heading_bin_and_residual() -> None:
    n = 36
    c = bin_centres(n)
    out = torch.zeros(1, 2 * n)
    out[0, 5] = 10.0
    out[0, n + 5] = 0.25  # a quarter bin width past the bin centre
    a = float(decode_heading(out, n)[0])
    assert math.isclose(a, c[5] + 0.25 * 2 * math.pi / n, abs_tol=1e-6)
    out[0, n + 5] = 5.0  # residual clamped to one bin
    assert math.isclose(float(decode_heading(out, n)[0]), c[5] + 2 * math.pi / n, abs_tol=1e-6)


def test_detector_output_contract() -> None:
    det = Detector(_model(), "7")
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (128, 160, 3), dtype=np.uint8)
    o = det.detect(frame)
    assert isinstance(o.seen, bool) and 0.0 <= o.score <= 1.0
    with pytest.raises(DetectorError, match="trained for 160x128"):
        det.detect(np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(DetectorError, match="uint8"):
        det.detect(np.zeros((128, 160), np.float32))
    # thresholds at 0 -> always seen; the Detection message validates the fields
    cfg0 = DetectorConfig(**{**SMALL.to_dict(), "heat_threshold": 0.0, "obj_threshold": 0.0})
    d0 = Detector(_model(cfg=cfg0), "7", "v1")
    msg = d0.detection(frame, "7", seq=3, stamp_ns=42)
    assert msg.seen and msg.seq == 3 and msg.stamp_ns == 42 and msg.detector == "v1"
    x0, y0, x1, y1 = msg.bbox
    assert x0 <= x1 and y0 <= y1 and -math.pi <= msg.heading <= math.pi
    # the install's per-camera score threshold: the same frame scoring below it is not seen
    high = DetectorConfig(**{**cfg0.to_dict(), "min_score": msg.score + 1e-3})
    unseen = Detector(_model(cfg=high), "7").detect(frame)
    assert not unseen.seen and unseen.score == pytest.approx(msg.score, rel=1e-4)


def test_checkpoint_round_trip(tmp_path) -> None:
    m = _model(1)
    with torch.no_grad():  # make batch-norm statistics non-default so they must round-trip
        for b in m.modules():
            if isinstance(b, torch.nn.BatchNorm2d):
                b.running_mean.uniform_(-0.1, 0.1)
    bg = np.random.default_rng(3).integers(0, 255, (128, 160, 3), dtype=np.uint8)
    m.set_background(bg)
    p = save_checkpoint(tmp_path / "sub" / "cam7.pt", m, SMALL, "7", {"spin_frames": 10},
                        {"val_center_px": 1.5})
    assert not list(p.parent.glob("*.tmp"))  # temp file renamed away
    ck = load_checkpoint(p)
    assert ck.config == SMALL and ck.camera_id == "7"
    assert ck.data_summary == {"spin_frames": 10} and ck.metrics == {"val_center_px": 1.5}
    assert ck.version.startswith("7-")
    for k, v in m.state_dict().items():
        assert torch.equal(v, ck.model.state_dict()[k]), k
    np.testing.assert_array_equal(ck.model.background_image(), bg)  # the empty scene too
    frame = np.random.default_rng(2).integers(0, 255, (128, 160, 3), dtype=np.uint8)
    assert Detector(m).detect(frame) == Detector.load(p).detect(frame)


def test_inference_copy_answers_as_the_model_and_is_a_snapshot() -> None:
    cfg0 = DetectorConfig(**{**SMALL.to_dict(), "heat_threshold": 0.0, "obj_threshold": 0.0})
    m = _model(4, cfg0)
    rng = np.random.default_rng(5)
    with torch.no_grad():  # batch norms that do something: folding them must keep it
        for b in m.modules():
            if isinstance(b, torch.nn.BatchNorm2d):
                b.running_mean.uniform_(-0.2, 0.2)
                b.running_var.uniform_(0.5, 2.0)
                b.weight.uniform_(0.5, 1.5)
                b.bias.uniform_(-0.2, 0.2)
    m.set_background(rng.integers(0, 255, (128, 160, 3), dtype=np.uint8))
    fast, plain = Detector(m, "7"), Detector(m, "7", optimize=False)
    frames = [rng.integers(0, 255, (128, 160, 3), dtype=np.uint8) for _ in range(4)]
    for frame in frames:
        a, b = fast.detect(frame), plain.detect(frame)
        assert a.seen and b.seen
        np.testing.assert_allclose(a.center, b.center, atol=1e-3)
        np.testing.assert_allclose(a.bbox, b.bbox, atol=1e-3)
        assert abs(math.remainder(a.heading - b.heading, 2 * math.pi)) < 1e-3
        assert a.score == pytest.approx(b.score, abs=1e-5)
    before = fast.detect(frames[0])
    with torch.no_grad():  # training on after the detector was made does not reach it
        m.refiner.fc[-1].bias.add_(0.3)
    assert fast.detect(frames[0]) == before
    assert plain.detect(frames[0]).center != before.center


def test_missing_corrupt_and_incompatible_checkpoints(tmp_path) -> None:
    with pytest.raises(DetectorError, match="no checkpoint file"):
        load_checkpoint(tmp_path / "absent.pt")
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(DetectorError, match=r"garbage\.pt: corrupt checkpoint"):
        load_checkpoint(bad)
    good = save_checkpoint(tmp_path / "ok.pt", _model(), SMALL, "7", {}, {})
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DetectorError, match=r"trunc\.pt: corrupt"):
        load_checkpoint(trunc)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(DetectorError, match="not a robot-relay detector checkpoint"):
        load_checkpoint(other)
    blob = torch.load(good, weights_only=True)
    blob["config"]["pos_channels"] = [16, 16, 16]  # weights no longer fit
    torch.save(blob, other)
    with pytest.raises(DetectorError, match="weights do not fit the config"):
        load_checkpoint(other)
    blob["config"]["bogus"] = 1
    torch.save(blob, other)
    with pytest.raises(DetectorError, match="unknown fields"):
        load_checkpoint(other)
    blob = torch.load(good, weights_only=True)
    blob["version"] = 99
    torch.save(blob, other)
    with pytest.raises(DetectorError, match="version 99"):
        load_checkpoint(other)


def test_mask_crop_keeps_the_robot_and_greys_the_background() -> None:
    rng = np.random.default_rng(0)
    bg = rng.integers(40, 200, (64, 64, 3), dtype=np.uint8)
    frame = np.clip(bg.astype(np.int16) * 1.1, 0, 255).astype(np.uint8)  # exposure flicker
    frame[20:40, 24:36] = (30, 90, 240)  # the robot
    out = mask_crop(frame, bg, SMALL)
    np.testing.assert_array_equal(out[22:38, 26:34], frame[22:38, 26:34])
    far = np.ones((64, 64), bool)
    far[16:44, 20:40] = False
    assert np.abs(out[far].astype(int) - 128).max() <= 8  # flicker removed, background grey
    # Without a background (none stored yet) the crop is the plain frame crop.
    full = np.zeros((128, 160, 3), np.uint8)
    full[40:60, 60:80] = 200
    plain = orientation_crop(full, None, 70.0, 50.0, 32.0, SMALL)
    side = SMALL.orientation_side  # its own size (48), not the refiner's
    assert plain.shape == (side, side, 3) and plain.max() == 200


@pytest.mark.parametrize("side", [1, 2, 7, 64, 65, 96])
def test_mask_crop_equals_its_plain_numpy_definition(side: int) -> None:
    """The fast mask (histogram medians, pairwise channel maxima) is bit-for-bit the plain
    one: odd and even pixel counts, dark crops, a black background, exposure gains."""
    rng = np.random.default_rng(side)
    crops, bgs = [], []
    for k in range(40):
        crop = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
        if k % 3 == 0:
            crop //= np.uint8(rng.integers(2, 9))
        bg = np.clip(crop * rng.uniform(0.8, 1.2) + rng.integers(-15, 16, crop.shape), 0,
                     255).astype(np.uint8)
        if k % 5 == 0:
            bg[:] = 0
        if k % 7 == 0:
            crop[: side // 2] = 200  # many equal brightness values around the median
        np.testing.assert_array_equal(mask_crop(crop, bg, SMALL),
                                      mask_crop_plain(crop, bg, SMALL), err_msg=f"{k}")
        crops.append(crop)
        bgs.append(bg)
    # A batch at once (the refiner's training batches): each crop as it is alone.
    batch = mask_crops(np.stack(crops), np.stack(bgs), SMALL)
    for k, (crop, bg) in enumerate(zip(crops, bgs, strict=True)):
        np.testing.assert_array_equal(batch[k], mask_crop_plain(crop, bg, SMALL),
                                      err_msg=f"batch {k}")


def test_background_shape_is_checked_and_mirror_average_is_a_valid_heading() -> None:
    m = _model()
    with pytest.raises(DetectorError, match="background: expected uint8 128x160x3"):
        m.set_background(np.zeros((480, 640, 3), np.uint8))
    cfg0 = DetectorConfig(**{**SMALL.to_dict(), "heat_threshold": 0.0, "obj_threshold": 0.0})
    model = _model(cfg=cfg0)
    frame = np.random.default_rng(4).integers(0, 255, (128, 160, 3), dtype=np.uint8)
    crop = orientation_crop(frame, None, 80.0, 64.0, 40.0, cfg0)
    det = Detector(model)
    a = det._heading(crop)
    b = det._heading(np.ascontiguousarray(crop[:, ::-1]))
    # The mirrored crop's heading is the mirror of the crop's: a -> pi - a.
    assert -math.pi <= a <= math.pi
    assert abs(math.remainder(b - (math.pi - a), 2 * math.pi)) < 1e-5


def test_refiner_sees_the_robot_on_grey_whatever_the_floor() -> None:
    """The same robot on two floors: the refiner's masked crops agree (it cannot learn "the
    centre is by that tile"); unmasked they differ."""
    crops = {}
    for mask in (True, False):
        cfg = DetectorConfig(refine_mask=mask)
        out = []
        for seed in (1, 2):
            floor = np.random.default_rng(seed).integers(40, 200, (480, 640, 3), np.uint8)
            floor = cv2.GaussianBlur(floor, (0, 0), 2.0)  # a textured floor
            frame = floor.copy()
            cv2.circle(frame, (300, 200), 18, (250, 250, 250), -1)
            cv2.circle(frame, (306, 200), 6, (20, 60, 230), -1)
            out.append(refiner_crop(frame, floor, 301.5, 198.0, 64.0, cfg).astype(int))
        crops[mask] = out
    inside = np.zeros((64, 64), bool)
    inside[8:-8, 8:-8] = True
    masked = np.abs(crops[True][0] - crops[True][1]).max(2)
    plain = np.abs(crops[False][0] - crops[False][1]).max(2)
    assert np.median(masked[inside]) == 0 and np.percentile(masked[inside], 90) <= 2
    assert np.median(plain[inside]) > 3


def test_config_of_an_older_checkpoint_keeps_its_unmasked_refiner() -> None:
    d = DetectorConfig().to_dict()
    assert d["refine_mask"] is True
    del d["refine_mask"]
    assert DetectorConfig.from_dict(d).refine_mask is False


def test_a_checkpoint_from_before_orient_crop_keeps_its_64_px_orientation_net(tmp_path) -> None:
    # Saved with the orientation estimator on the refiner's crop size, without the field:
    # it loads as that net and estimates headings from 64 px crops; a current config uses
    # 48 px crops and a net sized for them.
    old_cfg = dataclasses.replace(SMALL, orient_crop=0)
    model = _model(cfg=old_cfg)
    path = tmp_path / "old.pt"
    save_checkpoint(path, model, old_cfg, "c", {}, {})
    blob = torch.load(path, weights_only=True)
    del blob["config"]["orient_crop"]
    torch.save(blob, path)
    loaded = load_checkpoint(path)
    assert loaded.config.orientation_side == SMALL.crop == 64
    det = Detector(loaded.model)
    est = det.heading_estimate(np.full((64, 64, 3), 128, np.uint8))
    assert math.isfinite(est.heading)
    with pytest.raises(DetectorError, match="orientation crop: expected 64x64x3"):
        det.heading_estimate(np.full((48, 48, 3), 128, np.uint8))
    assert DetectorConfig().orientation_side == 48 == SMALL.orientation_side
    with pytest.raises(DetectorError, match="orient_crop"):
        DetectorConfig(orient_crop=40).validate()
