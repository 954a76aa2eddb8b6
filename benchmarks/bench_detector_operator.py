"""The detector operator's cost per frame against bare inference, measured in one run.

Usage::

    .venv/bin/python benchmarks/bench_detector_operator.py [--model PATH] [--frames 200]

Frames are camera 7 of the default scenario, rendered by the simulator and JPEG-encoded at
the scenario's quality (what a camera edge sends). The model is ``--model`` (an installed
checkpoint) or an untrained one biased to see the robot in every frame, so that every stage
(position net, refiner, orientation) runs. One torch thread.

Rows (CPU time of this process per frame, mean, all threads: on a shared machine the wall
time mostly measures the other processes; the median wall time is printed beside it; ratios
against the first row, all rows measured interleaved frame by frame in one run):

* ``detect, model as trained``: ``Detector.detect`` on the decoded frame with
  ``optimize=False``: the training model's layers as they are (bare inference, the baseline);
* ``detect``: the same with the detector's inference copy of the model (batch norms folded,
  channels-last; what the operator runs);
* ``decode + detect``: JPEG decoding and inference;
* ``operator (in-process)``: the operator's frame handler through
  :class:`relay.fakebus.OperatorHarness` (message decoding, checkpoint check, JPEG
  decoding, inference, Detection);
* ``operator over Zenoh``: a frame published on a loopback router to a running detector
  operator until its Detection arrives back, one frame at a time (transport both ways).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.sim.scenario import SCENARIO_DIR, load_scenario
from edge.sim.world import World
from operators.detector import DetectorOperator, DetectorOperatorSettings
from relay import config
from relay import messages as m
from relay.bus import ZenohBus, ZenohOptions, free_loopback_endpoint
from relay.detector.model import (
    Detector,
    DetectorConfig,
    DetectorModel,
    load_checkpoint,
    save_checkpoint,
)
from relay.fakebus import OperatorHarness
from relay.keys import Keys
from relay.runtime import Runner

CAM = "7"
K = Keys()


def frames(n: int) -> list[m.Frame]:
    world = World(load_scenario(SCENARIO_DIR / "default.json5"))
    q = world.scenario.sensor.jpeg_quality
    pts = world.viewable_positions(CAM)
    rng = np.random.default_rng(0)
    out = []
    for seq in range(n):
        x, y = pts[rng.integers(len(pts))]
        world.place_robot(float(x), float(y), float(rng.uniform(-3.14, 3.14)))
        world.step(0.1)
        img = world.render(CAM)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
        assert ok
        out.append(m.Frame(CAM, seq, world.time_ns, img.shape[1], img.shape[0], buf.tobytes()))
    return out


class ZenohHop:
    """A detector operator behind a loopback router; ``hop`` sends one frame and waits for
    its Detection."""

    def __init__(self, model_dir: Path) -> None:
        import zenoh

        endpoint = free_loopback_endpoint()
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.router = zenoh.open(conf)

        def bus() -> ZenohBus:
            return ZenohBus.open(ZenohOptions(mode="client", connect=(endpoint,),
                                              multicast_scouting=False), "bench")

        settings = config.load(DetectorOperatorSettings, model_dir=str(model_dir))
        self.runner = Runner(DetectorOperator(settings), bus(), keys=K, ident="bench",
                             install_signals=False)
        self.thread = threading.Thread(target=self.runner.run, daemon=True)
        self.thread.start()
        self.client = bus()
        self.arrived = threading.Event()
        self.client.subscribe(K.detection(CAM), lambda _k, _p: self.arrived.set())
        self.runner.started.wait(10)
        self.client.wait_for_subscribers(K.frame(CAM), 10)

    def hop(self, payload: bytes) -> None:
        self.arrived.clear()
        self.client.publish(K.frame(CAM), payload, latest_only=False)
        if not self.arrived.wait(30):
            raise RuntimeError("no detection came back")

    def close(self) -> None:
        self.runner.request_stop()
        self.thread.join(10)
        self.client.close()
        self.router.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, help="an installed checkpoint of camera 7")
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    items = frames(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = Path(tmp)
        if args.model:
            (model_dir / f"{CAM}.pt").write_bytes(args.model.read_bytes())
        else:
            torch.manual_seed(0)
            model = DetectorModel(DetectorConfig())
            with torch.no_grad():  # see the robot everywhere: every stage runs
                model.position.head.bias[0] = 6.0
                model.refiner.fc[-1].bias[6] = 6.0
            save_checkpoint(model_dir / f"{CAM}.pt", model, model.cfg, CAM, {}, {})
        ck = load_checkpoint(model_dir / f"{CAM}.pt")
        det = Detector(ck.model, ck.camera_id, ck.version)
        plain = Detector(ck.model, ck.camera_id, ck.version, optimize=False)
        harness = OperatorHarness(DetectorOperator(config.load(
            DetectorOperatorSettings, model_dir=str(model_dir))))
        remote = ZenohHop(model_dir)
        payloads = [m.encode(f) for f in items]

        def decode(f: m.Frame) -> np.ndarray:
            return cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)

        decoded = [decode(f) for f in items]
        ways = {
            "detect, model as trained": lambda i: plain.detect(decoded[i]),
            "detect": lambda i: det.detect(decoded[i]),
            "decode + detect": lambda i: det.detect(decode(items[i])),
            "operator (in-process)": lambda i: harness.send(K.frame(CAM), items[i]),
            "operator over Zenoh": lambda i: remote.hop(payloads[i]),
        }
        wall: dict[str, list[float]] = {name: [] for name in ways}
        cpu: dict[str, list[float]] = {name: [] for name in ways}
        try:
            for fn in ways.values():  # warm-up (and the operators load the checkpoint)
                fn(0)
            # Interleaved, frame by frame, so that the load of a shared machine falls on
            # every row alike.
            for i in range(len(items)):
                for name, fn in ways.items():
                    t0, c0 = time.perf_counter(), time.process_time()
                    fn(i)
                    cpu[name].append(time.process_time() - c0)
                    wall[name].append(time.perf_counter() - t0)
        finally:
            remote.close()
        rows = [(name, 1e3 * statistics.mean(cpu[name]), 1e3 * statistics.median(wall[name]))
                for name in ways]
        seen = sum(d.seen for _, d in harness.outputs)
    base_cpu, base_wall = rows[0][1], rows[0][2]
    size = statistics.median(len(f.jpeg) for f in items) / 1024
    print(f"camera {CAM}, {len(items)} frames {items[0].width}x{items[0].height}, JPEG median "
          f"{size:.0f} KiB, model {'--model' if args.model else 'untrained (sees all)'}, "
          f"{seen}/{len(harness.outputs)} seen; one torch thread")
    print(f"  {'':<26} {'CPU ms/frame':>12} {'ratio':>6}   {'wall ms (median)':>16} {'ratio':>6}")
    for name, c, w in rows:
        print(f"  {name:<26} {c:12.2f} {c / base_cpu:6.2f}   {w:16.2f} {w / base_wall:6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
