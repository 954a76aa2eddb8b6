"""Turtlebot2 / Kobuki base over its serial protocol (115200 8N1).

Wire format (Kobuki protocol specification, "Appendix: Protocol Specification" of the
kobuki_driver docs, and kobuki_core ``src/driver/command.cpp`` / ``packet_finder.cpp``)::

    0xAA 0x55 | length (1 B, bytes of payload) | payload (sub-payloads) | checksum (1 B)

The checksum is the XOR of every byte after the two header bytes (length and payload). A
payload is a sequence of sub-payloads ``id (1 B) | size (1 B) | data (size B)``; all
multi-byte fields are little-endian.

Commands: "base control" is sub-payload 0x01 of size 4: speed (int16, mm/s) and radius
(int16, mm). Feedback: the robot streams packets about every 20 ms; sub-payload 0x01
"basic sensor data" (size 15) carries timestamp, bumper, wheel drop, cliff, encoders, PWM,
buttons, charger, battery and over-current flags (kobuki_core ``packets/core_sensors.hpp``).

Velocity conventions: ``v`` m/s forward, ``w`` rad/s counter-clockwise positive. They map to
Kobuki's (speed, radius) as kobuki_core ``DiffDrive::velocityCommands`` does:

- straight (|w| < 1e-4): radius 0, speed = v in mm/s;
- pure rotation (|v| < 1e-4 or |v/w| rounds to <= 1 mm): radius 1, speed = w * wheelbase / 2
  in mm/s;
- arc: radius = v / w in mm (positive turns left), and speed is the speed of the outer wheel,
  (radius + sign(radius) * wheelbase / 2) * w in mm/s.

Deliberate departures from kobuki_core: values are rounded rather than truncated; the arc
speed is computed from the radius actually sent; and an arc whose radius does not fit in
int16 (> 32.767 m) is sent as straight motion instead of a saturated radius whose speed was
computed for a different arc.
"""

from __future__ import annotations

import contextlib
import math
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass

import serial

HEADER = b"\xaa\x55"
BASE_CONTROL_ID = 0x01  # command sub-payload: speed + radius
BASIC_SENSOR_DATA_ID = 0x01  # feedback sub-payload: core sensors
WHEELBASE_M = 0.230  # m, wheel-to-wheel distance ("bias" in kobuki_core)
MIN_PAYLOAD_LEN = 3  # the spec's minimum: one sub-payload holding one data byte
_EPSILON = 1e-4  # same threshold kobuki_core uses to detect straight / rotation
_INT16_MAX = 32767
_BASE_CONTROL = struct.Struct("<hh")
_BASIC_SENSOR = struct.Struct("<HBBBHHbbBBBB")  # 15 bytes


class KobukiError(RuntimeError):
    """The Kobuki serial link failed (cannot open, write failed, closed)."""


def checksum(data: bytes) -> int:
    """XOR of ``data``: pass the length byte and the payload."""
    cs = 0
    for b in data:
        cs ^= b
    return cs


def build_packet(payload: bytes) -> bytes:
    """Frame ``payload`` (concatenated sub-payloads) with header, length and checksum."""
    if not MIN_PAYLOAD_LEN <= len(payload) <= 255:
        raise ValueError(f"payload length must be in [{MIN_PAYLOAD_LEN}, 255], got {len(payload)}")
    body = bytes([len(payload)]) + payload
    return HEADER + body + bytes([checksum(body)])


def build_sub_payload(sub_id: int, data: bytes) -> bytes:
    """One ``id | size | data`` sub-payload."""
    if not 0 <= sub_id <= 255 or len(data) > 255:
        raise ValueError(f"sub-payload id {sub_id} / size {len(data)} does not fit one byte")
    return bytes([sub_id, len(data)]) + data


def build_base_control(speed_mm_s: int, radius_mm: int) -> bytes:
    """A complete base-control packet (11 bytes)."""
    for name, value in (("speed_mm_s", speed_mm_s), ("radius_mm", radius_mm)):
        if not -32768 <= value <= _INT16_MAX:
            raise ValueError(f"{name} must fit int16, got {value}")
    data = _BASE_CONTROL.pack(speed_mm_s, radius_mm)
    return build_packet(build_sub_payload(BASE_CONTROL_ID, data))


def _int16(x: float) -> int:
    return max(-32768, min(_INT16_MAX, round(x)))


def velocity_to_speed_radius(
    v: float, w: float, wheelbase_m: float = WHEELBASE_M
) -> tuple[int, int]:
    """Convert (v m/s, w rad/s) to Kobuki (speed mm/s, radius mm); see the module docstring."""
    if not (math.isfinite(v) and math.isfinite(w)):
        raise ValueError(f"velocity must be finite, got v={v!r}, w={w!r}")
    half_base_mm = 1000.0 * wheelbase_m / 2.0
    if abs(w) < _EPSILON:
        return _int16(1000.0 * v), 0
    radius = 1000.0 * v / w
    # Decide on the rounded radius: 1.4 mm must not go out as 1, Kobuki's rotation code.
    radius_mm = round(radius)
    if abs(v) < _EPSILON or abs(radius_mm) <= 1:
        return _int16(half_base_mm * w), 1
    if abs(radius_mm) > _INT16_MAX:
        return _int16(1000.0 * v), 0
    speed = (radius_mm + math.copysign(half_base_mm, radius_mm)) * w
    return _int16(speed), radius_mm


