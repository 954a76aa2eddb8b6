"""`relay experiment` end to end on the learned system, over a real router, in fast mode.

The scenario is the living room of ``two_rooms`` on its own with its two overlapping
cameras (A, B), so that the whole pipeline fits a test: learned detectors, learned masks,
a graph learned from random walks over the bus, then the protocol A -> B -> A with the
planner and the controllers.

Training detectors is the slow part (minutes on a loaded machine, even with the tiny
settings below), so the install is made once per session by the ``installed`` fixture
(``relay install all``, the same installer `relay experiment` calls) and the test then runs
`relay experiment` on it: the install is reused (cached), masks and graph are made by the
experiment itself. ``RELAY_E2E_DIR`` names a directory to keep that install between
sessions.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

import pytest
from support import run_relay

pytestmark = pytest.mark.integration

SCENARIO = """\
// The living room of two_rooms alone, with its two overlapping cameras (A, B).
{
  name: "living_room",
  seed: 11,
  ceiling_height: 2.5,
  lighting: { direction: [-0.4, 0.3, 1.0], ambient: 0.55, flicker_std: 0.015 },
  sensor: { noise_std: 3.0, jpeg_quality: 75 },
  rooms: [
    { id: "living", polygon: [[0, 0], [6, 0], [6, 4.5], [0, 4.5]],
      floor: { color: [168, 122, 80], texture: "planks", scale: 0.15, brightness: 1.1 },
      wall: { color: [232, 226, 206], texture: "plain" } },
  ],
  walls: [
    { from: [0, 0], to: [6, 0] }, { from: [6, 0], to: [6, 4.5] },
    { from: [6, 4.5], to: [0, 4.5] }, { from: [0, 4.5], to: [0, 0] },
  ],
  furniture: [
    { id: "sofa", center: [1.0, 3.2], size: [0.9, 2.0], height: 0.8, color: [70, 90, 120] },
    { id: "tv_unit", center: [3.0, 0.3], size: [1.8, 0.45], height: 0.55, color: [40, 40, 40] },
  ],
  cameras: [
    { id: "A", position: [0.25, 0.25], height: 2.3, yaw_deg: 35, pitch_deg: 38, fov_deg: 80,
      prompt: [320, 380] },
    { id: "B", position: [5.75, 4.25], height: 2.4, yaw_deg: 210, pitch_deg: 45, roll_deg: 3,
      fov_deg: 75, prompt: [320, 380] },
  ],
  robot: { start: { x: 3.5, y: 1.8, theta_deg: 0 } },
}
"""
# Training is bounded by steps, not by its CPU-time budget (set far above what the steps
# take), so the install is the same on a fast and a slow machine.
TINY = ["--collect", "n_spins=3", "--collect", "n_negatives=40", "--collect",
        "walk_frames=800", "--train", "max_seconds=600", "--train", "max_steps=250"]


@pytest.fixture(scope="session")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    root = Path(os.environ.get("RELAY_E2E_DIR") or tmp_path_factory.mktemp("e2e"))
    root.mkdir(parents=True, exist_ok=True)
    scenario = root / "living_room.json5"
    if not scenario.exists() or scenario.read_text() != SCENARIO:
        scenario.write_text(SCENARIO)
    work = root / "work"
    done = run_relay("install", "all", "--scenario", str(scenario), "--dir", str(work), *TINY,
                     timeout=1500)
    assert done.returncode == 0, done.stderr[-2000:]
    return scenario, work


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_experiment_end_to_end_on_the_learned_system(installed, tmp_path):
    scenario, work = installed
    out_csv, out_json = tmp_path / "exp.csv", tmp_path / "exp.json"
    done = run_relay("experiment", "--scenario", str(scenario), "--dir", str(work),
                     "--cycle", "A", "B", "--cycles", "1", "--seed", "0", "--walk-frames",
                     "150", "--graph-wall-s", "300", "--traversal-wall-s", "240",
                     "--csv", str(out_csv), "--json", str(out_json), *TINY, timeout=600)
    assert done.returncode == 0, (done.stdout[-3000:], done.stderr[-3000:])
    # The install was reused; masks and the graph were made from the learned system.
    assert "complete, reused" in done.stdout
    assert {p.name for p in (work / "masks").glob("*.png")} == {"A.png", "B.png"}
    graph = json.loads((work / "graph" / "graph.json").read_text())
    assert {(e["src"], e["dst"]) for e in graph["edges"]} >= {("A", "B"), ("B", "A")}
    # The table and the records: both traversals ran over the bus and were scored.
    assert "A->B" in done.stdout and "Human" in done.stdout and "autonomy by time" in done.stdout
    rows = list(csv.DictReader(io.StringIO(out_csv.read_text())))
    assert [(r["src"], r["dst"]) for r in rows] == [("A", "B"), ("B", "A")]
    body = json.loads(out_json.read_text())
    assert body["legs"] == ["A->B", "B->A"] and body["runs"] == 1
    for rec in body["records"]:
        assert rec["state"] in ("succeeded", "failed", "aborted")
        assert rec["traversal_s"] >= 0 and rec["premove_s"] >= 0
        # The scorer's truth: the robot's true path, against the human's shortest one. A
        # success may be shorter: the robot stops up to 5 px short of the target (about
        # 5 cm here), and the human's path keeps its clearance around the furniture (a
        # 0.54 m leg: the robot's 0.46 m, stopped 3.2 px short, was correct).
        assert rec["human_path_m"] > 0 and len(rec["path"]) >= 2
        assert rec["path_m"] >= math.dist(rec["path"][0], rec["path"][-1]) - 1e-9
        assert rec["path_m"] >= 0.8 * rec["human_path_m"] or rec["state"] != "succeeded"
    assert body["summary"]["successes"] >= 1, body["summary"]
    assert all(h > 0 for h in body["human_s"])
    # Every process the experiment started has exited.
    pids = json.loads((work / "logs" / "pids.json").read_text())
    assert set(pids) >= {"router", "graph", "sim", "controller", "planner"}
    assert any(name.startswith("detector") for name in pids)  # one, or a shard per core
    assert not [name for name, pid in pids.items() if alive(pid)]
