"""Installation data collection against the simulator ``World``, in process.

This is the learning side of an install; the over-the-network version (frames from the
camera edge, commands to the robot edge) will drive the same steps through the bus.

Per camera, three datasets, each a directory of chunk files ``<kind>_<nnn>.npz`` written
atomically (temp + fsync + os.replace), so an interrupted collection keeps every chunk
written so far and a rerun skips them. A rerun first checks what is there
(:func:`valid_chunks`): stray temp files of a killed write and chunks that do not read back
whole (truncated, garbage, arrays missing) are removed and collected again:

- ``spins``: one chunk per spin location. The robot is placed at a location (standing in
  for the installer driving it there) and turns ``spin_turns`` full turns in place. Labels
  come only from the first and last frame (here from the scorer, as a person would draw
  them); the rest are interpolated (:func:`relay.detector.labels.interpolate_boxes`).
- ``negatives``: frames with the robot out of view (the installer drives it away).
- ``walk``: random environment walks driven by the trained position detector only. The
  robot drives straight inside an image-space boundary, turns by a random angle when its
  detected centre leaves it, and goes on. The boundary defaults to the true drivable mask
  eroded by ``boundary_margin_px`` (a stand-in for the polygon a user draws; the system
  proper would take it from the drivable-region step). Chunks store detections and the
  commands; heading labels come from motion at training time
  (:func:`relay.detector.labels.headings_from_track`).

Chunk arrays: ``jpeg`` (uint8, all frames' JPEG bytes concatenated) with ``jpeg_off``
(int64, N+1 offsets), ``stamp_ns`` (int64, N). Spins add ``boxes`` (N, 4) and
``centers`` (N, 2) px; walks add ``seen`` (N,), ``det_center`` (N, 2), ``det_box`` (N, 4)
(NaN where not seen), ``cmd`` (N, 2) (v m/s, w rad/s) and ``straight`` (N,).

Ground truth is read only where a person would act (placing the robot, drawing the two
boxes of a spin, confirming the robot is out of view) and, in :func:`collect_walk`, to
score the labels in the returned summary; never for control or labels of the walk.
"""

from __future__ import annotations

import io
import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from relay.atomic import write_atomic
from relay.detector.labels import headings_from_segments, interpolate_boxes, wrap_angle

Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclass(frozen=True)
class CollectSettings:
    n_spins: int = 5  # spin locations per camera
    spin_turns: float = 3.0  # full turns per spin
    spin_rate: float = 1.5  # rad/s commanded (clipped by the robot's limit)
    n_negatives: int = 120  # frames without the robot
    walk_frames: int = 3360  # frames of random walk (5 min 36 s at 10 fps): 7 legs of 480
    # The walk is this many legs of equal length, each from a place the (simulated)
    # installer sets the robot down at, spread over the view as the spins are (the middle
    # of each spin's part of the view: walk_places): one long walk from one place seldom
    # crosses a doorway into the part of a view beyond it (a room seen through a door),
    # and the orientation network fails where it never went.
    walk_starts: int = 5  # (fewer when a leg would be shorter than MIN_LEG_FRAMES)
    # ... then this many more legs of that length, each from the place whose part of the
    # view has the least heading-label box area (straight frames x box size) so far: a
    # room seen through a door is walked from one place only, the robot is small there,
    # and one leg left the orientation network too little to learn its heading from.
    walk_extra_legs: int = 2
    walk_speed: float = 0.3  # m/s straight-line speed
    turn_rate: float = 1.5  # rad/s when turning at the boundary
    boundary_margin_px: int = 2  # drivable mask eroded by this much -> walk boundary
    # ... and the centre turns this many of its box widths inside that boundary: a margin
    # on the floor's scale, wide near the camera, narrow far away. A fixed margin in px
    # (12 px before) kept the walk off the far floor by walls and doorways, where the robot
    # is small, and the orientation estimator failed there. 0: the fixed margin alone.
    boundary_margin_widths: float = 0.15
    settle_frames: int = 4  # frames after a turn before motion counts as straight
    # Share of boundary turns aimed at the least visited part of the walk region (the rest
    # random): a purely random walk keeps to some parts of a view and leaves the robot
    # unseen (unlabelled) elsewhere, e.g. far up the image. 0 = the paper's random turns.
    coverage_bias: float = 0.7
    # Aim those turns by floor area, not image area: the far part of a view is a sliver of
    # the image but much of the floor (the detected box height gives the scale). Off by
    # default: it helped one camera and hurt two (eval_detector.py), the box height being a
    # poor scale where the camera sees the robot's mast.
    coverage_by_floor: bool = False
    # Aim those turns also by direction: a cell's weight for a line towards it is multiplied
    # by how rare that image direction (one of DIRECTION_BINS) is among the straight frames
    # driven in the cell so far, to this power. Without it a part of the view reached along
    # one line only (a room seen through a door, entered and left up and down the image) is
    # labelled with two headings, and the estimator fails there on a robot crossing it.
    # 0: cells only.
    coverage_by_direction: float = 1.0
    chunk_frames: int = 200  # walk frames per chunk file
    seed: int = 0


# -- chunk files ----------------------------------------------------------------------------

def save_chunk(path: Path, **arrays: np.ndarray) -> None:
    """np.savez, written atomically: an interrupted collection keeps whole chunks only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue())


def encode_jpeg(frame: np.ndarray, quality: int) -> np.ndarray:
    """A frame's JPEG bytes (uint8, 1-D), as the camera edge would send them."""
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.ravel()


