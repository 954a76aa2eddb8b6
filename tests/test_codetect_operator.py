"""The co-detection operator: pairs published and logged, virtual splits, bad input."""

import json

import pytest
from support import Signal, eventually

from operators.codetect import Codetect, CodetectSettings
from relay import config
from relay.codetect_store import read_records
from relay.fakebus import OperatorHarness
from relay.keys import Keys
from relay.messages import CoDetection, Detection, decode, encode

K = Keys()
MS = 1_000_000


def det(cam, stamp_ms, center=None, seq=0):
    if center is None:
        return Detection(cam=cam, seq=seq, stamp_ns=stamp_ms * MS, seen=False)
    return Detection(cam=cam, seq=seq, stamp_ns=stamp_ms * MS, seen=True,
                     bbox=(center[0] - 5, center[1] - 5, center[0] + 5, center[1] + 5),
                     center=center, heading=0.0, score=0.9)


def make(tmp_path, **kw):
    settings = config.load(CodetectSettings, log=str(tmp_path / "codetect.log"), **kw)
    return OperatorHarness(Codetect(settings))


def test_pairs_are_published_on_the_pair_key_and_appended_to_the_log(tmp_path):
    h = make(tmp_path, tolerance_ms=40.0)
    assert h.send(K.detection("8"), det("8", 1000, (10.0, 20.0), seq=1)) == []
    out = h.send(K.detection("7"), det("7", 1030, (30.0, 40.0), seq=2))
    assert [k for k, _ in out] == [K.codetect("7", "8")]
    pair = out[0][1]
    assert isinstance(pair, CoDetection) and pair.pixel_a == (30.0, 40.0)
    h.send(K.detection("4"), det("4", 1035, (1.0, 2.0), seq=3))  # pairs with 7 and 8
    h.send(K.detection("8"), det("8", 1200, (11.0, 21.0), seq=4))  # too late for any
    h.operator.on_stop()
    logged = read_records(tmp_path / "codetect.log")
    assert [(p.cam_a, p.cam_b) for p in logged] == [("7", "8"), ("4", "7"), ("4", "8")]
    assert [p for _, p in h.outputs] == logged


def test_nothing_paired_writes_no_file_and_bad_payloads_are_counted(tmp_path):
    h = make(tmp_path)
    h.send(K.detection("7"), det("7", 1000, (1.0, 1.0)))
    h.send(K.detection("8"), b"\x00garbage")
    assert not (tmp_path / "codetect.log").exists()
    assert h.ctx.stats.get(K.detection("8")).decode_errors == 1


def test_a_virtual_split_maps_detections_into_its_parts(tmp_path):
    virtual = tmp_path / "virtual.json5"
    virtual.write_text("""// camera 5 split in two halves
    { cameras: { "5": [ { id: "5a", polygon: [[0, 0], [320, 0], [320, 479], [0, 479]] },
                        { id: "5b", polygon: [[320, 0], [639, 0], [639, 479], [320, 479]] } ] } }
    """)
    h = make(tmp_path, virtual=str(virtual))
    h.send(K.detection("6"), det("6", 1000, (100.0, 100.0)))
    (key, pair), = h.send(K.detection("5"), det("5", 1010, (500.0, 100.0)))
    assert key == K.codetect("5b", "6") and pair.cam_a == "5b"


def test_bad_settings_are_refused(tmp_path):
    with pytest.raises(config.ConfigError, match="tolerance_ms"):
        config.load(CodetectSettings, tolerance_ms=-1.0)
    with pytest.raises(ValueError, match="does not exist"):
        Codetect(config.load(CodetectSettings, virtual=str(tmp_path / "none.json5")))


@pytest.mark.integration
def test_relay_run_codetect_over_a_router(router, make_bus, children, tmp_path):
    log = tmp_path / "codetect.log"
    proc = children.relay("run", "codetect", "--connect", router.endpoint, "--log", str(log),
                          "--id", "cd1")
    sub = make_bus()
    got: list[CoDetection] = []
    changed = Signal()
    sub.subscribe(K.codetect("*", "*"),
                  lambda k, p: (got.append(decode(p, CoDetection)), changed.update()))
    pub = make_bus()
    assert pub.wait_for_subscribers(K.detection("7"), 30), children.output(proc, 1)
    for i in range(5):
        pub.publish(K.detection("8"), encode(det("8", 1000 + 100 * i, (10.0 + i, 5.0), i)),
                    latest_only=False)
        pub.publish(K.detection("7"), encode(det("7", 1010 + 100 * i, (20.0 + i, 6.0), i)),
                    latest_only=False)
    assert changed.wait(lambda: len(got) == 5, timeout=20)
    assert [(p.cam_a, p.seq_a, p.seq_b) for p in got] == [("7", i, i) for i in range(5)]
    def published():  # counted just after each publication: ask until all five show
        replies = pub.query(K.stats("codetect", "cd1"), timeout_s=2.0)
        stats = json.loads(replies[0][1]) if replies else {"keys": {}}
        return sum(c["published"] for c in stats["keys"].values()) >= 5

    assert eventually(published, timeout=20)
    proc.terminate()
    assert proc.wait(30) == 0
    assert read_records(log) == got
