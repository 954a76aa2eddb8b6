"""Short training runs that must beat untrained models, and simulator data collection."""

from __future__ import annotations

import dataclasses
import io
import itertools
import math
import shutil
import sys
import threading
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from edge.sim.scenario import SCENARIO_DIR, load_scenario
from edge.sim.world import World
from relay.detector.collect import (
    MIN_LEG_FRAMES,
    ChunkError,
    CollectSettings,
    chunks,
    collect_negatives,
    collect_spins,
    collect_walk,
    label_area_per_place,
    load_kind,
    pack_jpegs,
    place_pixels,
    save_chunk,
    spin_locations,
    unpack_jpegs,
    walk_places,
)
from relay.detector.labels import headings_from_track, wrap_angle
from relay.detector.model import (
    DetectorConfig,
    DetectorModel,
    DetectorOutput,
    decode_heading,
    decode_position,
    downscale,
    to_tensor,
)
from relay.detector.train import (
    OrientData,
    TrainSettings,
    _orient_batch,
    _orient_context,
    background_image,
    orient_data,
    paste,
    pasted_frames,
    photometric,
    position_data,
    robot_cutout,
    size_by_row,
    train_orientation,
    train_position,
    train_refiner,
    train_with_spin_headings,
)

CAM = "7"
TINY = CollectSettings(n_spins=3, spin_turns=0.4, n_negatives=20, walk_frames=160,
                       chunk_frames=80)


@pytest.fixture(scope="module")
def world() -> World:
    torch.set_num_threads(1)
    return World(load_scenario(SCENARIO_DIR / "default.json5"))


@pytest.fixture(scope="module")
def spin_dir(world: World, tmp_path_factory) -> object:
    root = tmp_path_factory.mktemp("cam7")
    collect_spins(world, CAM, root, TINY)
    collect_negatives(world, CAM, root, TINY)
    return root


def test_spins_are_labelled_and_resumable(world: World, spin_dir) -> None:
    spins = load_kind(spin_dir, "spins")
    assert len(spins) == 3
    for ch in spins:
        n = len(ch["stamp_ns"])
        assert len(ch["jpeg_off"]) == n + 1 and ch["boxes"].shape == (n, 4)
        assert np.all(np.diff(ch["stamp_ns"]) > 0)
    assert len(load_kind(spin_dir, "negatives")[0]["stamp_ns"]) == 20
    paths = chunks(spin_dir, "spins")
    before = {p: p.read_bytes() for p in paths}
    paths[1].unlink()  # as if interrupted before the second spin was written
    out = collect_spins(world, CAM, spin_dir, TINY)
    assert out["spins_written"] == 1
    assert paths[0].read_bytes() == before[paths[0]]
    old = np.load(io.BytesIO(before[paths[1]]))["boxes"]
    np.testing.assert_allclose(np.load(paths[1])["boxes"], old, atol=1.0)  # same spin again


def _centre_errors(model: DetectorModel, data, idx) -> np.ndarray:
    """Argmax centre error (px), thresholds ignored, so an untrained model is scored too."""
    out = []
    with torch.no_grad():
        for i in idx:
            _, c, _ = decode_position(model.position(to_tensor(downscale(data.frames[i],
                                                                         model.cfg))[None]),
                                      model.cfg)
            out.append(np.linalg.norm(c - data.centers[i]))
    return np.array(out)


def test_short_position_training_beats_untrained(spin_dir) -> None:
    data = position_data(spin_dir, 0.2)
    val = np.nonzero(data.val & np.isfinite(data.centers[:, 0]))[0]
    assert len(val) >= 9
    torch.manual_seed(0)
    model = DetectorModel(DetectorConfig()).eval()
    before = np.median(_centre_errors(model, data, val))
    s = TrainSettings(max_steps=150, batch=16, eval_every=50, patience=10, max_seconds=40)
    metrics = train_position(model, data, s, cb=lambda *_: None)
    after = np.median(_centre_errors(model.eval(), data, val))
    assert metrics["position_steps"] >= 50
    assert after < 10.0 and after < 0.2 * before, (before, after)


def test_refiner_steps_set_the_refiners_budget_alone(spin_dir) -> None:
    """refiner_steps budgets the refiner whatever max_steps says (0: max_steps); it is a
    position-step setting (the refiner is trained in that step), and a negative value is
    refused."""
    from relay.install import InstallError, check_settings, position_settings

    data = position_data(spin_dir, 0.2)
    calls: list[tuple[int, int]] = []
    s = TrainSettings(max_steps=2, refiner_steps=3, batch=4, eval_every=1, patience=10,
                      max_seconds=40)
    torch.manual_seed(0)
    model = DetectorModel(DetectorConfig())
    model.set_background(background_image(spin_dir))
    out = train_refiner(model, data, s, cb=lambda _n, step, total, _i: calls.append(
        (step, total)))
    assert out["refiner_steps"] == 3
    assert calls and all(total == 3 for _, total in calls)
    out = train_refiner(model, data, dataclasses.replace(s, refiner_steps=0),
                        cb=lambda *_: None)
    assert out["refiner_steps"] == 2
    assert position_settings(s) != position_settings(dataclasses.replace(s, refiner_steps=0))
    with pytest.raises(InstallError, match="refiner_steps"):
        check_settings(CollectSettings(), dataclasses.replace(s, refiner_steps=-1))


