"""Orientation training augmentation: squashed and blurred crops keep true labels."""

from __future__ import annotations

import math

import numpy as np
from test_detector_train import _dot_frames

from relay.detector.labels import wrap_angle
from relay.detector.model import DetectorConfig
from relay.detector.train import OrientData, _orient_batch, _orient_context


def dot_frames(n: int, rng: np.random.Generator) -> OrientData:
    """A white disc with an orange dot towards the heading, on grey (the training tests')."""
    return _dot_frames(n, rng)


def dot_directions(x) -> list[float]:
    img = (x.numpy().transpose(0, 2, 3, 1) + 0.5) * 255  # BGR
    out = []
    for k in range(len(img)):
        dot = img[k, ..., 2] - img[k, ..., 0] > 80  # orange: red far above blue
        disc = img[k].min(2) > 160
        vv, uu = np.nonzero(dot)
        cv_, cu = np.argwhere(disc | dot).mean(0)
        out.append(math.atan2(vv.mean() - cv_, uu.mean() - cu))
    return out


def test_squashed_and_blurred_crops_keep_their_labels() -> None:
    data = dot_frames(32, np.random.default_rng(5))
    cfg = DetectorConfig(orient_mask=False)
    ctx = _orient_context(data, cfg)
    x, ang = _orient_batch(data, np.arange(32), cfg, np.random.default_rng(6), True, ctx,
                           rotate=math.pi, squash=0.5, blur=2.0)
    err = [abs(math.degrees(wrap_angle(a - float(t))))
           for a, t in zip(dot_directions(x), ang, strict=True)]
    assert max(err) < 10.0, err
    # The crops really are squashed (else the labels above would match trivially): the
    # disc is an ellipse, taller or wider by up to exp(0.5).
    img = (x.numpy().transpose(0, 2, 3, 1) + 0.5) * 255
    ratios = []
    for k in range(len(img)):
        vv, uu = np.nonzero((img[k].min(2) > 160) | (img[k, ..., 2] - img[k, ..., 0] > 80))
        ratios.append((vv.max() - vv.min() + 1) / (uu.max() - uu.min() + 1))
    assert max(ratios) > 1.25 and min(ratios) < 0.8, ratios


def test_opposite_mass_counts_the_bins_a_quarter_turn_around_the_back() -> None:
    from relay.detector.model import bin_centres, opposite_mass

    n = 36
    c = bin_centres(n)
    probs = np.zeros(n)
    probs[[0, 4, 9]] = (0.5, 0.3, 0.2)  # -175, -135, -85 deg
    # Heading +5 deg: its back is -175 deg; bins within 45 deg of it: 0 and 4 (40 deg off).
    assert math.isclose(opposite_mass(probs, c[18]), 0.8)
    assert opposite_mass(probs, c[0]) == 0.0


def test_heading_estimate_of_the_mirror_pair_is_consistent() -> None:
    import torch

    from relay.detector.model import Detector, DetectorModel

    torch.manual_seed(0)
    cfg = DetectorConfig(frame_w=160, frame_h=128, in_w=80, in_h=64,
                         pos_channels=(8, 8, 8), crop_channels=(8, 8, 8, 8))
    det = Detector(DetectorModel(cfg))
    side = cfg.orientation_side
    crop = np.random.default_rng(2).integers(0, 255, (side, side, 3), np.uint8)
    est = det.heading_estimate(crop)
    mirrored = det.heading_estimate(np.ascontiguousarray(crop[:, ::-1]))
    # The mirror crop's answers are the crop's mirrored (a -> pi - a), its opposite mass too.
    assert abs(wrap_angle(mirrored.heading - (math.pi - est.heading))) < 1e-5
    assert math.isclose(mirrored.opposite_mass, est.opposite_mass, abs_tol=1e-5)
    assert 0.0 <= est.opposite_mass <= 1.0
