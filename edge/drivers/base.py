"""Base-driver protocol and the safety governor that sits in front of every base.

Units and conventions: ``v`` is forward linear speed in m/s, ``w`` is angular speed in rad/s,
counter-clockwise positive. Time is passed in as ``now_s`` (seconds on any monotonic clock) so
the governor is a pure function of its inputs: no sleeps, no wall clock, replayable.

The governor bounds every command to the configured speed limits, optionally limits
acceleration, rejects non-finite commands, and acts as a watchdog: once no command has arrived
for ``timeout_s`` it outputs a stop, so a robot whose controller dies or whose link drops stops
by itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable


@runtime_checkable
class BaseDriver(Protocol):
    """A robot base that accepts velocity commands."""

    def send(self, v: float, w: float) -> None:
        """Command forward speed ``v`` (m/s) and angular speed ``w`` (rad/s, CCW positive)."""
        ...

    def stop(self) -> None:
        """Command zero velocity."""
        ...

    def close(self) -> None:
        """Stop the base and release the transport; further ``send`` calls fail."""
        ...


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class GovernorConfig:
    """Limits applied by :class:`SafetyGovernor`."""

    max_linear: float = 0.3  # m/s, bound on |v|
    max_angular: float = 1.0  # rad/s, bound on |w|
    max_linear_accel: float | None = None  # m/s^2, bound on |dv/dt|; None = unlimited
    max_angular_accel: float | None = None  # rad/s^2, bound on |dw/dt|; None = unlimited
    timeout_s: float = 0.5  # s, watchdog: stop once no command arrived for this long

    def __post_init__(self) -> None:
        _check_positive("max_linear", self.max_linear)
        _check_positive("max_angular", self.max_angular)
        _check_positive("timeout_s", self.timeout_s)
        if self.max_linear_accel is not None:
            _check_positive("max_linear_accel", self.max_linear_accel)
        if self.max_angular_accel is not None:
            _check_positive("max_angular_accel", self.max_angular_accel)


class GovernorOutput(NamedTuple):
    """What to send to the base now."""

    v: float  # m/s
    w: float  # rad/s, CCW positive
    stopped_by_watchdog: bool  # True while no fresh command exists


def _ramp(current: float, target: float, accel: float | None, dt: float) -> float:
    if accel is None:
        return target
    step = accel * dt
    return min(max(target, current - step), current + step)


class SafetyGovernor:
    """Bounds, rate-limits and watches velocity commands; see the module docstring.

    Speed bounding scales ``v`` and ``w`` by one common factor, so an over-limit command keeps
    its turning radius (the arc the controller asked for) instead of being bent by clipping
    each axis on its own. Acceleration limits are per axis and apply to the ramp between
    successive :meth:`output` calls; stopping (watchdog, rejected command, :meth:`stop`) is
    always immediate, and a ramp after a stop starts from zero at the first active output.
    """

    def __init__(self, config: GovernorConfig | None = None) -> None:
        self.config = config if config is not None else GovernorConfig()
        self.accepted = 0  # commands taken
        self.rejected = 0  # non-finite commands refused
        self.watchdog_trips = 0  # times a command expired into a watchdog stop
        self._target = (0.0, 0.0)
        self._last_command_s: float | None = None
        self._armed = False  # a command arrived since the last watchdog stop
        self._out = (0.0, 0.0)
        self._last_output_s: float | None = None
        self._moving = False  # last output came from the ramp, not from a stop

    def command(self, v: float, w: float, now_s: float) -> bool:
        """Store a command received at ``now_s``; return False if it was rejected.

        A non-finite command is counted and stops the base at once; it still counts as a
        command arrival, so the stop is reported as a rejection rather than a watchdog stop.
        """
        _check_time(now_s)
        self._last_command_s = now_s
        self._armed = True
        if not (math.isfinite(v) and math.isfinite(w)):
            self.rejected += 1
            self._hard_stop()
            return False
        self.accepted += 1
        self._target = self._bound(v, w)
        return True

    def stop(self) -> None:
        """Drop the current command: output zero until the next command."""
        self._last_command_s = None
        self._armed = False
        self._hard_stop()

    def output(self, now_s: float) -> GovernorOutput:
        """Return the bounded command to apply at ``now_s``."""
        _check_time(now_s)
        cfg = self.config
        if self._last_command_s is None or now_s - self._last_command_s >= cfg.timeout_s:
            if self._armed:
                self.watchdog_trips += 1
                self._armed = False
            self._hard_stop()
            self._last_output_s = now_s
            return GovernorOutput(0.0, 0.0, True)
        if self._moving and self._last_output_s is not None:
            dt = max(0.0, now_s - self._last_output_s)
        else:
            dt = 0.0
        v = _ramp(self._out[0], self._target[0], cfg.max_linear_accel, dt)
        w = _ramp(self._out[1], self._target[1], cfg.max_angular_accel, dt)
        self._out = (v, w)
        self._last_output_s = now_s
        self._moving = True
        return GovernorOutput(v, w, False)

    def _bound(self, v: float, w: float) -> tuple[float, float]:
        scale = 1.0
        if abs(v) > self.config.max_linear:
            scale = self.config.max_linear / abs(v)
        if abs(w) * scale > self.config.max_angular:
            scale = self.config.max_angular / abs(w)
        # min() guards the last ulp so the bound holds exactly after the multiply.
        v_out = math.copysign(min(abs(v) * scale, self.config.max_linear), v)
        w_out = math.copysign(min(abs(w) * scale, self.config.max_angular), w)
        return v_out, w_out

    def _hard_stop(self) -> None:
        self._target = (0.0, 0.0)
        self._out = (0.0, 0.0)
        self._moving = False


def _check_time(now_s: float) -> None:
    if not math.isfinite(now_s):
        raise ValueError(f"now_s must be finite, got {now_s!r}")
