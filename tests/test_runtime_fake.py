"""Runtime behaviour on the in-memory bus: delivery order, latest-only, errors, stop."""

import threading

from support import Signal

from operators.blob_detector import BlobDetector, BlobDetectorSettings
from relay import messages as m
from relay.fakebus import FakeBus, OperatorHarness
from relay.keys import Keys
from relay.runtime import Runner

K = Keys()


def frame(seq, cam="3"):
    return m.Frame(cam, seq, seq * 1000, 64, 48, b"\xff\xd8 not really a jpeg")


class Recorder:
    """Records what it handles; can be made to block to simulate a slow consumer."""

    role = "recorder"

    def __init__(self):
        self.frames, self.cmds, self.ticks = [], [], 0
        self.gate = threading.Event()
        self.gate.set()
        self.entered = threading.Event()
        self.changed = Signal()

    def setup(self, ctx):
        self.ctx = ctx
        ctx.subscribe(K.frame(), m.Frame, self.on_frame)
        ctx.subscribe(K.cmd_vel(), m.CmdVel, self.on_cmd)
        ctx.serve(K.info("3"), self.on_info)

    def on_frame(self, key, f):
        self.entered.set()
        self.gate.wait(10)
        self.frames.append((f.cam, f.seq))
        self.changed.update()

    def on_cmd(self, key, c):
        if c.v < 0:
            raise ValueError("negative speed")
        self.cmds.append(c.seq)
        self.changed.update()
        return K.status(c.robot), m.Status(c.robot, c.stamp_ns, "driving", detail=str(c.seq))

    def on_info(self, key, params):
        return key, m.CameraInfo("3", 640, 480, detector_version=params)


