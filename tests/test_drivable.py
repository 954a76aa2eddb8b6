"""Drivable region: segmentation from one prompt, SAM loading errors, mask storage."""

from __future__ import annotations

import os
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

import relay.atomic as atomic
from relay.drivable import (
    DrivableError,
    DrivableSettings,
    SamBackend,
    decode_mask_png,
    encode_mask_png,
    load_mask,
    save_mask,
    segment_drivable,
    sidecar_path,
)

H, W = 240, 320
PROMPT = (160.0, 200.0)


def synthetic_scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A tiled floor trapezoid under grey walls, with a lighting gradient, two boxes on it
    (one grey like the floor but brighter) and sensor noise; returns (BGR, true floor)."""
    rng = np.random.default_rng(seed)
    floor = np.zeros((H, W), np.uint8)
    cv2.fillPoly(floor, [np.array([[10, 239], [309, 239], [250, 80], [70, 80]])], 255)
    boxes = np.zeros((H, W), np.uint8)
    cv2.rectangle(boxes, (60, 150), (100, 200), 255, -1)
    cv2.rectangle(boxes, (200, 110), (240, 140), 255, -1)
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    tone = 0.92 + 0.12 * rng.random((8, 10)).astype(np.float32)  # per-tile brightness
    tiles = tone[(vv // 30).astype(int), (uu // 32).astype(int)]
    tiles[(vv % 30 < 2) | (uu % 32 < 2)] = 0.62  # grout lines
    light = 0.8 + 0.35 * vv / H  # brighter towards the camera
    img = np.empty((H, W, 3), np.float32)
    img[:] = (150, 165, 190)  # BGR: warm-grey floor colour
    img *= (tiles * light)[..., None]
    img[floor == 0] = (178, 196, 202)  # a bluish-grey wall, darker than the floor
    img[(floor == 0) & (vv > 70) & (vv < 84)] = 70  # skirting board
    img[boxes > 0] = (60, 80, 140)  # brown box colour
    img[110:141, 200:241] = np.array((190, 205, 235)) * 1.1  # floor-grey but brighter
    img += rng.normal(0, 2.5, img.shape)
    truth = np.where((floor > 0) & (boxes == 0), 255, 0).astype(np.uint8)
    truth[110:141, 200:241] = 0
    return np.clip(img, 0, 255).astype(np.uint8), truth


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.count_nonzero((a > 0) & (b > 0)) / np.count_nonzero((a > 0) | (b > 0)))


def test_synthetic_floor_is_recovered_as_one_component() -> None:
    img, truth = synthetic_scene()
    mask = segment_drivable(img, PROMPT)
    assert mask.dtype == np.uint8 and mask.shape == (H, W)
    assert set(np.unique(mask)) <= {0, 255}
    assert iou(mask, truth) >= 0.93
    assert mask[int(PROMPT[1]), int(PROMPT[0])] == 255
    n, _ = cv2.connectedComponents((mask > 0).astype(np.uint8), connectivity=8)
    assert n == 2  # background label plus exactly one region
    assert not mask[153:198, 63:98].any(), "the brown box must stay an obstacle"
    assert np.count_nonzero(mask[115:136, 205:236]) < 20, "the bright box is an obstacle"


def test_median_of_frames_removes_a_moving_blob() -> None:
    frames = []
    for i in range(5):
        img, truth = synthetic_scene(seed=i)
        cv2.circle(img, (120 + 25 * i, 170), 9, (30, 30, 30), -1)  # a dark robot moving
        frames.append(img)
    mask = segment_drivable(frames, PROMPT)
    assert iou(mask, truth) >= 0.93


@pytest.mark.parametrize("prompt", [(-3, 10), (320, 10), (10, 240), (float("nan"), 5)])
def test_prompt_outside_image_is_an_error(prompt: tuple[float, float]) -> None:
    img, _ = synthetic_scene()
    with pytest.raises(DrivableError, match="outside"):
        segment_drivable(img, prompt)


def test_prompt_on_an_obstacle_is_an_error() -> None:
    img, _ = synthetic_scene()
    with pytest.raises(DrivableError, match="obstacle"):
        segment_drivable(img, (220, 125))  # on the bright box, 1.6% of the image


def test_bad_images_and_settings_are_errors() -> None:
    with pytest.raises(DrivableError):
        segment_drivable(np.zeros((10, 10), np.uint8), (2, 2))
    with pytest.raises(DrivableError):
        segment_drivable([], (2, 2))
    with pytest.raises(ValueError, match="blur_px"):
        DrivableSettings(blur_px=4)
    with pytest.raises(ValueError, match="core_k"):
        DrivableSettings(core_k=0)


def test_real_simulator_camera() -> None:
    from edge.sim.scenario import load_scenario
    from edge.sim.world import World

    world = World(load_scenario("warehouse"))
    spec = next(c for c in world.scenario.cameras if c.id == "w2")
    assert not world.robot_mask("w2").any()  # the robot starts out of this view
    frames = []
    for _ in range(3):
        frames.append(world.render("w2"))
        world.step(0.1)
    mask = segment_drivable(frames, spec.prompt)
    assert iou(mask, world.floor_mask("w2")) >= 0.9


def two_floor_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A grey tiled floor and, beside it, a blue carpet (another surface), under walls."""
    rng = np.random.default_rng(4)
    img = np.full((H, W, 3), (120, 150, 170), np.uint8)  # walls
    grey = np.zeros((H, W), np.uint8)
    grey[100:, :150] = 255
    blue = np.zeros((H, W), np.uint8)
    blue[100:, 170:] = 255
    img[grey > 0] = (160, 165, 168)
    img[blue > 0] = (150, 90, 60)
    noisy = img.astype(np.int16) + rng.normal(0, 2.0, img.shape).astype(np.int16)
    return np.clip(noisy, 0, 255).astype(np.uint8), grey, blue


