"""Spin label interpolation, label-file validation and heading-from-motion labelling."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from relay.detector.labels import (
    LabelError,
    headings_from_segments,
    headings_from_track,
    interpolate_boxes,
    label_document,
    load_labels,
    parse_labels,
    spin_headings,
    wrap_angle,
)


def test_interpolate_boxes_endpoints_and_midpoint() -> None:
    b = interpolate_boxes((10, 20, 30, 60), (14, 18, 40, 62), 5)
    assert b.shape == (5, 4)
    np.testing.assert_allclose(b[0], [10, 20, 30, 60])
    np.testing.assert_allclose(b[-1], [14, 18, 40, 62])
    np.testing.assert_allclose(b[2], [12, 19, 35, 61])
    assert np.all(np.diff(b[:, 2]) > 0)  # monotonic in between
    np.testing.assert_allclose(interpolate_boxes((1, 2, 3, 4), (5, 6, 7, 8), 1), [[1, 2, 3, 4]])
    with pytest.raises(LabelError, match="n_frames"):
        interpolate_boxes((1, 2, 3, 4), (1, 2, 3, 4), 0)


def _doc() -> dict:
    return {"version": 1, "camera": "7", "width": 640, "height": 480,
            "spins": [{"frames": ["a.jpg", "b.jpg", "c.jpg"], "first_box": [10, 20, 40, 80],
                       "last_box": [12, 20, 42, 80]}],
            "negatives": [0, 1]}


def test_label_file_round_trip(tmp_path) -> None:
    p = tmp_path / "labels.json"
    p.write_text(json.dumps(_doc()))
    lf = load_labels(p)
    assert lf.camera == "7" and lf.root == tmp_path and lf.negatives == (0, 1)
    spin = lf.spins[0]
    np.testing.assert_allclose(spin.boxes()[1], [11, 20, 41, 80])
    np.testing.assert_allclose(spin.centers()[0], [25, 50])  # box centre by default
    doc = label_document("7", 640, 480, [{"frames": [3, 4], "first_box": [1, 1, 5, 5],
                                         "last_box": [1, 1, 5, 5], "first_center": [3, 4],
                                         "last_center": [3, 4]}])
    assert parse_labels(doc).spins[0].first_center == (3.0, 4.0)


@pytest.mark.parametrize(("edit", "match"), [
    (lambda d: d.pop("camera"), r"^camera: missing"),
    (lambda d: d.update(version=2), r"^version: unsupported"),
    (lambda d: d.update(width=0), r"^width: must be an integer"),
    (lambda d: d.update(extra=1), r"^extra: unknown field"),
    (lambda d: d.update(spins=[]), r"^spins: must be a non-empty list"),
    (lambda d: d["spins"][0].update(first_box=[40, 20, 10, 80]), r"^spins\[0\]\.first_box: needs"),
    (lambda d: d["spins"][0].update(last_box=[1, 2, 3]), r"^spins\[0\]\.last_box: must be"),
    (lambda d: d["spins"][0].update(last_box=[0, 0, 700, 80]), r"spins\[0\]\.last_box: outside"),
    (lambda d: d["spins"][0].update(frames=["a.jpg"]), r"^spins\[0\]\.frames: must be a list"),
    (lambda d: d["spins"][0].update(frames=["a", -1]), r"^spins\[0\]\.frames\[1\]"),
    (lambda d: d["spins"][0].update(first_center=[3, 4]), r"both first_center and last_center"),
    (lambda d: d["spins"][0].pop("last_box"), r"^spins\[0\]\.last_box: missing"),
    (lambda d: d["spins"][0].update(first_box=[1, 2, "x", 4]), r"first_box\[2\]: must be a"),
])
def test_label_validation_names_the_field(edit, match) -> None:
    d = _doc()
    edit(d)
    with pytest.raises(LabelError, match=match):
        parse_labels(d)


def test_label_file_errors_name_the_file(tmp_path) -> None:
    with pytest.raises(LabelError, match="no such label file"):
        load_labels(tmp_path / "nope.json")
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(LabelError, match=r"bad\.json: not a readable JSON"):
        load_labels(p)
    d = _doc()
    d["spins"][0]["first_box"] = [5, 5, 1, 1]
    p.write_text(json.dumps(d))
    with pytest.raises(LabelError, match=r"bad.json: spins\[0\]\.first_box"):
        load_labels(p)


def _track(rng: np.random.Generator, noise: float):
    """Straight at 30 deg (2 px/frame), turn in place 10 frames, straight at -100 deg."""
    pts, straight, true = [], [], []
    p = np.array([100.0, 100.0])
    for a, n, st in ((math.radians(30), 40, True), (0.0, 10, False),
                     (math.radians(-100), 40, True)):
        for _ in range(n):
            if st:
                p = p + 2.0 * np.array([math.cos(a), math.sin(a)])
            pts.append(p.copy())
            straight.append(st)
            true.append(a if st else np.nan)
    c = np.array(pts) + rng.normal(0, noise, (len(pts), 2))
    stamps = np.arange(len(pts)) * 100_000_000  # 10 fps in ns
    return c, stamps, np.array(straight), np.array(true)


def test_heading_from_motion_on_straight_and_turning_track() -> None:
    rng = np.random.default_rng(0)
    c, t, s, true = _track(rng, noise=0.5)
    h = headings_from_track(c, t, s, min_step_px=0.8, window=11)
    lab = np.isfinite(h)
    assert lab.sum() >= 40  # most of the 60 full straight windows get a label
    assert not lab[~s].any()  # never while turning
    err = np.degrees(np.abs((h[lab] - true[lab] + np.pi) % (2 * np.pi) - np.pi))
    assert np.median(err) < 3 and err.max() < 10
    # image convention: u right, v down; a segment moving up-left has heading in (-pi, -pi/2)
    assert np.all((h[50:] > -np.pi) & (h[50:] < -np.pi / 2) | ~lab[50:])


def test_heading_from_motion_rejects_small_steps_gaps_unseen_and_curves() -> None:
    n = 30
    t = np.arange(n) * 100
    still = np.c_[np.linspace(0, 3, n), np.zeros(n)]  # 0.1 px per frame: noise-level motion
    assert np.isnan(headings_from_track(still, t, np.ones(n, bool), min_step_px=0.8)).all()
    line = np.c_[np.arange(n) * 3.0, np.zeros(n)]
    h = headings_from_track(line, t, np.ones(n, bool))
    np.testing.assert_allclose(h[4:-4], 0.0, atol=1e-9)  # default window 9
    assert np.isnan(h[:4]).all() and np.isnan(h[-4:]).all()
    holed = line.copy()
    holed[15] = np.nan  # not seen -> no window containing it is labelled
    assert np.isnan(headings_from_track(holed, t, np.ones(n, bool))[11:20]).all()
    gap = t.copy()
    gap[15:] += 1000  # a dropped stretch of frames
    assert np.isnan(headings_from_track(line, gap, np.ones(n, bool))[11:19]).all()
    arc = np.c_[60 * np.cos(np.linspace(0, 2, n)), 60 * np.sin(np.linspace(0, 2, n))]
    assert np.isnan(headings_from_track(arc, t, np.ones(n, bool), max_turn_deg=8)).all()
    with pytest.raises(ValueError, match="window"):
        headings_from_track(line, t, np.ones(n, bool), window=4)


def _errors_deg(h: np.ndarray, true: np.ndarray) -> np.ndarray:
    lab = np.isfinite(h)
    return np.degrees(np.abs((h[lab] - true[lab] + np.pi) % (2 * np.pi) - np.pi))


def test_segment_headings_beat_windows_on_a_noisy_track() -> None:
    rng = np.random.default_rng(1)
    c, t, s, true = _track(rng, noise=0.8)
    seg = headings_from_segments(c, t, s)
    win = headings_from_track(c, t, s)
    assert not np.isfinite(seg[~s]).any()  # never while turning
    assert np.isfinite(seg[s]).mean() > 0.9  # nearly every straight frame, ends included
    e_seg, e_win = _errors_deg(seg, true), _errors_deg(win, true)
    assert np.median(e_seg) < 1.0 and e_seg.max() < 2.5
    assert np.median(e_seg) < 0.5 * np.median(e_win), (np.median(e_seg), np.median(e_win))
    # One label per run: the run's frames all carry the same heading.
    assert np.ptp(seg[:40][np.isfinite(seg[:40])]) == 0


def test_segment_headings_drop_outliers_and_split_runs() -> None:
    n = 40
    t = np.arange(n) * 100
    line = np.c_[np.arange(n) * 2.0, np.arange(n) * 1.0]  # atan2(1, 2)
    bad = line.copy()
    bad[20] += (0.0, 9.0)  # one wild detection
    h = headings_from_segments(bad, t, np.ones(n, bool))
    assert np.isnan(h[20]) and np.isfinite(np.delete(h, 20)).all()
    np.testing.assert_allclose(np.delete(h, 20), math.atan2(1, 2), atol=1e-6)
    # Time order gives the sign: the same points driven backwards point the other way.
    back = headings_from_segments(line[::-1].copy(), t, np.ones(n, bool))
    np.testing.assert_allclose(back, math.atan2(-1, -2), atol=1e-6)
    holed = line.copy()
    holed[10] = np.nan  # unseen: the runs on either side are labelled separately
    h = headings_from_segments(holed, t, np.ones(n, bool))
    assert np.isnan(h[10]) and np.isfinite(h[:10]).all() and np.isfinite(h[11:]).all()
    short = np.ones(n, bool)
    short[5] = False  # a 5-frame run before it is too short (min_frames 6)
    assert np.isnan(headings_from_segments(line, t, short)[:5]).all()
    gap = t.copy()
    gap[30:] += 1000  # dropped frames: the 10 after the gap are their own run
    h = headings_from_segments(line, gap, np.ones(n, bool))
    assert np.isfinite(h).all()
    still = np.c_[np.linspace(0, 4, n), np.zeros(n)]  # 4 px in all: too little motion
    assert np.isnan(headings_from_segments(still, t, np.ones(n, bool))).all()
    arc = np.c_[80 * np.cos(np.linspace(0, 1.2, n)), 80 * np.sin(np.linspace(0, 1.2, n))]
    assert np.isnan(headings_from_segments(arc, t, np.ones(n, bool))).all()  # a curve
    with pytest.raises(ValueError, match="min_frames"):
        headings_from_segments(line, t, np.ones(n, bool), min_frames=2)
    with pytest.raises(ValueError, match="straight_mask"):
        headings_from_segments(line, t, np.ones(n - 1, bool))


def _spin(j: np.ndarray, scale: float, rng: np.random.Generator, n: int = 380,
          flips: float = 0.2, wild: float = 0.15) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Commanded yaw of three turns, the true image headings through the local map j (the
    real turn ``scale`` times the commanded one) and noisy estimates of them: 12 deg of
    noise, a share of front/back flips and a share of answers anywhere."""
    yaw = np.linspace(0.0, 6 * math.pi, n)
    d = np.c_[np.cos(scale * yaw + 0.3), np.sin(scale * yaw + 0.3)] @ j.T
    true = np.arctan2(d[:, 1], d[:, 0])
    est = true + rng.normal(0, math.radians(12), n)
    r = rng.random(n)
    est[r < flips] += math.pi
    est[(r >= flips) & (r < flips + wild)] = rng.uniform(-math.pi, math.pi,
                                                        ((r >= flips) & (r < flips + wild)).sum())
    return yaw, true, np.asarray(wrap_angle(est))


