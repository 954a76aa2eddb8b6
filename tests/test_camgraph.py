"""The networkx camera graph: changes, availability, messages, atomic files, exports."""

import json

import networkx as nx
import pytest

from relay.camgraph import CamGraph, GraphError, edge_json, export_bytes
from relay.messages import CameraGraph, HandoverEdge, decode, encode


def edge(src, dst, support=20):
    return HandoverEdge(src, dst, (10.0, 20.0), (30.0, 40.0), support, 12.5, 7.0,
                        ((9.0, 19.0), (11.0, 21.0)))


def sample() -> CamGraph:
    g = CamGraph()
    g.add_camera("7")
    g.add_camera("8")
    g.set_edges("7", "8", [edge("7", "8"), edge("8", "7")])
    return g


def test_changes_bump_the_revision_only_when_something_changes():
    g = sample()
    rev = g.revision
    assert not g.set_edges("7", "8", [edge("7", "8"), edge("8", "7")])
    assert g.revision == rev
    assert g.set_edges("7", "8", [edge("7", "8", support=30), edge("8", "7")])
    assert g.revision == rev + 1 and g.edge("7", "8").support == 30
    assert g.set_edges("7", "8", [])  # both directions gone
    assert g.edges() == [] and g.revision == rev + 2
    with pytest.raises(GraphError, match="not between"):
        g.set_edges("7", "8", [edge("7", "4")])


def test_availability_keeps_edges_and_usable_drops_the_camera():
    g = sample()
    assert g.set_available("8", False)
    assert not g.set_available("8", False)
    assert len(g.edges()) == 2 and not g.available("8")
    assert list(g.usable().nodes) == ["7"]
    assert g.set_available("8", True) and sorted(g.usable().edges) == [("7", "8"), ("8", "7")]
    with pytest.raises(GraphError, match="unknown camera"):
        g.set_available("9", True)
    assert g.node("7") == {"cam": "7", "available": True, "out": ["8"], "in": ["8"]}


def test_a_camera_added_later_grows_the_graph_and_set_edges_adds_missing_nodes():
    g = sample()
    g.set_edges("8", "4", [edge("8", "4"), edge("4", "8")])
    assert g.cameras == ["4", "7", "8"] and not g.available("4")  # unseen until its token
    assert [e.dst for e in g.edges_from("8")] == ["4", "7"]


def test_message_round_trip_and_codec():
    g = sample()
    g.set_available("8", False)
    msg = g.to_message(stamp_ns=123)
    assert msg.unavailable == ("8",) and msg.stamp_ns == 123
    assert decode(encode(msg), CameraGraph) == msg
    assert CameraGraph.from_json(msg.to_json()) == msg
    back = CamGraph.from_message(msg)
    assert back.to_message(123) == msg and not back.available("8")


def test_save_is_atomic_and_load_reads_it_back(tmp_path):
    path = tmp_path / "state" / "graph.json"
    g = sample()
    g.save(path)
    assert CamGraph.load(path).to_message() == g.to_message()
    assert [p.name for p in path.parent.iterdir()] == ["graph.json"]  # no temp left behind
    assert CamGraph.load(tmp_path / "absent.json").cameras == []
    path.write_text("{not json")
    with pytest.raises(GraphError, match="not a usable graph"):
        CamGraph.load(path)


def test_graphml_and_json_exports(tmp_path):
    g = sample()
    g.set_available("7", False)
    g.export(tmp_path / "g.graphml", "graphml")
    read = nx.read_graphml(tmp_path / "g.graphml")
    assert sorted(read.edges) == [("7", "8"), ("8", "7")]
    assert read.nodes["7"]["available"] is False
    attrs = read.edges["7", "8"]
    assert attrs["support"] == 20 and attrs["clearance_px"] == 12.5
    assert json.loads(attrs["cluster_px"]) == [[9.0, 19.0], [11.0, 21.0]]
    g.export(tmp_path / "g.json", "json")
    assert CameraGraph.from_json((tmp_path / "g.json").read_bytes()) == g.to_message()
    with pytest.raises(GraphError, match="unknown export format"):
        export_bytes(g.to_message(), "dot")
    body = json.loads(edge_json(edge("7", "8")))
    assert body["src"] == "7" and body["cluster_px"] == [[9.0, 19.0], [11.0, 21.0]]


def test_unavailable_must_name_nodes():
    with pytest.raises(ValueError, match="unavailable"):
        CameraGraph(nodes=("7",), unavailable=("8",))