def test_several_prompts_give_the_union_of_their_surfaces() -> None:
    img, grey, blue = two_floor_scene()
    one = segment_drivable(img, (70, 180))
    assert iou(one, grey) > 0.95 and not (one & blue).any()
    both = segment_drivable(img, [(70, 180), (240, 180)])
    assert iou(both, grey | blue) > 0.95
    # A second prompt inside the first region adds nothing; a bad one is still an error.
    assert np.array_equal(segment_drivable(img, [(70, 180), (80, 200)]), one)
    with pytest.raises(DrivableError, match="outside"):
        segment_drivable(img, [(70, 180), (400, 10)])
    with pytest.raises(DrivableError, match="prompt"):
        segment_drivable(img, "bad")  # type: ignore[arg-type]


def test_floor_of_another_room_through_a_doorway_is_found() -> None:
    """Default scenario camera 8 sees office A's carpet through a door of the tiled corridor:
    the openings step adds it from the one corridor prompt; without it, it is missed."""
    from edge.sim.scenario import load_scenario
    from edge.sim.world import World

    world = World(load_scenario("default"))
    spec = world.scenario.camera("8")
    world.place_robot(5.5, -1.5, 0.0)  # in meeting room B, out of camera 8's view
    assert not world.robot_mask("8").any()
    frames = []
    for _ in range(3):
        frames.append(world.render("8"))
        world.step(0.1)
    floor = world.floor_mask("8") > 0
    view = world.static_view("8")
    room = world.floor_map.room_at(view.points[..., 0], view.points[..., 1])
    carpet = floor & (room == [r.id for r in world.scenario.rooms].index("office_a"))
    assert carpet.sum() > 3000
    mask = segment_drivable(frames, spec.prompt) > 0
    assert (mask & carpet).sum() > 0.8 * carpet.sum()
    assert iou(mask, floor) >= 0.93
    single = segment_drivable(frames, spec.prompt, DrivableSettings(opening_max_frac=0)) > 0
    assert (single & carpet).sum() < 0.1 * carpet.sum()


# -- Segment Anything backend ----------------------------------------------------------


def test_sam_without_package_is_an_error(monkeypatch: pytest.MonkeyPatch,
                                         tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "segment_anything", None)  # import now fails
    ckpt = tmp_path / "sam.pth"
    ckpt.write_bytes(b"x")
    with pytest.raises(DrivableError, match="segment_anything"):
        SamBackend(ckpt)


def _fake_sam(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    loaded: list[str] = []

    def build(checkpoint: str) -> object:
        loaded.append(checkpoint)
        raise RuntimeError("invalid load key, 'n'")  # what torch.load says for junk

    mod = types.ModuleType("segment_anything")
    mod.sam_model_registry = {"vit_b": build}  # type: ignore[attr-defined]
    mod.SamPredictor = object  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "segment_anything", mod)
    return loaded