def test_weight_average_is_what_the_loop_evaluates_and_keeps() -> None:
    """With ``ema`` the loop evaluates and keeps the moving average of the weights (with its
    warm-up), not the last trained weights, and trains on from the trained ones; orient_ema
    is an orientation-only setting, refused outside [0, 1)."""
    from relay.detector.train import _Loop
    from relay.install import InstallError, check_settings, position_settings

    torch.manual_seed(0)
    net = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        net.weight.fill_(0.0)
    s = TrainSettings(max_steps=4, eval_every=2, patience=10, lr=0.1, warmup_steps=1,
                      max_seconds=40)
    seen: list[float] = []
    trained: list[float] = []

    def loss_fn(_batch: None) -> torch.Tensor:  # the loss pulls the weight up, step by step
        trained.append(float(net.weight.detach()))
        return -net.weight.sum()

    def eval_fn() -> dict[str, float]:
        seen.append(float(net.weight.detach()))
        return {"score": -seen[-1]}  # the larger the weight, the better

    _Loop("t", net.parameters(), s, lambda *_: None, ema=0.5).run(
        net, lambda _step: None, loss_fn, eval_fn, "score")
    # loss_fn reads the weight before each step: trained[k] is the weight after k steps.
    # The average starts at the initial weight 0; decays 1/10, 2/11 (warm-up) after steps
    # 1 and 2, when the first evaluation sees it.
    d1, d2 = 1 / 10, 2 / 11
    assert seen[0] == pytest.approx(d2 * (d1 * 0.0 + (1 - d1) * trained[1])
                                    + (1 - d2) * trained[2], rel=1e-5)
    assert len(seen) == 2 and seen[0] < trained[2]  # the average lags the weights
    assert float(net.weight.detach()) == pytest.approx(seen[-1])  # the best evaluated
    t = TrainSettings()
    assert position_settings(t) == position_settings(dataclasses.replace(t, orient_ema=0.0))
    for bad in (1.0, -0.1, math.nan):
        with pytest.raises(InstallError, match="orient_ema"):
            check_settings(CollectSettings(), dataclasses.replace(t, orient_ema=bad))


def _synthetic_orient(n: int, rng: np.random.Generator) -> OrientData:
    """Grey frames with a white disc and an orange arrow pointing along the heading."""
    frames, boxes, heading = [], [], []
    for _ in range(n):
        f = np.full((128, 160, 3), 90, np.uint8)
        cu, cv_ = rng.uniform(40, 120), rng.uniform(40, 90)
        a = rng.uniform(-math.pi, math.pi)
        cv2.circle(f, (round(cu), round(cv_)), 14, (235, 235, 235), -1)
        d = np.array([math.cos(a), math.sin(a)])
        p = np.array([cu, cv_])
        tri = np.array([p + 11 * d, p - 7 * d + 7 * d[::-1] * (1, -1),
                        p - 7 * d - 7 * d[::-1] * (1, -1)])
        cv2.fillConvexPoly(f, np.round(tri).astype(np.int32), (30, 70, 230))
        frames.append(f)
        boxes.append((cu - 15, cv_ - 15, cu + 15, cv_ + 15))
        heading.append(a)
    val = np.zeros(n, bool)
    val[int(0.8 * n):] = True
    return OrientData(frames, np.array(boxes), np.array(heading), val)


def test_short_orientation_training_beats_untrained() -> None:
    torch.set_num_threads(1)
    data = _synthetic_orient(300, np.random.default_rng(0))
    cfg = DetectorConfig()
    torch.manual_seed(0)
    model = DetectorModel(cfg).eval()
    vx, va = _orient_batch(data, np.nonzero(data.val)[0], cfg, np.random.default_rng(1), False)

    def err() -> float:
        with torch.no_grad():
            p = decode_heading(model.orientation(vx), cfg.n_bins).double().numpy()
        return float(np.median(np.degrees(np.abs(wrap_angle(p - va.numpy())))))

    before = err()
    s = TrainSettings(max_steps=200, batch=32, eval_every=50, patience=10, max_seconds=40)
    out = train_orientation(model, data, s, cb=lambda *_: None)
    model.eval()
    after = err()
    assert after < 15.0 and after < 0.3 * before, (before, after)
    assert out["orientation_attempts"] == 1  # it learned: no second run


def test_orientation_run_that_did_not_learn_is_restarted_and_installs_repeat() -> None:
    """Three steps cannot learn headings: the run is started again from other weights (three
    runs in all). The weights depend on the settings' seed only, not on what the process
    drew before (two installs of the same data give the same estimator)."""
    torch.set_num_threads(1)
    data = _synthetic_orient(60, np.random.default_rng(0))
    s = TrainSettings(max_steps=3, batch=8, eval_every=1, patience=10, max_seconds=40)
    states = []
    for k in range(2):
        torch.manual_seed(100 + k)  # a different state of the global generator each time
        model = DetectorModel(DetectorConfig())
        out = train_orientation(model, data, s, cb=lambda *_: None)
        assert out["orientation_attempts"] == 3
        states.append(model.orientation.state_dict())
    for name, v in states[0].items():
        assert torch.equal(v, states[1][name]), name


def test_orientation_steps_set_the_estimators_budget_alone() -> None:
    """orientation_steps budgets the orientation runs (the spin stage takes half of it)
    whatever max_steps says; the position step's recorded settings leave it out, so
    changing it retrains the estimator only."""
    from relay.install import InstallError, check_settings, position_settings

    torch.set_num_threads(1)
    data = _synthetic_orient(60, np.random.default_rng(0))
    s = TrainSettings(max_steps=3, orientation_steps=5, batch=8, eval_every=1, patience=10,
                      max_seconds=40)
    torch.manual_seed(0)
    model = DetectorModel(DetectorConfig())
    out = train_orientation(model, data, s, cb=lambda *_: None, attempts=1)
    assert out["orientation_steps"] == 5
    # Trained channels-last, handed back in the layout inference and checkpoints expect.
    assert all(p.is_contiguous() for p in model.orientation.parameters())
    assert position_settings(s) == position_settings(dataclasses.replace(s, orientation_steps=0))
    assert position_settings(s) != position_settings(dataclasses.replace(s, max_steps=4))
    with pytest.raises(InstallError, match="orientation_steps"):
        check_settings(CollectSettings(), dataclasses.replace(s, orientation_steps=-1))
    for bad in (-0.1, math.nan, 5.0):
        with pytest.raises(InstallError, match="boundary_margin_widths"):
            check_settings(CollectSettings(boundary_margin_widths=bad), s)
    for field, bad in (("coverage_bias", 1.5), ("coverage_bias", math.nan),
                       ("coverage_by_direction", -1.0), ("coverage_by_direction", math.nan)):
        with pytest.raises(InstallError, match=field):
            check_settings(CollectSettings(**{field: bad}), s)