def start(op, bus):
    runner = Runner(op, bus, keys=K, ident="t1", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    assert runner.started.wait(5)
    return runner, thread


def test_latest_only_keeps_newest_frame_per_camera():
    bus, op = FakeBus(), Recorder()
    op.gate.clear()
    runner, thread = start(op, bus)
    try:
        bus.publish(K.frame("3"), m.encode(frame(0)), latest_only=True)
        assert op.entered.wait(5)  # the consumer is now stuck on frame 0
        for seq in range(1, 20):
            bus.publish(K.frame("3"), m.encode(frame(seq)), latest_only=True)
            bus.publish(K.frame("4"), m.encode(frame(seq, "4")), latest_only=True)
        op.gate.set()
        assert op.changed.wait(lambda: len(op.frames) == 3)
        assert sorted(op.frames) == [("3", 0), ("3", 19), ("4", 19)]
        assert runner.stats.get(K.frame("3")).stale_dropped == 18
        assert runner.stats.get(K.frame("4")).stale_dropped == 18
    finally:
        runner.request_stop()
        thread.join(5)


def test_reliable_inputs_are_all_handled_in_order_and_answered():
    bus, op = FakeBus(), Recorder()
    runner, thread = start(op, bus)
    try:
        for seq in range(500):
            bus.publish(K.cmd_vel("r1"), m.encode(m.CmdVel("r1", 0.1, 0.0, seq, seq)),
                        latest_only=False)
        assert op.changed.wait(lambda: len(op.cmds) == 500)
        assert op.cmds == list(range(500))
        assert runner.stats.wait_for(lambda st: st.get(K.status("r1")).published == 500, 5)
        statuses = [msg.detail for _, msg in bus.decoded(K.status("r1"))]
        assert statuses == [str(i) for i in range(500)]
    finally:
        runner.request_stop()
        thread.join(5)
    assert not thread.is_alive()


def test_bad_input_is_counted_and_serving_goes_on():
    bus, op = FakeBus(), Recorder()
    runner, thread = start(op, bus)
    try:
        bus.publish(K.cmd_vel("r1"), b"\x00garbage", latest_only=False)
        bus.publish(K.cmd_vel("r1"), m.encode(frame(1)), latest_only=False)  # wrong type
        bus.publish(K.cmd_vel("r1"), m.encode(m.CmdVel("r1", -1.0, 0, 0, 7)), latest_only=False)
        bus.publish(K.cmd_vel("r1"), m.encode(m.CmdVel("r1", 0.2, 0, 0, 8)), latest_only=False)
        assert op.changed.wait(lambda: op.cmds == [8])
        st = runner.stats.get(K.cmd_vel("r1"))
        assert (st.received, st.decode_errors, st.handler_errors, st.handled) == (4, 2, 1, 1)
        assert "negative speed" in st.last_error
    finally:
        runner.request_stop()
        thread.join(5)


def test_liveliness_queryables_and_clean_stop():
    bus, op = FakeBus(), Recorder()
    runner, thread = start(op, bus)
    assert bus.alive(K.alive_all()) == [K.alive("recorder", "t1")]
    [(_key, payload)] = bus.query(K.info("3") + "?v9")
    assert m.decode(payload, m.CameraInfo).detector_version == "v9"
    [(_, stats)] = bus.query(K.stats("recorder", "t1"))
    assert b'"role": "recorder"' in stats
    runner.request_stop(3)
    thread.join(5)
    assert not thread.is_alive()
    assert bus.alive(K.alive_all()) == [] and bus.closed
    assert not bus.has_subscribers(K.frame("3"))


def test_timers_and_operator_initiated_stop():
    class Counter:
        role = "counter"

        def __init__(self):
            self.n = 0

        def setup(self, ctx):
            self.ctx = ctx
            ctx.every(0.001, self.tick)

        def tick(self):
            self.n += 1
            if self.n == 5:
                self.ctx.stop(4)
            return K.status("r"), m.Status("r", self.n, "idle")

    bus = FakeBus()
    code = Runner(Counter(), bus, keys=K, ident="c", install_signals=False).run()
    assert code == 4
    assert [msg.stamp_ns for _, msg in bus.decoded(K.status())] == [1, 2, 3, 4, 5]


def test_harness_drives_an_operator_without_a_network():
    import cv2
    import numpy as np

    img = np.zeros((48, 64, 3), np.uint8)
    cv2.circle(img, (40, 20), 6, (255, 255, 255), -1)
    jpeg = cv2.imencode(".jpg", img)[1].tobytes()
    h = OperatorHarness(BlobDetector(BlobDetectorSettings()))
    [(key, det)] = h.send(K.frame("3"), m.Frame("3", 5, 99, 64, 48, jpeg))
    assert key == K.detection("3") and det.seen and det.seq == 5 and det.stamp_ns == 99
    assert abs(det.center[0] - 40) < 1.5 and abs(det.center[1] - 20) < 1.5
    assert h.send(K.frame("3"), b"junk") == []
    assert h.send(K.frame("3"), m.Frame("3", 6, 100, 64, 48, b"not a jpeg")) == []
    assert h.ctx.stats.get(K.frame("3")).decode_errors == 1
    assert h.ctx.stats.get(K.frame("3")).handler_errors == 1
    [(_, det)] = h.send(K.frame("3"), m.Frame("3", 7, 101, 64, 48, jpeg))
    assert det.seen and det.seq == 7


def test_a_bad_query_reply_is_counted_and_serving_goes_on():
    class BadReplier(Recorder):
        def on_info(self, key, params):
            return K.status("r1"), m.Status("r1", 0, "idle")  # outside the query's key

    bus, op = FakeBus(), BadReplier()
    runner, thread = start(op, bus)
    try:
        assert bus.query(K.info("3")) == []
        assert runner.stats.get(f"query:{K.info('3')}").handler_errors == 1
        bus.publish(K.cmd_vel("r1"), m.encode(m.CmdVel("r1", 0.1, 0, 0, 1)), latest_only=False)
        assert op.changed.wait(lambda: op.cmds == [1])
    finally:
        runner.request_stop()
        thread.join(5)


def test_timers_run_under_a_constant_stream_of_input():
    class Busy:
        role = "busy"

        def __init__(self):
            self.ticks = self.inputs = 0

        def setup(self, ctx):
            self.ctx = ctx
            ctx.subscribe(K.goal("r"), m.Goal, self.on_goal)
            ctx.every(0.001, self.tick)

        def on_goal(self, key, goal):
            self.inputs += 1
            return key, goal  # feeds itself: there is always input waiting

        def tick(self):
            if not self.inputs:  # ticks count once the stream has begun (the test thread
                return  # may publish the first input after several ticks on a busy machine)
            self.ticks += 1
            if self.ticks == 5:
                self.ctx.stop(0)

    bus, op = FakeBus(), Busy()
    runner = Runner(op, bus, keys=K, ident="b", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    assert runner.started.wait(5)
    bus.publish(K.goal("r"), m.encode(m.Goal("r", "3", 1.0, 2.0)), latest_only=False)
    thread.join(10)
    assert not thread.is_alive() and op.ticks == 5 and op.inputs > 0


def test_the_stats_key_answers_only_once_on_start_has_run():
    """An answer on the stats key means ready: on_start (where an operator prepares what a
    first input needs, e.g. the controller's handover fields) has finished."""
    import threading

    from relay.runtime import Runner

    class SlowStart(Recorder):
        def __init__(self) -> None:
            super().__init__()
            self.entered, self.release = threading.Event(), threading.Event()
            self.during: list = []

        def on_start(self):
            self.during = bus.query(K.stats("recorder", "t1"))  # asked while starting
            self.entered.set()
            self.release.wait(10)

    bus, op = FakeBus(), SlowStart()
    runner = Runner(op, bus, keys=K, ident="t1", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        assert op.entered.wait(5)
        assert op.during == [] and bus.query(K.stats("recorder", "t1")) == []
        assert not runner.started.is_set()
        op.release.set()
        assert runner.started.wait(5)
        [(_, stats)] = bus.query(K.stats("recorder", "t1"))
        assert b'"role": "recorder"' in stats
    finally:
        op.release.set()
        runner.request_stop()
        thread.join(5)