def pack_encoded(blobs: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Frames' JPEG bytes (:func:`encode_jpeg`) as a chunk's ``jpeg`` + ``jpeg_off``."""
    off = np.zeros(len(blobs) + 1, np.int64)
    off[1:] = np.cumsum([len(b) for b in blobs])
    data = np.concatenate(blobs) if blobs else np.zeros(0, np.uint8)
    return {"jpeg": data, "jpeg_off": off}


def pack_jpegs(frames: list[np.ndarray], quality: int) -> dict[str, np.ndarray]:
    """JPEG-encode frames (as the camera edge would) into ``jpeg`` + ``jpeg_off`` arrays."""
    return pack_encoded([encode_jpeg(f, quality) for f in frames])


def unpack_jpegs(chunk: Any, which: Any = None) -> list[np.ndarray]:
    """The chunk's frames decoded: all of them, or those of the indices ``which``."""
    data, off = chunk["jpeg"], chunk["jpeg_off"]
    idx = range(len(off) - 1) if which is None else which
    return [cv2.imdecode(data[off[i]:off[i + 1]], cv2.IMREAD_COLOR) for i in idx]


def chunks(root: Path, kind: str) -> list[Path]:
    return sorted(Path(root).glob(f"{kind}_[0-9][0-9][0-9].npz"))


# Arrays every chunk of a kind must hold, beyond jpeg, jpeg_off and stamp_ns.
CHUNK_ARRAYS = {"spins": ("boxes", "centers"), "negatives": (),
                "walk": ("seen", "det_center", "det_box", "cmd", "straight")}


class ChunkError(RuntimeError):
    """A chunk file that cannot be used (truncated, garbage, arrays missing or inconsistent)."""


def read_chunk(path: Path, kind: str) -> dict[str, np.ndarray]:
    """All arrays of one chunk, checked: ChunkError naming the file and the problem."""
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}  # reads every array: finds truncation
    except Exception as e:  # zipfile / numpy raise many types for a damaged file
        raise ChunkError(f"{path}: unreadable chunk ({type(e).__name__}: {e})") from None
    need = ("jpeg", "jpeg_off", "stamp_ns", *CHUNK_ARRAYS.get(kind, ()))
    missing = [k for k in need if k not in arrays]
    if missing:
        raise ChunkError(f"{path}: chunk lacks {missing}")
    n = len(arrays["stamp_ns"])
    off = arrays["jpeg_off"]
    if len(off) != n + 1 or off[0] != 0 or off[-1] != len(arrays["jpeg"]) or \
            (np.diff(off) < 0).any():
        raise ChunkError(f"{path}: JPEG offsets do not fit {n} frames")
    bad = [k for k in need[3:] if len(arrays[k]) != n]
    if bad:
        raise ChunkError(f"{path}: {bad} do not have {n} rows")
    return arrays


def valid_chunks(root: Path, kind: str, log: Callable[[str], None] | None = None
                 ) -> list[Path]:
    """Chunks of one kind that read back whole; the rest is removed so it is collected again.

    A collection killed while writing leaves at most a stray temp file beside the chunks
    (:func:`relay.atomic.write_atomic`); a chunk damaged otherwise (a full disk, a partial
    copy) fails :func:`read_chunk`. Both are deleted, named through ``log``.
    """
    root = Path(root)
    for tmp in root.glob(f".{kind}_*.tmp"):
        tmp.unlink(missing_ok=True)
        if log:
            log(f"{tmp}: removed a partly written chunk")
    good = []
    for p in chunks(root, kind):
        try:
            read_chunk(p, kind)
        except ChunkError as e:
            p.unlink(missing_ok=True)
            if log:
                log(f"{e}; removed, it is collected again")
            continue
        good.append(p)
    return good


def load_kind(root: Path, kind: str) -> list[dict[str, np.ndarray]]:
    """All chunks of one kind, as dicts of arrays (frames not yet decoded); ChunkError for
    a damaged one (a collection run again replaces it, see :func:`valid_chunks`)."""
    return [read_chunk(p, kind) for p in chunks(root, kind)]


def jpeg_roundtrip(frame: np.ndarray, quality: int) -> np.ndarray:
    """What a detector behind the network sees of a rendered frame."""
    return cv2.imdecode(encode_jpeg(frame, quality), cv2.IMREAD_COLOR)


# -- spins and negatives --------------------------------------------------------------------