class _TruthDetector:
    """Test double for the walk: the scorer's truth as detections (tests only)."""

    def __init__(self, world: World):
        self.world = world

    def detect(self, frame: np.ndarray, with_heading: bool = True) -> DetectorOutput:
        t = self.world.truth(CAM)
        if not t.visible:
            return DetectorOutput(False)
        return DetectorOutput(True, t.bbox, t.center, None, 1.0)


def test_walk_stays_in_boundary_and_labels_heading(world: World, tmp_path) -> None:
    out = collect_walk(world, CAM, tmp_path, _TruthDetector(world), TINY)
    assert len(chunks(tmp_path, "walk")) == 2 and out["walk_resets"] == 0
    ch = load_kind(tmp_path, "walk")
    straight = np.concatenate([c["straight"] for c in ch])
    assert 0.3 < straight.mean() < 1.0  # it drove straight and it turned
    assert np.concatenate([c["seen"] for c in ch]).mean() > 0.9
    labelled = sum(np.isfinite(headings_from_track(c["det_center"], c["stamp_ns"],
                                                   c["straight"])).sum() for c in ch)
    assert labelled >= 20
    again = collect_walk(world, CAM, tmp_path, _TruthDetector(world), TINY)
    assert again["walk_new"] == 0  # resumable: the target is already on disk
    # Labels against the scorer's truth are in the summary (scoring only, never stored).
    assert out["walk_labels"] >= 20 and out["walk_label_err_median_deg"] < 2.0
    # A damaged chunk (as after a crash of something that wrote it) is found and redone;
    # the whole one is kept as it is, and the new chunk does not overwrite it.
    first, second = chunks(tmp_path, "walk")
    kept = second.read_bytes()
    first.write_bytes(first.read_bytes()[:1000])
    with pytest.raises(ChunkError, match=r"walk_000\.npz: unreadable chunk"):
        load_kind(tmp_path, "walk")
    log: list[str] = []
    redo = collect_walk(world, CAM, tmp_path, _TruthDetector(world), TINY, log=log.append)
    assert redo["walk_new"] == TINY.chunk_frames and any("walk_000" in m for m in log)
    assert second.read_bytes() == kept
    assert [p.name for p in chunks(tmp_path, "walk")] == ["walk_001.npz", "walk_002.npz"]
    assert sum(len(c["stamp_ns"]) for c in load_kind(tmp_path, "walk")) == TINY.walk_frames


class _RecordingDetector(_TruthDetector):
    """The truth detector that also keeps every frame it was given."""

    def __init__(self, world: World):
        super().__init__(world)
        self.frames: list[np.ndarray] = []

    def detect(self, frame: np.ndarray, with_heading: bool = True) -> DetectorOutput:
        self.frames.append(frame.copy())
        return super().detect(frame, with_heading)


def test_walk_stores_the_frames_its_detector_saw(world: World, tmp_path) -> None:
    """The walk's chunks hold the very JPEG frames the detector was shown, so its stored
    boxes and the pixels training reads them on are the same frame's."""
    det = _RecordingDetector(world)
    collect_walk(world, CAM, tmp_path, det, TINY)
    stored = [f for ch in load_kind(tmp_path, "walk") for f in unpack_jpegs(ch)]
    assert len(stored) == len(det.frames) == TINY.walk_frames
    assert all(np.array_equal(a, b) for a, b in zip(stored, det.frames, strict=True))
    assert any(not np.array_equal(a, b) for a, b in itertools.pairwise(stored))


def test_walk_legs_start_at_places_spread_over_the_view(world: World, tmp_path) -> None:
    """Two legs of 200 frames: the second starts where the installer sets the robot down
    (the second of two spread places), not where the first ended, and no straight run, so
    no heading label, spans the jump. A rerun after losing the second chunk walks that leg
    again from the same place."""
    s = dataclasses.replace(TINY, walk_starts=2, walk_frames=2 * MIN_LEG_FRAMES,
                            chunk_frames=MIN_LEG_FRAMES)
    out = collect_walk(world, CAM, tmp_path, _TruthDetector(world), s)
    assert out["walk_starts"] == 2
    places = walk_places(world, CAM, spin_locations(world, CAM, 2,
                                                    np.random.default_rng([s.seed, 14])))
    first, second = load_kind(tmp_path, "walk")
    start = np.array(world.pixel_of(CAM, *places[1], world.scenario.robot.base_height))
    assert math.dist(second["det_center"][0], start) < 15.0
    assert math.dist(second["det_center"][0], first["det_center"][-1]) > 30.0
    assert not second["straight"][:s.settle_frames].any()
    # A walk too short for two legs of MIN_LEG_FRAMES is one.
    short = collect_walk(world, CAM, tmp_path / "short", _TruthDetector(world),
                         dataclasses.replace(s, walk_frames=2 * MIN_LEG_FRAMES - 1))
    assert short["walk_starts"] == 1
    chunks(tmp_path, "walk")[1].unlink()
    collect_walk(world, CAM, tmp_path, _TruthDetector(world), s)
    redone = load_kind(tmp_path, "walk")[1]
    assert math.dist(redone["det_center"][0], start) < 15.0


class _GridWorld:
    """A view of a 10 x 4 grid of floor points (1 m apart), each seen at 10 px per metre
    with the robot (radius 0.2 m) 20 px tall everywhere, ``clear`` m clear of obstacles
    except where ``clearance`` says otherwise: what :func:`walk_places` reads of a world."""

    scenario = SimpleNamespace(robot=SimpleNamespace(base_height=0.0, mast_height=2.0,
                                                     radius=0.2))

    def __init__(self, clearance: dict[tuple[float, float], float] | None = None,
                 clear: float = 1.0) -> None:
        given = clearance or {}
        self.floor_map = SimpleNamespace(clearance_at=lambda x, y: np.array(
            [given.get((a, b), clear) for a, b in zip(x, y, strict=True)]))

    def viewable_positions(self, cam: str, margin_px: float) -> np.ndarray:
        return np.array([(x, y) for x in range(10) for y in range(4)], float)

    def pixel_of(self, cam: str, x: float, y: float, z: float, occluded_ok: bool = False):
        return 10.0 * x, 10.0 * y - 10.0 * z


