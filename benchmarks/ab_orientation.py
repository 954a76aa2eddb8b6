"""A/B of orientation training settings on the same install data and the same test frames.

Usage (after ``eval_detector.py --cameras 5 8 --out DIR`` has installed the cameras)::

    .venv/bin/python benchmarks/ab_orientation.py --out DIR --cameras 5 8 \\
        --b orient_squash=0.35 orient_blur=2.0

Per camera: the orientation estimator of DIR/cam_<C>.pt is trained again from scratch on
that install's walk, then on walk and spins (DIR/cam_<C>/; the install's two stages),
once with the default TrainSettings (A) and once with the overrides (B), same seed and
CPU budget, position networks untouched; both are scored by eval_detector's evaluation
on the same held-out trajectories (per-frame heading h_, tracked t_; val: the training's
best held-out score, median + 0.2 p95 deg on walk runs; steps: training steps done).
With the default TrainSettings the CPU-time budget (``max_seconds``) binds, and training
is then not bit-reproducible; ``--base NAME=VALUE ...`` changes both variants, and
``--base orientation_steps=1000 max_seconds=600`` trains as ``relay demo`` does, bounded by
steps, which at the install's seed reproduces its estimator exactly (on one thread, as the
demo's two-at-a-time installs on two cores). Even so a difference of a degree or two is
noise: rerun with another --seed to see its size, the seed alone moves a camera's heading
p95 by several degrees. ``--only-b`` trains variant B alone when A is already measured.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from eval_detector import evaluate

from edge.sim.scenario import SCENARIO_DIR, load_scenario
from edge.sim.world import World
from relay.detector.model import Detector, load_checkpoint
from relay.detector.train import TrainSettings, orient_data, train_orientation_stages


def overrides(items: list[str]) -> dict[str, float]:
    """NAME=VALUE items as TrainSettings overrides, each of its field's type."""
    names = {f.name for f in dataclasses.fields(TrainSettings)}
    defaults = TrainSettings()
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            raise SystemExit(f"expected NAME=VALUE with a TrainSettings name, got {item!r}")
        out[key] = type(getattr(defaults, key))(float(value))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="eval_detector's --out dir")
    ap.add_argument("--cameras", nargs="+", required=True)
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--b", nargs="+", required=True, metavar="NAME=VALUE",
                    help="TrainSettings overrides of variant B")
    ap.add_argument("--base", nargs="+", default=[], metavar="NAME=VALUE",
                    help="TrainSettings overrides of both variants (e.g. the demo's budget: "
                         "orientation_steps=1000 max_seconds=600)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (both variants)")
    ap.add_argument("--eval-seeds", type=int, nargs="+", default=[7, 11])
    ap.add_argument("--n-eval", type=int, default=400)
    ap.add_argument("--only-b", action="store_true",
                    help="train and score variant B alone (A already measured, same seeds)")
    a = ap.parse_args(argv)
    path = Path(a.scenario)
    sc = load_scenario(path if path.exists() else SCENARIO_DIR / f"{a.scenario}.json5")
    base = dataclasses.replace(TrainSettings(seed=a.seed), **overrides(a.base))
    variants = {"A": base, "B": dataclasses.replace(base, **overrides(a.b))}
    if a.only_b:
        del variants["A"]
    print(f"B: {a.b}")
    print(f"{'cam':>4} {'var':>3} {'seed':>4} {'h_med':>6} {'h_p95':>6} {'t_med':>6} "
          f"{'t_p95':>6} {'val':>6} {'steps':>5}")
    for cam in a.cameras:
        ck = load_checkpoint(a.out / f"cam_{cam}.pt")
        data = orient_data(a.out / f"cam_{cam}", base.val_fraction,
                           ck.model.background_image())
        for name, settings in variants.items():
            model = copy.deepcopy(ck.model)
            torch.manual_seed(a.seed)  # a fresh estimator, the same for both variants
            model.orientation = type(model.orientation)(model.cfg, 2 * model.cfg.n_bins)
            torch.set_num_threads(1)
            m = train_orientation_stages(model, a.out / f"cam_{cam}", data, settings,
                                         cb=lambda *_: None)
            det = Detector(model.eval(), cam)
            for seed in a.eval_seeds:
                r = evaluate(det, World(sc, seed=sc.seed + 1000), cam, a.n_eval, 0, seed)
                print(f"{cam:>4} {name:>3} {seed:4d} {r['h_med']:6.1f} {r['h_p95']:6.1f} "
                      f"{r['t_med']:6.1f} {r['t_p95']:6.1f} "
                      f"{m['orientation_best_val_score']:6.1f} "
                      f"{m['orientation_steps']:5d}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
