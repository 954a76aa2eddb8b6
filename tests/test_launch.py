"""`relay launch`: dataflow files, supervision with bounded restarts, --only, Ctrl-C."""

import io
import json
import os
import signal
import threading

import pytest
from support import Signal, free_port

from relay.bus import ZenohBus, ZenohOptions
from relay.config import ConfigError
from relay.keys import Keys
from relay.launch import Launcher, load_dataflow, parse_dataflow

K = Keys()


def flow_text(endpoint, processes, restart=None):
    return json.dumps({"router": {"listen": [endpoint], "host": "hub"},
                       "restart": restart or {"max_restarts": 3, "window_s": 60,
                                              "backoff_s": 0.1},
                       "processes": processes})


@pytest.mark.parametrize("text, error", [
    ("{", "not valid json5"),
    ("{processes: []}", "non-empty list"),
    ("{processes: [{name: 'a'}]}", r"processes\[0\]\.run: required"),
    ("{processes: [{name: 'a', run: 'teleporter'}]}", "unknown process 'teleporter'"),
    ("{processes: [{name: 'a/b', run: 'router'}]}", r"processes\[0\]\.name"),
    ("{processes: [{name: 'a', run: 'router', restart: 'sometimes'}]}", "restart: must be"),
    ("{processes: [{name: 'a', run: 'router', colour: 1}]}", "unknown field.*colour"),
    ("{processes: [{name: 'a', run: 'router'}, {name: 'a', run: 'router'}]}", "unique"),
    ("{restart: {max_restarts: -1}, processes: [{name: 'a', run: 'router'}]}", "max_restarts"),
])
def test_bad_dataflows_are_refused_clearly(text, error):
    with pytest.raises(ConfigError, match=error):
        parse_dataflow(text)


def test_missing_file():
    with pytest.raises(ConfigError, match="cannot read dataflow"):
        load_dataflow("/nonexistent/flow.json5")


def test_only_selects_one_hosts_processes():
    flow = parse_dataflow(flow_text("tcp/127.0.0.1:1", [
        {"name": "cam", "run": "edge-camera-synthetic", "host": "cam-1"},
        {"name": "det", "run": "blob-detector", "host": "gpu"},
        {"name": "det2", "run": "blob-detector", "host": "gpu"},
    ]))
    gpu = Launcher(flow, only="gpu", connect=("tcp/10.0.0.2:7447",))
    assert [c.name for c in gpu.children] == ["det", "det2"] and gpu.router is None
    assert "tcp/10.0.0.2:7447" in gpu.children[0].argv
    hub = Launcher(flow, only="hub")
    assert hub.children == [] and hub.router is not None
    with pytest.raises(ConfigError, match="no process"):
        Launcher(flow, only="nobody")


@pytest.mark.integration
def test_launch_restarts_a_killed_process_and_stops_all():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    flow = parse_dataflow(flow_text(endpoint, [
        {"name": "det", "run": "blob-detector", "args": ["--cam", "9"]}]))
    out = io.StringIO()
    launcher = Launcher(flow, out=out, log_level="warning")
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(launcher.run()), daemon=True)
    thread.start()
    bus = None
    try:
        assert launcher.router is not None and launcher.router.ready.wait(20)
        bus = ZenohBus.open(ZenohOptions(mode="client", connect=(endpoint,),
                                         multicast_scouting=False), "test")
        events: list[tuple[str, bool]] = []
        changed = Signal()
        bus.watch_alive(K.alive("blob-detector", "det"),
                        lambda k, alive: (events.append((k, alive)), changed.update()))
        assert changed.wait(lambda: events[-1:] == [(K.alive("blob-detector", "det"), True)],
                            timeout=30)
        first = launcher.children[0].proc
        os.kill(first.pid, signal.SIGKILL)
        assert changed.wait(lambda: [a for _, a in events] == [True, False, True], timeout=30)
        second = launcher.children[0].proc
        assert second.pid != first.pid and second.poll() is None
        assert "restarting det" in out.getvalue()
    finally:
        if bus:
            bus.close()
        launcher.request_stop()
        thread.join(30)
    assert result == [0]
    assert launcher.router.proc.poll() is not None
    assert all(c.proc.poll() is not None for c in launcher.children)


def test_bounded_restarts_give_up():
    flow = parse_dataflow(json.dumps({
        "restart": {"max_restarts": 2, "window_s": 60, "backoff_s": 0.0},
        "processes": [{"name": "bad", "run": "blob-detector", "args": ["--threshold", "999"]}],
    }))
    out = io.StringIO()
    assert Launcher(flow, out=out).run() == 1
    text = out.getvalue()
    assert text.count("exited with code 2") == 3
    assert "threshold must be in 0..255" in text and "giving up" in text


def test_restart_fields_are_type_checked():
    with pytest.raises(ConfigError, match=r"restart\.max_restarts: expected a number"):
        parse_dataflow("{restart: {max_restarts: 'x'}, processes: [{name: 'a', run: 'router'}]}")
