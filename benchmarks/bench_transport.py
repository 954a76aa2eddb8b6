"""Transport benchmark: a 60 KB frame through one operator hop vs a bare Zenoh pub/sub pair.

Both paths go through one `relay router` process on loopback, measured in the same run:

* bare:  publisher (this process) -> router -> subscriber (this process)
* hop:   publisher -> router -> operator process (decode Frame, handler, encode, publish)
         -> router -> subscriber

Latency mode publishes at a fixed rate well below saturation and reports p50/p99 of
(arrival - send) on this host's monotonic-synchronised wall clock; throughput mode publishes
back to back and reports delivered messages per second. Frames use the frame QoS
(best effort, drop under congestion), so throughput also reports the delivered fraction.

    .venv/bin/python benchmarks/bench_transport.py [--size 60000] [--count 1000] [--rate 200]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from relay import messages as m
from relay.bus import ZenohBus, ZenohOptions, free_loopback_endpoint
from relay.keys import Keys

K = Keys("bench")
SRC, DST, BARE = K.frame("src"), K.frame("dst"), K.frame("bare")


class Hop:
    """The operator under test: re-publishes every frame under another camera's key."""

    role = "bench-hop"

    def setup(self, ctx):
        ctx.subscribe(SRC, m.Frame, self.on_frame)

    def on_frame(self, key, frame):
        return DST, m.Frame("dst", frame.seq, frame.stamp_ns, frame.width, frame.height,
                            frame.jpeg)


def bus(endpoint: str) -> ZenohBus:
    return ZenohBus.open(ZenohOptions(mode="client", connect=(endpoint,),
                                      multicast_scouting=False), "bench")


class Receiver:
    def __init__(self, b: ZenohBus, key: str, expected: int) -> None:
        self.arrivals: dict[int, int] = {}
        self.expected = expected
        self.last_arrival = 0.0
        self.done = threading.Event()
        self.handle = b.subscribe(key, self.on_sample, direct=False)

    def on_sample(self, key: str, payload: bytes) -> None:
        frame = m.decode(payload, m.Frame)
        self.arrivals[frame.seq] = time.time_ns() - frame.stamp_ns
        self.last_arrival = time.perf_counter()
        if frame.seq == self.expected - 1:
            self.done.set()


def run_path(pub: ZenohBus, sub: ZenohBus, send_key: str, recv_key: str, payload: bytes,
             count: int, rate_hz: float | None) -> dict:
    rx = Receiver(sub, recv_key, count)
    assert pub.wait_for_subscribers(send_key, 10), f"nothing subscribes to {send_key}"
    period = 1.0 / rate_hz if rate_hz else 0.0
    start = time.perf_counter()
    for seq in range(count):
        if period:
            target = start + seq * period
            while (delay := target - time.perf_counter()) > 0:
                time.sleep(delay)
        frame = m.Frame("src", seq, time.time_ns(), 640, 480, payload)
        pub.publish(send_key, m.encode(frame), latest_only=True)
    rx.done.wait(10)
    rx.handle.undeclare()
    elapsed = max(rx.last_arrival - start, 1e-9)  # to the last arrival, not the wait
    lat_ms = np.array(list(rx.arrivals.values()), dtype=float) / 1e6
    return {
        "delivered": len(rx.arrivals), "sent": count,
        "msgs_per_s": round(len(rx.arrivals) / elapsed, 1),
        "p50_ms": round(float(np.percentile(lat_ms, 50)), 3) if lat_ms.size else None,
        "p99_ms": round(float(np.percentile(lat_ms, 99)), 3) if lat_ms.size else None,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=60_000, help="frame payload bytes")
    parser.add_argument("--count", type=int, default=1000, help="frames per measurement")
    parser.add_argument("--rate", type=float, default=200.0, help="latency-mode rate (Hz)")
    parser.add_argument("--burst", type=int, default=3000, help="frames per throughput run")
    parser.add_argument("--hop", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.hop:  # child mode: be the operator
        from relay.runtime import Runner

        return Runner(Hop(), bus(args.hop), keys=K, ident="hop").run()

    endpoint = free_loopback_endpoint()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    router = subprocess.Popen([sys.executable, "-m", "relay", "router", "--listen", endpoint,
                               "--prefix", "bench", "--log-level", "warning"],
                              stdout=subprocess.PIPE, text=True, env=env)
    hop = None
    try:
        assert router.stdout is not None and "listening" in router.stdout.readline()
        hop = subprocess.Popen([sys.executable, __file__, "--hop", endpoint], env=env)
        pub, sub = bus(endpoint), bus(endpoint)
        payload = os.urandom(args.size)
        run_path(pub, sub, SRC, DST, payload, 100, args.rate)  # warm-up: routes, caches
        results = {}
        for mode, rate, count in (("latency", args.rate, args.count),
                                  ("throughput", None, args.burst)):
            results[f"bare_{mode}"] = run_path(pub, sub, BARE, BARE, payload, count, rate)
            results[f"hop_{mode}"] = run_path(pub, sub, SRC, DST, payload, count, rate)
        pub.close()
        sub.close()
    finally:
        for proc in (hop, router):
            if proc and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.wait(10)
    frame_bytes = len(m.encode(m.Frame("src", 0, 0, 640, 480, payload)))
    print(f"frame: {args.size} B payload, {frame_bytes} B encoded; latency: {args.count} "
          f"frames at {args.rate:g} Hz; throughput: {args.burst} frames back to back")
    print(f"{'path':<8}{'mode':<12}{'delivered':>10}{'msgs/s':>10}{'p50 ms':>9}{'p99 ms':>9}")
    for name, r in results.items():
        path, mode = name.split("_")
        print(f"{path:<8}{mode:<12}{r['delivered']:>10}{r['msgs_per_s']:>10}"
              f"{r['p50_ms']:>9}{r['p99_ms']:>9}")
    bl, hl = results["bare_latency"], results["hop_latency"]
    bt, ht = results["bare_throughput"], results["hop_throughput"]
    print(f"hop/bare ratios: p50 latency {hl['p50_ms'] / bl['p50_ms']:.2f}x, p99 latency "
          f"{hl['p99_ms'] / bl['p99_ms']:.2f}x, "
          f"throughput {ht['msgs_per_s'] / bt['msgs_per_s']:.2f}x")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