def test_walk_legs_start_in_the_middle_of_their_spin_places_part_of_the_view() -> None:
    """Spins at the view's two far corners; each leg starts at the grid point nearest the
    centroid of the points nearer its spin than the other's (ties to the first): for
    (0, 0) those with 3x + y <= 15 (21 points, centroid (2.14, 1.43)), so (2, 1); for
    (9, 3) the other 19 (centroid (7.11, 1.58)), so (7, 2). A spin place with no point of
    its own (outside the view) is kept. A point is only taken where it is
    WALK_PLACE_CLEARANCE_M clear of obstacles beyond the robot's radius, if its part of the
    view has such a point; else among the part's clearest (within half that margin)."""
    corners = np.array([[0.0, 0.0], [9.0, 3.0]])
    got = walk_places(_GridWorld(), "c", corners)
    np.testing.assert_array_equal(got, [[2.0, 1.0], [7.0, 2.0]])
    got = walk_places(_GridWorld(), "c", np.vstack([corners, [[90.0, 90.0]]]))
    np.testing.assert_array_equal(got, [[2.0, 1.0], [7.0, 2.0], [90.0, 90.0]])
    # Not where the floor is tight for the robot (0.25 m < 0.2 + 0.1): the next nearest
    # the centroid, (2, 2)...
    got = walk_places(_GridWorld({(2.0, 1.0): 0.25}), "c", corners)
    np.testing.assert_array_equal(got, [[2.0, 2.0], [7.0, 2.0]])
    # ... unless the whole part is: then the nearest of its clearest points, those within
    # 0.05 m of the clearest ((1, 3) at 0.28 m and (3, 0) at 0.26 m; the rest 0.1 m):
    # (3, 0), 1.67 from the centroid against 1.94. In the other part all are alike.
    got = walk_places(_GridWorld({(1.0, 3.0): 0.28, (3.0, 0.0): 0.26}, clear=0.1), "c",
                      corners)
    np.testing.assert_array_equal(got, [[3.0, 0.0], [7.0, 2.0]])


def test_label_area_counts_straight_frames_by_the_nearest_place() -> None:
    """Each straight frame's box area counts for the place nearest its centre, distances in
    the robot's size at the place; turning and unseen frames count nowhere."""
    places = np.array([[100.0, 300.0], [300.0, 50.0]])
    size = np.array([40.0, 10.0])
    boxes = np.array([[90, 290, 110, 310],     # at place 0: 400 px^2
                      [215, 155, 225, 165],    # 184 px (4.6 sizes) from place 0, 136 px
                      #                          (13.6 sizes) from the small place 1: place 0
                      [295, 45, 305, 55],      # at place 1: 100 px^2
                      [95, 295, 105, 305],     # turning: not a label
                      [np.nan] * 4], float)    # not seen
    straight = np.array([True, True, True, False, True])
    area = label_area_per_place(boxes, straight, places, size)
    np.testing.assert_allclose(area, [400.0 + 100.0, 100.0])
    np.testing.assert_allclose(label_area_per_place(boxes[:0], straight[:0], places, size),
                               [0.0, 0.0])


def test_extra_walk_legs_go_where_the_labels_are_fewest(world: World, tmp_path) -> None:
    """Two spread legs, then an extra one from the place with the least labelled box area
    in the first two; a rerun that lost the extra leg's chunk walks it from the same place."""
    s = dataclasses.replace(TINY, walk_starts=2, walk_extra_legs=1,
                            walk_frames=3 * MIN_LEG_FRAMES, chunk_frames=MIN_LEG_FRAMES)
    out = collect_walk(world, CAM, tmp_path, _TruthDetector(world), s)
    places = walk_places(world, CAM, spin_locations(world, CAM, 2,
                                                    np.random.default_rng([s.seed, 14])))
    uv, size = place_pixels(world, CAM, places)
    first, second, extra = load_kind(tmp_path, "walk")
    area = label_area_per_place(np.concatenate([first["det_box"], second["det_box"]]),
                                np.concatenate([first["straight"], second["straight"]]),
                                uv, size)
    want = int(np.argmin(area))
    assert out["walk_legs"] == 3 and out["walk_leg_places"] == [0, 1, want]
    assert math.dist(extra["det_center"][0], uv[want]) < 15.0
    chunks(tmp_path, "walk")[2].unlink()
    again = collect_walk(world, CAM, tmp_path, _TruthDetector(world), s)
    assert again["walk_new"] == MIN_LEG_FRAMES and again["walk_leg_places"] == [0, 1, want]
    assert math.dist(load_kind(tmp_path, "walk")[2]["det_center"][0], uv[want]) < 15.0
    # No room for more legs of MIN_LEG_FRAMES: no extra leg.
    short = collect_walk(world, CAM, tmp_path / "short", _TruthDetector(world),
                         dataclasses.replace(s, walk_frames=3 * MIN_LEG_FRAMES - 1))
    assert short["walk_legs"] == 2


