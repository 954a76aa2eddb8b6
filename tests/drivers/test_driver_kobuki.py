import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.drivers.base import BaseDriver
from edge.drivers.kobuki import (
    BasicSensorData,
    KobukiConfig,
    KobukiDriver,
    KobukiError,
    PacketParser,
    build_base_control,
    build_packet,
    build_sub_payload,
    speed_radius_to_velocity,
    velocity_to_speed_radius,
)

# (v m/s, w rad/s) -> (speed mm/s, radius mm) worked by hand from kobuki_core
# DiffDrive::velocityCommands with wheelbase 0.230 m (half = 115 mm).
CASES = [
    ((0.0, 0.0), (0, 0)),  # stop
    ((0.2, 0.0), (200, 0)),  # straight
    ((-0.15, 0.0), (-150, 0)),  # straight back
    ((0.0, 1.0), (115, 1)),  # pure rotation, CCW: speed = w * b / 2
    ((0.0, -2.0), (-230, 1)),  # pure rotation, CW
    ((0.0005, 1.0), (115, 1)),  # |v/w| = 0.5 mm <= 1 mm: rotation
    ((-0.0027, -2.0), (-230, 1)),  # 1.35 mm rounds to 1, the rotation code: rotation
    ((0.003, 1.5), (176, 2)),  # 2 mm arc: (2 + 115) * 1.5 = 175.5 -> 176
    ((0.2, 0.4), (246, 500)),  # left arc: (500 + 115) * 0.4
    ((0.2, -0.4), (246, -500)),  # right arc: (-500 - 115) * -0.4
    ((-0.2, 0.4), (-246, -500)),  # reversing arc
    ((0.01, 0.0002), (10, 0)),  # radius 50 m does not fit int16: straight
]


@pytest.mark.parametrize(("vw", "expected"), CASES)
def test_velocity_to_speed_radius(vw, expected):
    assert velocity_to_speed_radius(*vw) == expected


def test_non_finite_velocity_is_refused():
    with pytest.raises(ValueError, match="finite"):
        velocity_to_speed_radius(math.nan, 0.0)


@settings(max_examples=300, deadline=None)
@given(v=st.floats(-0.7, 0.7), w=st.floats(-3.0, 3.0))
def test_conversion_inverts(v, w):
    speed, radius = velocity_to_speed_radius(v, w)
    v2, w2 = speed_radius_to_velocity(speed, radius)
    if radius == 1:  # rotation in place: v dropped by design (|v| tiny)
        assert abs(v) < 1e-4 or abs(v / w) < 0.0015
        assert w2 == pytest.approx(w, abs=0.01)
    elif radius == 0:
        assert v2 == pytest.approx(v, abs=0.001)
    else:
        # Rounding to whole mm and mm/s: compare the wheel speeds the base will drive.
        for a, b in ((v - 0.115 * w, v2 - 0.115 * w2), (v + 0.115 * w, v2 + 0.115 * w2)):
            assert a == pytest.approx(b, abs=0.003)


def test_base_control_packet_bytes():
    # speed 256 = 00 01, radius -2 = fe ff; checksum = 06^01^04^00^01^fe^ff = 03
    packet = build_base_control(256, -2)
    assert packet.hex() == "aa5506" + "0104" + "0001" + "feff" + "03"


@settings(max_examples=200, deadline=None)
@given(speed=st.integers(-32768, 32767), radius=st.integers(-32768, 32767))
def test_build_then_parse_round_trip(speed, radius):
    parser = PacketParser()
    (subs,) = parser.feed(build_base_control(speed, radius))
    assert len(subs) == 1 and subs[0].sub_id == 0x01
    assert struct.unpack("<hh", subs[0].data) == (speed, radius)


sensor_data = st.builds(
    BasicSensorData,
    timestamp_ms=st.integers(0, 65535),
    bumper=st.integers(0, 7),
    wheel_drop=st.integers(0, 3),
    cliff=st.integers(0, 7),
    left_encoder=st.integers(0, 65535),
    right_encoder=st.integers(0, 65535),
    left_pwm=st.integers(-128, 127),
    right_pwm=st.integers(-128, 127),
    buttons=st.integers(0, 7),
    charger=st.integers(0, 255),
    battery_dv=st.integers(0, 255),
    over_current=st.integers(0, 3),
)


def feedback_packet(data: BasicSensorData, extra: bytes = b"") -> bytes:
    return build_packet(build_sub_payload(0x01, data.to_bytes()) + extra)


