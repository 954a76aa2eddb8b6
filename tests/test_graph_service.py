"""The graph service: learning from co-detections, queryables over a real router,
availability following liveliness, incremental install, persistence, virtual splits."""

import json
import threading

import msgpack
import networkx as nx
import numpy as np
import pytest
from support import Signal, run_relay

from operators.graph_service import GraphService, GraphServiceSettings
from relay import config
from relay.camgraph import CamGraph
from relay.codetect_store import CodetectStore
from relay.drivable import save_mask
from relay.fakebus import OperatorHarness
from relay.keys import Keys
from relay.messages import CameraGraph, CoDetection, GraphUpdate, decode, encode
from relay.runtime import Runner

K = Keys()
W, H = 320, 240


def pairs(cam_a, cam_b, n=60, seed=0, start_seq=0, centre=(160.0, 120.0)):
    """Co-detections of a robot wandering around ``centre`` in a (b sees it shifted)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        u, v = np.array(centre) + rng.uniform(-30, 30, 2)
        out.append(CoDetection(stamp_ns=(start_seq + i) * 100_000_000, cam_a=cam_a,
                               cam_b=cam_b, seq_a=start_seq + i, seq_b=start_seq + i,
                               pixel_a=(float(u), float(v)),
                               pixel_b=(float(u) - 50.0, float(v) + 20.0)))
    return out


@pytest.fixture
def masks(tmp_path):
    folder = tmp_path / "masks"
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :20] = 0
    for cam in ("4", "5", "7", "8"):
        save_mask(folder / f"{cam}.png", mask, {"cam": cam, "prompt": [160, 120],
                                                 "backend": "test"})
    return folder


def settings(tmp_path, masks, **kw):
    values = {"graph_file": str(tmp_path / "graph.json"), "log": str(tmp_path / "codetect.log"),
              "mask_dir": str(masks), "rebuild_period_s": 0.1, **kw}
    return config.load(GraphServiceSettings, **values)


# --- without a network --------------------------------------------------------------------


def test_edges_are_learnt_persisted_and_served(tmp_path, masks):
    h = OperatorHarness(GraphService(settings(tmp_path, masks)))
    for p in pairs("7", "8"):
        h.send(K.codetect("7", "8"), p)
    (key, update), = h.tick("rebuild")
    assert key == K.graph_update() and isinstance(update, GraphUpdate)
    graph = update.graph
    assert graph.nodes == ("7", "8") and {(e.src, e.dst) for e in graph.edges} == {
        ("7", "8"), ("8", "7")}
    e = graph.edge("7", "8")
    assert e.support == 60 and e.clearance_px > 0 and len(e.cluster_px) == 60
    assert np.allclose(np.array(e.dst_px), np.array(e.src_px) + np.array([-50, 20]), atol=2)
    assert CamGraph.load(tmp_path / "graph.json").to_message() == CamGraph.from_message(
        graph).to_message()
    assert h.tick("rebuild") == []  # nothing new: no update
    (_k, body), = h.ask(K.graph())
    assert CameraGraph.from_json(body) == graph
    (_k, body), = h.ask(K.graph_edge("8", "7"))
    assert json.loads(body)["src_px"] == list(graph.edge("8", "7").src_px)
    for p in pairs("7", "8"):  # the same co-detections again (log + stream): no change
        h.send(K.codetect("7", "8"), p)
    assert h.tick("rebuild") == []


def test_a_restart_reads_the_graph_file_and_the_codetect_log(tmp_path, masks):
    with CodetectStore.open(tmp_path / "codetect.log") as store:
        for p in pairs("4", "8", seed=3):
            store.append(p)
    h = OperatorHarness(GraphService(settings(tmp_path, masks)))
    (_k, update), = h.tick("rebuild")
    assert {(e.src, e.dst) for e in update.graph.edges} == {("4", "8"), ("8", "4")}
    again = OperatorHarness(GraphService(settings(tmp_path, masks, log="")))
    (_k, body), = again.ask(K.graph())
    assert {(e.src, e.dst) for e in CameraGraph.from_json(body).edges} == {
        ("4", "8"), ("8", "4")}
    for p in pairs("4", "8", n=3, seed=9, start_seq=500):  # too few for edges of their own
        again.send(K.codetect("4", "8"), p)
    again.tick("rebuild")
    (_k, body), = again.ask(K.graph())
    assert len(CameraGraph.from_json(body).edges) == 2  # the persisted edges are kept


def test_a_corrupt_graph_file_is_a_clear_error(tmp_path, masks):
    (tmp_path / "graph.json").write_text("garbage")
    with pytest.raises(ValueError, match="not a usable graph"):
        OperatorHarness(GraphService(settings(tmp_path, masks)))


def test_virtual_split_adds_interface_edges(tmp_path, masks):
    virtual = tmp_path / "virtual.json5"
    virtual.write_text('{cameras: {"5": [{id: "5a", polygon: [[0, 0], [160, 0], [160, 239],'
                       ' [0, 239]]}, {id: "5b", polygon: [[160, 0], [319, 0], [319, 239],'
                       ' [160, 239]]}]}}')
    h = OperatorHarness(GraphService(settings(tmp_path, masks, virtual=str(virtual))))
    (_k, update), = h.tick("rebuild")
    graph = update.graph
    assert set(graph.nodes) == {"5a", "5b"}
    ab = graph.edge("5a", "5b")
    assert ab is not None and graph.edge("5b", "5a") is not None
    assert abs(ab.src_px[0] - 160) <= 1 and ab.src_px == ab.dst_px


# --- over a real router -------------------------------------------------------------------


@pytest.fixture
def service(make_bus, tmp_path, masks):
    op = GraphService(settings(tmp_path, masks))
    runner = Runner(op, make_bus(), keys=K, ident="g1", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    watcher = make_bus()
    updates: list[GraphUpdate] = []
    changed = Signal()
    watcher.subscribe(K.graph_update(),
                      lambda k, p: (updates.append(decode(p, GraphUpdate)), changed.update()))
    thread.start()
    assert runner.started.wait(10)
    pub = make_bus()
    assert pub.wait_for_subscribers(K.codetect("7", "8"), 10)
    yield op, pub, updates, changed
    runner.request_stop()
    thread.join(10)
    assert not thread.is_alive()


def ask(bus, selector):
    """(ok replies as (key, payload), error texts) of a query."""
    ok, err = [], []
    for reply in bus.session.get(selector, timeout=5.0):
        if reply.ok is not None:
            ok.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        else:
            err.append(reply.err.payload.to_string())
    return ok, err


def learn(pub, changed, updates, records):
    for p in records:
        pub.publish(K.codetect(p.cam_a, p.cam_b), encode(p), latest_only=False)
    want = {(records[0].cam_a, records[0].cam_b), (records[0].cam_b, records[0].cam_a)}
    assert changed.wait(lambda: bool(updates) and want <= {
        (e.src, e.dst) for e in updates[-1].graph.edges}, timeout=20)


@pytest.mark.integration
def test_queryables_whole_graph_json_and_msgpack_node_edges_and_errors(service):
    _op, pub, updates, changed = service
    learn(pub, changed, updates, pairs("7", "8"))
    graph = updates[-1].graph
    (key, body), = ask(pub, K.graph())[0]
    assert key == K.graph() and CameraGraph.from_json(body) == graph
    (key, body), = ask(pub, K.graph() + "?format=msgpack")[0]
    assert decode(body, CameraGraph) == graph
    (key, body), = ask(pub, K.graph_edge("7", "8"))[0]
    assert key == K.graph_edge("7", "8") and json.loads(body)["support"] == 60
    (key, body), = ask(pub, K.graph_edge("8", "7") + "?format=msgpack")[0]
    assert msgpack.unpackb(body)["dst"] == "7"
    ok, _err = ask(pub, K.graph_edge("7", "*"))
    assert [k for k, _ in ok] == [K.graph_edge("7", "8")]
    (key, body), = ask(pub, K.graph_node("8"))[0]
    assert json.loads(body) == {"cam": "8", "available": False, "out": ["7"], "in": ["7"]}
    for selector, text in [(K.graph() + "?format=xml", "unknown format 'xml'"),
                           (K.graph() + "?colour=red", "unknown query parameter 'colour'"),
                           (K.graph_node("9"), "unknown camera '9'"),
                           (K.graph_edge("7", "9"), "unknown camera '9'"),
                           (K.graph_edge("9", "*"), "unknown camera '9'"),
                           (K.graph() + "/nonsense", "selects nothing")]:
        ok, err = ask(pub, selector)
        assert ok == [] and len(err) == 1 and text in err[0], (selector, err)


@pytest.mark.integration
def test_availability_follows_the_camera_token_and_edges_are_kept(service, make_bus):
    _op, pub, updates, changed = service
    learn(pub, changed, updates, pairs("7", "8"))
    assert set(updates[-1].graph.unavailable) == {"7", "8"}  # no camera token yet
    camera = make_bus()
    token = camera.token(K.cam_alive("8"))
    assert changed.wait(lambda: updates[-1].graph.unavailable == ("7",), timeout=20)
    token.undeclare()
    assert changed.wait(lambda: set(updates[-1].graph.unavailable) == {"7", "8"}, timeout=20)
    assert len(updates[-1].graph.edges) == 2  # unavailable, not forgotten
    token = camera.token(K.cam_alive("8"))
    assert changed.wait(lambda: updates[-1].graph.unavailable == ("7",), timeout=20)
    assert {(e.src, e.dst) for e in updates[-1].graph.edges} == {("7", "8"), ("8", "7")}
    (_k, body), = ask(pub, K.graph_node("8"))[0]
    assert json.loads(body)["available"] is True
    camera.close()  # the whole camera process goes away
    assert changed.wait(lambda: "8" in updates[-1].graph.unavailable, timeout=20)


@pytest.mark.integration
def test_a_camera_installed_later_grows_the_running_graph(service, make_bus):
    _op, pub, updates, changed = service
    learn(pub, changed, updates, pairs("7", "8"))
    before = updates[-1].graph.edges
    newcomer = make_bus()
    token = newcomer.token(K.cam_alive("4"))  # camera 4 comes on line: a node, no edges
    assert changed.wait(lambda: "4" in updates[-1].graph.nodes
                        and "4" not in updates[-1].graph.unavailable, timeout=20)
    learn(pub, changed, updates, pairs("4", "8", seed=5, start_seq=1000))
    graph = updates[-1].graph
    assert graph.nodes == ("4", "7", "8")
    assert {(e.src, e.dst) for e in graph.edges} == {("7", "8"), ("8", "7"), ("4", "8"),
                                                     ("8", "4")}
    assert all(e in graph.edges for e in before)  # the rest kept running unchanged
    token.undeclare()


@pytest.mark.integration
def test_relay_graph_prints_and_exports(service, router, tmp_path):
    _op, pub, updates, changed = service
    learn(pub, changed, updates, pairs("7", "8"))
    printed = run_relay("graph", "--connect", router.endpoint)
    assert printed.returncode == 0, printed.stderr
    assert {(e.src, e.dst) for e in CameraGraph.from_json(printed.stdout).edges} == {
        ("7", "8"), ("8", "7")}
    out = tmp_path / "graph.graphml"
    exported = run_relay("graph", "--connect", router.endpoint, "--export", "graphml",
                         str(out))
    assert exported.returncode == 0, exported.stderr
    assert sorted(nx.read_graphml(out).edges) == [("7", "8"), ("8", "7")]
    bad = run_relay("graph", "--connect", router.endpoint, "--export", "dot", str(out))
    assert bad.returncode == 2 and "graphml or json" in bad.stderr


def test_the_simulator_declares_a_token_per_camera_it_publishes():
    from edge.sim_node import SimNode, SimSettings
    from relay.fakebus import FakeBus

    bus = FakeBus()
    runner = Runner(SimNode(SimSettings(scenario="two_rooms", cameras=("A", "C"))), bus,
                    keys=K, ident="s1", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        assert runner.started.wait(20)
        assert bus.alive(K.cam_alive("*")) == [K.cam_alive("A"), K.cam_alive("C")]
    finally:
        runner.request_stop()
        thread.join(10)
    assert not thread.is_alive()


def test_the_service_clusters_with_the_handover_defaults_and_passes_its_own_on():
    """The service's clustering settings are relay.handover's by default (a replay of a log
    with HandoverSettings() gives the service's graph), and each flag reaches it."""
    from relay.handover import HandoverSettings

    assert GraphServiceSettings().handover() == HandoverSettings()
    assert GraphServiceSettings(clearance_share=1.0, eps_px=12.0).handover() == \
        HandoverSettings(clearance_share=1.0, eps_px=12.0)