def test_spin_headings_fit_one_local_map_through_noise_and_flips() -> None:
    rng = np.random.default_rng(0)
    # The floor seen from above (a rotation), obliquely (foreshortened), and mirrored.
    for j in (np.array([[0.0, -1.0], [1.0, 0.0]]), np.array([[1.0, 0.3], [0.1, 0.35]]),
              np.array([[1.0, 0.0], [0.2, -0.5]])):
        yaw, true, est = _spin(j, 1.05, rng)
        fit = spin_headings(est, yaw)
        assert fit is not None
        err = np.degrees(np.abs(wrap_angle(fit.labels - true)))
        assert np.median(err) < 2.0 and np.percentile(err, 95) < 8.0, (j, err)
        assert abs(fit.scale - 1.05) < 0.01
        raw = np.degrees(np.abs(wrap_angle(est - true)))
        assert np.percentile(err, 95) < 0.2 * np.percentile(raw, 95)  # far better than its input


def test_spin_headings_refuse_what_fits_no_map() -> None:
    rng = np.random.default_rng(1)
    yaw = np.linspace(0.0, 6 * math.pi, 380)
    assert spin_headings(rng.uniform(-math.pi, math.pi, 380), yaw) is None  # noise
    assert spin_headings(np.full(380, np.nan), yaw) is None  # no answers
    _, _, est = _spin(np.array([[1.0, 0.0], [0.0, 1e-3]]), 1.0, rng)  # degenerate: a line
    assert spin_headings(est, yaw) is None


def test_commanded_yaw_ramps_then_turns_at_the_rate() -> None:
    from relay.detector.collect import commanded_yaw

    t = np.array([0.0, 0.2, 0.375, 1.375])
    y = commanded_yaw(t, 1.5, 4.0)  # ramp lasts 0.375 s
    np.testing.assert_allclose(y, [0.0, 0.5 * 4.0 * 0.04, 0.5 * 1.5 * 0.375,
                                   0.5 * 1.5 * 0.375 + 1.5])
