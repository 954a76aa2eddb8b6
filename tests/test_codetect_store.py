"""The co-detection log survives a kill at any moment: complete records kept, torn tail cut."""

import signal
import subprocess
import sys
import textwrap

import pytest
from support import REPO

from relay.codetect_store import MAGIC, CodetectStore, StoreError, read_records
from relay.messages import CoDetection


def record(i: int) -> CoDetection:
    return CoDetection(stamp_ns=1_000_000 * i, cam_a="7", cam_b="8", seq_a=i, seq_b=i + 1,
                       pixel_a=(float(i % 640), 10.5), pixel_b=(20.25, float(i % 480)),
                       score=0.9, skew_ns=i % 7)


def test_records_round_trip_and_survive_reopening(tmp_path):
    path = tmp_path / "log" / "codetect.log"
    with CodetectStore.open(path) as store:
        assert store.recovered == []
        for i in range(50):
            store.append(record(i))
    assert read_records(path) == [record(i) for i in range(50)]
    with CodetectStore.open(path) as store:
        assert store.recovered == [record(i) for i in range(50)] and store.dropped_bytes == 0
        store.append(record(50))
    assert read_records(path)[-1] == record(50)


@pytest.mark.parametrize("cut", [1, 4, 8, 9, 20])
def test_a_torn_tail_is_truncated_on_open_and_appending_continues(tmp_path, cut):
    path = tmp_path / "codetect.log"
    with CodetectStore.open(path) as store:
        for i in range(10):
            store.append(record(i))
    data = path.read_bytes()
    with CodetectStore.open(path) as store:
        store.append(record(10))
    full = path.read_bytes()
    path.write_bytes(full[:len(data) + cut])  # record 10 torn after `cut` bytes
    assert read_records(path) == [record(i) for i in range(10)]  # readers change nothing
    assert len(path.read_bytes()) == len(data) + cut
    with CodetectStore.open(path) as store:
        assert store.recovered == [record(i) for i in range(10)]
        assert store.dropped_bytes == cut
        store.append(record(11))
    assert read_records(path) == [*(record(i) for i in range(10)), record(11)]


def test_a_corrupt_record_ends_the_log_there(tmp_path):
    path = tmp_path / "codetect.log"
    with CodetectStore.open(path) as store:
        for i in range(5):
            store.append(record(i))
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF  # flip bits in the last record's payload: its checksum fails
    path.write_bytes(bytes(data))
    assert read_records(path) == [record(i) for i in range(4)]


def test_not_a_log_is_refused_and_a_torn_magic_is_restarted(tmp_path):
    other = tmp_path / "other.bin"
    other.write_bytes(b"hello world, not a log")
    with pytest.raises(StoreError, match="not a co-detection log"):
        CodetectStore.open(other)
    with pytest.raises(StoreError, match="not a co-detection log"):
        read_records(other)
    torn = tmp_path / "torn.log"
    torn.write_bytes(MAGIC[:3])
    with CodetectStore.open(torn) as store:
        store.append(record(1))
    assert read_records(torn) == [record(1)]
    assert read_records(tmp_path / "absent.log") == []


WRITER = textwrap.dedent("""
    import sys
    from relay.codetect_store import CodetectStore
    from relay.messages import CoDetection
    store = CodetectStore.open(sys.argv[1])
    i = 0
    while True:
        store.append(CoDetection(stamp_ns=1_000_000 * i, cam_a="7", cam_b="8", seq_a=i,
                                 seq_b=i + 1, pixel_a=(float(i % 640), 10.5),
                                 pixel_b=(20.25, float(i % 480)), score=0.9, skew_ns=i % 7))
        i += 1
        if i % 500 == 0:
            print(i, flush=True)
""")


def test_sigkill_mid_append_keeps_every_complete_record(tmp_path):
    path = tmp_path / "codetect.log"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, text=True)
    try:
        reported = 0
        assert proc.stdout is not None
        for line in proc.stdout:  # wait until it has appended a few thousand, still going
            reported = int(line)
            if reported >= 3000:
                break
        proc.send_signal(signal.SIGKILL)  # mid-loop: no close, no flush, no fsync
        assert proc.wait(10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if proc.stdout:
            proc.stdout.close()
    assert reported >= 3000
    survivors = read_records(path)
    assert len(survivors) >= reported
    assert survivors == [record(i) for i in range(len(survivors))]
    with CodetectStore.open(path) as store:  # the writer's recovery agrees with the reader
        assert store.recovered == survivors
        store.append(record(len(survivors)))
    assert len(read_records(path)) == len(survivors) + 1
