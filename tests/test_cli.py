"""The `relay` command: help everywhere, one-line errors, status and graph over a router."""

import threading

import pytest
from support import Signal, eventually, free_port, run_relay

from relay import messages as m
from relay.keys import Keys
from relay.registry import PROCESSES, resolve
from relay.runtime import Runner

K = Keys()


def one_line_error(proc):
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    return lines[-1]


@pytest.mark.parametrize("args", [["--help"], ["run", "--list"], ["run", "blob-detector",
                                                                   "--help"],
                                  ["router", "--help"], ["launch", "--help"],
                                  ["status", "--help"], ["graph", "--help"], ["demo", "--help"],
                                  ["run", "edge-camera-synthetic", "--help"]])
def test_help(args):
    proc = run_relay(*args)
    assert proc.returncode == 0, proc.stderr
    assert "usage" in proc.stdout.lower() or "blob-detector" in proc.stdout


@pytest.mark.parametrize("name", sorted(PROCESSES))
def test_every_process_renders_its_help(name, capsys):
    """Every operator's and edge process's --help, settings included (a help text with a
    bare % once broke argparse's formatting of `relay run controller --help`)."""
    with pytest.raises(SystemExit) as stop:
        resolve(name)(["--help"])
    assert stop.value.code == 0
    assert "usage" in capsys.readouterr().out.lower()


def test_a_demo_recording_not_ending_in_rrd_is_refused_before_anything_starts():
    line = one_line_error(run_relay("demo", "--record", "run.txt"))
    assert "recording file 'run.txt' should end in .rrd" in line


def test_unknown_operator():
    line = one_line_error(run_relay("run", "teleporter"))
    assert "unknown operator or edge process 'teleporter'" in line


def test_bad_setting_value():
    line = one_line_error(run_relay("run", "blob-detector", "--threshold", "999"))
    assert "threshold must be in 0..255" in line


def test_bad_flag():
    proc = run_relay("status", "--bogus")
    assert proc.returncode == 2 and "unrecognized arguments" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_unreachable_router():
    dead = f"tcp/127.0.0.1:{free_port()}"
    for args in (["status"], ["graph"], ["run", "blob-detector"]):
        line = one_line_error(run_relay(*args, "--connect", dead))
        assert "cannot join the Zenoh network" in line, args


def test_missing_dataflow_file():
    line = one_line_error(run_relay("launch", "/nonexistent.json5"))
    assert "cannot read dataflow" in line


class GraphService:
    role = "graph"

    def __init__(self, graph):
        self.graph = graph

    def setup(self, ctx):
        ctx.serve(K.graph(), lambda key, params: (K.graph(), self.graph.to_json()))


@pytest.mark.integration
def test_status_and_graph_over_a_router(router, make_bus):
    graph = m.CameraGraph(("7", "8"), (m.HandoverEdge("7", "8", (10, 20), (30, 40), 12, 5.0),))
    runner = Runner(GraphService(graph), make_bus(), keys=K, ident="g1", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        assert runner.started.wait(10)
        watcher = make_bus()
        alive = Signal()
        seen = []
        watcher.watch_alive(K.alive_all(), lambda k, a: (seen.append(k), alive.update()))
        assert alive.wait(lambda: K.alive("graph", "g1") in seen)
        # The router answers the query; it may learn of the token a moment after the watcher.
        status = eventually(lambda: (lambda p: p if "g1" in p.stdout else None)(
            run_relay("status", "--connect", router.endpoint)), timeout=15)
        assert status and status.returncode == 0
        assert "graph" in status.stdout and "g1" in status.stdout
        shown = run_relay("graph", "--connect", router.endpoint)
        assert shown.returncode == 0, shown.stderr
        assert m.CameraGraph.from_json(shown.stdout) == graph
    finally:
        runner.request_stop()
        thread.join(10)
    empty = run_relay("graph", "--connect", router.endpoint, "--timeout", "0.5")
    assert empty.returncode == 1 and "no graph service answered" in empty.stderr


@pytest.mark.parametrize("args, text", [
    (["run", "blob-detector", "--cam", "a/b"], "invalid camera id 'a/b'"),
    (["run", "detection-sink", "--cam", "a/b"], "invalid camera id 'a/b'"),
    (["run", "blob-detector", "--id", "a*b"], "invalid process id 'a*b'"),
    (["graph", "--edge", "a/b", "c"], "invalid camera"),
    (["status", "--prefix", "a//b"], "invalid key prefix chunk"),
    (["run", "blob-detector", "--threshold", "high"], "invalid int value"),
])
def test_bad_names_and_values_give_one_line(args, text):
    proc = run_relay(*args)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and text in lines[0] and "Traceback" not in proc.stderr


def test_router_takes_its_endpoints_from_a_config_file(tmp_path, children):
    import json

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = tmp_path / "router.json5"
    conf.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [endpoint]},
                                "scouting": {"multicast": {"enabled": False}}}))
    router = children.relay("router", "--zenoh-config", str(conf))
    assert children.wait_for(router, f"listening on {endpoint}")
    status = run_relay("status", "--connect", endpoint)
    assert status.returncode == 0 and "router" in status.stdout