def speed_radius_to_velocity(
    speed_mm_s: int, radius_mm: int, wheelbase_m: float = WHEELBASE_M
) -> tuple[float, float]:
    """Inverse of :func:`velocity_to_speed_radius`: (v m/s, w rad/s) the base will drive."""
    half_base_mm = 1000.0 * wheelbase_m / 2.0
    if radius_mm == 0:
        return speed_mm_s / 1000.0, 0.0
    if radius_mm == 1:
        return 0.0, speed_mm_s / half_base_mm
    w = speed_mm_s / (radius_mm + math.copysign(half_base_mm, radius_mm))
    return radius_mm * w / 1000.0, w


@dataclass(frozen=True)
class BasicSensorData:
    """Feedback sub-payload 0x01 (flag bits from kobuki_core ``core_sensors.hpp``)."""

    timestamp_ms: int  # robot clock, ms, wraps at 65536
    bumper: int  # bits: 0x01 right, 0x02 centre, 0x04 left
    wheel_drop: int  # bits: 0x01 right, 0x02 left
    cliff: int  # bits: 0x01 right, 0x02 centre, 0x04 left
    left_encoder: int  # ticks, wraps at 65536
    right_encoder: int  # ticks, wraps at 65536
    left_pwm: int  # signed motor PWM
    right_pwm: int  # signed motor PWM
    buttons: int  # bits: 0x01 B0, 0x02 B1, 0x04 B2
    charger: int  # low nibble: 0 discharging, 2 charged, 6 charging; 0x10 docking base
    battery_dv: int  # battery voltage, 0.1 V units
    over_current: int  # bits: 0x01 left wheel, 0x02 right wheel

    @property
    def bumper_pressed(self) -> bool:
        return self.bumper != 0

    @property
    def wheel_dropped(self) -> bool:
        return self.wheel_drop != 0

    @property
    def cliff_detected(self) -> bool:
        return self.cliff != 0

    @property
    def battery_v(self) -> float:
        return self.battery_dv / 10.0

    @classmethod
    def from_bytes(cls, data: bytes) -> BasicSensorData:
        if len(data) != _BASIC_SENSOR.size:
            raise ValueError(f"basic sensor data is {_BASIC_SENSOR.size} bytes, got {len(data)}")
        return cls(*_BASIC_SENSOR.unpack(data))

    def to_bytes(self) -> bytes:
        return _BASIC_SENSOR.pack(
            self.timestamp_ms, self.bumper, self.wheel_drop, self.cliff, self.left_encoder,
            self.right_encoder, self.left_pwm, self.right_pwm, self.buttons, self.charger,
            self.battery_dv, self.over_current,
        )  # fmt: skip


@dataclass(frozen=True)
class SubPayload:
    sub_id: int
    data: bytes


