import contextlib
import json
import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from relay import messages as m

text = st.text(min_size=1, max_size=8)
coord = st.floats(-1e4, 1e4, allow_nan=False)
stamp = st.integers(0, 2**63 - 1)


def bbox_strategy():
    return st.tuples(coord, coord, coord, coord).map(
        lambda b: (min(b[0], b[2]), min(b[1], b[3]), max(b[0], b[2]), max(b[1], b[3])))


frames = st.builds(m.Frame, cam=text, seq=st.integers(0, 2**40), stamp_ns=stamp,
                   width=st.integers(1, 4096), height=st.integers(1, 4096),
                   jpeg=st.binary(min_size=1, max_size=256))
detections = st.one_of(
    st.builds(m.Detection, cam=text, seq=st.integers(0, 10**9), stamp_ns=stamp,
              seen=st.just(True), bbox=bbox_strategy(), center=st.tuples(coord, coord),
              heading=st.floats(-math.pi, math.pi), score=st.floats(0, 1)),
    st.builds(m.Detection, cam=text, seq=st.integers(0, 10**9), stamp_ns=stamp,
              seen=st.just(False)),
)
codetections = st.builds(
    m.CoDetection, stamp_ns=stamp, cam_a=st.just("7"), cam_b=st.just("8"),
    seq_a=st.integers(0, 10**6), seq_b=st.integers(0, 10**6), pixel_a=st.tuples(coord, coord),
    pixel_b=st.tuples(coord, coord), score=st.floats(0, 1), skew_ns=st.integers(0, 10**9))
goals = st.one_of(
    st.builds(m.Goal, robot=text, cam=text, u=coord, v=coord, goal_id=st.text(max_size=8),
              stamp_ns=stamp, through=st.booleans(), aim=st.none() | st.tuples(coord, coord),
              heading=st.none() | st.floats(-math.pi, math.pi)),
    st.builds(m.Goal, robot=text, cam=text, u=coord, v=coord, goal_id=st.text(max_size=8),
              stamp_ns=stamp, through=st.just(True), next_cam=text,
              next_target=st.tuples(coord, coord),
              homography=st.tuples(*[coord] * 9),
              exits=st.lists(st.tuples(coord, coord), min_size=1, max_size=5).map(tuple)))
cmds = st.builds(m.CmdVel, robot=text, v=st.floats(-2, 2), w=st.floats(-5, 5), stamp_ns=stamp,
                 seq=st.integers(0, 10**9), cam=st.text(max_size=4))
statuses = st.builds(m.Status, robot=text, stamp_ns=stamp, state=st.sampled_from(
    m.STATUS_STATES), detail=st.text(max_size=30))


@st.composite
def plans(draw):
    cams = draw(st.lists(st.sampled_from("345678"), min_size=1, max_size=5))
    steps = tuple(m.PlanStep(c, draw(coord), draw(coord),
                             cams[i + 1] if i + 1 < len(cams) else None)
                  for i, c in enumerate(cams))
    return m.Plan(robot="tb2", goal_id="g", stamp_ns=draw(stamp), steps=steps,
                  cost=float(len(cams) - 1))


@st.composite
def graphs(draw):
    nodes = tuple(draw(st.lists(st.sampled_from("345678"), min_size=2, max_size=6,
                                unique=True)))
    pairs = draw(st.lists(st.tuples(st.sampled_from(nodes), st.sampled_from(nodes)),
                          max_size=8, unique=True))
    homography = st.just(()) | st.tuples(*[st.floats(-100, 100)] * 9)
    edges = tuple(m.HandoverEdge(a, b, (draw(coord), draw(coord)), (draw(coord), draw(coord)),
                                 draw(st.integers(0, 1000)), draw(st.floats(0, 500)),
                                 homography=draw(homography))
                  for a, b in pairs if a != b)
    return m.CameraGraph(nodes=nodes, edges=edges, revision=draw(st.integers(0, 100)))