def spin_locations(world: Any, cam: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) floor points (m) whose pixels are spread over the camera's viewable floor.

    Farthest-point sampling, starting from the point nearest the median pixel, with pixel
    distances counted in robot sizes (the robot's image height at the two points): the
    robot looks alike within about its own size, so this spreads the spins over how it
    looks, near and far, instead of over pixels (which would leave the far floor, where
    the robot is small and looks down its side, to a single spin or none).
    """
    pts = world.viewable_positions(cam, margin_px=8.0)
    if len(pts) < n:
        raise RuntimeError(f"camera {cam}: only {len(pts)} viewable floor points")
    uv, size = place_pixels(world, cam, pts)
    # Drop the most extreme 3 % so the spin stays fully in view with actuation drift.
    keep = np.linalg.norm(uv - np.median(uv, 0), axis=1)
    keep = keep <= np.quantile(keep, 0.97)
    pts, uv, size = pts[keep], uv[keep], size[keep]
    first = int(np.argmin(np.linalg.norm(uv - np.median(uv, 0), axis=1)))
    chosen = [first]
    d = size_distance(uv, size, uv[first], size[first])
    for _ in range(n - 1):
        k = int(np.argmax(d + rng.uniform(0, 1e-3, len(d))))
        chosen.append(k)
        d = np.minimum(d, size_distance(uv, size, uv[k], size[k]))
    return pts[chosen]


def size_distance(uv_a: np.ndarray, size_a: Any, uv_b: np.ndarray, size_b: Any) -> np.ndarray:
    """Image distance between robot centres ``uv`` (..., 2) px in robot sizes, the mean of
    the robot's image sizes at the two (broadcast like numpy)."""
    return np.linalg.norm(uv_a - uv_b, axis=-1) * 2.0 / (size_a + size_b)


def walk_places(world: Any, cam: str, spin_places: np.ndarray) -> np.ndarray:
    """(n, 2) floor points (m) where the walk's legs start, one per spin place: the viewable
    floor point nearest the floor centroid of the part of the view the spin place stands
    for (the viewable points nearer to it than to any other spin place, in robot sizes as
    :func:`spin_locations` counts). The spins go to the view's extremes, where the robot
    looks most unlike elsewhere; a walk set down there starts in a corner. On
    ``two_rooms`` camera C the far room's spin place is a pocket between a sofa, a box and
    a wall, some 30 px across in the image: the three legs of 480 frames set down there
    spent 1408 of their 1440 frames in it, and the rest of that room got few heading
    labels."""
    spin_places = np.asarray(spin_places, float).reshape(-1, 2)
    pts = np.asarray(world.viewable_positions(cam, margin_px=8.0), float).reshape(-1, 2)
    if not len(pts) or not len(spin_places):
        return spin_places
    uv, size = place_pixels(world, cam, pts)
    spin_uv, spin_size = place_pixels(world, cam, spin_places)
    owner = size_distance(uv[:, None], size[:, None], spin_uv[None], spin_size[None]
                          ).argmin(axis=1)
    # Set down clear of furniture by WALK_PLACE_CLEARANCE_M (where the part has such
    # floor): the grid's reachable points are only just clear at its edges.
    clearance = world.floor_map.clearance_at(pts[:, 0], pts[:, 1])
    need = world.scenario.robot.radius + WALK_PLACE_CLEARANCE_M
    out = spin_places.copy()
    for j in range(len(spin_places)):
        mine = owner == j
        if not mine.any():
            continue
        # ... else the part's clearest floor, within half that margin of its clearest point.
        ok = mine & (clearance >= min(need, clearance[mine].max()
                                      - 0.5 * WALK_PLACE_CLEARANCE_M))
        centroid = pts[mine].mean(axis=0)
        out[j] = pts[ok][np.argmin(np.linalg.norm(pts[ok] - centroid, axis=1))]
    return out


def place_pixels(world: Any, cam: str, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, 2) of the robot's base centre at floor points (n, 2) and the robot's
    image size there (px, base to mast top, at least 1): where the installer sets it down."""
    robot = world.scenario.robot
    uv = np.array([world.pixel_of(cam, x, y, robot.base_height, occluded_ok=True)
                   for x, y in pts], float).reshape(-1, 2)
    top = np.array([world.pixel_of(cam, x, y, robot.mast_height, occluded_ok=True)
                    for x, y in pts], float).reshape(-1, 2)
    return uv, np.maximum(np.linalg.norm(uv - top, axis=1), 1.0)


def label_area_per_place(boxes: np.ndarray, straight: np.ndarray, place_uv: np.ndarray,
                         place_size: np.ndarray) -> np.ndarray:
    """Box area (px^2) summed over the straight-driving frames (the heading labels' input)
    nearest each place: a frame counts for the place nearest its detected box centre,
    distances in the robot's image size at the place. Area, not frames: the orientation
    network sees a far robot in few pixels, and needs more such frames to learn its heading
    (a room seen through a door, walked from one place, failed with as many labels there
    as a near place has)."""
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    ok = np.asarray(straight, bool) & np.isfinite(boxes).all(axis=1)
    b = boxes[ok]
    if not len(b) or not len(place_uv):
        return np.zeros(len(place_uv))
    centre = (b[:, :2] + b[:, 2:]) / 2
    d = np.linalg.norm(centre[:, None, :] - place_uv[None], axis=2) / place_size[None]
    area = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    return np.bincount(d.argmin(axis=1), weights=area, minlength=len(place_uv))


def commanded_yaw(t: np.ndarray, rate: float, accel: float) -> np.ndarray:
    """Yaw (rad) turned by ``t`` s after a turn at ``rate`` rad/s was commanded from rest,
    with the base's angular acceleration limit ``accel`` rad/s^2: what the install asked of
    the robot during a spin (the base's real turn differs by some per cent; the spin
    heading labels fit that scale, :func:`relay.detector.labels.spin_headings`)."""
    t = np.asarray(t, np.float64)
    t_ramp = rate / accel
    return np.where(t < t_ramp, 0.5 * accel * t ** 2,
                    0.5 * rate * t_ramp + rate * (t - t_ramp))


def collect_spins(world: Any, cam: str, root: Path, s: CollectSettings,
                  progress: Progress | None = None, log: Callable[[str], None] | None = None
                  ) -> dict[str, Any]:
    """Labelled spins for one camera into ``root/spins_<k>.npz``; skips chunks already there
    and whole, redoes damaged or missing ones (the same spin: the draws do not depend on
    which chunks exist)."""
    rng = np.random.default_rng([s.seed, 11])
    fps = world.scenario.camera(cam).fps
    q = world.scenario.sensor.jpeg_quality
    locs = spin_locations(world, cam, s.n_spins, rng)
    rate = min(s.spin_rate, world.scenario.robot.max_angular)
    accel = world.scenario.robot.angular_accel
    n_frames = math.ceil((2 * math.pi * s.spin_turns / rate + rate / accel) * fps) + 1
    written = 0
    have = set(valid_chunks(root, "spins", log))
    for k, (x, y) in enumerate(locs):
        path = Path(root) / f"spins_{k:03d}.npz"
        theta = float(rng.uniform(-math.pi, math.pi))  # drawn even when skipping: resumable
        if path in have:
            continue
        world.place_robot(float(x), float(y), theta)
        world.set_command(0.0, rate)
        frames, stamps = [], []
        first = world.truth(cam)
        for i in range(n_frames):
            if i:
                world.step(1.0 / fps)
            frames.append(world.render(cam))
            stamps.append(world.time_ns)
        last = world.truth(cam)
        world.set_command(0.0, 0.0)
        if first.bbox is None or last.bbox is None or first.center is None:
            raise RuntimeError(f"camera {cam}: spin {k} at ({x:.2f}, {y:.2f}) not in view")
        # The person's labels: two boxes and two centre clicks; the rest interpolated.
        boxes = interpolate_boxes(first.bbox, last.bbox, n_frames)
        centers = interpolate_boxes(first.center, last.center, n_frames)
        t = (np.array(stamps, np.float64) - stamps[0]) / 1e9
        save_chunk(path, **pack_jpegs(frames, q), stamp_ns=np.array(stamps, np.int64),
                   boxes=boxes.astype(np.float32), centers=centers.astype(np.float32),
                   floor_xy=np.array([x, y], np.float32),
                   yaw_cmd=commanded_yaw(t, rate, accel).astype(np.float32))
        written += 1
        if progress:
            progress("spins", k + 1, len(locs))
    return {"spin_locations": len(locs), "spin_frames": int(n_frames * len(locs)),
            "spins_written": written}


def out_of_view_positions(world: Any, cam: str, n: int, rng: np.random.Generator
                           ) -> list[tuple[float, float]]:
    """Reachable floor points where the robot is entirely out of this camera's view."""
    xs = [p[0] for r in world.scenario.rooms for p in r.polygon]
    ys = [p[1] for r in world.scenario.rooms for p in r.polygon]
    out: list[tuple[float, float]] = []
    for _ in range(200 * n):
        if len(out) >= n:
            break
        x, y = rng.uniform(min(xs), max(xs)), rng.uniform(min(ys), max(ys))
        if not world.is_reachable(x, y):
            continue
        try:
            world.place_robot(x, y, float(rng.uniform(-math.pi, math.pi)))
        except ValueError:
            continue
        t = world.truth(cam)
        if t.visible_fraction == 0.0 and t.bbox is None:
            out.append((x, y))
    return out


def collect_negatives(world: Any, cam: str, root: Path, s: CollectSettings,
                      progress: Progress | None = None, log: Callable[[str], None] | None = None
                      ) -> dict[str, Any]:
    """Frames without the robot into ``root/negatives_000.npz`` (skipped if there and
    whole)."""
    path = Path(root) / "negatives_000.npz"
    if path in valid_chunks(root, "negatives", log):
        return {"negatives": len(read_chunk(path, "negatives")["stamp_ns"])}
    rng = np.random.default_rng([s.seed, 12])
    fps = world.scenario.camera(cam).fps
    spots = out_of_view_positions(world, cam, max(4, s.n_negatives // 10), rng)
    frames, stamps = [], []
    if spots:
        for i in range(s.n_negatives):
            x, y = spots[i % len(spots)]
            world.place_robot(x, y, float(rng.uniform(-math.pi, math.pi)))
            world.step(1.0 / fps)  # new time -> new sensor noise and flicker
            frames.append(world.render(cam))
            stamps.append(world.time_ns)
            if progress and (i + 1) % 40 == 0:
                progress("negatives", i + 1, s.n_negatives)
    save_chunk(path, **pack_jpegs(frames, world.scenario.sensor.jpeg_quality),
               stamp_ns=np.array(stamps, np.int64))
    return {"negatives": len(frames)}


# -- random environment walks ---------------------------------------------------------------

def default_boundary(world: Any, cam: str, margin_px: int) -> np.ndarray:
    """HxW bool walk boundary (see module doc): drivable pixels, eroded by margin_px, where
    the whole robot stays in view (pixels of World.viewable_positions, the robot centre
    projected at base height, closed over the 5 cm grid)."""
    m = world.drivable_mask(cam)
    k = 2 * margin_px + 1
    m = cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    view = np.zeros_like(m, np.uint8)
    z = world.scenario.robot.base_height
    for x, y in world.viewable_positions(cam, margin_px=8.0):
        uv = world.pixel_of(cam, float(x), float(y), z, occluded_ok=True)
        if uv is not None:
            view[round(uv[1]), round(uv[0])] = 255
    view = cv2.morphologyEx(view, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    view = cv2.erode(view, np.ones((3, 3), np.uint8))
    return m & (view > 0)


# Part of the simulated walk's settings (a change walks again): 2, legs set down at
# walk_places instead of at the spin places.
SIM_WALK_VERSION = 2
WALK_PLACE_CLEARANCE_M = 0.1  # a walk leg's place is this clear of obstacles beyond the
# robot's radius where its part of the view has such floor (walk_places)
COVERAGE_CELLS = 6  # the walk's visit grid is this many cells on a side
DIRECTION_BINS = 4  # image directions of straight driving counted per cell: right, down, ...
YAW_SIGN_MAX_RAD = 2.6  # a turn this large or larger shows no clear sign in the image
YAW_TEACHING_MAX_RAD = 2.45  # random turns stay below this until the sign is known
TRACK_FRAMES = 10  # straight-driving centres the walker keeps
BLOCKED_WIDTHS = 0.08  # a full track that moved less than this many box widths: blocked
BLOCKED_MIN_PX = 2.0  # ... or less than this (detection noise)
GRACE_SLACK_PX = 3.0  # a centre this much further out after a turn is leaving, not noise
SCALE_MIN_BOXES = 30  # detections before the box-size model weights cells by floor area
SCALE_PIXEL_STEP = 4  # every 4th region pixel (each way) sums a cell's floor area
MIN_LEG_FRAMES = 200  # a walk leg has room for a few straight runs and turns
AIM_NOISE_RAD = 0.3  # aimed turns are off by up to this much at random: still a random walk
AIM_CANDIDATES = 600  # region pixels an aimed turn tries for a line of sight (at most)
AIM_STEP_PX = 1.0  # spacing of the line-of-sight test along a segment (px)
AIM_START_SLACK_PX = 20.0  # the segment's first px may leave the region (the centre is at
# its edge when it turns)


class BoxScale:
    """Detected box height as a plane over the image, h ~ a*u + b*v + c, fitted on the
    walk's own detections (running least squares): over a flat floor the image scale of a
    ground point is linear in its pixel (it vanishes on the horizon line), so the floor
    area one pixel shows is ~ 1 / h^2. No calibration: the detections are the ruler."""

    def __init__(self) -> None:
        self.xtx = np.zeros((3, 3))
        self.xty = np.zeros(3)
        self.n = 0
        self.h_lo, self.h_hi = math.inf, 0.0

    def add(self, center: tuple[float, float], box: Any) -> None:
        h = float(box[3]) - float(box[1])
        if not (math.isfinite(h) and h > 0):
            return
        x = np.array([center[0], center[1], 1.0])
        self.xtx += np.outer(x, x)
        self.xty += x * h
        self.n += 1
        self.h_lo, self.h_hi = min(self.h_lo, h), max(self.h_hi, h)

    def heights(self, u: np.ndarray, v: np.ndarray) -> np.ndarray | None:
        """Predicted box heights (px) at pixels, clipped to half/twice the heights seen;
        None until enough detections (or too little spread) make the plane well posed."""
        if self.n < SCALE_MIN_BOXES or np.linalg.cond(self.xtx) > 1e12:
            return None
        a, b, c = np.linalg.solve(self.xtx, self.xty)
        return np.clip(a * u + b * v + c, 0.5 * self.h_lo, 2.0 * self.h_hi)


def direction_bin(angle: Any) -> Any:
    """The DIRECTION_BINS bin of image direction(s) ``angle`` (rad): bin 0 is centred on
    +u (right), bin 1 on +v (down), and so on."""
    width = 2 * math.pi / DIRECTION_BINS
    return (np.floor((np.asarray(angle) + width / 2) / width).astype(np.int64)
            % DIRECTION_BINS)


class _Walker:
    """Image-space random walk state machine on detected centres only."""

    def __init__(self, boundary: np.ndarray, s: CollectSettings, fps: float,
                 rng: np.random.Generator):
        self.b, self.s, self.fps, self.rng = boundary, s, fps, rng
        self.turn_left = 0  # frames of turning still to do
        self.turn_w = 0.0
        self.grace = 0  # frames after a turn during which leaving the boundary is tolerated
        # ... while the centre comes back (px from the region, the least since the turn):
        # a turn that left the robot facing further out must not drive it into the wall.
        self.grace_closest = math.inf
        # px from each pixel outside the region to the region (0 inside), and from each
        # pixel inside it to the nearest pixel outside (0 outside)
        inside = (np.asarray(boundary) > 0).astype(np.uint8)
        self.outside_px = cv2.distanceTransform(1 - inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        self.inside_px = cv2.distanceTransform(inside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        self.unseen = 0
        self.straight_for = 0
        # Visits per cell of a COVERAGE_CELLS x COVERAGE_CELLS grid over the region's box.
        vv, uu = np.nonzero(boundary)
        self.box = (uu.min(), vv.min(), uu.max() + 1, vv.max() + 1) if len(uu) else None
        self.visits = np.zeros((COVERAGE_CELLS, COVERAGE_CELLS), np.int64)
        # Straight-driving frames per cell and image direction (coverage_by_direction).
        self.direction_visits = np.zeros((COVERAGE_CELLS ** 2, DIRECTION_BINS), np.int64)
        self.cell_free = np.zeros_like(self.visits, bool)
        self.sample_uv: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
        self.sample_cell = np.zeros(0, np.int64)
        if self.box is not None:
            rows, cols = self._cell(uu, vv)
            cell = (rows * COVERAGE_CELLS + cols).ravel()
            n = np.bincount(cell, minlength=COVERAGE_CELLS ** 2)
            free = n > 0
            self.cell_free = free.reshape(COVERAGE_CELLS, COVERAGE_CELLS)
            # A sample of the region's pixels and their cells: the pixels aimed turns aim
            # at, and the floor-area weights.
            pick = (uu % SCALE_PIXEL_STEP == 0) & (vv % SCALE_PIXEL_STEP == 0)
            self.sample_uv = (uu[pick].astype(float), vv[pick].astype(float))
            self.sample_cell = cell[pick]
        self.scale = BoxScale()
        self.track: list[tuple[float, float]] = []  # centres while driving straight
        self.blocked_turns = 0  # turns because the robot did not move while driving
        # How a turn shows in the image: +1 or -1 per observed turn (image direction change
        # over commanded angle), summed; a camera looking down gives -1, a mirrored one +1.
        self.yaw_votes = 0
        self.before_turn: tuple[float, float] | None = None  # (image direction, angle)

    def _cell(self, u: Any, v: Any) -> tuple[Any, Any]:
        assert self.box is not None
        u0, v0, u1, v1 = self.box
        col = np.clip(((np.asarray(u) - u0) * COVERAGE_CELLS // (u1 - u0)).astype(int), 0,
                      COVERAGE_CELLS - 1)
        row = np.clip(((np.asarray(v) - v0) * COVERAGE_CELLS // (v1 - v0)).astype(int), 0,
                      COVERAGE_CELLS - 1)
        return row, col

    def _direction(self) -> float | None:
        """Image direction (rad) the centre moved in while driving straight lately."""
        if len(self.track) < 3:
            return None
        du, dv = self.track[-1][0] - self.track[0][0], self.track[-1][1] - self.track[0][1]
        return math.atan2(dv, du) if math.hypot(du, dv) >= 3.0 else None

    def _learn_yaw_sign(self) -> None:
        """After a turn, compare the image direction change with the commanded angle."""
        now = self._direction()
        if self.before_turn is None or now is None:
            return
        before, angle = self.before_turn
        self.before_turn = None
        change = math.remainder(now - before, 2 * math.pi)
        if 0.5 < abs(angle) < YAW_SIGN_MAX_RAD and abs(change) > 0.3:  # near 180 deg unclear
            self.yaw_votes += 1 if (change > 0) == (angle > 0) else -1

    def _aimed_turn(self, center: tuple[float, float]) -> float | None:
        """Robot turn (rad) towards a pixel of the least visited part of the region that a
        straight drive from ``center`` reaches (:meth:`_aim_point`), from the direction the
        centre moved in lately; None when that direction, how turns show in the image, or
        such a pixel is not known."""
        now = self._direction()
        if now is None or self.yaw_votes == 0:
            return None
        target = self._aim_point(center)  # None too for an empty region
        if target is None:
            return None
        want = math.atan2(target[1] - center[1], target[0] - center[0])
        delta = math.remainder(want - now, 2 * math.pi)
        sign = 1.0 if self.yaw_votes > 0 else -1.0  # image change = sign * robot angle
        return sign * delta + float(self.rng.uniform(-AIM_NOISE_RAD, AIM_NOISE_RAD))

    def _aim_point(self, center: tuple[float, float]) -> tuple[float, float] | None:
        """A region pixel in sight of ``center`` (the straight image segment to it stays in
        the region: the robot centre's floor plane maps straight drives to straight image
        lines), in a cell drawn by its weight (floor or image area over 1 + visits) among
        the cells with such pixels. Aiming at a cell's mean pixel instead sends the robot
        into the wall beside a doorway when the cell lies beyond it, and a part of the view
        behind a narrow passage (a room seen through a door) is then never walked."""
        uu, vv = self.sample_uv
        if not len(uu):
            return None
        pick = (self.rng.choice(len(uu), AIM_CANDIDATES, replace=False)
                if len(uu) > AIM_CANDIDATES else np.arange(len(uu)))
        tu, tv = uu[pick], vv[pick]
        seen = self._in_sight(center, tu, tv)
        if not seen.any():
            return None
        cells = self.sample_cell[pick][seen]
        area = self._cell_area()
        area_of = area.ravel()[cells] if np.ndim(area) else np.ones(cells.size)
        weight = area_of / (1.0 + self.visits.ravel()[cells])
        if self.s.coverage_by_direction > 0:
            weight = weight * self._direction_rarity(center, tu[seen], tv[seen], cells
                                                     ) ** self.s.coverage_by_direction
        # A cell's weight, shared among its pixels in sight: cells are drawn by weight.
        share = weight / np.bincount(cells, minlength=self.visits.size)[cells]
        k = int(self.rng.choice(cells.size, p=share / share.sum()))
        return float(tu[seen][k]), float(tv[seen][k])

    def _direction_rarity(self, c: tuple[float, float], tu: np.ndarray, tv: np.ndarray,
                          cells: np.ndarray) -> np.ndarray:
        """Per target pixel, how rare the image direction from ``c`` to it is among the
        straight frames of its cell: the share a uniform spread would give over the share
        seen (add-one smoothed), so 1 for an even spread and an unvisited cell, above 1 for
        a direction the cell lacks."""
        bins = direction_bin(np.arctan2(tv - c[1], tu - c[0]))
        counts = self.direction_visits[cells]
        return (counts.sum(1) + DIRECTION_BINS) / (
            DIRECTION_BINS * (counts[np.arange(cells.size), bins] + 1.0))

    def _in_sight(self, c: tuple[float, float], tu: np.ndarray, tv: np.ndarray) -> np.ndarray:
        """Per target pixel, whether the segment from ``c`` to it stays in the region."""
        h, w = self.b.shape
        length = np.hypot(tu - c[0], tv - c[1])
        steps = max(2, math.ceil(float(length.max(initial=0.0)) / AIM_STEP_PX) + 1)
        f = np.linspace(0.0, 1.0, steps)[None, :]
        pu = np.rint(c[0] + f * (tu[:, None] - c[0])).astype(np.int64)
        pv = np.rint(c[1] + f * (tv[:, None] - c[1])).astype(np.int64)
        on = (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
        inside = np.zeros(pu.shape, bool)
        inside[on] = self.b[pv[on], pu[on]] > 0
        # The first pixels: the centre itself may lie just outside the region at a turn.
        near = f * length[:, None] <= AIM_START_SLACK_PX
        return (inside | near).all(1)

    def _cell_area(self) -> np.ndarray | float:
        """Each cell's share of the region's floor area, relative (1 everywhere until the
        box-size model is known or when weighting by image area)."""
        h = self.scale.heights(*self.sample_uv) if self.s.coverage_by_floor else None
        if h is None or not len(h):
            return 1.0
        area = np.bincount(self.sample_cell, weights=1.0 / h ** 2,
                           minlength=COVERAGE_CELLS ** 2).reshape(self.visits.shape)
        return area / area[self.cell_free].mean()

    def shortfall(self, c: tuple[float, float], width: float | None = None) -> float:
        """px the centre ``c`` lacks to be inside the region by the margin its box width
        (px) asks for (``boundary_margin_widths``); <= 0 when it is."""
        h, w = self.b.shape
        iu, iv = round(c[0]), round(c[1])
        need = self.s.boundary_margin_widths * width if width and math.isfinite(width) else 0.0
        if not (0 <= iu < w and 0 <= iv < h):  # off the image: via its nearest edge pixel
            eu, ev = min(max(iu, 0), w - 1), min(max(iv, 0), h - 1)
            return need + float(self.outside_px[ev, eu]) + abs(iu - eu) + abs(iv - ev)
        if not self.b[iv, iu]:
            return need + float(self.outside_px[iv, iu]) + 1.0
        return need - float(self.inside_px[iv, iu])  # the region's edge pixels: 1

    def _coming_back(self, shortfall: float) -> bool:
        """Whether a centre short of the region (by ``shortfall`` px) is no further from it
        than any centre since the last turn (within GRACE_SLACK_PX of detection noise)."""
        self.grace_closest = min(self.grace_closest, shortfall)
        return shortfall <= self.grace_closest + GRACE_SLACK_PX

    def _blocked(self, width: float | None) -> bool:
        """Whether the robot, driving straight for the last second (the track is full),
        moved less than BLOCKED_WIDTHS of its box width: pushing against a wall or a box
        that the boundary does not show (a door jamb the mask gets wrong). Far away, where
        the floor is foreshortened, driving away moves the centre ~0.25 widths a second."""
        if len(self.track) < TRACK_FRAMES or not width or not math.isfinite(width):
            return False
        moved = math.dist(self.track[0], self.track[-1])
        return moved < max(BLOCKED_MIN_PX, BLOCKED_WIDTHS * width)

    def restart(self) -> None:
        """The robot was set down somewhere else: no turn, grace or straight run goes on
        (its centre jumped); the visits and how turns show in the image are kept."""
        self.turn_left = self.grace = self.straight_for = self.unseen = 0
        self.grace_closest = math.inf
        self.track.clear()
        self.before_turn = None

    def _start_turn(self, angle: float) -> None:
        w = math.copysign(self.s.turn_rate, angle)
        self.turn_w = w
        self.turn_left = max(1, round(abs(angle) / self.s.turn_rate * self.fps))
        self.grace = round(1.5 * self.fps)
        self.grace_closest = math.inf
        self.straight_for = 0

    def expected_command(self) -> tuple[float, float]:
        """What :meth:`command` returns next unless that frame's detection changes the plan:
        the turn going on, else straight on (the walk renders the next frame with it while
        it detects, and again when the detection changed it)."""
        if self.turn_left > 0:
            return 0.0, self.turn_w
        return self.s.walk_speed, 0.0

    def command(self, seen: bool, center: tuple[float, float] | None,
                box: Any = None) -> tuple[float, float]:
        """(v, w) for the next frame interval given this frame's detection (its box, when
        given, teaches the walker the image scale for :attr:`CollectSettings.coverage_by_floor`)."""
        self.unseen = 0 if seen else self.unseen + 1
        cell = None  # the visit grid's cell of this frame's centre (row, col)
        if seen and center is not None and self.box is not None:
            row, col = self._cell(center[0], center[1])
            cell = int(row), int(col)
            self.visits[cell] += 1
            if box is not None and self.s.coverage_by_floor:
                self.scale.add(center, box)
        if self.turn_left > 0:
            self.turn_left -= 1
            return 0.0, self.turn_w
        lost = not seen and self.unseen >= 3
        width = float(box[2] - box[0]) if box is not None else None
        short = self.shortfall(center, width) if seen and center is not None else 0.0
        out = short > 0.0
        if self.grace > 0:
            self.grace -= 1
            if out and not self._coming_back(short):
                self.grace = 0
        blocked = self._blocked(width)
        self.blocked_turns += blocked
        if ((lost or out) and self.grace == 0) or blocked:
            aimed = None
            if not (lost or blocked) and center is not None and \
                    self.rng.random() < self.s.coverage_bias:
                aimed = self._aimed_turn(center)
            if aimed is not None:
                angle = aimed
            elif lost or blocked:  # out of sight, or against something the mask does not
                # show: turn round and come back the way it went
                angle = (math.pi + self.rng.uniform(-0.3, 0.3)) * self.rng.choice([-1, 1])
            else:  # a random turn, biased to turn away (90..270 deg) so the walk goes on;
                # until a turn has shown how turns look in the image, one of 90..140 deg,
                # whose sign the image shows (near 180 deg it does not): the aimed turns
                # need it, and a view with long straight runs has few turns to learn from.
                top = 3 * math.pi / 2 if self.yaw_votes else YAW_TEACHING_MAX_RAD
                angle = self.rng.uniform(math.pi / 2, top) * self.rng.choice([-1, 1])
            direction = self._direction()
            self.before_turn = None if direction is None else (direction, float(angle))
            self.track.clear()
            self._start_turn(float(angle))
            self.turn_left -= 1
            return 0.0, self.turn_w
        self.straight_for += 1
        if seen and center is not None and self.straight_for > self.s.settle_frames:
            self.track.append(center)
            del self.track[:-TRACK_FRAMES]  # the last second of straight driving (at 10 fps)
            direction = self._direction()
            if direction is not None and cell is not None:
                self.direction_visits[cell[0] * COVERAGE_CELLS + cell[1],
                                      direction_bin(direction)] += 1
            if self.before_turn is not None:  # until the direction after the turn shows
                self._learn_yaw_sign()
        return self.s.walk_speed, 0.0


def _label_error_summary(errs: list[np.ndarray]) -> dict[str, Any]:
    """Heading-from-motion label error against truth (deg), for the install summary."""
    e = np.concatenate(errs) if errs else np.zeros(0)
    if not e.size:
        return {"walk_labels": 0}
    return {"walk_labels": int(e.size),
            "walk_label_err_median_deg": round(float(np.median(e)), 2),
            "walk_label_err_p95_deg": round(float(np.percentile(e, 95)), 2)}


class WalkChunk:
    """The walk frames being recorded into one chunk: per frame its stamp, the detection,
    the command and whether the robot was driving straight (the heading labels' input).
    The frames themselves are kept by the caller (rendered images or received JPEGs)."""

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.stamp: list[int] = []
        self.seen: list[bool] = []
        self.center: list[tuple[float, float]] = []
        self.box: list[tuple[float, ...]] = []
        self.cmd: list[tuple[float, float]] = []
        self.straight: list[bool] = []

    def __len__(self) -> int:
        return len(self.stamp)

    def add(self, stamp_ns: int, seen: bool, center: Any, bbox: Any, v: float, w: float,
            straight: bool) -> None:
        self.stamp.append(stamp_ns)
        self.seen.append(seen)
        self.center.append(center if seen else (np.nan, np.nan))
        self.box.append(bbox if seen else (np.nan,) * 4)
        self.cmd.append((v, w))
        self.straight.append(straight)

    def save(self, path: Path, jpegs: dict[str, np.ndarray]) -> None:
        """Write the chunk (atomically, with the packed frames) and start a new one."""
        save_chunk(path, **jpegs, stamp_ns=np.array(self.stamp, np.int64),
                   seen=np.array(self.seen, bool),
                   det_center=np.array(self.center, np.float32),
                   det_box=np.array(self.box, np.float32),
                   cmd=np.array(self.cmd, np.float32),
                   straight=np.array(self.straight, bool))
        self.clear()


def _walk_frame(world: Any, cam: str, quality: int) -> tuple[np.ndarray, Any, int]:
    """The camera's frame now as sent (JPEG), the truth (scoring only) and the stamp."""
    return encode_jpeg(world.render(cam), quality), world.truth(cam), world.time_ns


def _step_and_frame(world: Any, cam: str, quality: int, command: tuple[float, float],
                    dt_s: float) -> tuple[np.ndarray, Any, int]:
    world.set_command(*command)
    world.step(dt_s)
    return _walk_frame(world, cam, quality)


def collect_walk(world: Any, cam: str, root: Path, detector: Any, s: CollectSettings,
                 boundary: np.ndarray | None = None, start_xy: tuple[float, float] | None = None,
                 progress: Progress | None = None, log: Callable[[str], None] | None = None,
                 ahead: bool = False) -> dict[str, Any]:
    """Random walk driven by ``detector`` (a :class:`relay.detector.model.Detector`).

    Writes ``root/walk_<k>.npz`` chunks of ``chunk_frames``; existing whole chunks count
    towards ``walk_frames`` (a rerun continues where an interrupted one stopped, with a new
    walk; damaged chunks are removed and their frames collected again).
    The walk has ``s.walk_starts`` legs (fewer when a leg would be shorter than
    ``MIN_LEG_FRAMES``), each from one of as many places spread over the view
    (:func:`walk_places` of as many :func:`spin_locations`), then ``s.walk_extra_legs``
    more of the same length, each from the place with the least labelled box area so far
    (:func:`label_area_per_place`, on the detections); or one leg from ``start_xy`` alone
    when given. The walker keeps what it learnt (visits, how turns show) from one leg to
    the next. If the robot stays unseen for 10 s it is put back where its leg started (the
    installer). ``ahead``: render each next frame on a second thread while the frame
    before it is detected (a second core's worth of speed; the same walk).
    """
    root = Path(root)
    done = valid_chunks(root, "walk", log)
    # What the walk saw so far, frame by frame (the chunks on disk, then this run's): the
    # extra legs' places are chosen from it, the same again when a rerun resumes.
    boxes: list[np.ndarray] = []
    straights: list[np.ndarray] = []
    for path in done:
        chunk_arrays = read_chunk(path, "walk")
        boxes.append(np.asarray(chunk_arrays["det_box"], float).reshape(-1, 4))
        straights.append(np.asarray(chunk_arrays["straight"], bool))
    have = sum(len(b) for b in boxes)
    k = int(done[-1].stem.rsplit("_", 1)[1]) + 1 if done else 0  # never over a whole chunk
    rng = np.random.default_rng([s.seed, 13, k])
    fps = world.scenario.camera(cam).fps
    q = world.scenario.sensor.jpeg_quality
    if boundary is None:
        boundary = default_boundary(world, cam, s.boundary_margin_px)
    # The places come from their own generator: the same whichever chunk a rerun starts at.
    n_spread = max(1, min(s.walk_starts, s.walk_frames // MIN_LEG_FRAMES))
    n_legs = n_spread + max(0, min(s.walk_extra_legs, s.walk_frames // MIN_LEG_FRAMES - n_spread))
    if start_xy is not None:
        places, n_legs = np.array([start_xy], float), 1
    else:
        places = walk_places(world, cam, spin_locations(
            world, cam, n_spread, np.random.default_rng([s.seed, 14])))
    place_uv, place_size = place_pixels(world, cam, places)
    leg_places: list[int] = []

    def leg_of(frame: int) -> int:
        return min(frame * n_legs // max(s.walk_frames, 1), n_legs - 1)

    def place_of(leg: int) -> int:
        while len(leg_places) <= leg:
            j = len(leg_places)
            if j < n_spread:
                leg_places.append(j)
                continue
            first = -(-j * max(s.walk_frames, 1) // n_legs)  # the leg's first frame
            b = np.concatenate(boxes or [np.zeros((0, 4))])[:first]
            st = np.concatenate(straights or [np.zeros(0, bool)])[:first]
            area = label_area_per_place(b, st, place_uv, place_size)
            leg_places.append(int(np.argmin(area)))
        return leg_places[leg]

    def set_down(leg: int) -> None:  # the installer puts the robot at the leg's place
        x, y = places[place_of(leg)]
        world.place_robot(float(x), float(y), float(rng.uniform(-math.pi, math.pi)))

    leg = leg_of(have)
    set_down(leg)
    walker = _Walker(boundary, s, fps, rng)
    jpegs: list[np.ndarray] = []  # the frames as sent: what the detector saw, and is stored
    chunk = WalkChunk()
    resets, t0, err, missed = 0, time.perf_counter(), [], 0
    true_heading: list[float] = []  # scoring only: the labels' error in the summary
    label_err: list[np.ndarray] = []
    n_new = max(0, s.walk_frames - have)
    # With ``ahead`` the next frame is rendered on a second thread while this one is
    # detected, with the command the walker gives unless the detection changes its plan
    # (:meth:`_Walker.expected_command`); when it does (a turn starts, the robot is put back)
    # the world goes back and renders it again. The frames are the same either way.
    pool = ThreadPoolExecutor(1, thread_name_prefix="walk-render") if ahead else None
    frame = _walk_frame(world, cam, q) if n_new else None
    guesses = guessed_wrong = 0
    try:
        for i in range(n_new):
            assert frame is not None
            jpeg, t, stamp = frame
            jpegs.append(jpeg)
            guess = walker.expected_command()
            guessed = None
            if pool is not None and i < n_new - 1 and leg_of(have + i + 1) == leg:
                before = world.snapshot()
                guessed = pool.submit(_step_and_frame, world, cam, q, guess, 1.0 / fps)
                guesses += 1
            o = detector.detect(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), with_heading=False)
            v, w = walker.command(o.seen, o.center, o.bbox)
            straight = w == 0.0 and walker.straight_for > s.settle_frames
            # t: scoring the detections only (summary), never acted on
            if o.seen and t.visible and t.center is not None:
                err.append(math.dist(o.center, t.center))
            true_heading.append(t.heading_img if t.heading_img is not None else math.nan)
            missed += (not o.seen) and t.visible_fraction >= 0.99
            chunk.add(stamp, o.seen, o.center, o.bbox, v, w, straight)
            boxes.append(np.array([o.bbox if o.seen else (np.nan,) * 4], float))
            straights.append(np.array([straight]))
            frame = guessed.result() if guessed is not None else None
            put_back = walker.unseen > 10 * fps
            if frame is not None and (put_back or (v, w) != guess):
                world.restore(before)
                frame, guessed_wrong = None, guessed_wrong + 1
            if put_back:
                set_down(leg)
                walker.unseen, resets = 0, resets + 1
            if leg_of(have + i + 1) != leg and i < n_new - 1:  # the next leg, from its place
                leg = leg_of(have + i + 1)
                set_down(leg)
                walker.restart()
            if frame is None:
                world.set_command(v, w)
                world.step(1.0 / fps)
                frame = _walk_frame(world, cam, q) if i < n_new - 1 else None
            if len(chunk) >= s.chunk_frames or i == n_new - 1:
                lab = headings_from_segments(np.array(chunk.center, np.float64),
                                             np.array(chunk.stamp, np.int64),
                                             np.array(chunk.straight, bool))
                chunk.save(root / f"walk_{k:03d}.npz", pack_encoded(jpegs))
                jpegs.clear()
                ok = np.isfinite(lab)
                label_err.append(np.degrees(np.abs(wrap_angle(lab[ok] -
                                                              np.array(true_heading)[ok]))))
                true_heading.clear()
                k += 1
                if progress:
                    progress("walk", have + i + 1, s.walk_frames)
    finally:
        if pool is not None:  # an interrupted walk: the render going on ends first
            pool.shutdown(wait=True)
    world.set_command(0.0, 0.0)
    return {"walk_frames": int(s.walk_frames), "walk_new": n_new, "walk_resets": resets,
            "walk_starts": len(places), "walk_legs": n_legs,
            "walk_leg_places": [place_of(j) for j in range(n_legs)],
            "walk_s": round(time.perf_counter() - t0, 1),
            "walk_center_err_median_px": float(np.median(err)) if err else None,
            "walk_seen_share": round(len(err) / max(n_new, 1), 3),
            "walk_missed_fully_visible": int(missed),
            **_label_error_summary(label_err),
            "walk_blocked_turns": walker.blocked_turns,
            "walk_rendered_ahead": guesses - guessed_wrong, "walk_rendered_again": guessed_wrong,
            "collisions": len(world.collisions)}
