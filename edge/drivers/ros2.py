"""ROS 2 ``geometry_msgs/msg/Twist`` over Zenoh via zenoh-bridge-ros2dds.

Serialisation: a ROS 2 (DDS) sample is an XCDR1 stream behind a 4-byte encapsulation header;
``00 01 00 00`` is CDR little-endian (``00 00 00 00`` big-endian). CDR aligns each primitive
to its size relative to the end of that header, so a Twist (two Vector3 of three float64:
linear x y z, then angular x y z) is 48 bytes with no padding: 52 bytes in all.

Key naming: zenoh-plugin-ros2dds maps a ROS 2 name to a Zenoh key by dropping the leading
``/``, prefixed by the bridge's namespace (also without its leading ``/``) when one is set:
``ros2_name_to_key_expr`` in ``zenoh-plugin-ros2dds/src/ros2_utils.rs``. A bridge started with
``-n /bot1`` therefore exposes the robot's ``/cmd_vel`` as ``bot1/cmd_vel``, and routes a
Zenoh put on ``bot1/cmd_vel`` to its local ``/cmd_vel`` subscribers.

Conventions: ``v`` m/s forward is ``linear.x``; ``w`` rad/s counter-clockwise is ``angular.z``
(ROS REP 103).
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass

CDR_LE_HEADER = b"\x00\x01\x00\x00"
CDR_BE_HEADER = b"\x00\x00\x00\x00"
_TWIST_LE = struct.Struct("<6d")
_TWIST_BE = struct.Struct(">6d")
TWIST_CDR_SIZE = len(CDR_LE_HEADER) + _TWIST_LE.size  # 52 bytes

Vector3 = tuple[float, float, float]

# A ROS 2 name token: alphanumerics and underscores, not starting with a digit.
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclass(frozen=True)
class Twist:
    linear: Vector3 = (0.0, 0.0, 0.0)  # m/s, x forward, y left, z up
    angular: Vector3 = (0.0, 0.0, 0.0)  # rad/s about x, y, z; z counter-clockwise

    @classmethod
    def planar(cls, v: float, w: float) -> Twist:
        """A ground-robot command: forward speed ``v`` m/s, turn rate ``w`` rad/s."""
        return cls(linear=(v, 0.0, 0.0), angular=(0.0, 0.0, w))


def encode_twist(twist: Twist) -> bytes:
    """Serialise ``twist`` as little-endian CDR with its encapsulation header."""
    return CDR_LE_HEADER + _TWIST_LE.pack(*twist.linear, *twist.angular)


def decode_twist(data: bytes) -> Twist:
    """Parse a CDR Twist (either byte order); raise ValueError if it is not one."""
    header = bytes(data[:4])
    if header == CDR_LE_HEADER:
        body = _TWIST_LE
    elif header == CDR_BE_HEADER:
        body = _TWIST_BE
    else:
        raise ValueError(f"not a plain CDR encapsulation header: {header.hex()}")
    # Writers may pad the sample to a multiple of 4 bytes; a Twist is already aligned, so
    # anything longer than 3 extra bytes is another message.
    if not TWIST_CDR_SIZE <= len(data) < TWIST_CDR_SIZE + 4:
        raise ValueError(f"a CDR Twist is {TWIST_CDR_SIZE} bytes, got {len(data)}")
    values = body.unpack_from(data, 4)
    return Twist(linear=values[:3], angular=values[3:])


def _tokens(name: str, what: str) -> list[str]:
    stripped = name.strip("/")
    if not stripped:
        return []
    tokens = stripped.split("/")
    for token in tokens:
        if not _TOKEN.fullmatch(token):
            raise ValueError(
                f"{what} {name!r}: token {token!r} is not a valid ROS 2 name token "
                "(letters, digits, '_', not starting with a digit)"
            )
    return tokens


def ros2dds_topic_key(topic: str, namespace: str = "") -> str:
    """Zenoh key under which zenoh-bridge-ros2dds routes ROS 2 ``topic``.

    ``topic`` is taken as fully qualified (``cmd_vel`` and ``/cmd_vel`` are the same);
    ``namespace`` is the bridge's ``-n``/``namespace`` setting, ``""`` or ``"/"`` for none.
    """
    topic_tokens = _tokens(topic, "topic")
    if not topic_tokens:
        raise ValueError(f"topic {topic!r} is empty")
    return "/".join(_tokens(namespace, "namespace") + topic_tokens)


class Ros2TwistDriver:
    """:class:`~edge.drivers.base.BaseDriver` publishing CDR Twists for a ROS 2 base.

    ``publish(key, payload)`` is the transport (a Zenoh put in the robot edge); this class
    only decides the key and the bytes.
    """

    def __init__(
        self,
        publish: Callable[[str, bytes], None],
        topic: str = "/cmd_vel",
        namespace: str = "",
    ) -> None:
        self.key = ros2dds_topic_key(topic, namespace)
        self._publish = publish
        self._closed = False

    def send(self, v: float, w: float) -> None:
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f"velocity must be finite, got v={v!r}, w={w!r}")
        if self._closed:
            raise RuntimeError("Ros2TwistDriver is closed")
        self._publish(self.key, encode_twist(Twist.planar(v, w)))

    def stop(self) -> None:
        self.send(0.0, 0.0)

    def close(self) -> None:
        if not self._closed:
            self.stop()
            self._closed = True
