"""The per-camera heading track: flips undone, real turns kept, resets and re-locks."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from relay.detector.track import HeadingTrack, HeadingTrackSettings, wrap

DT = 0.1  # s, 10 fps


def angle_err(a: float, b: float) -> float:
    return abs(wrap(a - b))


def feed(track: HeadingTrack, headings, t0: float = 0.0, masses=None):
    masses = masses if masses is not None else [None] * len(headings)
    return [track.update(t0 + k * DT, h, m) for k, (h, m) in enumerate(zip(headings, masses,
                                                                           strict=True))]


def test_isolated_flips_are_turned_around_once_the_track_is_confident():
    rng = np.random.default_rng(0)
    truth = 0.4 + 0.2 * np.sin(np.arange(60) * 0.1)  # gentle weaving
    measured = truth + rng.normal(0, math.radians(3), truth.size)
    flips = [10, 11, 25, 40, 41, 42]
    measured[flips] += math.pi
    out = feed(HeadingTrack(), measured)
    assert [o.action for o in out[:3]] == ["new", "follow", "follow"]
    assert all(out[k].action == "flip" for k in flips)
    errs = [math.degrees(angle_err(o.heading, t)) for o, t in zip(out, truth, strict=True)]
    assert max(errs) < 12
    # Without the track those frames are 180 deg off.
    assert min(math.degrees(angle_err(measured[k], truth[k])) for k in flips) > 160


def test_fast_turn_within_the_turn_rate_is_followed_not_flipped():
    s = HeadingTrackSettings(max_turn_rate=3.0)
    rate = 2.8  # rad/s: 0.28 rad (16 deg) a frame, half a turn in ~1.1 s
    truth = [wrap(1.0 + rate * DT * k) for k in range(40)]
    out = feed(HeadingTrack(s), truth)
    assert all(o.action in ("new", "follow") for o in out)
    assert max(angle_err(o.heading, t) for o, t in zip(out, truth, strict=True)) < 1e-9


def test_implausible_jump_that_is_no_flip_is_limited_to_the_turn_rate():
    s = HeadingTrackSettings(max_turn_rate=2.0, tolerance_deg=20)
    track = HeadingTrack(s)
    feed(track, [0.0] * 5)
    o = track.update(5 * DT, math.radians(100))  # 100 deg in 0.1 s, not 180 deg either
    assert o.action == "limit" and o.confident
    assert math.isclose(o.heading, 2.0 * DT + math.radians(20), abs_tol=1e-9)
    assert track.update(6 * DT, 0.1).action == "follow"  # back on track


def test_a_not_yet_confident_track_does_not_correct():
    track = HeadingTrack(HeadingTrackSettings(confirm_frames=3))
    out = feed(track, [0.0, 0.02, math.pi, math.pi + 0.01])
    assert [o.action for o in out] == ["new", "follow", "new", "follow"]
    assert math.isclose(out[2].heading, wrap(math.pi))


def test_gap_resets_the_track_and_the_next_heading_is_taken_as_is():
    s = HeadingTrackSettings(max_gap_s=1.0, max_turn_rate=1.0)
    track = HeadingTrack(s)
    feed(track, [0.5] * 10)
    assert track.confident
    # Robot unseen for 1.5 s; it may come back facing the other way: no correction.
    o = track.update(0.9 + 1.5, 0.5 + math.pi)
    assert o.action == "new" and not o.confident
    assert math.isclose(o.heading, wrap(0.5 + math.pi))
    assert not track.confident
    # Just inside the gap (a turn of at most 0.95 rad + tolerance since) it is flipped.
    track2 = HeadingTrack(s)
    feed(track2, [0.5] * 10)
    assert track2.update(0.9 + 0.95, 0.5 + math.pi).action == "flip"


def test_stamps_going_backwards_reset_the_track():
    track = HeadingTrack()
    feed(track, [0.0] * 5, t0=100.0)
    assert track.update(3.0, math.pi).action == "new"


def test_persistent_disagreement_relocks_on_the_measurements():
    s = HeadingTrackSettings(relock_frames=4)
    track = HeadingTrack(s)
    # The track started on flipped frames: it is confidently wrong.
    feed(track, [math.pi + 0.3] * 5)
    assert track.confident
    out = feed(track, [0.3] * 8, t0=0.5)
    assert [o.action for o in out[:4]] == ["flip", "flip", "flip", "relock"]
    assert all(angle_err(o.heading, 0.3) < 1e-9 for o in out[3:])
    assert [o.action for o in out[4:]] == ["follow"] * 4


def test_opposite_mass_gates_the_flip():
    s = HeadingTrackSettings(min_opposite_mass=0.1)
    track = HeadingTrack(s)
    feed(track, [0.0] * 5)
    # The estimator was sure of the opposite direction: not a confusion, so only limited.
    assert track.update(0.5, math.pi, opposite_mass=0.01).action == "limit"
    track = HeadingTrack(s)
    feed(track, [0.0] * 5)
    o = track.update(0.5, math.pi, opposite_mass=0.3)
    assert o.action == "flip" and angle_err(o.heading, 0.0) < 1e-9


@pytest.mark.parametrize("kw, match", [
    ({"max_turn_rate": 0.0}, "max_turn_rate"),
    ({"tolerance_deg": 95.0}, "tolerance_deg"),
    ({"confirm_frames": 0}, "confirm_frames"),
    ({"relock_frames": 1.5}, "relock_frames"),
    ({"min_opposite_mass": 2.0}, "min_opposite_mass"),
    ({"max_gap_s": math.nan}, "max_gap_s"),
    ({"motion_gate_deg": 120.0}, "motion_gate_deg"),
    ({"motion_window_s": -1.0}, "motion_window_s"),
    ({"motion_weight": 1.5}, "motion_weight"),
    ({"motion_weight": math.nan}, "motion_weight"),
])
def test_bad_settings_are_rejected(kw, match):
    with pytest.raises(ValueError, match=match):
        HeadingTrackSettings(**kw)


def test_non_finite_input_is_rejected():
    with pytest.raises(ValueError, match="finite"):
        HeadingTrack().update(0.0, math.nan)


def drive(heading: float, n: int, speed_px_s: float = 30.0, start=(100.0, 200.0),
          noise_px: float = 0.0, seed: int = 0):
    """Centres of a robot driving straight along ``heading`` at 10 fps."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)[:, None]
    d = np.array([math.cos(heading), math.sin(heading)])
    pts = np.array(start) + k * DT * speed_px_s * d + rng.normal(0, noise_px, (n, 2))
    return [tuple(p) for p in pts]


