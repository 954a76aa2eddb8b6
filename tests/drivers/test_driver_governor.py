import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.drivers.base import BaseDriver, GovernorConfig, SafetyGovernor


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="max_linear"):
        GovernorConfig(max_linear=0)
    with pytest.raises(ValueError, match="timeout_s"):
        GovernorConfig(timeout_s=math.nan)
    with pytest.raises(ValueError, match="max_angular_accel"):
        GovernorConfig(max_angular_accel=-1.0)


def test_within_limits_passes_through():
    g = SafetyGovernor(GovernorConfig(max_linear=0.5, max_angular=1.0))
    g.command(0.2, -0.4, now_s=0.0)
    assert g.output(0.1) == (0.2, -0.4, False)


def test_over_limit_is_scaled_keeping_the_arc():
    g = SafetyGovernor(GovernorConfig(max_linear=0.5, max_angular=1.0))
    g.command(1.0, 0.5, now_s=0.0)  # radius 2 m
    v, w, stopped = g.output(0.0)
    assert (v, w, stopped) == (0.5, 0.25, False)
    g.command(0.1, -4.0, now_s=0.1)  # angular bound binds
    v, w, _ = g.output(0.1)
    assert w == -1.0
    assert v == pytest.approx(0.025)


def test_watchdog_stops_after_timeout_and_resumes():
    g = SafetyGovernor(GovernorConfig(timeout_s=0.5))
    assert g.output(0.0) == (0.0, 0.0, True)  # nothing commanded yet
    g.command(0.2, 0.1, now_s=1.0)
    assert g.output(1.49) == (0.2, 0.1, False)
    assert g.output(1.5) == (0.0, 0.0, True)
    assert g.output(3.0) == (0.0, 0.0, True)
    assert g.watchdog_trips == 1
    g.command(0.1, 0.0, now_s=3.0)
    assert g.output(3.1) == (0.1, 0.0, False)


def test_nan_and_inf_are_rejected_and_stop():
    g = SafetyGovernor()
    g.command(0.2, 0.0, now_s=0.0)
    assert g.output(0.05).v == 0.2
    assert g.command(math.nan, 0.0, now_s=0.1) is False
    assert g.output(0.1) == (0.0, 0.0, False)
    assert g.command(0.1, math.inf, now_s=0.2) is False
    assert g.output(0.2) == (0.0, 0.0, False)
    assert (g.rejected, g.accepted) == (2, 1)
    assert g.command(0.1, 0.0, now_s=0.3) is True
    assert g.output(0.3).v == 0.1


def test_stop_clears_the_command():
    g = SafetyGovernor()
    g.command(0.2, 0.0, now_s=0.0)
    g.stop()
    assert g.output(0.01) == (0.0, 0.0, True)


def test_acceleration_ramp_from_stop():
    g = SafetyGovernor(GovernorConfig(max_linear=1.0, max_linear_accel=0.5, timeout_s=10.0))
    g.command(0.3, 0.0, now_s=0.0)
    outputs = [g.output(0.1 * i).v for i in range(10)]
    assert outputs[0] == 0.0  # a ramp after a stop starts from zero
    assert outputs[1:7] == pytest.approx([0.05, 0.1, 0.15, 0.2, 0.25, 0.3])
    assert outputs[-1] == 0.3


def test_non_finite_time_is_an_error():
    with pytest.raises(ValueError, match="now_s"):
        SafetyGovernor().output(math.nan)


class _Recorder:
    def send(self, v: float, w: float) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...


def test_protocol_is_structural():
    assert isinstance(_Recorder(), BaseDriver)


_speed = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.floats(-5, 5)


@settings(max_examples=200, deadline=None)
@given(
    stream=st.lists(
        st.tuples(_speed, _speed, st.floats(0.0, 0.8), st.booleans()), min_size=1, max_size=60
    ),
    accel=st.none() | st.floats(0.1, 5.0),
)
def test_random_streams_stay_within_limits(stream, accel):
    cfg = GovernorConfig(
        max_linear=0.4, max_angular=1.2, max_linear_accel=accel, max_angular_accel=accel
    )
    g = SafetyGovernor(cfg)
    now = 0.0
    last_cmd = None
    prev = None
    for v, w, dt, send in stream:
        now += dt
        if send:
            g.command(v, w, now)
            last_cmd = (v, w, now)
        out = g.output(now)
        assert math.isfinite(out.v) and math.isfinite(out.w)
        assert abs(out.v) <= cfg.max_linear and abs(out.w) <= cfg.max_angular
        fresh = last_cmd is not None and now - last_cmd[2] < cfg.timeout_s
        assert out.stopped_by_watchdog == (not fresh)
        if last_cmd is not None and not (math.isfinite(last_cmd[0]) and math.isfinite(last_cmd[1])):
            assert (out.v, out.w) == (0.0, 0.0)
        if accel is not None and prev is not None and (out.v, out.w) != (0.0, 0.0):
            step = accel * (now - prev[2]) + 1e-9
            assert abs(out.v - prev[0]) <= step and abs(out.w - prev[1]) <= step
        prev = (out.v, out.w, now)