@settings(max_examples=200, deadline=None)
@given(
    packets=st.lists(sensor_data, min_size=1, max_size=5),
    garbage=st.lists(st.binary(max_size=12).filter(lambda b: 0xAA not in b), max_size=6),
    cut=st.integers(1, 40),
)
def test_parser_recovers_every_packet_from_garbage_and_torn_reads(packets, garbage, cut):
    stream = b""
    for i, p in enumerate(packets):
        stream += (garbage[i] if i < len(garbage) else b"") + feedback_packet(p)
    parser = PacketParser()
    found = []
    for i in range(0, len(stream), cut):
        found += parser.feed(stream[i : i + cut])
    parsed = [BasicSensorData.from_bytes(subs[0].data) for subs in found]
    assert parsed == packets


def test_unknown_sub_payloads_are_skipped_by_length():
    data = BasicSensorData(1, 0x02, 0, 0, 10, 20, 0, 0, 0, 0, 160, 0)
    gyro = build_sub_payload(0x04, bytes(7))
    version = build_sub_payload(0x0A, bytes(4))
    parser = PacketParser()
    (subs,) = parser.feed(build_packet(gyro + build_sub_payload(0x01, data.to_bytes()) + version))
    assert [s.sub_id for s in subs] == [0x04, 0x01, 0x0A]
    assert BasicSensorData.from_bytes(subs[1].data) == data
    assert data.bumper_pressed and data.battery_v == 16.0


def test_corrupted_checksum_is_rejected_and_false_header_resyncs():
    good = feedback_packet(BasicSensorData(7, 1, 0, 0, 0, 0, 0, 0, 0, 0, 150, 0))
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    # A stray header whose "packet" would swallow the good one must not hide it.
    stream = bytes(bad) + b"\xaa\x55\x05\x00" + good
    parser = PacketParser()
    found = parser.feed(stream)
    assert len(found) == 1
    assert BasicSensorData.from_bytes(found[0][0].data).timestamp_ms == 7
    assert parser.checksum_errors == 2


def test_sub_payload_overrun_is_malformed():
    parser = PacketParser()
    assert parser.feed(build_packet(b"\x01\x09\x00\x00")) == []
    assert parser.malformed == 1


def test_bad_port_gives_clear_error(tmp_path):
    missing = str(tmp_path / "ttyKobuki")
    with pytest.raises(KobukiError, match=r"cannot open Kobuki serial port .*ttyKobuki"):
        KobukiDriver(missing)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="read_timeout_s"):
        KobukiConfig(read_timeout_s=0)


def test_driver_against_fake_kobuki(fake_kobuki):
    with KobukiDriver(fake_kobuki.port) as driver:
        assert isinstance(driver, BaseDriver)
        driver.send(0.2, 0.0)  # straight
        driver.send(0.2, 0.4)  # arc
        driver.send(0.0, -1.0)  # pure rotation
        driver.stop()
        commands = fake_kobuki.wait_for_commands(4)
        assert commands == [(200, 0), (246, 500), (-115, 1), (0, 0)]

        pressed = BasicSensorData(100, 0x04, 0, 0, 1000, 1010, 5, 5, 0, 0x06, 165, 0)
        corrupt = bytearray(
            feedback_packet(BasicSensorData(101, 0, 0x03, 0, 0, 0, 0, 0, 0, 0, 1, 0))
        )
        corrupt[-1] ^= 0x5A
        fake_kobuki.write(b"\x00\x13garbage\xaa" + bytes(corrupt) + b"\x55\x55")
        fake_kobuki.write(feedback_packet(pressed, build_sub_payload(0x03, bytes(3))))
        got = driver.wait_for_feedback(5.0)
        assert got == pressed
        assert got.bumper_pressed and not got.wheel_dropped
        assert driver.parser.checksum_errors == 1
        assert driver.feedback_count == 1

        released = BasicSensorData(120, 0, 0, 0, 1100, 1110, 0, 0, 0, 0x06, 165, 0)
        seen = driver.feedback_count
        fake_kobuki.write(feedback_packet(released))
        assert driver.wait_for_feedback(5.0, since=seen) == released
        assert driver.wait_for_feedback(5.0, lambda d: not d.bumper_pressed) == released
        assert driver.wait_for_feedback(0.01, lambda d: d.bumper_pressed) is None
    # close() sends a final stop and releases the port.
    assert fake_kobuki.wait_for_commands(5)[-1] == (0, 0)
    with pytest.raises(KobukiError, match="closed"):
        driver.send(0.1, 0.0)
    assert driver.reader_error is None
