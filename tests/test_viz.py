"""Rerun visualisation: pure drawing helpers, the operator on a memory recording, and a
simulated dataflow recorded by ``relay run viz --save`` and read back with Rerun's reader."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from support import REPO, Signal

from operators.viz import Viz, VizSettings, _last_strip
from operators.viz import main as viz_main
from relay import config, viz
from relay import messages as m
from relay.drivable import encode_mask_png, save_mask
from relay.fakebus import OperatorHarness
from relay.field import make_field
from relay.keys import Keys
from relay.runtime import Runner

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

K = Keys()
W, H = 160, 120
S = 1_000_000_000


def open_mask() -> np.ndarray:
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :6] = 0
    mask[40:80, 90:110] = 0
    return mask


def jpeg(w: int = W, h: int = H) -> bytes:
    img = np.zeros((h, w, 3), np.uint8)
    cv2.circle(img, (w // 2, h // 2), 10, (255, 255, 255), -1)
    return cv2.imencode(".jpg", img)[1].tobytes()


def read_rrd(path: Path) -> dict[str, list]:
    """entity path -> record batches of the (first) recording in an .rrd file."""
    out: dict[str, list] = defaultdict(list)
    for chunk in RrdReader(str(path)).stream().to_chunks():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def stamps(batches: list, timeline: str = viz.TIMELINE_STAMP) -> list[int]:
    """Sorted time points (ns, or sequence numbers) of an entity on one timeline."""
    import pyarrow as pa

    points: list[int] = []
    for batch in batches:
        if timeline in batch.schema.names:
            col = batch.column(timeline)
            if pa.types.is_timestamp(col.type):
                col = col.cast(pa.int64())
            points += [v for v in col.to_pylist() if v is not None]
    return sorted(points)


def log_texts(ent: dict[str, list]) -> list[str]:
    return [t for b in ent["/log"] for row in b.column("TextLog:text").to_pylist() for t in row]


def components(batches: list) -> set[str]:
    return {name for b in batches for name in b.schema.names}


# ------------------------------------------------------------------------- pure helpers


def test_entity_paths_escape_like_rerun():
    for name in ("3", "5a", "cam-1.x_2", "a:b", "tb2", "é", "a\\b", "x(1)"):
        assert viz.path_part(name) == rr.escape_entity_path_part(name), name
    assert viz.cam_path("5a", "robot", "box") == "cams/5a/robot/box"
    assert viz.robot_path("tb2", "cmd", "v") == "robots/tb2/cmd/v"
    assert viz.stats_path("viz", "h-1", "errors") == "stats/viz/h-1/errors"
    with pytest.raises(viz.VizError):
        viz.path_part("")


def test_relay_viz_imports_without_rerun():
    code = ("import sys; sys.modules['rerun'] = None\n"
            "import relay.viz as v\n"
            "assert v.cam_path('3', 'image') == 'cams/3/image'\n"
            "try:\n    v.Recorder(v.SinkSpec(save='x.rrd'))\n"
            "except v.VizError as e:\n    print('refused:', e)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "refused: the Rerun SDK is not installed" in out.stdout


def test_field_classes_run_from_blue_at_the_goal_to_red_and_hide_obstacles():
    mask = open_mask()
    fld = make_field("geodesic", mask, (140.0, 100.0))
    classes = viz.field_classes(fld.values, fld.free)
    assert classes.shape == (H, W) and classes.dtype == np.uint8
    assert (classes[mask == 0] == 0).all()
    top = viz.FIELD_FIRST + viz.FIELD_LEVELS - 1
    assert (classes[mask > 0] >= viz.FIELD_FIRST).all() and classes.max() == top
    assert classes[100, 140] == viz.FIELD_FIRST  # the goal: the lowest level
    assert classes[10, 10] >= top - 2  # the far corner: (nearly) the highest
    palette = {i: colour for i, _label, colour in viz.overlay_classes()}
    assert palette[0][3] == 0 and palette[viz.DRIVABLE_CLASS] == viz.DRIVABLE_COLOUR
    r, _g, b, _a = palette[viz.FIELD_FIRST]
    assert b > r  # turbo: blue at the low end ...
    r, _g, b, _a = palette[top]
    assert r > b  # ... red at the high end
    assert len(palette) == viz.FIELD_FIRST + viz.FIELD_LEVELS
    with pytest.raises(viz.VizError, match="equal"):
        viz.field_classes(fld.values, fld.free[:-1])


def test_field_classes_of_an_unreachable_field_show_nothing():
    values = np.full((4, 5), np.inf)
    assert not viz.field_classes(values, np.ones((4, 5), bool)).any()


def test_arrow_grid_points_downhill_on_drivable_cells_only():
    mask = open_mask()
    goal = (140.0, 100.0)
    fld = make_field("geodesic", mask, goal)
    origins, vectors = viz.arrow_grid(fld, 16.0, length_px=10.0)
    assert len(origins) > 20
    cols, rows = np.rint(origins).astype(int).T
    assert (mask[rows, cols] > 0).all()
    assert np.allclose(np.hypot(*vectors.T), 10.0)
    # In the open half (left of the block) every arrow heads towards the goal's side.
    left = origins[:, 0] < 80
    to_goal = np.array(goal) - origins[left]
    cos = (to_goal * vectors[left]).sum(1) / (np.hypot(*to_goal.T) * 10.0)
    assert (cos > 0).mean() > 0.9
    assert viz.grid_points((H, W), 40.0).tolist()[0] == [20.0, 20.0]
    with pytest.raises(viz.VizError):
        viz.grid_points((H, W), 0.5)


GRAPH = m.CameraGraph(nodes=("3", "4", "10"), edges=(
    m.HandoverEdge("3", "4", (1, 2), (3, 4), support=7),
    m.HandoverEdge("4", "3", (3, 4), (1, 2), support=2),
    m.HandoverEdge("4", "10", (5, 6), (7, 8), support=5)))


def test_graph_drawing_highlights_plan_and_control_and_labels_support():
    d = viz.graph_drawing(GRAPH, cameras=["9"], plan=("3", "4"), control="3")
    assert d.node_ids[:4] == ("3", "4", "9", "10")  # natural order, extra cameras included
    colour = dict(zip(d.node_ids, d.colors, strict=True))
    assert colour["3"] == viz.CONTROL_COLOUR and colour["4"] == viz.PLAN_COLOUR
    assert colour["10"] == viz.IDLE_COLOUR and colour["9"] == viz.IDLE_COLOUR
    label = dict(zip(d.node_ids, d.labels, strict=True))
    assert label["3<>4"] == "n=7/2" and label["4<>10"] == "n=5"  # one label per pair
    assert colour["3<>4"] == viz.PLAN_COLOUR and colour["4<>10"] == viz.LABEL_COLOUR
    assert set(d.edges) == {("3", "3<>4"), ("3<>4", "4"), ("4", "3<>4"), ("3<>4", "3"),
                            ("4", "4<>10"), ("4<>10", "10")}
    pos = dict(zip(d.node_ids, d.positions, strict=True))
    assert pos["3<>4"] == pytest.approx(np.mean([pos["3"], pos["4"]], axis=0).tolist())
    assert viz.graph_drawing(None, ["a"]).node_ids == ("a",)
    offline = m.CameraGraph(nodes=("3", "4"), unavailable=("4",))
    d = viz.graph_drawing(offline)
    assert d.labels == ("3", "4 (offline)") and d.colors[1] == viz.OFFLINE_COLOUR


def test_handover_marks_label_exits_with_the_next_camera():
    points, labels, others = viz.handover_marks(GRAPH, "4")
    assert labels == ["-> 3 (n=2)", "-> 10 (n=5)"] and others == ["3", "10"]
    assert points == [(3, 4), (5, 6)]
    # Camera 10 cannot hand back to 4: it shows where the robot comes in.
    assert viz.handover_marks(GRAPH, "10") == ([(7, 8)], ["from 4"], ["4"])


def test_latency_is_only_reported_between_comparable_clocks():
    assert viz.wall_latency_ms(1_700_000_000 * S, 1_700_000_000 * S + 25_000_000) == 25.0
    assert viz.wall_latency_ms(3 * S, 1_700_000_000 * S) is None  # a simulated clock


def test_sink_spec_validation():
    with pytest.raises(viz.VizError, match="rerun\\+http"):
        viz.SinkSpec(connect=("localhost:9876",))
    with pytest.raises(viz.VizError, match="different ports"):
        viz.SinkSpec(spawn=True, serve=True)
    with pytest.raises(viz.VizError, match=r"\.rrd"):
        viz.SinkSpec(save="out.mp4")
    spec = viz.SinkSpec(serve=True, grpc_port=9877, web_port=9091)
    assert spec.web_viewer_url() == \
        "http://127.0.0.1:9091/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9877%2Fproxy"
    assert viz.SinkSpec().empty and not spec.empty
    from relay.launch import ProcessSpec

    spec = ProcessSpec(**viz.demo_process("out/demo.rrd"))
    assert spec.run == "viz" and spec.args == ("--save", "out/demo.rrd")


def test_settings_and_command_line_refuse_bad_input(capsys):
    with pytest.raises(config.ConfigError, match="field"):
        config.load(VizSettings, field="straight")
    with pytest.raises(config.ConfigError, match="rerun"):
        config.load(VizSettings, rerun_connect=("tcp/1.2.3.4:7447",))
    assert viz_main([]) == 2
    assert "give at least one sink" in capsys.readouterr().err
    assert viz_main(["--save", "/nonexistent/dir/x.rrd"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_track_strips_break_where_the_robot_left():
    assert _last_strip([(0, 0), (1, 1), None, (5, 5), (6, 6)]) == [(5, 5), (6, 6)]
    assert _last_strip([(0, 0), (1, 1), None]) == [(0, 0), (1, 1)]
    assert _last_strip([]) == []


# ----------------------------------------------------------------- operator, in memory


def test_operator_logs_every_input_at_its_stamp(tmp_path):
    save_mask(tmp_path / "A.png", open_mask(), {"cam": "A", "prompt": [20, 20],
                                                 "backend": "test"})
    settings = config.load(VizSettings, mask_dir=str(tmp_path), image_hz=0.0)
    recorder = viz.Recorder(viz.SinkSpec(), memory=True)
    h = OperatorHarness(Viz(settings, recorder))
    graph = m.CameraGraph(nodes=("A", "B"), edges=(
        m.HandoverEdge("A", "B", (150.0, 60.0), (10.0, 60.0), support=4),), revision=1,
        stamp_ns=5 * S)
    h.send(K.graph_update(), m.GraphUpdate(graph, "test"))
    plan = m.Plan("tb2", "g1", 6 * S, (m.PlanStep("A", 150.0, 60.0, "B"),
                                      m.PlanStep("B", 40.0, 60.0)))
    h.send(K.plan("tb2"), plan)
    h.send(K.plan("tb2"), plan)  # the same target again: the field is not rebuilt
    h.send(K.status("tb2"), m.Status("tb2", 6 * S, "driving", "g1", cam="A", steps=2))
    for i in range(4):
        stamp = 7 * S + i * 100_000_000
        h.send(K.frame("A"), m.Frame("A", i, stamp, W, H, jpeg()))
        h.send(K.detection("A"), m.Detection(
            "A", i, stamp, seen=True, bbox=(30.0 + i, 50, 50.0 + i, 70), center=(40.0 + i, 60),
            heading=0.1, score=0.8, width=W, height=H))
        h.send(K.cmd_vel("tb2"), m.CmdVel("tb2", 0.2, -0.1 * i, stamp, i, "A"))
    h.send(K.detection("A"), m.Detection("A", 4, 8 * S, seen=False))
    h.send(K.detection("A"), m.Detection("A", 5, 8 * S + 1, seen=False))  # nothing to clear
    h.send(K.codetect("A", "B"), m.CoDetection(8 * S, "A", "B", 3, 3, (150, 60), (10, 60)))
    h.send(K.status("tb2"), m.Status("tb2", 9 * S, "failed", "g1", cam="A", detail="lost"))
    h.send(K.detection("A"), b"garbage")  # counted by the runtime, reported in the log
    h.tick("housekeeping")

    path = tmp_path / "mem.rrd"
    path.write_bytes(recorder.drain_rrd())
    ent = read_rrd(path)
    frame_stamps = [7 * S + i * 100_000_000 for i in range(4)]
    assert stamps(ent["/cams/A/image"]) == frame_stamps
    assert stamps(ent["/cams/A/image"], viz.TIMELINE_SEQ) == [0, 1, 2, 3]
    assert "EncodedImage:blob" in components(ent["/cams/A/image"])
    # Cleared once, when no longer seen: a flat clear on the robot and each of its parts.
    assert stamps(ent["/cams/A/robot"]) == [8 * S]
    for part in ("box", "centre", "heading"):
        assert stamps(ent[f"/cams/A/robot/{part}"]) == [*frame_stamps, 8 * S], part
    assert stamps(ent["/cams/A/track"]) == frame_stamps[1:]  # a strip needs two points
    assert "SegmentationImage:buffer" in components(ent["/cams/A/drivable"])
    assert stamps(ent["/cams/A/field"]) == [6 * S]  # once, despite the repeated plan
    assert stamps(ent["/cams/A/field/arrows"]) == [6 * S]
    assert stamps(ent["/cams/A/target"]) == [6 * S, 6 * S]
    assert stamps(ent["/cams/A/handover"]) == [5 * S]
    assert stamps(ent["/cams/B/handover"]) == [5 * S]
    assert stamps(ent["/cams/A/codetect"]) == [8 * S]
    assert {"GraphNodes:node_ids", "GraphEdges:edges"} <= components(ent["/graph"])
    assert stamps(ent["/robots/tb2/cmd/v"]) == frame_stamps
    assert stamps(ent["/robots/tb2/cmd/w"]) == frame_stamps
    assert len(stamps(ent["/latency/tb2/command_ms"])) == 4
    texts = log_texts(ent)
    assert any("plan g1 through A -> B" in t for t in texts)
    assert any("tb2: failed in camera A" in t and "lost" in t for t in texts)
    assert any("viz: 1 new errors" in t for t in texts)
    assert not ent.get("/cams/B/field")  # camera B has no mask: no field


# --------------------------------------------------- a simulated dataflow, over a router


class ScriptedPipeline:
    """Answers every frame of the simulator with a seen detection (a box in the image
    centre) and, for camera A, a command, as detector and controller would."""

    def __init__(self, bus):
        self.bus = bus
        self.frames: dict[str, list[tuple[int, int]]] = defaultdict(list)
        self.changed = Signal()
        self.lock = threading.Lock()
        bus.subscribe(K.frame(), self.on_frame, direct=False)

    def on_frame(self, key, payload):
        f = m.decode(payload, m.Frame)
        with self.lock:
            first = not self.frames
            self.frames[f.cam].append((f.seq, f.stamp_ns))
        if first:
            self.bus.publish(K.status("tb2"), m.encode(
                m.Status("tb2", f.stamp_ns, "driving", "g1", cam="A")), latest_only=False)
        u, v = f.width / 2 + f.seq, f.height / 2
        self.bus.publish(K.detection(f.cam), m.encode(m.Detection(
            f.cam, f.seq, f.stamp_ns, seen=True, bbox=(u - 20, v - 15, u + 20, v + 15),
            center=(u, v), heading=0.0, score=0.9, width=f.width, height=f.height)),
            latest_only=False)
        if f.cam == "A":
            self.bus.publish(K.cmd_vel("tb2"), m.encode(
                m.CmdVel("tb2", 0.1, 0.0, f.stamp_ns, f.seq, "A")), latest_only=False)
        self.changed.update()


class GraphAndInfoService:
    """Serves the graph (JSON, as the graph service does) and one camera's CameraInfo."""

    role = "graph-service"

    def __init__(self, graph, info):
        self.graph = graph
        self.info = info

    def setup(self, ctx):
        ctx.serve(K.graph(), lambda key, params: (K.graph(), self.graph.to_json()))
        ctx.serve(K.info(self.info.cam), lambda key, params: (K.info(self.info.cam), self.info))