any_message = st.one_of(frames, detections, codetections, goals, cmds, statuses, plans(),
                        graphs(), graphs().map(m.GraphUpdate),
                        st.builds(m.CameraInfo, cam=text, width=st.integers(1, 4096),
                                  height=st.integers(1, 4096), drivable_png=st.binary()))


@given(any_message)
def test_round_trip(msg):
    assert m.decode(m.encode(msg)) == msg
    assert m.decode(m.encode(msg), type(msg)) == msg


@given(graphs())
def test_graph_json_round_trip(graph):
    assert m.CameraGraph.from_json(graph.to_json()) == graph


@settings(max_examples=300)
@given(st.binary(max_size=512))
def test_random_bytes_raise_only_decode_error(data):
    with contextlib.suppress(m.DecodeError):
        m.decode(data)


def _envelope(tag, body, version=(m.WIRE_MAJOR, m.WIRE_MINOR)):
    return msgpack.packb({"v": list(version), "t": tag, "d": body}, use_bin_type=True)


@settings(max_examples=300)
@given(st.sampled_from([c.TAG for c in m.MESSAGE_TYPES]),
       st.dictionaries(st.sampled_from(["cam", "seq", "stamp_ns", "seen", "bbox", "jpeg",
                                        "width", "height", "robot", "v", "w", "steps", "nodes",
                                        "state", "graph", "u", "cam_a", "cam_b"]),
                       st.one_of(st.none(), st.integers(-(2**63), 2**63 - 1), st.floats(),
                                 st.text(max_size=3),
                                 st.binary(max_size=3), st.booleans(),
                                 st.lists(st.integers(-9, 9), max_size=4))))
def test_wrong_types_raise_only_decode_error(tag, body):
    with contextlib.suppress(m.DecodeError):
        m.decode(_envelope(tag, body))


def test_missing_field_names_it():
    with pytest.raises(m.DecodeError, match=r"cmd_vel\.w: missing field"):
        m.decode(_envelope("cmd_vel", {"robot": "r", "v": 0.1, "stamp_ns": 0, "seq": 1}))


def test_wrong_type_names_field():
    with pytest.raises(m.DecodeError, match=r"frame\.seq: expected an integer"):
        m.decode(_envelope("frame", {"cam": "3", "seq": "1", "stamp_ns": 0, "width": 1,
                                     "height": 1, "jpeg": b"x"}))


def test_non_finite_numbers_are_refused():
    body = {"robot": "r", "v": float("nan"), "w": 0.0, "stamp_ns": 0, "seq": 1}
    with pytest.raises(m.DecodeError, match="finite"):
        m.decode(_envelope("cmd_vel", body))


def test_newer_major_is_refused_newer_minor_is_read():
    body = {"robot": "r", "v": 0.1, "w": 0.0, "stamp_ns": 0, "seq": 1}
    with pytest.raises(m.DecodeError, match=r"version 2\.0"):
        m.decode(_envelope("cmd_vel", body, (2, 0)))
    later = m.decode(_envelope("cmd_vel", {**body, "added_later": [1, 2]}, (1, 9)))
    assert later == m.CmdVel("r", 0.1, 0.0, 0, 1)


def test_oversized_payload_is_refused_before_parsing():
    big = m.encode(m.Frame("3", 0, 0, 640, 480, b"x" * 2000))
    with pytest.raises(m.DecodeError, match="exceeds"):
        m.decode(big, max_bytes=1000)


def test_expected_type_is_enforced():
    with pytest.raises(m.DecodeError, match="expected a frame message, got cmd_vel"):
        m.decode(m.encode(m.CmdVel("r", 0, 0, 0, 0)), m.Frame)