def test_sam_missing_or_corrupt_checkpoint_is_an_error(monkeypatch: pytest.MonkeyPatch,
                                                       tmp_path: Path) -> None:
    loaded = _fake_sam(monkeypatch)
    with pytest.raises(DrivableError, match="does not exist"):
        SamBackend(tmp_path / "missing.pth", "vit_b")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(DrivableError, match="unknown SAM model type"):
        SamBackend(junk, "vit_q")
    with pytest.raises(DrivableError, match="cannot load SAM checkpoint"):
        SamBackend(junk, "vit_b")
    assert loaded == [str(junk)]


# -- storage and wire encoding ---------------------------------------------------------


def test_png_round_trip() -> None:
    _, mask = synthetic_scene()
    data = encode_mask_png(mask)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert np.array_equal(decode_mask_png(data), mask)
    with pytest.raises(DrivableError):
        decode_mask_png(b"garbage")
    with pytest.raises(DrivableError):
        decode_mask_png(b"")


def test_save_load_round_trip(tmp_path: Path) -> None:
    _, mask = synthetic_scene()
    path = tmp_path / "masks" / "cam7.png"
    save_mask(path, mask, {"cam": "7", "prompt": [160, 200], "backend": "region"})
    loaded, meta = load_mask(path)
    assert np.array_equal(loaded, mask)
    assert meta["cam"] == "7" and meta["prompt"] == [160, 200] and meta["backend"] == "region"
    assert (meta["width"], meta["height"]) == (W, H) and meta["created_ns"] > 0
    assert sorted(p.name for p in path.parent.iterdir()) == ["cam7.json", "cam7.png"]


def test_failed_write_leaves_the_old_mask(tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    _, mask = synthetic_scene()
    path = tmp_path / "cam7.png"
    save_mask(path, mask, {"cam": "7"})
    before = path.read_bytes(), sidecar_path(path).read_bytes()

    def crash(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", crash)
    with pytest.raises(DrivableError, match="No space left"):
        save_mask(path, 255 - mask, {"cam": "7"})
    monkeypatch.undo()
    assert (path.read_bytes(), sidecar_path(path).read_bytes()) == before
    assert sorted(os.listdir(tmp_path)) == ["cam7.json", "cam7.png"]  # no temp files left
    assert np.array_equal(load_mask(path)[0], mask)


def test_missing_or_corrupt_mask_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(DrivableError, match="does not exist"):
        load_mask(tmp_path / "none.png")
    _, mask = synthetic_scene()
    path = tmp_path / "cam.png"
    save_mask(path, mask, {"cam": "c"})
    path.write_bytes(path.read_bytes()[:40])  # truncated PNG
    with pytest.raises(DrivableError, match="corrupt"):
        load_mask(path)
    save_mask(path, mask, {"cam": "c"})
    sidecar_path(path).write_text("{not json")
    with pytest.raises(DrivableError, match="sidecar"):
        load_mask(path)


def test_robot_width_line_and_row_dependent_erosion():
    from relay.drivable import RobotWidth, erode_for_robot

    v = np.array([100.0, 200.0, 300.0, 400.0])
    half = 5.0 + 0.05 * v  # 10 px wide far up the view, 25 px near the bottom
    centers = np.stack([np.full(4, 320.0), v], 1)
    boxes = np.stack([320 - half, v - 20, 320 + half, v + 20], 1)
    width = RobotWidth.fit(np.vstack([centers, [[np.nan, np.nan]]]),
                           np.vstack([boxes, [[np.nan] * 4]]))  # unlabelled rows skipped
    assert (width.a, width.b) == pytest.approx((5.0, 0.05))
    mask = np.zeros((480, 640), np.uint8)
    mask[:, 100:540] = 255  # a corridor with walls left and right
    eroded = erode_for_robot(mask, width, extra_px=2.0)
    for row in (100, 400):
        cols = np.flatnonzero(eroded[row])
        margin = width.at(row) + 2.0
        assert cols[0] - 100 == pytest.approx(margin, abs=1.5)  # wider margin lower down
        assert 539 - cols[-1] == pytest.approx(margin, abs=1.5)
    one_row = RobotWidth.fit(centers[:1], boxes[:1])
    assert (one_row.a, one_row.b) == (pytest.approx(10.0), 0.0)
    with pytest.raises(DrivableError, match="no labelled boxes"):
        RobotWidth.fit(np.full((1, 2), np.nan), np.full((1, 4), np.nan))