def test_interrupted_spins_are_detected_redone_and_the_rest_reused(world: World, spin_dir,
                                                                   tmp_path) -> None:
    root = tmp_path / "cam7"
    shutil.copytree(spin_dir, root)
    paths = chunks(root, "spins")
    before = {p: p.read_bytes() for p in paths}
    # A kill while writing the third chunk: what write_atomic leaves is a temp file; a
    # chunk truncated by other means (full disk, partial copy) is the worse case.
    (root / ".spins_002.npz.x1y2.tmp").write_bytes(before[paths[2]][:5000])
    paths[2].write_bytes(before[paths[2]][: len(before[paths[2]]) // 2])
    neg = chunks(root, "negatives")[0]
    neg.write_bytes(b"PK\x03\x04 not a zip")
    log: list[str] = []
    out = collect_spins(world, CAM, root, TINY, log=log.append)
    assert out["spins_written"] == 1
    assert collect_negatives(world, CAM, root, TINY, log=log.append)["negatives"] == 20
    assert len(log) == 3 and not list(root.glob(".*.tmp"))
    for p in paths[:2]:
        assert p.read_bytes() == before[p]  # reused untouched
    redone = load_kind(root, "spins")[2]
    old = np.load(io.BytesIO(before[paths[2]]))
    np.testing.assert_allclose(redone["boxes"], old["boxes"], atol=1.0)  # the same spin
    assert len(load_kind(root, "negatives")[0]["stamp_ns"]) == 20


def _dot_frames(n: int, rng: np.random.Generator) -> OrientData:
    """A white disc with an orange dot 9 px along the heading, for augmentation geometry."""
    frames, boxes, heading = [], [], []
    for _ in range(n):
        f = np.full((96, 96, 3), 90, np.uint8)
        a = rng.uniform(-math.pi, math.pi)
        cv2.circle(f, (48, 48), 14, (235, 235, 235), -1)
        cv2.circle(f, (round(48 + 9 * math.cos(a)), round(48 + 9 * math.sin(a))), 4,
                   (30, 70, 230), -1)
        frames.append(f)
        boxes.append((33.5, 33.5, 62.5, 62.5))
        heading.append(a)
    return OrientData(frames, np.array(boxes), np.array(heading), np.zeros(n, bool))


class _NoFrames(list):
    """Frames that must not be read below index ``start`` (their crops are cached)."""

    def __init__(self, frames: list[np.ndarray], start: int):
        super().__init__(frames)
        self.start = start

    def __getitem__(self, i):  # type: ignore[override]
        assert i >= self.start, f"frame {i} decoded again"
        return super().__getitem__(i)


@pytest.mark.parametrize("masked", [False, True])
def test_orientation_context_reuses_the_crops_made_for_the_same_first_frames(masked) -> None:
    """The spin stage's set starts with the walk's frames: their context crops are taken
    from the walk set's cache, only the new frames' are made, and the result is what
    making them all afresh gives (masked on the empty scene or not). Other crop settings,
    or other boxes under the cached crops, make them afresh."""
    walk = _dot_frames(10, np.random.default_rng(5))
    more = _dot_frames(6, np.random.default_rng(6))
    walk.background = np.full((96, 96, 3), 90, np.uint8) if masked else None
    cfg = DetectorConfig(orient_mask=masked)
    walk_ctx = _orient_context(walk, cfg)

    def both(frames, context, boxes=None):
        return OrientData(frames, np.r_[walk.boxes, more.boxes] if boxes is None else boxes,
                          np.r_[walk.heading, more.heading], np.zeros(16, bool),
                          walk.background, context=context)

    fresh = _orient_context(both(walk.frames + more.frames, None), cfg)
    cached = both(_NoFrames(walk.frames + more.frames, 10), walk.context)
    assert np.array_equal(_orient_context(cached, cfg), fresh)
    assert np.array_equal(fresh[:10], walk_ctx)
    other = dataclasses.replace(cfg, orient_margin=cfg.orient_margin * 1.3)
    with pytest.raises(AssertionError, match="decoded again"):
        _orient_context(both(_NoFrames(walk.frames + more.frames, 10), walk.context), other)
    moved = np.r_[walk.boxes + 1.0, more.boxes]
    with pytest.raises(AssertionError, match="decoded again"):
        _orient_context(both(_NoFrames(walk.frames + more.frames, 10), walk.context, moved),
                        cfg)


def test_photometric_noise_is_per_sample_repeatable_and_bounded() -> None:
    """Sensor noise from the bank: each sample's own (uncorrelated with the others'), of
    the drawn strength (at most 5 grey levels), and the same for the same seed."""
    x = np.full((24, 40, 40, 3), 128, np.uint8)
    y = photometric(x, np.random.default_rng(1))
    assert y.dtype == np.float32 and np.array_equal(y, photometric(x, np.random.default_rng(1)))
    assert not np.array_equal(y, photometric(x, np.random.default_rng(2)))
    resid = (y - y.mean(axis=(1, 2), keepdims=True)).reshape(24, -1)
    std = resid.std(1)
    assert std.max() < 5.05 and std.min() < 2.0 < std.max()
    corr = np.corrcoef(resid[std > 1.0])
    assert np.abs(corr[~np.eye(len(corr), dtype=bool)]).max() < 0.1


def test_orientation_augmentation_turns_crop_and_label_alike() -> None:
    data = _dot_frames(24, np.random.default_rng(3))
    cfg = DetectorConfig(orient_mask=False)
    ctx = _orient_context(data, cfg)
    x, ang = _orient_batch(data, np.arange(24), cfg, np.random.default_rng(4), True, ctx,
                           rotate=math.pi)
    img = (x.numpy().transpose(0, 2, 3, 1) + 0.5) * 255  # BGR
    err = []
    for k in range(24):
        dot = img[k, ..., 2] - img[k, ..., 0] > 100  # orange: red far above blue
        disc = img[k].min(2) > 180
        vv, uu = np.nonzero(dot)
        cv_, cu = np.argwhere(disc | dot).mean(0)
        a = math.atan2(vv.mean() - cv_, uu.mean() - cu)
        err.append(abs(math.degrees(wrap_angle(a - float(ang[k])))))
    assert max(err) < 8.0, err  # turned, mirrored and shifted crops keep their labels


def test_pasted_robots_are_labelled_where_they_were_pasted(world: World, spin_dir) -> None:
    data = position_data(spin_dir, 0.2)
    bg = background_image(spin_dir)
    a, _b = size_by_row(data)
    assert a > 0  # farther (higher in the view) -> smaller
    i = int(np.nonzero(np.isfinite(data.centers[:, 0]))[0][0])
    cut = robot_cutout(data.frames[i], bg, data.boxes[i], data.centers[i])
    assert cut is not None
    # Moved by (+60, -40) px and shrunk to 0.7: the pixels that change are the robot's,
    # inside the box the label gives, and the box is the source box moved and scaled alike.
    c = data.centers[i] + (60.0, -40.0)
    out, box = paste(bg, cut, c, 0.7)
    changed = np.abs(out.astype(int) - bg.astype(int)).max(2) > 25
    vv, uu = np.nonzero(changed)
    assert len(uu) > 0.15 * (box[2] - box[0]) * (box[3] - box[1])
    inside = (uu >= box[0] - 1) & (uu <= box[2] + 1) & (vv >= box[1] - 1) & (vv <= box[3] + 1)
    assert inside.mean() > 0.95
    src = data.boxes[i]
    np.testing.assert_allclose(box, np.r_[c + 0.7 * (src[:2] - data.centers[i]),
                                          c + 0.7 * (src[2:] - data.centers[i])])
    # The robot's middle lands on the labelled centre (the centre is the robot's, not the
    # box's, so compare against where the source's changed pixels sat relative to it).
    src_changed = np.abs(data.frames[i].astype(int) - bg.astype(int)).max(2) > 25
    sv, su = np.nonzero(src_changed[int(src[1]):int(src[3]) + 1, int(src[0]):int(src[2]) + 1])
    src_off = np.array([su.mean() + int(src[0]), sv.mean() + int(src[1])]) - data.centers[i]
    np.testing.assert_allclose([uu.mean(), vv.mean()], c + 0.7 * src_off, atol=2.0)

    add = pasted_frames(data, bg, 12, np.random.default_rng(5))
    assert add is not None and len(add.frames) == 12 and not add.val.any()
    h, w = bg.shape[:2]
    for f, box in zip(add.frames, add.boxes, strict=True):
        assert 0 <= box[0] < box[2] <= w and 0 <= box[1] < box[3] <= h
        diff = cv2.blur(np.abs(f.astype(np.float32) - bg).max(2), (9, 9))
        v, u = np.unravel_index(int(np.argmax(diff)), diff.shape)
        assert box[0] - 4 <= u <= box[2] + 4 and box[1] - 4 <= v <= box[3] + 4
    both = position_data(spin_dir, 0.2, paste_frames=12)
    assert len(both.frames) == len(data.frames) + 12
    assert both.val.sum() == data.val.sum()  # the held-out frames stay real


def test_pasted_robots_come_from_the_spin_nearest_in_row(spin_dir) -> None:
    """A robot pasted into a spin's row is cut from that spin: its box has that spin's shape
    (a far robot is seen down its side, its box taller than wide; a near one from above)."""
    data = position_data(spin_dir, 0.2)
    bg = background_image(spin_dir)
    lab = np.isfinite(data.centers[:, 0])
    rows = data.centers[lab, 1]
    aspect = (data.boxes[lab, 3] - data.boxes[lab, 1]) / (data.boxes[lab, 2] - data.boxes[lab, 0])
    spin_rows = np.unique(np.round(rows, -1))
    assert np.ptp(spin_rows) > 100  # the spins are near and far
    add = pasted_frames(data, bg, 60, np.random.default_rng(8), row_scale=2.0)
    assert add is not None
    checked = 0
    for c, box in zip(add.centers, add.boxes, strict=True):
        near = np.abs(rows - c[1]) < 4
        if not near.any():
            continue
        a = (box[3] - box[1]) / (box[2] - box[0])
        assert abs(a / np.median(aspect[near]) - 1) < 0.15, (c, a, np.median(aspect[near]))
        checked += 1
    assert checked >= 3


def test_spins_cover_the_far_floor(world: World) -> None:
    """Spins are spread in robot sizes, not pixels: every camera gets one where the robot
    looks small (far floor), not only ones spread over the near floor's many pixels."""
    robot = world.scenario.robot
    for cam in ("5", "7", "8"):
        pts = world.viewable_positions(cam, margin_px=8.0)

        def height(xy: np.ndarray, cam: str = cam) -> np.ndarray:
            return np.array([world.pixel_of(cam, x, y, robot.base_height, occluded_ok=True)[1]
                             - world.pixel_of(cam, x, y, robot.mast_height, occluded_ok=True)[1]
                             for x, y in xy])

        spins = spin_locations(world, cam, 5, np.random.default_rng([0, 11]))
        assert len(spins) == 5
        assert height(spins).min() <= np.percentile(height(pts), 10), cam


class _ScoreByBrightness:
    """Stands in for relay.detector.model.Detector: every frame is 'seen' with a score equal
    to its mean grey level / 255 (so a test chooses each frame's score); black frames and
    scores below the config's min_score are not seen."""

    def __init__(self, model, camera_id, version=""):
        self.cfg = model.cfg

    def detect(self, frame, with_heading=True):
        score = float(frame.mean()) / 255.0
        if score < 0.01 or score < self.cfg.min_score:
            return DetectorOutput(False, score=score)
        return DetectorOutput(True, (0.0, 0.0, 1.0, 1.0), (0.5, 0.5), None, score)


def _grey_chunk(root, kind, levels, **arrays) -> None:
    frames = [np.full((48, 64, 3), lv, np.uint8) for lv in levels]
    save_chunk(root / f"{kind}_000.npz", **pack_jpegs(frames, 95),
               stamp_ns=np.arange(len(frames), dtype=np.int64), **arrays)


@pytest.mark.parametrize(("neg_level", "expected"), [
    (20, 1.5 * 20 / 255),  # a persistent false peak: 1.5 x its score, well below the robot
    (0, 0.0),  # nothing fires on the empty scene: no threshold
    (120, 0.5 * 150 / 255),  # close to the robot's scores: capped at half its low end
])
def test_score_threshold_sits_between_the_empty_scene_and_the_robot(
        tmp_path, monkeypatch, neg_level, expected) -> None:
    import relay.detector.train as train_mod

    monkeypatch.setattr(train_mod, "Detector", _ScoreByBrightness)
    _grey_chunk(tmp_path, "negatives", [neg_level] * 10)
    n = 40
    _grey_chunk(tmp_path, "spins", np.linspace(150, 250, n).round(),
                boxes=np.zeros((n, 4), np.float32), centers=np.zeros((n, 2), np.float32))
    seen = np.zeros(n, bool)
    seen[::2] = True  # the walk's frames where the robot was followed count; not the rest
    _grey_chunk(tmp_path, "walk", np.where(seen, 200, 5), seen=seen,
                det_center=np.zeros((n, 2)), det_box=np.zeros((n, 4)),
                cmd=np.zeros((n, 2)), straight=np.zeros(n, bool))
    model = DetectorModel(DetectorConfig())
    cfg, info = train_mod.calibrate_min_score(model, tmp_path)
    # JPEG moves a flat grey level by about one step
    assert cfg.min_score == pytest.approx(expected, abs=2.5 / 255)
    assert model.cfg is cfg  # the model carries it into its checkpoint
    assert info["score_neg_n"] == 10 and info["score_pos_n"] == 60
    assert info["score_pos_below"] == 0
    assert info["score_neg_false"] == (10 if neg_level else 0)
    assert info["score_neg_false_after"] == (10 if neg_level == 120 else 0)


def test_spin_frames_join_the_orientation_set_with_fitted_headings(world: World, spin_dir,
                                                                  tmp_path, monkeypatch) -> None:
    """The second orientation stage: spins recorded with their commanded turn are labelled
    through the fitted local map and trained on with the walk; a spin whose estimates fit
    no map is left out; without usable spins nothing is trained."""
    import relay.detector.model as model_mod

    root = tmp_path / "cam"
    shutil.copytree(spin_dir, root)
    collect_walk(world, CAM, root, _TruthDetector(world), TINY)
    j = np.array([[1.0, 0.3], [0.1, 0.4]])  # the local map the stub estimator "sees"
    spin_paths = chunks(root, "spins")
    answers: list[float] = []
    for k, path in enumerate(spin_paths):
        d = dict(np.load(path))
        yaw = np.linspace(0.0, 6 * math.pi, len(d["stamp_ns"]))
        d["yaw_cmd"] = yaw.astype(np.float32)
        np.savez(path, **d)
        if k == 0:  # answers that fit no map: this spin is left out
            answers += list(np.random.default_rng(k).uniform(-math.pi, math.pi, len(yaw)))
        else:
            dd = np.c_[np.cos(yaw), np.sin(yaw)] @ j.T
            answers += list(np.arctan2(dd[:, 1], dd[:, 0]))
    it = iter(answers)
    monkeypatch.setattr(model_mod.Detector, "heading_estimate",
                        lambda self, crop: model_mod.HeadingEstimate(*(next(it),) * 3, 0.0))
    torch.manual_seed(0)
    model = DetectorModel(DetectorConfig())
    model.set_background(background_image(root))
    walk = orient_data(root, 0.2, model.background_image())
    s = TrainSettings(max_steps=10, orientation_steps=4, batch=8, eval_every=2,
                      max_seconds=40)
    before = {k: v.clone() for k, v in model.orientation.state_dict().items()}
    out = train_with_spin_headings(model, root, walk, s, cb=lambda *_: None)
    n_spin = sum(len(np.load(p)["stamp_ns"]) for p in spin_paths[1:])
    assert out["spin_heading_frames"] == n_spin
    assert out["orientation_spins_steps"] == 2  # half the orientation budget
    assert any(not torch.equal(v, before[k]) for k, v in model.orientation.state_dict().items())

    it = iter(np.random.default_rng(9).uniform(-math.pi, math.pi, len(answers)))
    assert train_with_spin_headings(model, root, walk, s, cb=lambda *_: None) == {
        "spin_heading_frames": 0}


# -- work side by side ----------------------------------------------------------------------------

def test_batches_made_ahead_are_the_batches_made_when_asked() -> None:
    """_Batches calls make in step order on its own thread when ahead: the same batches,
    the builder's error is raised at its step, and leaving early stops the thread."""
    from relay.detector.train import _Batches

    def run(ahead: bool, n: int, take: int) -> tuple[list, set[str]]:
        rng = np.random.default_rng(5)
        threads: set[str] = set()

        def make(step: int) -> tuple[int, float]:
            threads.add(threading.current_thread().name)
            return step, float(rng.standard_normal())

        with _Batches(make, n, ahead) as batches:
            got = [batches.get(k) for k in range(1, take + 1)]
        assert batches.thread is None or not batches.thread.is_alive()
        return got, threads

    serial, where = run(False, 6, 6)
    assert where == {threading.current_thread().name}
    ahead, where_ahead = run(True, 6, 6)
    assert ahead == serial and where_ahead == {"batches"}
    early, _ = run(True, 10_000, 2)  # early stopping: the thread does not build on
    assert early == serial[:2]

    def broken(step: int) -> int:
        if step == 3:
            raise ValueError("bad frame")
        return step

    for ahead_ in (False, True):
        with _Batches(broken, 5, ahead_) as batches:
            assert [batches.get(1), batches.get(2)] == [1, 2]
            with pytest.raises(ValueError, match="bad frame"):
                batches.get(3)


def test_cpu_time_is_shared_among_the_loops_running_at_once() -> None:
    from relay.detector.train import _CpuShares

    now = [0.0]
    shares = _CpuShares(clock=lambda: now[0])
    with shares.share() as first:
        now[0] = 4.0  # alone: all of it
        assert first() == pytest.approx(4.0)
        with shares.share() as second:
            now[0] = 10.0  # two at once: half each
            assert second() == pytest.approx(3.0)
            assert first() == pytest.approx(7.0)
        now[0] = 12.0  # alone again
        assert first() == pytest.approx(9.0)


def _position_and_refiner(spin_dir, threads: int, **kw) -> tuple[DetectorModel, dict, list]:
    from relay.detector.train import train_position_and_refiner

    data = position_data(spin_dir, 0.2)
    torch.manual_seed(0)
    model = DetectorModel(DetectorConfig())
    model.set_background(background_image(spin_dir))
    s = TrainSettings(max_steps=kw.pop("max_steps", 6), refiner_steps=kw.pop("refiner_steps", 8),
                      batch=4, eval_every=3, patience=10, max_seconds=600, threads=threads)
    calls: list[tuple[str, int, int]] = []
    out = train_position_and_refiner(model, data, s, kw.pop(
        "cb", lambda stage, step, total, _info: calls.append((stage, step, total))))
    return model, out, calls


def test_position_and_refiner_side_by_side_are_the_nets_trained_one_after_the_other(
        spin_dir) -> None:
    """On two cores the position net and refiner train at once, each on one torch thread:
    the weights are those of training them one after the other on one core, bit for bit;
    progress is one stage that completes."""
    torch.set_num_threads(1)  # the installer's task_threads on one or two cores
    one, out_one, calls_one = _position_and_refiner(spin_dir, threads=1)
    two, out_two, calls_two = _position_and_refiner(spin_dir, threads=2)
    for (name, a), b in zip(one.state_dict().items(), two.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert out_one["position_steps"] == out_two["position_steps"] == 6
    assert out_one["refiner_steps"] == out_two["refiner_steps"] == 8
    assert {stage for stage, *_ in calls_one} == {"position", "refiner"}
    assert {stage for stage, *_ in calls_two} == {"position + refiner"}
    assert calls_two[0] == ("position + refiner", 0, 14)
    assert calls_two[-1] == ("position + refiner", 14, 14)


def test_work_side_by_side_stops_together_and_raises_the_error(spin_dir, monkeypatch) -> None:
    """An error in the refiner stops the position net at its next step and is raised; an
    interrupt of the position net, or one while the refiner trains on alone, stops the
    refiner before it ends."""
    from relay.detector import train as T

    data = position_data(spin_dir, 0.2)
    model = DetectorModel(DetectorConfig())  # no background: the refiner refuses to start
    s = TrainSettings(max_steps=100_000, batch=4, eval_every=1, patience=100_000,
                      max_seconds=1e6, threads=2)
    position_steps: list[int] = []

    def record(_stage: str, step: int, _total: int, info: dict) -> None:
        if any(k.startswith("position_") for k in info):
            position_steps.append(step)

    with pytest.raises(ValueError, match="refine_mask needs the model's background"):
        T.train_position_and_refiner(model, data, s, record)
    assert len(position_steps) < 1000  # the position net stopped long before its budget

    model.set_background(background_image(spin_dir))
    seen: list[tuple[str, int]] = []

    def interrupt(_stage: str, step: int, _total: int, info: dict) -> None:
        seen.append((_stage, step))
        if any(k.startswith("position_") for k in info):
            raise KeyboardInterrupt  # Ctrl-C during the position net's evaluation

    with pytest.raises(KeyboardInterrupt):
        T.train_position_and_refiner(model, data, s, interrupt)
    assert seen and all(step < 1000 for _stage, step in seen)
    _no_training_thread_lives_on()

    # Ctrl-C while the position net is done and the refiner trains on alone: the wait for
    # the refiner is interrupted (as a signal would, at its next check).
    quick = dataclasses.replace(s, max_steps=2, refiner_steps=3000, eval_every=1)
    refiner_steps: list[int] = []
    interrupted: list[bool] = []
    wait = T._wait

    def interrupted_wait(event: threading.Event) -> None:
        if not interrupted and sys._getframe(1).f_code.co_name == "train_position_and_refiner":
            interrupted.append(True)
            raise KeyboardInterrupt
        wait(event)

    def count(_stage: str, step: int, _total: int, info: dict) -> None:
        if any(k.startswith("refiner_") for k in info):
            refiner_steps.append(step)

    monkeypatch.setattr(T, "_wait", interrupted_wait)
    with pytest.raises(KeyboardInterrupt):
        T.train_position_and_refiner(model, data, quick, count)
    _no_training_thread_lives_on()
    # Bounded, so that a refiner left running fails here (it would report 3000 steps).
    assert interrupted and len(refiner_steps) < 1000


def _no_training_thread_lives_on() -> None:
    """The refiner's and the batch builders' threads have ended (or are past their last
    step: each signals its end just before it returns)."""
    for t in threading.enumerate():
        if t.name in ("refiner", "batches"):
            t.join(5.0)
            assert not t.is_alive(), t


class _PixelDetector:
    """Test double that reads the frame only (the robot: pixels unlike the empty scene), so
    it may run while the world renders on: the truth detector reads the world itself."""

    def __init__(self, background: np.ndarray):
        self.background = background.astype(np.int16)

    def detect(self, frame: np.ndarray, with_heading: bool = True) -> DetectorOutput:
        diff = np.abs(frame.astype(np.int16) - self.background).max(2) > 45
        n, _, stats, cents = cv2.connectedComponentsWithStats(diff.astype(np.uint8))
        if n < 2:
            return DetectorOutput(False)
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        x, y, w, h, area = stats[k]
        if area < 30:
            return DetectorOutput(False)
        return DetectorOutput(True, (float(x), float(y), float(x + w), float(y + h)),
                              (float(cents[k][0]), float(cents[k][1])), None, 1.0)


def test_walk_rendered_ahead_is_the_walk_rendered_in_turn(tmp_path) -> None:
    """Rendering each next frame while the last is detected (guessing the command, going
    back when the detection changed it) gives the walk of rendering them in turn: the same
    chunks, byte for byte, and the world where the walk left it."""
    settings = dataclasses.replace(TINY, walk_frames=2 * MIN_LEG_FRAMES,
                                   chunk_frames=MIN_LEG_FRAMES // 2, walk_starts=2)
    walks = {}
    for ahead in (False, True):
        w = World(load_scenario(SCENARIO_DIR / "default.json5"))
        root = tmp_path / str(ahead)
        out = collect_walk(w, CAM, root, _PixelDetector(w.static_view(CAM).image), settings,
                           ahead=ahead)
        walks[ahead] = (out, [dict(np.load(p)) for p in chunks(root, "walk")], w.snapshot())
    (out_a, chunks_a, end_a), (out_b, chunks_b, end_b) = walks[False], walks[True]
    assert len(chunks_a) == len(chunks_b) == 4
    for a, b in zip(chunks_a, chunks_b, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert end_a == end_b
    ahead_, again = out_b.pop("walk_rendered_ahead"), out_b.pop("walk_rendered_again")
    assert (out_a.pop("walk_rendered_ahead"), out_a.pop("walk_rendered_again")) == (0, 0)
    out_a.pop("walk_s"), out_b.pop("walk_s")
    assert out_a == out_b
    # Most frames were rendered ahead; the turns' starts were guessed wrong and redone.
    assert ahead_ > 0.8 * settings.walk_frames and again > 0
    assert out_a["walk_legs"] == 2  # and the robot was set down at the second leg's place