def test_motion_settles_front_back_even_on_a_new_track():
    truth = 2.0
    centres = drive(truth, 12, noise_px=0.5)
    measured = [truth + math.pi] * 12  # the estimator is consistently backwards
    track = HeadingTrack()
    out = [track.update(k * DT, h, None, c)
           for k, (h, c) in enumerate(zip(measured, centres, strict=True))]
    # Until the robot has moved far enough there is nothing to tell; then the motion does.
    assert out[0].action == "new" and angle_err(out[0].heading, truth) > 3
    moving = [o for o in out if o.action == "motion"]
    assert len(moving) >= 8
    assert all(angle_err(o.heading, truth) < math.radians(5) for o in moving)
    # Without the centres the same (consistent) measurements are taken as they are.
    raw = feed(HeadingTrack(), measured)
    assert all(angle_err(o.heading, truth) > 3 for o in raw)


@pytest.mark.parametrize("weight", [0.0, 0.3, 1.0])
def test_while_moving_a_close_estimate_is_blended_with_the_motion_and_a_far_one_replaced(
        weight):
    truth = -0.7
    centres = drive(truth, 20, speed_px_s=40.0, noise_px=0.3, seed=1)
    # Alternating: 8 deg off (blended: weight 0 keeps it, 1 takes the motion), 50 deg off
    # (a bad estimate: replaced by the motion), and 180 + 8 deg off (front/back settled,
    # then blended like the first).
    offsets = [math.radians(d) for d in (8, 50, 188)] * 7
    track = HeadingTrack(HeadingTrackSettings(motion_gate_deg=20.0, motion_weight=weight))
    out = [track.update(k * DT, truth + offsets[k], None, c) for k, c in enumerate(centres)]
    moving = [(k, o) for k, o in enumerate(out) if o.action == "motion"]
    assert len(moving) >= 15
    for k, o in moving:
        want = 8.0 * (1 - weight) if k % 3 != 1 else 0.0  # the motion direction: ~truth
        assert abs(math.degrees(angle_err(o.heading, truth)) - want) < 1.5, (k, o)


def test_turning_in_place_gives_no_motion_cue():
    track = HeadingTrack()
    headings = [0.2 * k for k in range(15)]  # 2 rad/s, within the turn rate
    out = [track.update(k * DT, h, None, (300.0 + 0.3 * (k % 2), 200.0))
           for k, h in enumerate(headings)]
    assert all(o.action in ("new", "follow") for o in out)
    assert max(angle_err(o.heading, h) for o, h in zip(out, headings, strict=True)) < 1e-9


def test_the_motion_window_restarts_with_the_track():
    track = HeadingTrack()
    centres = drive(0.0, 10)
    for k, c in enumerate(centres):
        track.update(k * DT, 0.0, None, c)
    # Back after a gap, standing still at the far end: the old centres must not count.
    o = track.update(10.0, math.pi, None, centres[-1])
    assert o.action == "new" and len(track.centres) == 1


def test_the_motion_weighs_more_for_a_far_robot():
    """The share towards the motion is motion_weight for a near robot (box at least
    large_box_px tall, or of unknown size), motion_weight_small for a far one (at most
    small_box_px), linear between; the blend uses the frame's box height; bad sizes are
    refused."""
    s = HeadingTrackSettings(motion_weight=0.1, motion_weight_small=0.7, small_box_px=30.0,
                             large_box_px=50.0)
    track = HeadingTrack(s)
    assert track.weight(None) == track.weight(50.0) == track.weight(80.0) == 0.1
    assert track.weight(30.0) == track.weight(12.0) == 0.7
    assert track.weight(40.0) == pytest.approx(0.4)
    truth = 0.4
    centres = drive(truth, 20, speed_px_s=40.0, noise_px=0.0, seed=2)
    for height, weight in ((80.0, 0.1), (20.0, 0.7)):
        track = HeadingTrack(dataclasses.replace(s, motion_gate_deg=30.0))
        out = [track.update(k * DT, truth + math.radians(10), None, c, height)
               for k, c in enumerate(centres)]
        moving = [o for o in out if o.action == "motion"]
        assert len(moving) >= 15
        for o in moving:  # 10 deg off, moved ``weight`` of the way to the motion (~truth)
            assert math.degrees(angle_err(o.heading, truth)) == pytest.approx(
                10 * (1 - weight), abs=1.0)
    with pytest.raises(ValueError, match="box height"):
        HeadingTrack().update(0.0, 0.0, None, (1.0, 1.0), -3.0)
    with pytest.raises(ValueError, match="small_box_px"):
        HeadingTrackSettings(small_box_px=60.0, large_box_px=50.0)
    with pytest.raises(ValueError, match="motion_weight_small"):
        HeadingTrackSettings(motion_weight_small=1.2)
