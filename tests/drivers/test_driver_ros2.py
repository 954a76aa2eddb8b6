import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.drivers.base import BaseDriver
from edge.drivers.ros2 import (
    TWIST_CDR_SIZE,
    Ros2TwistDriver,
    Twist,
    decode_twist,
    encode_twist,
    ros2dds_topic_key,
)


def test_bytes_match_hand_built_cdr():
    # OMG CDR, little-endian encapsulation (representation id 0x0001, options 0), then
    # linear.x/y/z and angular.x/y/z as IEEE-754 float64 LE; all naturally aligned.
    expected = bytes([0x00, 0x01, 0x00, 0x00]) + struct.pack(
        "<dddddd", 0.25, 0.0, 0.0, 0.0, 0.0, -0.5
    )
    assert encode_twist(Twist.planar(0.25, -0.5)) == expected
    assert TWIST_CDR_SIZE == len(expected) == 52
    # 0.25 = 0x3fd0000000000000: stored LSB first, right after the 4-byte header.
    assert expected[4:12].hex() == "000000000000d03f"


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(linear=st.tuples(finite, finite, finite), angular=st.tuples(finite, finite, finite))
def test_round_trip(linear, angular):
    twist = Twist(linear=linear, angular=angular)
    assert decode_twist(encode_twist(twist)) == twist


def test_decode_big_endian_and_padding():
    be = bytes(4) + struct.pack(">6d", 1, 2, 3, 4, 5, 6)
    assert decode_twist(be) == Twist((1, 2, 3), (4, 5, 6))
    assert decode_twist(encode_twist(Twist.planar(1, 2)) + b"\x00\x00") == Twist.planar(1, 2)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "encapsulation"),
        (b"\x00\x07\x00\x00" + bytes(48), "encapsulation"),  # XCDR2 / unknown
        (b"\x00\x01\x00\x00" + bytes(40), "52 bytes"),
        (b"\x00\x01\x00\x00" + bytes(60), "52 bytes"),
    ],
)
def test_decode_rejects_malformed(data, message):
    with pytest.raises(ValueError, match=message):
        decode_twist(data)


@pytest.mark.parametrize(
    ("topic", "namespace", "key"),
    [
        ("/cmd_vel", "", "cmd_vel"),
        ("cmd_vel", "/", "cmd_vel"),
        ("/cmd_vel", "/bot1", "bot1/cmd_vel"),
        ("/mobile_base/commands/velocity", "robots/r2", "robots/r2/mobile_base/commands/velocity"),
    ],
)
def test_ros2dds_key_mapping(topic, namespace, key):
    assert ros2dds_topic_key(topic, namespace) == key


@pytest.mark.parametrize(
    ("topic", "namespace"),
    [("", ""), ("/", ""), ("/cmd*vel", ""), ("/a//b", ""), ("/2fast", ""), ("/cmd_vel", "$x")],
)
def test_bad_names_are_refused(topic, namespace):
    with pytest.raises(ValueError):
        ros2dds_topic_key(topic, namespace)


def test_driver_publishes_twists_on_the_bridge_key():
    sent: list[tuple[str, bytes]] = []
    driver = Ros2TwistDriver(lambda key, payload: sent.append((key, payload)), namespace="/bot1")
    assert isinstance(driver, BaseDriver)
    driver.send(0.3, 0.7)
    driver.stop()
    with pytest.raises(ValueError, match="finite"):
        driver.send(math.inf, 0.0)
    driver.close()
    driver.close()
    assert [key for key, _ in sent] == ["bot1/cmd_vel"] * 3
    assert [decode_twist(p) for _, p in sent] == [
        Twist.planar(0.3, 0.7),
        Twist.planar(0.0, 0.0),
        Twist.planar(0.0, 0.0),
    ]
    with pytest.raises(RuntimeError, match="closed"):
        driver.send(0.1, 0.0)
