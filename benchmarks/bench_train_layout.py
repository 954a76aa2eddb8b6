"""Training step time of the detector's networks in torch's default layout (NCHW) and
channels-last, the layout ``relay.detector.train`` trains in.

Usage::

    .venv/bin/python benchmarks/bench_train_layout.py [--threads 1] [--steps 40]

Per network: ms per AdamW step (forward, backward, update) on one batch of random input of
the size training uses, after warm-up steps, both layouts in the same run, and the ratio
channels-last / NCHW (below 1: channels-last is faster). ``orient_64px`` is the orientation
estimator on 64 px crops (before ``DetectorConfig.orient_crop``): its channels-last time
against the ``orientation`` row's is what the 48 px crop saves a step.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relay.detector.model import REFINE_OUT, CropNet, DetectorConfig, PositionNet
from relay.detector.train import TrainSettings


def step_ms(make: Callable[[], torch.nn.Module], shape: tuple[int, ...], channels_last: bool,
            steps: int, warmup: int = 8) -> float:
    torch.manual_seed(0)
    net = make()
    x = torch.randn(*shape)
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), 1e-3)
    for i in range(warmup + steps):
        if i == warmup:
            t0 = time.perf_counter()
        loss = net(x).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return (time.perf_counter() - t0) / steps * 1000


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=40)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg, s = DetectorConfig(), TrainSettings()
    nets = {
        "position": (lambda: PositionNet(cfg), (s.batch, 3, s.patch, s.patch)),
        "refiner": (lambda: CropNet(cfg, REFINE_OUT), (s.batch, 3, cfg.crop, cfg.crop)),
        "orientation": (lambda: CropNet(cfg, 2 * cfg.n_bins, cfg.orientation_side),
                        (s.batch, 3, cfg.orientation_side, cfg.orientation_side)),
        # The orientation estimator on the refiner's 64 px crops, as before orient_crop.
        "orient_64px": (lambda: CropNet(cfg, 2 * cfg.n_bins, cfg.crop),
                        (s.batch, 3, cfg.crop, cfg.crop)),
    }
    print(f"torch {torch.__version__}, {a.threads} thread(s), batch {s.batch}")
    print(f"{'network':>12} {'nchw_ms':>8} {'cl_ms':>8} {'ratio':>6}")
    for name, (make, shape) in nets.items():
        base = step_ms(make, shape, False, a.steps)
        cl = step_ms(make, shape, True, a.steps)
        print(f"{name:>12} {base:8.1f} {cl:8.1f} {cl / base:6.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