def test_unknown_tag_and_bad_envelope():
    with pytest.raises(m.DecodeError, match="unknown message type"):
        m.decode(_envelope("teleport", {}))
    with pytest.raises(m.DecodeError, match="expected keys"):
        m.decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(m.DecodeError, match="bad version"):
        m.decode(msgpack.packb({"v": "1", "t": "frame", "d": {}}))
    with pytest.raises(m.DecodeError, match="must be bytes"):
        m.decode(12345)  # type: ignore[arg-type]


def test_deep_nesting_does_not_crash():
    data = b"\x91" * 100_000 + b"\xc0"
    with pytest.raises(m.DecodeError):
        m.decode(data)


def test_semantic_validation():
    with pytest.raises(ValueError, match="needs bbox"):
        m.Detection("3", 0, 0, seen=True)
    with pytest.raises(m.DecodeError, match="needs bbox"):
        m.decode(_envelope("detection", {"cam": "3", "seq": 0, "stamp_ns": 0, "seen": True}))
    with pytest.raises(ValueError, match="hands over"):
        m.Plan("r", "g", 0, (m.PlanStep("7", 0, 0, "8"), m.PlanStep("4", 0, 0)))
    with pytest.raises(ValueError, match="state must be"):
        m.Status("r", 0, "dancing")
    with pytest.raises(ValueError, match="ended_ns"):
        m.Status("r", 10, "succeeded", ended_ns=-1)
    # A status from a reader of an older minor version (no ended_ns) decodes with 0.
    old = m.decode(_envelope("status", {"robot": "r", "stamp_ns": 5, "state": "succeeded"},
                             version=(m.WIRE_MAJOR, 1)))
    assert old.ended_ns == 0
    crossing = {"next_cam": "5", "next_target": (1.0, 2.0), "homography": (1.0,) * 9,
                "exits": ((3.0, 4.0),)}
    m.Goal("r", "7", 0, 0, through=True, **crossing)
    with pytest.raises(ValueError, match="come together"):
        m.Goal("r", "7", 0, 0, through=True, **{**crossing, "exits": ()})
    with pytest.raises(ValueError, match="exits need through"):
        m.Goal("r", "7", 0, 0, **crossing)
    with pytest.raises(ValueError, match="9 entries"):
        m.Goal("r", "7", 0, 0, through=True, **{**crossing, "homography": (1.0,) * 4})
    with pytest.raises(m.DecodeError, match="come together"):
        m.decode(_envelope("goal", {"robot": "r", "cam": "7", "u": 0.0, "v": 0.0,
                                    "next_cam": "5"}))
    with pytest.raises(ValueError, match="not a node"):
        m.CameraGraph(("7",), (m.HandoverEdge("7", "8", (0, 0), (0, 0)),))
    with pytest.raises(ValueError, match="self-loop"):
        m.HandoverEdge("7", "7", (0, 0), (0, 0))
    with pytest.raises(ValueError, match="9 entries"):
        m.HandoverEdge("7", "8", (0, 0), (0, 0), homography=(1.0, 0.0, 0.0))
    # A graph written before homographies existed still reads, without them.
    old = m.CameraGraph(("7", "8"), (m.HandoverEdge("7", "8", (1, 2), (3, 4)),))
    body = json.loads(old.to_json())
    del body["edges"][0]["homography"]
    assert m.CameraGraph.from_json(json.dumps(body)) == old


@pytest.mark.parametrize("text", ["", "{", "[]", '{"format": "other"}',
                                  '{"format": "robot-relay/graph", "version": 99}',
                                  '{"format": "robot-relay/graph", "version": 1}',
                                  '{"format": "robot-relay/graph", "version": 1, "nodes": 3}'])
def test_bad_graph_json(text):
    with pytest.raises(m.DecodeError):
        m.CameraGraph.from_json(text)


def test_encode_refuses_non_messages():
    with pytest.raises(TypeError):
        m.encode({"v": 1})
    with pytest.raises(TypeError):
        m.encode(m.PlanStep("3", 0, 0))