@pytest.mark.integration
def test_viz_records_a_simulated_dataflow(router, make_bus, children, tmp_path):
    from edge.sim.scenario import load_scenario

    scenario = load_scenario(REPO / "edge/sim/scenarios/two_rooms.json5")
    sizes = {c.id: (c.width, c.height_px) for c in scenario.cameras}
    masks = {}
    for cam, (w, h) in sizes.items():
        masks[cam] = np.full((h, w), 255, np.uint8)
        masks[cam][: h // 3] = 0  # the far wall
    for cam in ("A", "B"):  # C's mask comes from its info queryable instead
        save_mask(tmp_path / f"{cam}.png", masks[cam], {"cam": cam, "prompt": [320, 460],
                                                        "backend": "test"})
    info = m.CameraInfo("C", *sizes["C"], drivable_png=encode_mask_png(masks["C"]))
    graph = m.CameraGraph(nodes=tuple(sizes), edges=(
        m.HandoverEdge("A", "B", (500.0, 400.0), (200.0, 300.0), support=9),
        m.HandoverEdge("B", "C", (600.0, 350.0), (100.0, 380.0), support=3)), revision=2)
    service = Runner(GraphAndInfoService(graph, info), make_bus(), keys=K, ident="graph",
                     install_signals=False)
    service_thread = threading.Thread(target=service.run, daemon=True)
    service_thread.start()
    assert service.started.wait(10)
    pipeline = ScriptedPipeline(make_bus())

    out = tmp_path / "flow.rrd"
    viewer = children.relay("run", "viz", "--save", str(out), "--mask-dir", str(tmp_path),
                            "--image-hz", "0", "--stats-period-s", "0.5",
                            "--connect", router.endpoint, "--id", "viz-test")
    try:
        assert children.wait_for(viewer, "viz/viz-test running", 30), children.output(viewer, 1)
        control = make_bus()
        assert control.wait_for_subscribers(K.plan("tb2"), 10)
        plan = m.Plan("tb2", "g1", 0, (m.PlanStep("A", 320.0, 400.0, "B"),
                                       m.PlanStep("B", 300.0, 420.0)))
        control.publish(K.plan("tb2"), m.encode(plan), latest_only=False)
        # C's mask is asked for at start, from a worker thread: wait for it to be taken.
        assert children.wait_for(viewer, "camera C: drivable mask", 15), \
            children.output(viewer, 1)
        sim = children.relay("run", "sim", "two_rooms", "--clock", "fast", "--duration-s", "1.5",
                             "--connect", router.endpoint)
        assert sim.wait(60) == 0, children.output(sim, 1)
        assert pipeline.frames["A"], "the simulator published no frames"
        viewer.send_signal(signal.SIGINT)
        assert viewer.wait(30) == 0, children.output(viewer, 1)
    finally:
        service.request_stop()
        service_thread.join(10)

    ent = read_rrd(out)
    for cam in sizes:
        published = sorted(stamp for _seq, stamp in pipeline.frames[cam])
        logged = stamps(ent[f"/cams/{cam}/image"])
        assert logged and set(logged) <= set(published), cam  # message stamps, no others
        assert set(stamps(ent[f"/cams/{cam}/robot/box"])) <= set(published)
        assert len(stamps(ent[f"/cams/{cam}/robot/box"])) >= len(published) // 2
        assert "SegmentationImage:buffer" in components(ent[f"/cams/{cam}/drivable"])
    seqs = {seq for seq, _stamp in pipeline.frames["A"]}
    assert set(stamps(ent["/cams/A/image"], viz.TIMELINE_SEQ)) <= seqs
    assert stamps(ent["/cams/A/field"]) == [0] and stamps(ent["/cams/B/field"]) == [0]
    assert stamps(ent["/cams/A/handover"]) and stamps(ent["/cams/C/handover"])
    nodes = [n for b in ent["/graph"] for row in b.column("GraphNodes:node_ids").to_pylist()
             for n in row]
    assert {"A", "B", "C", "A<>B", "B<>C"} <= set(nodes)
    cmd_stamps = sorted(stamp for _seq, stamp in pipeline.frames["A"])
    assert set(stamps(ent["/robots/tb2/cmd/v"])) <= set(cmd_stamps)
    assert stamps(ent["/robots/tb2/cmd/v"])
    assert stamps(ent["/latency/tb2/command_ms"])
    assert any(p.startswith("/stats/sim/") for p in ent) or any(
        p.startswith("/stats/viz/") for p in ent)
    texts = log_texts(ent)
    assert any("graph revision 2" in t for t in texts)
    assert any("tb2: driving in camera A" in t for t in texts)
    assert any("viz stopping" in t for t in texts)  # written on SIGINT: the file is complete
    assert RrdReader(str(out)).blueprints(), "the recording carries its blueprint"


@pytest.mark.integration
def test_viz_serves_a_web_viewer_and_prints_its_url(router, children):
    import urllib.request

    from support import free_port

    grpc_port, web_port = free_port(), free_port()
    proc = children.relay("run", "viz", "--serve", "--grpc-port", str(grpc_port),
                          "--web-port", str(web_port), "--stats-period-s", "0",
                          "--connect", router.endpoint, "--id", "viz-serve")
    url = viz.SinkSpec(serve=True, grpc_port=grpc_port, web_port=web_port).web_viewer_url()
    assert children.wait_for(proc, f"web viewer: open {url}", 30), children.output(proc, 1)
    with urllib.request.urlopen(url, timeout=10) as reply:  # the viewer's page
        assert reply.status == 200 and b"<html" in reply.read().lower()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 0, children.output(proc, 1)


def test_a_goal_draws_its_field_and_a_new_plan_elsewhere_clears_it(tmp_path):
    save_mask(tmp_path / "A.png", open_mask(), {"cam": "A", "prompt": [20, 20],
                                                 "backend": "test"})
    recorder = viz.Recorder(viz.SinkSpec(), memory=True)
    h = OperatorHarness(Viz(config.load(VizSettings, mask_dir=str(tmp_path)), recorder))
    h.send(K.goal("tb2"), m.Goal("tb2", "A", 140.0, 100.0, "g7", 2 * S))
    h.send(K.goal("tb2"), m.Goal("tb2", "A", 100.0, 50.0, "g8", 2 * S + 5))  # on the block
    h.send(K.plan("tb2"), m.Plan("tb2", "g9", 3 * S, (m.PlanStep("B", 10.0, 10.0),)))
    path = tmp_path / "goal.rrd"
    path.write_bytes(recorder.drain_rrd())
    ent = read_rrd(path)
    # Drawn at 2 s; the target on an obstacle has no field (cleared, reported); then the
    # plan that does not pass through A clears A's target.
    assert stamps(ent["/cams/A/field"]) == [2 * S, 2 * S + 5, 3 * S]
    assert stamps(ent["/cams/A/field/arrows"]) == [2 * S, 2 * S + 5, 3 * S]
    assert stamps(ent["/cams/A/target"]) == [2 * S, 2 * S + 5, 3 * S]
    assert stamps(ent["/cams/B/target"]) == [3 * S]
    texts = log_texts(ent)
    assert "tb2: goal g7 (140, 100) in camera A" in texts
    assert any("no field to draw for target (100, 50)" in t for t in texts)


def test_a_stop_goal_for_no_camera_clears_the_targets(tmp_path):
    """The planner stops every controller with a Goal for camera '': no target is drawn,
    the previous one is cleared and the log says so (no handler error)."""
    save_mask(tmp_path / "A.png", open_mask(), {"cam": "A", "prompt": [20, 20],
                                                 "backend": "test"})
    recorder = viz.Recorder(viz.SinkSpec(), memory=True)
    op = Viz(config.load(VizSettings, mask_dir=str(tmp_path)), recorder)
    h = OperatorHarness(op)
    h.send(K.goal("tb2"), m.Goal("tb2", "A", 140.0, 100.0, "g7", 2 * S))
    h.send(K.goal("tb2"), m.Goal("tb2", "", 0.0, 0.0, "g7#stop", 3 * S))
    assert h.ctx.stats.total("handler_errors") == 0
    path = tmp_path / "stop.rrd"
    path.write_bytes(recorder.drain_rrd())
    ent = read_rrd(path)
    assert stamps(ent["/cams/A/target"]) == [2 * S, 3 * S]  # drawn, then cleared
    assert "tb2: stop (g7#stop)" in log_texts(ent)
