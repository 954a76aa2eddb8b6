"""The robot edge: ``CmdVel`` in, governed velocity out to one robot base.

``relay run edge-robot --robot ID --backend kobuki|ros2|log`` subscribes (reliably) to
``<prefix>/robot/<robot>/cmd_vel`` and, on a control timer at ``rate`` Hz, sends the
:class:`~edge.drivers.base.SafetyGovernor` output to the base. It publishes nothing of its
own; only the ``ros2`` backend puts CDR Twists on the bridge key.

Units: ``v`` m/s forward, ``w`` rad/s counter-clockwise positive; limits in m/s, rad/s,
m/s^2 and rad/s^2; the watchdog timeout in s.

Conventions:

* Commands for another robot cannot arrive (the key names the robot); a ``CmdVel`` whose
  ``robot`` field disagrees with the key is refused with ``ValueError``, which the runner
  counts as a handler error.
* Ordering: per sender camera, a command whose ``(stamp_ns, seq)`` is not newer than the last
  one applied from that camera is dropped (a duplicate or a reordered delivery); across
  cameras, a command stamped before the newest applied stamp is dropped (a late command from
  the camera that handed over). Stamps are the frames' capture stamps, so they compare across
  camera hosts. The memory is cleared whenever the watchdog trips, so a controller or
  simulator that restarts with a fresh clock or sequence is obeyed again after one timeout.
* Time: the watchdog must measure how long this process has heard nothing, so it runs on the
  local monotonic clock (injectable), not on message stamps.
* The watchdog stop is sent once per trip, then nothing until a fresh command arrives, so the
  base stays stopped without flooding the link. On shutdown the driver is closed, which sends
  a final stop (the :class:`~edge.drivers.base.BaseDriver` contract).

Backends: ``kobuki`` (Turtlebot2 on a serial port; a port that cannot be opened is a one-line
start-up error), ``ros2`` (``geometry_msgs/Twist`` for zenoh-bridge-ros2dds on the key
:func:`~edge.drivers.ros2.ros2dds_topic_key` gives, which is not under the relay prefix) and
``log`` (no hardware: logs each governed command at debug level and keeps the last one).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from edge.drivers.base import BaseDriver, GovernorConfig, GovernorOutput, SafetyGovernor
from edge.drivers.kobuki import KobukiDriver, KobukiError
from edge.drivers.ros2 import Ros2TwistDriver, ros2dds_topic_key
from relay import runtime
from relay.config import setting
from relay.keys import check_name
from relay.messages import CmdVel, SimDrive, encode

BACKENDS = ("kobuki", "ros2", "sim", "log")
#: Consecutive control ticks whose driver call failed before the process exits 1 (so that
#: ``relay launch`` restarts it and the port is reopened); at 20 Hz about one second.
MAX_DRIVER_FAILURES = 20
log = logging.getLogger("relay.edge-robot")


class BackendError(OSError):
    """The robot base cannot be driven (e.g. the serial port cannot be opened)."""


@dataclass(frozen=True)
class RobotSettings:
    robot: str = setting("", "robot id (required), one key chunk, e.g. tb2")
    backend: str = setting("log", "base driver: kobuki (serial), ros2 (Twist via "
                                  "zenoh-bridge-ros2dds), sim (the simulator's robot, run "
                                  "with --robot-edge external) or log (dry run)")
    port: str = setting("/dev/ttyUSB0", "kobuki: serial port device")
    topic: str = setting("/cmd_vel", "ros2: Twist topic name")
    namespace: str = setting("", "ros2: the bridge's namespace (its -n flag); empty = none")
    rate: float = setting(20.0, "control rate: governed commands sent to the base (Hz)")
    max_linear: float = setting(0.3, "bound on |v| (m/s)")
    max_angular: float = setting(1.0, "bound on |w| (rad/s)")
    max_linear_accel: float = setting(0.0, "bound on |dv/dt| (m/s^2); 0 = unlimited")
    max_angular_accel: float = setting(0.0, "bound on |dw/dt| (rad/s^2); 0 = unlimited")
    timeout_s: float = setting(0.5, "watchdog: stop the base after this long without a "
                                    "command (s)")

    def __post_init__(self) -> None:
        if not self.robot:
            raise ValueError("robot must be set (--robot ID)")
        check_name(self.robot, "robot id")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, "
                             f"got {self.backend!r}")
        if not (math.isfinite(self.rate) and 0 < self.rate <= 1000):
            raise ValueError(f"rate must be in (0, 1000] Hz, got {self.rate}")
        for name in ("max_linear_accel", "max_angular_accel"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0 (0 = unlimited), got {value}")
        self.governor_config()  # validates the limits, naming the field
        if self.timeout_s < 1.0 / self.rate:
            raise ValueError(f"timeout_s ({self.timeout_s} s) must be at least one control "
                             f"period (1/rate = {1.0 / self.rate:g} s)")
        if self.backend == "kobuki" and not self.port:
            raise ValueError("port must be set for the kobuki backend")
        if self.backend == "ros2":
            ros2dds_topic_key(self.topic, self.namespace)  # ValueError names the bad token

    def governor_config(self) -> GovernorConfig:
        return GovernorConfig(
            max_linear=self.max_linear, max_angular=self.max_angular,
            max_linear_accel=self.max_linear_accel or None,
            max_angular_accel=self.max_angular_accel or None, timeout_s=self.timeout_s)


class LogDriver:
    """A base that only logs: what a dry run would have sent, the last command kept."""

    def __init__(self, name: str = "log") -> None:
        self.name = name
        self.last: tuple[float, float] | None = None  # (v m/s, w rad/s) last sent
        self.sent = 0  # send/stop calls
        self.closed = False

    def send(self, v: float, w: float) -> None:
        if self.closed:
            raise RuntimeError("LogDriver is closed")
        self.last = (v, w)
        self.sent += 1
        log.debug("%s base: v=%.3f m/s w=%.3f rad/s", self.name, v, w)

    def stop(self) -> None:
        self.send(0.0, 0.0)

    def close(self) -> None:
        if not self.closed:
            self.stop()
            self.closed = True


class RobotEdgeCore:
    """Command ordering, governor and driver calls, with time passed in (no transport)."""

    def __init__(self, governor: SafetyGovernor, driver: BaseDriver) -> None:
        self.governor = governor
        self.driver = driver
        self.applied = 0  # commands handed to the governor
        self.stale = 0  # commands dropped as older than one already applied
        self.stops_sent = 0  # watchdog stops sent to the base
        self._last: dict[str, tuple[int, int]] = {}  # cam -> (stamp_ns, seq) last applied
        self._newest_stamp_ns = -1
        self._stopped = False  # the base was sent a stop for the current trip
        self._trips_seen = governor.watchdog_trips

    def on_command(self, cmd: CmdVel, now_s: float) -> bool:
        """Take ``cmd`` received at ``now_s`` (s, monotonic); False if it was dropped."""
        order = (cmd.stamp_ns, cmd.seq)
        last = self._last.get(cmd.cam)
        if (last is not None and order <= last) or cmd.stamp_ns < self._newest_stamp_ns:
            self.stale += 1
            return False
        self._last[cmd.cam] = order
        self._newest_stamp_ns = max(self._newest_stamp_ns, cmd.stamp_ns)
        self.applied += 1
        return self.governor.command(cmd.v, cmd.w, now_s)

    def tick(self, now_s: float) -> GovernorOutput:
        """Send the governed command for ``now_s`` to the base; return it."""
        out = self.governor.output(now_s)
        if self.governor.watchdog_trips != self._trips_seen:
            self._trips_seen = self.governor.watchdog_trips
            self._forget_order()
        if out.stopped_by_watchdog:
            if not self._stopped:
                self.driver.stop()  # if this raises, the next tick tries again
                self._stopped = True
                self.stops_sent += 1
        else:
            self._stopped = False
            self.driver.send(out.v, out.w)
        return out

    def close(self) -> None:
        """Stop the base and release the driver (close sends the final stop)."""
        self.governor.stop()
        self.driver.close()

    def _forget_order(self) -> None:
        self._last.clear()
        self._newest_stamp_ns = -1


class RobotEdge:
    """The edge-robot operator: a thin shell around :class:`RobotEdgeCore`."""

    role = "edge-robot"

    def __init__(self, settings: RobotSettings, *, driver: BaseDriver | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.clock = clock
        self._outbox: list[tuple[str, bytes]] = []  # ros2 puts, returned by the handlers
        self.driver = driver if driver is not None else open_driver(settings, self._collect)
        self.core = RobotEdgeCore(SafetyGovernor(settings.governor_config()), self.driver)
        self._driver_failures = 0

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        self.key = ctx.keys.cmd_vel(self.settings.robot)
        if isinstance(self.driver, SimBaseDriver):
            self.driver.key = ctx.keys.sim("robot", self.settings.robot, "drive")
        ctx.subscribe(self.key, CmdVel, self.on_cmd_vel)
        ctx.every(1.0 / self.settings.rate, self.control)
        ctx.log.info("robot %s: %s backend, limits %.2f m/s %.2f rad/s, watchdog %.2f s",
                     self.settings.robot, self.settings.backend, self.settings.max_linear,
                     self.settings.max_angular, self.settings.timeout_s)

    def on_cmd_vel(self, key: str, cmd: CmdVel) -> None:
        if cmd.robot != self.settings.robot:
            raise ValueError(f"cmd_vel on {key} is addressed to robot {cmd.robot!r}, "
                             f"not {self.settings.robot!r}; ignored")
        self.core.on_command(cmd, self.clock())

    def control(self) -> list[tuple[str, bytes]]:
        try:
            self.core.tick(self.clock())
        except (RuntimeError, OSError) as exc:  # KobukiError is a RuntimeError
            self._driver_failures += 1
            if self._driver_failures >= MAX_DRIVER_FAILURES:
                self.ctx.log.error("robot %s: base unreachable for %d control ticks, "
                                   "exiting: %s", self.settings.robot, self._driver_failures, exc)
                self.ctx.stop(1)
            raise  # the runner counts and logs it
        self._driver_failures = 0
        return self._drain()

    def on_stop(self) -> list[tuple[str, bytes]]:
        try:
            self.core.close()
        except (RuntimeError, OSError) as exc:  # KobukiError is a RuntimeError
            self.ctx.log.error("robot %s: final stop failed: %s", self.settings.robot, exc)
        return self._drain()

    def _collect(self, key: str, payload: bytes) -> None:
        self._outbox.append((key, payload))

    def _drain(self) -> list[tuple[str, bytes]]:
        out, self._outbox[:] = list(self._outbox), []
        return out


def open_driver(settings: RobotSettings,
                publish: Callable[[str, bytes], None] | None = None) -> Any:
    """The backend driver for ``settings``; :class:`BackendError` if it cannot be opened."""
    if settings.backend == "kobuki":
        try:
            return KobukiDriver(settings.port)
        except KobukiError as exc:
            raise BackendError(f"robot {settings.robot}: {exc}") from exc
    if settings.backend == "ros2":
        if publish is None:
            raise ValueError("the ros2 backend needs a publish callback")
        return Ros2TwistDriver(publish, settings.topic, settings.namespace)
    if settings.backend == "sim":
        if publish is None:
            raise ValueError("the sim backend needs a publish callback")
        return SimBaseDriver(settings.robot, publish)
    return LogDriver(f"robot {settings.robot}")


class SimBaseDriver:
    """The simulated robot's base, over the bus (``relay run sim --robot-edge external``).

    Lets the robot edge of a simulated robot run as its own process, on any host, exactly
    as it would for a real base; the key is set once the runtime knows the site prefix.
    """

    def __init__(self, robot: str, publish: Callable[[str, bytes], None]) -> None:
        self.robot = robot
        self.publish = publish
        self.key: str | None = None
        self.seq = 0

    def send(self, v: float, w: float) -> None:
        if self.key is None:
            raise RuntimeError("the sim base has no key yet (setup has not run)")
        self.seq += 1
        self.publish(self.key, encode(SimDrive(self.robot, float(v), float(w), self.seq)))

    def stop(self) -> None:
        self.send(0.0, 0.0)

    def close(self) -> None:
        if self.key is not None:
            self.stop()


def main(argv: list[str] | None = None) -> int:
    return runtime.main(RobotEdge, argv, role="edge-robot", settings=RobotSettings,
                        description=__doc__)
