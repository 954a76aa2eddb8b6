"""Whole processes over a real router: liveliness, signals, and the smoke dataflow."""

import json
import signal

import pytest
from support import Signal, eventually, free_port, run_relay

from relay.keys import Keys

pytestmark = pytest.mark.integration
K = Keys()


def watch(bus, key_expr):
    events: list[tuple[str, bool]] = []
    changed = Signal()
    bus.watch_alive(key_expr, lambda k, a: (events.append((k, a)), changed.update()))
    return events, changed


@pytest.mark.parametrize("sig, code", [(signal.SIGKILL, -9), (signal.SIGTERM, 0),
                                       (signal.SIGINT, 0)])
def test_liveliness_follows_a_process(router, make_bus, children, sig, code):
    events, changed = watch(make_bus(), K.alive("blob-detector", "*"))
    proc = children.relay("run", "blob-detector", "--connect", router.endpoint, "--id", "p1")
    key = K.alive("blob-detector", "p1")
    assert changed.wait(lambda: (key, True) in events, timeout=30), proc
    proc.send_signal(sig)
    assert proc.wait(30) == code
    assert changed.wait(lambda: events[-1] == (key, False), timeout=30)
    if sig != signal.SIGKILL:
        assert "stopped (exit 0)" in children.output(proc)


def test_smoke_dataflow_end_to_end_with_status(children, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    record = tmp_path / "demo.rrd"
    demo = children.relay("demo", "--smoke", "--listen", endpoint, "--log-level", "info",
                          "--record", str(record))
    # The launcher echoes the router's ready line.
    assert children.wait_for(demo, "listening on", timeout=30), children.output(demo, 1)
    from relay.bus import ZenohBus, ZenohOptions

    bus = ZenohBus.open(ZenohOptions(mode="client", connect=(endpoint,),
                                     multicast_scouting=False), "test")
    try:
        events, changed = watch(bus, K.alive_all())
        roles = {"edge-camera", "blob-detector", "detection-sink"}
        assert changed.wait(lambda: roles <= {K.parse(k).role for k, a in events if a},
                            timeout=30)
        def listed_roles():
            status = run_relay("status", "--connect", endpoint, "--json")
            assert status.returncode == 0, status.stderr
            rows = {row["role"]: row for row in json.loads(status.stdout)}
            return rows if roles | {"router"} <= set(rows) else None

        listed = eventually(listed_roles, timeout=15)
    finally:
        bus.close()
    assert listed, "relay status never listed the dataflow's processes"
    assert listed["detection-sink"]["id"] == "sink"
    rest = children.output(demo, timeout=60)
    assert demo.returncode == 0, rest
    summary = json.loads(next(ln.split("| ", 1)[1] for ln in rest.splitlines()
                              if '"detections"' in ln))
    assert summary["ok"] and summary["detections"] >= 75 and summary["seen"] >= 75
    assert "relay demo: finished" in rest
    # The demo records the dataflow in Rerun and says how to open the recording.
    assert record.stat().st_size > 0 and f"rerun {record}" in rest