class PacketParser:
    """Incremental parser for the Kobuki byte stream, robust to garbage and torn packets.

    Feed it whatever the port returned; it yields every complete packet whose checksum is
    right. After a bad checksum it drops only the first header byte and searches again, so a
    stray ``0xAA 0x55`` inside garbage cannot swallow the real packet that follows.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.packets = 0  # valid packets returned
        self.checksum_errors = 0  # framed packets with a wrong checksum
        self.malformed = 0  # packets with a bad length or sub-payload overrun
        self.discarded_bytes = 0  # bytes skipped while resynchronising

    def feed(self, data: bytes) -> list[list[SubPayload]]:
        """Consume ``data``; return the sub-payloads of each valid packet completed by it."""
        self._buf += data
        out: list[list[SubPayload]] = []
        while True:
            start = self._buf.find(HEADER)
            if start < 0:
                # Keep a trailing 0xAA: it may be the first half of a header.
                keep = 1 if self._buf.endswith(HEADER[:1]) else 0
                self.discarded_bytes += len(self._buf) - keep
                del self._buf[: len(self._buf) - keep]
                return out
            if start:
                self.discarded_bytes += start
                del self._buf[:start]
            if len(self._buf) < 3:
                return out
            length = self._buf[2]
            if length < MIN_PAYLOAD_LEN:
                self.malformed += 1
                self._skip_header_byte()
                continue
            total = 3 + length + 1
            if len(self._buf) < total:
                return out
            body = bytes(self._buf[2 : 3 + length])
            if checksum(body) != self._buf[3 + length]:
                self.checksum_errors += 1
                self._skip_header_byte()
                continue
            del self._buf[:total]
            subs = _split_sub_payloads(body[1:])
            if subs is None:
                self.malformed += 1
                continue
            self.packets += 1
            out.append(subs)

    def _skip_header_byte(self) -> None:
        self.discarded_bytes += 1
        del self._buf[:1]


def _split_sub_payloads(payload: bytes) -> list[SubPayload] | None:
    subs = []
    i = 0
    while i < len(payload):
        if i + 2 > len(payload):
            return None
        sub_id, size = payload[i], payload[i + 1]
        end = i + 2 + size
        if end > len(payload):
            return None
        subs.append(SubPayload(sub_id, payload[i + 2 : end]))
        i = end
    return subs


@dataclass(frozen=True)
class KobukiConfig:
    wheelbase_m: float = WHEELBASE_M  # m, wheel-to-wheel distance
    baudrate: int = 115200  # bit/s; the Kobuki's fixed rate
    read_timeout_s: float = 0.05  # s, serial read timeout; bounds how fast close() returns
    write_timeout_s: float = 0.2  # s, a write stuck this long raises KobukiError

    def __post_init__(self) -> None:
        for name in ("wheelbase_m", "read_timeout_s", "write_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if self.baudrate <= 0:
            raise ValueError(f"baudrate must be > 0, got {self.baudrate!r}")


class KobukiDriver:
    """:class:`~edge.drivers.base.BaseDriver` for a Kobuki on a serial port.

    A background thread reads the feedback stream; :attr:`feedback` is the latest basic
    sensor data and :meth:`wait_for_feedback` blocks until a matching packet arrives. A
    ``serial.Serial`` passed in is used as configured (a read timeout is added if it has none)
    and is closed by :meth:`close`.
    """

    def __init__(self, port: str | serial.Serial, config: KobukiConfig | None = None) -> None:
        self.config = config if config is not None else KobukiConfig()
        if isinstance(port, serial.Serial):
            self._serial = port
            if port.timeout is None:
                # A blocking read would keep the reader thread, and so close(), hanging.
                port.timeout = self.config.read_timeout_s
        else:
            try:
                self._serial = serial.Serial(
                    port,
                    baudrate=self.config.baudrate,
                    bytesize=serial.EIGHTBITS,
                    parity=serial.PARITY_NONE,
                    stopbits=serial.STOPBITS_ONE,
                    timeout=self.config.read_timeout_s,
                    write_timeout=self.config.write_timeout_s,
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                raise KobukiError(f"cannot open Kobuki serial port {port!r}: {exc}") from exc
        self.parser = PacketParser()
        self.reader_error: Exception | None = None  # why the reader thread stopped, if it did
        self._feedback: BasicSensorData | None = None
        self._feedback_count = 0
        self._cond = threading.Condition()
        self._write_lock = threading.Lock()
        self._closed = False
        self._stop_reader = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="kobuki-reader", daemon=True)
        self._reader.start()

    @property
    def feedback(self) -> BasicSensorData | None:
        with self._cond:
            return self._feedback

    @property
    def feedback_count(self) -> int:
        with self._cond:
            return self._feedback_count

    def wait_for_feedback(
        self,
        timeout_s: float,
        predicate: Callable[[BasicSensorData], bool] | None = None,
        since: int = 0,
    ) -> BasicSensorData | None:
        """Wait until more than ``since`` packets arrived and the latest matches ``predicate``.

        Returns that latest feedback, or None on timeout. Pass ``since=feedback_count`` to
        wait for a packet newer than the ones already seen.
        """
        with self._cond:

            def ready() -> bool:
                if self._feedback_count <= since or self._feedback is None:
                    return False
                return predicate is None or predicate(self._feedback)

            if self._cond.wait_for(ready, timeout_s):
                return self._feedback
            return None

    def send(self, v: float, w: float) -> None:
        speed, radius = velocity_to_speed_radius(v, w, self.config.wheelbase_m)
        self._write(build_base_control(speed, radius))

    def stop(self) -> None:
        self._write(build_base_control(0, 0))

    def close(self) -> None:
        if self._closed:
            return
        # Best effort: a dead link cannot take a stop, and close must still release it.
        with contextlib.suppress(KobukiError):
            self.stop()
        self._closed = True
        self._stop_reader.set()
        self._reader.join()
        self._serial.close()

    def __enter__(self) -> KobukiDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write(self, packet: bytes) -> None:
        with self._write_lock:
            if self._closed:
                raise KobukiError("Kobuki driver is closed")
            try:
                self._serial.write(packet)
            except (serial.SerialException, OSError) as exc:
                raise KobukiError(f"write to Kobuki failed: {exc}") from exc

    def _read_loop(self) -> None:
        while not self._stop_reader.is_set():
            try:
                data = self._serial.read(max(1, self._serial.in_waiting))
            except (serial.SerialException, OSError) as exc:
                self.reader_error = exc
                with self._cond:
                    self._cond.notify_all()
                return
            if data:
                self._handle(self.parser.feed(data))

    def _handle(self, packets: list[list[SubPayload]]) -> None:
        for subs in packets:
            for sub in subs:
                if sub.sub_id != BASIC_SENSOR_DATA_ID:
                    continue  # other feedback (gyro, IR, versions...) is not used here
                try:
                    data = BasicSensorData.from_bytes(sub.data)
                except ValueError:
                    self.parser.malformed += 1
                    continue
                with self._cond:
                    self._feedback = data
                    self._feedback_count += 1
                    self._cond.notify_all()
