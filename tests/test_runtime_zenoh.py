"""The runtime over a real Zenoh router on a loopback port (sessions in this process)."""

import threading

import pytest
from support import Signal, eventually
from test_runtime_fake import Recorder, frame

from relay import messages as m
from relay.keys import Keys
from relay.runtime import Runner

pytestmark = pytest.mark.integration
K = Keys()


@pytest.fixture
def running(make_bus):
    """Start a Recorder on its own client session; yield (op, runner, publisher bus)."""
    op = Recorder()
    runner = Runner(op, make_bus(), keys=K, ident="z1", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    assert runner.started.wait(10)
    pub = make_bus()
    # The router propagates declarations asynchronously: wait until ours can reach them.
    assert pub.wait_for_subscribers(K.cmd_vel("r1"), 10)
    assert pub.wait_for_subscribers(K.frame("3"), 10)
    yield op, runner, pub
    runner.request_stop()
    thread.join(10)
    assert not thread.is_alive()


def test_latest_only_frames_under_a_slow_consumer(running):
    op, runner, pub = running
    op.gate.clear()
    # Published reliably so the transport drops none of them (a best-effort put may be dropped
    # by a loaded router); what is under test is the runner's one-slot-per-key queue.
    pub.publish(K.frame("3"), m.encode(frame(0)), latest_only=False)
    assert op.entered.wait(10)
    for seq in range(1, 50):
        pub.publish(K.frame("3"), m.encode(frame(seq)), latest_only=False)
    # Wait until the runner has received all 49 frames it will get while blocked.
    assert runner.stats.wait_for(lambda st: st.get(K.frame("3")).received == 50, 10)
    op.gate.set()
    assert op.changed.wait(lambda: len(op.frames) == 2)
    assert op.frames == [("3", 0), ("3", 49)]
    assert runner.stats.get(K.frame("3")).stale_dropped == 48


def test_reliable_commands_arrive_complete_and_in_order(running):
    op, _runner, pub = running
    for seq in range(2000):
        pub.publish(K.cmd_vel("r1"), m.encode(m.CmdVel("r1", 0.1, 0.0, seq, seq)),
                    latest_only=False)
    assert op.changed.wait(lambda: len(op.cmds) == 2000, timeout=20)
    assert op.cmds == list(range(2000))


def test_malformed_payload_is_counted_and_serving_goes_on(running):
    op, runner, pub = running
    pub.publish(K.cmd_vel("r1"), b"\xc1\xc1 not msgpack", latest_only=False)
    pub.publish(K.cmd_vel("r1"), m.encode(m.CmdVel("r1", 0.1, 0.0, 0, 42)), latest_only=False)
    assert op.changed.wait(lambda: op.cmds == [42], timeout=10)
    assert runner.stats.get(K.cmd_vel("r1")).decode_errors == 1
    [(_key, payload)] = pub.query(K.info("3") + "?det-7")
    assert m.decode(payload, m.CameraInfo).detector_version == "det-7"


def test_liveliness_token_follows_the_runner(make_bus):
    watcher = make_bus()
    seen: dict[str, bool] = {}
    changed = Signal()

    def on_alive(key, alive):
        seen[key] = alive
        changed.update()

    watcher.watch_alive(K.alive_all(), on_alive)
    runner = Runner(Recorder(), make_bus(), keys=K, ident="lv", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    key = K.alive("recorder", "lv")
    try:
        assert changed.wait(lambda: seen.get(key) is True)
        # A query is answered by the router, which may learn of the token a moment later.
        alive_now = eventually(lambda: watcher.alive(K.alive_all(), timeout_s=1.0))
        assert alive_now == [key], alive_now
    finally:
        runner.request_stop()
        thread.join(10)
    assert changed.wait(lambda: seen.get(key) is False)


class TwoKeys:
    role = "two-keys"

    def __init__(self):
        self.seen: list[int] = []
        self.changed = Signal()

    def setup(self, ctx):
        ctx.subscribe(K.status("r1"), m.Status, self.on_msg)
        ctx.subscribe(K.goal("r1"), m.Goal, self.on_msg)

    def on_msg(self, key, msg):
        self.seen.append(msg.stamp_ns)
        self.changed.update()


def test_order_holds_across_keys_from_one_publisher(make_bus):
    op = TwoKeys()
    runner = Runner(op, make_bus(), keys=K, ident="o1", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        assert runner.started.wait(10)
        pub = make_bus()
        assert pub.wait_for_subscribers(K.status("r1"), 10)
        assert pub.wait_for_subscribers(K.goal("r1"), 10)
        for i in range(600):
            if i % 2:
                pub.publish(K.goal("r1"), m.encode(m.Goal("r1", "3", 0, 0, stamp_ns=i)),
                            latest_only=False)
            else:
                pub.publish(K.status("r1"), m.encode(m.Status("r1", i, "idle")),
                            latest_only=False)
        assert op.changed.wait(lambda: len(op.seen) == 600, timeout=20)
        assert op.seen == list(range(600))
    finally:
        runner.request_stop()
        thread.join(10)
