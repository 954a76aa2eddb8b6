"""Training loops for the position detector, refiner and orientation estimator, and the
whole simulated install of one camera (:func:`install_camera`).

Each loop: fixed seeds, on-the-fly augmentation (brightness/contrast, Gaussian noise,
small shifts and scales, horizontal flips with labels flipped), a held-out split made of
contiguous frames (the last ``val_fraction`` of every chunk: neighbouring frames are near
copies, so a random split would leak), evaluation every ``eval_every`` steps, early
stopping after ``patience`` evaluations without improvement (the best weights are kept),
and a budget of CPU time. Progress goes to a callback ``(stage, step, total, info)``; the
default prints one line per evaluation.

The PositionNet is fully convolutional, so it is trained on ``patch`` x ``patch`` patches
of the downscaled frame (a third of the pixels of a whole frame per sample) and applied to
whole frames.

Five spins show the robot at five places only; without more, the detector misses it where
it looks smaller than in any spin (far floor near the top of the view). So the position
set (for the PositionNet and the refiner) gets ``paste_frames`` copy-paste frames: the robot
cut from spin frames by background subtraction, scaled by the size-by-image-row line the
spins give, pasted onto robot-free frames at random places (:func:`pasted_frames`). The
held-out frames stay real.

The orientation estimator learns from the walk's heading-from-motion labels
(:func:`relay.detector.labels.headings_from_segments`, one robust line fit per straight
run: labels within a fraction of a degree of truth). A walk labels only as many distinct
headings as it has straight runs, and each place of the view is crossed in few directions,
so two things keep the estimator from memorising "this place -> that heading": its crops
show the robot on grey (the empty scene subtracted, :func:`relay.detector.model.mask_crop`),
and they are turned by up to ``orient_rotate_deg`` with the label turned alike. Its held-out
set is whole straight runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import itertools
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from relay.detector.collect import (
    CollectSettings,
    collect_negatives,
    collect_spins,
    collect_walk,
    load_kind,
    unpack_jpegs,
)
from relay.detector.labels import headings_from_segments, spin_headings, wrap_angle
from relay.detector.model import (
    BACKGROUND_MIN_FRAMES,
    REFINE_OUT,
    Detector,
    DetectorConfig,
    DetectorModel,
    bin_centres,
    crop_square,
    crop_window,
    decode_heading,
    downscale,
    mask_crop,
    mask_crops,
    orientation_crop,
    save_checkpoint,
    to_tensor,
)

Callback = Callable[[str, int, int, dict[str, float]], None]


@dataclass(frozen=True)
class TrainSettings:
    seed: int = 0
    batch: int = 32
    lr: float = 2e-3  # AdamW peak, after linear warm-up, cosine decay to 5 %
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    max_steps: int = 1500
    # Steps of the orientation estimator (its spin stage: half as many); 0 = max_steps. Its
    # steps are the cheapest (small crops), and heading needs more of them than position.
    orientation_steps: int = 0
    # Steps of the refiner; 0 = max_steps. Its 64x64 crops make its steps cheap (about half
    # a position step), and the centre's precision comes from it: a short position budget
    # need not cut it short too.
    refiner_steps: int = 0
    max_seconds: float = 40.0  # s of CPU time of this process per model (see _Loop)
    eval_every: int = 100  # steps
    patience: int = 4  # evaluations without improvement before stopping
    val_fraction: float = 0.15
    patch: int = 80  # px of the downscaled frame per PositionNet training sample
    neg_share: float = 0.3  # share of position/refiner samples without the robot
    threads: int = 0  # cores of this install; 0 = every core (parallel installs share them
    # out). With two or more, its work runs two ways at once (side_by_side), torch on half
    # of them: the networks are the same on one core and on two
    orient_rotate_deg: float = 45.0  # orientation crops turned by up to this (deg)
    paste_frames: int = 300  # synthetic position frames: spin robots pasted elsewhere
    # Orientation crops squashed vertically by up to exp(+-orient_squash) (label squashed
    # alike) and shown at up to 1/orient_blur of their resolution: the walk covers part of
    # the view only, and elsewhere the robot is seen at another angle (foreshortening) and
    # size (far robots are a few dozen px, upsampled into the crop). 0 / 1: off.
    orient_squash: float = 0.0
    orient_blur: float = 1.0
    # The orientation estimator is evaluated, kept and saved as the exponential moving
    # average of its weights with this decay per step (0 = the weights as trained): its
    # held-out error swings by several degrees from one evaluation to the next, and which
    # swing the best evaluation caught made one install's heading p95 12 deg, another's 38.
    orient_ema: float = 0.99

    def steps_of(self, net: str) -> int:
        """The step budget of ``net`` ("refiner" or "orientation"): its own
        ``<net>_steps`` where set (not 0), else ``max_steps``."""
        return getattr(self, f"{net}_steps") or self.max_steps


def torch_threads(threads: int, share: int = 1) -> int:
    """The cores for ``threads`` (0: every core, divided among ``share`` installs running
    side by side)."""
    if threads > 0:
        return threads
    import os

    return max(1, (os.cpu_count() or 1) // max(1, share))


def side_by_side(threads: int) -> bool:
    """Whether an install with ``threads`` cores (0: every core) runs its work two ways at
    once: the position net and the refiner trained at the same time, each batch built on a
    thread of its own while the step before it trains. Both use half the cores each."""
    return torch_threads(threads) >= 2


def task_threads(threads: int) -> int:
    """torch's threads for one piece of an install's work: half its cores when it runs its
    work side by side (:func:`side_by_side`), else all (one). On two cores, then, every
    network trains and detects on one torch thread, as in an install on one core: an
    install bounded by steps is the same, bit for bit, on one core or two (a CPU-time
    budget that binds stops where the load puts it, see :class:`_Loop`)."""
    cores = torch_threads(threads)
    return max(1, cores // 2) if side_by_side(threads) else cores


def print_progress(stage: str, step: int, total: int, info: dict[str, float]) -> None:
    txt = " ".join(f"{k}={v:.4g}" for k, v in info.items())
    print(f"[{stage}] step {step}/{total} {txt}", flush=True)


# -- augmentation ---------------------------------------------------------------------------

NOISE_BANK_SEED = 0x5EED  # the sensor-noise bank's seed: the same bank in every process


@functools.cache
def _noise_bank(size: int) -> np.ndarray:
    return np.random.default_rng(NOISE_BANK_SEED).standard_normal(size, dtype=np.float32)


def photometric(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """uint8 (B, H, W, 3) -> float32 in [0, 255]: per-sample contrast, brightness, colour
    gain and Gaussian noise (sensor noise and exposure flicker of other days).

    Each sample's unit noise is a window at a random place in one fixed bank of normal
    draws, several samples long: drawing it afresh took three quarters of the time of an
    orientation batch.
    """
    b = x.shape[0]
    y = x.astype(np.float32, order="C")  # C order: the row view below must be a view
    if b == 0:
        return y
    mean = y.mean(axis=(1, 2, 3), keepdims=True)
    contrast = rng.uniform(0.75, 1.3, (b, 1, 1, 1)).astype(np.float32)
    bright = rng.uniform(-25, 25, (b, 1, 1, 1)).astype(np.float32)
    gain = rng.uniform(0.92, 1.08, (b, 1, 1, 3)).astype(np.float32)
    sigma = rng.uniform(0, 5, b).astype(np.float32)
    # ((y - mean) * contrast + mean + bright) * gain, in two passes, each with its
    # per-sample (1, 1, 3) factors laid out along a whole row: numpy broadcasts a length-3
    # last axis element by element, four times slower (the same float32 products).
    h, w = y.shape[1:3]
    rows = y.reshape(b, h, w * 3)
    rows *= _along_row(contrast * gain, w)
    rows += _along_row((mean * (1 - contrast) + bright) * gain, w)
    n = y[0].size
    bank = _noise_bank(max(1 << 22, 8 * n))
    for k, start in enumerate(rng.integers(0, bank.size - n, b)):
        y[k] += bank[start:start + n].reshape(y.shape[1:]) * sigma[k]
    return np.clip(y, 0, 255, out=y)


def _along_row(per_channel: np.ndarray, width: int) -> np.ndarray:
    """(B, 1, 1, 3) or (B, 1, 1, 1) factors -> (B, 1, width * 3), as they fall on a row of
    (B, H, width, 3) images."""
    b = per_channel.shape[0]
    return np.ascontiguousarray(np.broadcast_to(per_channel, (b, 1, width, 3))).reshape(
        b, 1, width * 3)


def _to_input(y: np.ndarray) -> torch.Tensor:
    """float (B, H, W, 3) in [0, 255] -> network input (B, 3, H, W) in [-0.5, 0.5]."""
    # Channels last: the layout the HxWx3 images already have, and the one torch's CPU
    # convolutions train fastest in (benchmarks/bench_train_layout.py: 11-30 % faster).
    return (torch.from_numpy(y).permute(0, 3, 1, 2).div_(255.0).sub_(0.5)
            .contiguous(memory_format=torch.channels_last))


# -- datasets ---------------------------------------------------------------------------------

@dataclass
class PositionData:
    """Full-res frames with robot labels (centres/boxes NaN for negatives)."""

    frames: list[np.ndarray]
    centers: np.ndarray  # (N, 2) px
    boxes: np.ndarray  # (N, 4) px
    val: np.ndarray  # (N,) bool held-out


@dataclass
class OrientData:
    frames: Sequence[np.ndarray]  # full frames (a list, or JpegFrames)
    boxes: np.ndarray  # (N, 4) detected boxes, px
    heading: np.ndarray  # (N,) rad labels from motion
    val: np.ndarray
    background: np.ndarray | None = None  # the empty scene, for masked crops
    # The context crops (:func:`_orient_context`) of the first frames, as (the settings
    # that made them, the boxes they were cut at, the background, crops): the spin stage's
    # set starts with the walk's frames, whose crops (a JPEG decode and a masking each) are
    # then not made twice.
    context: tuple[tuple[Any, ...], np.ndarray, np.ndarray | None, np.ndarray] | None = \
        dataclasses.field(default=None, repr=False)


def _split(n: int, frac: float) -> np.ndarray:
    v = np.zeros(n, bool)
    k = round(n * frac)
    if k and n - k >= 1:
        v[n - k:] = True
    return v


def position_data(root: Path, val_fraction: float, paste_frames: int = 0,
                  seed: int = 0) -> PositionData:
    """Spin and negative chunks of one camera as one labelled set, plus ``paste_frames``
    training frames with a spin robot pasted elsewhere (:func:`pasted_frames`)."""
    frames, centers, boxes, val = [], [], [], []
    for ch in load_kind(root, "spins"):
        f = unpack_jpegs(ch)
        frames += f
        centers.append(ch["centers"])
        boxes.append(ch["boxes"])
        val.append(_split(len(f), val_fraction))
    for ch in load_kind(root, "negatives"):
        f = unpack_jpegs(ch)
        frames += f
        centers.append(np.full((len(f), 2), np.nan, np.float32))
        boxes.append(np.full((len(f), 4), np.nan, np.float32))
        val.append(_split(len(f), val_fraction))
    if not frames:
        raise RuntimeError(f"{root}: no spin or negative chunks")
    data = PositionData(frames, np.concatenate(centers).astype(np.float64),
                        np.concatenate(boxes).astype(np.float64), np.concatenate(val))
    if paste_frames > 0:
        add = pasted_frames(data, background_image(root), paste_frames,
                            np.random.default_rng([seed, 51]))
        if add is not None:
            data = PositionData(data.frames + add.frames, np.r_[data.centers, add.centers],
                                np.r_[data.boxes, add.boxes], np.r_[data.val, add.val])
    return data


# -- copy-paste augmentation ----------------------------------------------------------------
#
# Five spins show the robot at five places; far parts of the floor (small robot near the
# top of the view) are never seen, and the detector misses the robot there. The camera is
# fixed, so the empty scene is known: the robot is cut from spin frames by background
# subtraction, scaled by the size the spins show at each image row, and pasted onto
# robot-free frames at new places, labelled where it was pasted.

@dataclass(frozen=True)
class Cutout:
    """The robot of one spin frame: a window of the frame with its alpha mask."""

    rgb: np.ndarray  # (h, w, 3) uint8
    alpha: np.ndarray  # (h, w) float32 in [0, 1]
    center: np.ndarray  # (2,) labelled centre, window px
    box: np.ndarray  # (4,) labelled box, window px
    v: float  # labelled centre row in the frame (px)


def robot_cutout(frame: np.ndarray, background: np.ndarray, box: np.ndarray,
                 center: np.ndarray, lo: float = 6.0, hi: float = 18.0) -> Cutout | None:
    """The robot of a labelled frame, or None where background subtraction does not find
    it (occluded, or looks like the floor). The mask is the connected blob of pixels that
    differ from the empty scene nearest the labelled centre, so sensor noise and other
    changes elsewhere in the window are left behind."""
    h, w = frame.shape[:2]
    side = max(box[2] - box[0], box[3] - box[1])
    pad = 0.3 * side + 3
    x0, y0 = max(0, math.floor(box[0] - pad)), max(0, math.floor(box[1] - pad))
    x1, y1 = min(w, math.ceil(box[2] + pad)), min(h, math.ceil(box[3] + pad))
    if x1 - x0 < 4 or y1 - y0 < 4:
        return None
    f = frame[y0:y1, x0:x1].astype(np.float32)
    b = background[y0:y1, x0:x1].astype(np.float32)
    gain = float(np.median(f.sum(2) + 1.0) / max(np.median(b.sum(2) + 1.0), 1.0))
    diff = np.abs(f - gain * b).max(2)
    on = cv2.morphologyEx((diff > (lo + hi) / 2).astype(np.uint8), cv2.MORPH_CLOSE,
                          np.ones((5, 5), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(on, connectivity=8)
    if n < 2:
        return None
    ys, xs = np.nonzero(lab)
    cu, cv_ = center[0] - x0, center[1] - y0
    k = int(lab[ys, xs][np.argmin((xs - cu) ** 2 + (ys - cv_) ** 2)])
    blob = lab == k
    area = (box[2] - box[0]) * (box[3] - box[1])
    if stats[k, cv2.CC_STAT_AREA] < 0.25 * area:
        return None  # most of the robot not found: occluded or floor-coloured
    blob = cv2.dilate(blob.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    alpha = np.clip((diff - lo) / max(hi - lo, 1e-3), 0.0, 1.0)
    alpha = np.where(blob, np.maximum(alpha, cv2.erode(blob.astype(np.uint8),
                                                       np.ones((3, 3), np.uint8))), 0.0)
    return Cutout(frame[y0:y1, x0:x1].copy(), alpha.astype(np.float32),
                  np.array([cu, cv_]), np.asarray(box, np.float64) - (x0, y0, x0, y0),
                  float(center[1]))


def size_by_row(data: PositionData) -> tuple[float, float] | None:
    """(a, b) of the robot's image size s = a v + b (s = sqrt of the box area, v the centre
    row) fitted over the spins (one point per place), or None without a usable fit. On a
    flat floor seen by a pinhole camera the size falls linearly towards the horizon."""
    lab = np.isfinite(data.centers[:, 0])
    if lab.sum() < 2:
        return None
    v = data.centers[lab, 1]
    s = np.sqrt(np.prod(data.boxes[lab, 2:] - data.boxes[lab, :2], axis=1))
    # One point per place: frames are grouped by rounded centre.
    keys = np.round(data.centers[lab] / 4.0)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    pv = np.array([v[inv == g].mean() for g in range(inv.max() + 1)])
    ps = np.array([s[inv == g].mean() for g in range(inv.max() + 1)])
    if len(pv) < 2 or np.ptp(pv) < 20:
        return None
    a, b = np.polyfit(pv, ps, 1)
    return (float(a), float(b)) if a > 0 else None


def paste(base: np.ndarray, cut: Cutout, center: np.ndarray, scale: float,
          brightness: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``base`` with the cutout scaled by ``scale`` about its centre and moved so that the
    centre lands on ``center`` (full-res px); returns (frame, box)."""
    h, w = base.shape[:2]
    ch, cw = cut.alpha.shape
    # Window px j -> frame px center + scale * (j - cut.center); ROI at (ox, oy).
    ox = math.floor(center[0] - scale * cut.center[0]) - 1
    oy = math.floor(center[1] - scale * cut.center[1]) - 1
    rw, rh = math.ceil(scale * cw) + 3, math.ceil(scale * ch) + 3
    m = np.array([[scale, 0, center[0] - ox - scale * cut.center[0]],
                  [0, scale, center[1] - oy - scale * cut.center[1]]])
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    rgb = cv2.warpAffine(cut.rgb, m, (rw, rh), flags=interp, borderMode=cv2.BORDER_REPLICATE)
    al = cv2.warpAffine(cut.alpha, m, (rw, rh), flags=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)[..., None]
    out = base.copy()
    fx0, fy0, fx1, fy1 = max(ox, 0), max(oy, 0), min(ox + rw, w), min(oy + rh, h)
    if fx1 > fx0 and fy1 > fy0:
        a = al[fy0 - oy:fy1 - oy, fx0 - ox:fx1 - ox]
        r = rgb[fy0 - oy:fy1 - oy, fx0 - ox:fx1 - ox].astype(np.float32) * brightness
        roi = out[fy0:fy1, fx0:fx1].astype(np.float32)
        out[fy0:fy1, fx0:fx1] = np.clip(a * r + (1 - a) * roi, 0, 255).astype(np.uint8)
    box = np.r_[center + scale * (cut.box[:2] - cut.center),
                center + scale * (cut.box[2:] - cut.center)]
    return out, box


def pasted_frames(data: PositionData, background: np.ndarray, n: int,
                  rng: np.random.Generator, every: int = 3, row_scale: float = 30.0
                  ) -> PositionData | None:
    """``n`` training frames (val False): a robot cut from a training spin frame (every
    ``every``-th) pasted on a robot-free frame (a negative, else the empty scene) at a
    random place whose row gives the size (:func:`size_by_row`), from half the smallest
    size the spins show down the view to the bottom of the frame, fully inside it.

    The cutout is drawn with weight exp(-|row difference| / ``row_scale`` px) from the
    spins: a robot seen from another row is seen at another angle, and its centre (on the
    base, near the bottom of a far robot's box and near the middle of a near one's) sits
    elsewhere in its box; a near robot shrunk into a far row would teach a centre several
    px too high. Fewer frames where the robot fits few places; None when no robot can be
    cut out or placed."""
    h, w = background.shape[:2]
    lab = np.nonzero(~data.val & np.isfinite(data.centers[:, 0]))[0][::every]
    cuts = [c for i in lab if (c := robot_cutout(data.frames[i], background, data.boxes[i],
                                                 data.centers[i])) is not None]
    if not cuts:
        return None
    cut_rows = np.array([c.v for c in cuts])
    negs = np.nonzero(~np.isfinite(data.centers[:, 0]))[0]
    fit = size_by_row(data)
    sizes = np.sqrt(np.prod(data.boxes[lab, 2:] - data.boxes[lab, :2], axis=1))
    if fit is not None:
        a, b = fit
        v_top = max(0.0, (0.5 * float(sizes.min()) - b) / a)
    else:
        v_top = 0.0
    v_top = min(v_top, h - 1.0)
    frames, centers, boxes = [], [], []
    for _ in range(50 * n):  # bounded: a robot as large as the frame fits nowhere
        if len(frames) >= n:
            break
        c = np.array([rng.uniform(0, w), rng.uniform(v_top, h)])
        d = np.abs(cut_rows - c[1])
        p = np.exp(-(d - d.min()) / row_scale)
        cut = cuts[rng.choice(len(cuts), p=p / p.sum())]
        if fit is not None:
            scale = (fit[0] * c[1] + fit[1]) / (fit[0] * cut.v + fit[1])
        else:
            scale = math.exp(rng.normal(0, 0.2))
        if not 0.35 <= scale <= 1.3:  # far from the source size: blur / too few px
            continue
        box = np.r_[c + scale * (cut.box[:2] - cut.center),
                    c + scale * (cut.box[2:] - cut.center)]
        if not (box[0] >= 1 and box[1] >= 1 and box[2] <= w - 2 and box[3] <= h - 2):
            continue
        base = data.frames[negs[rng.integers(len(negs))]] if negs.size else background
        f, box = paste(base, cut, c, scale, float(rng.uniform(0.9, 1.1)))
        frames.append(f)
        centers.append(c)
        boxes.append(box)
    if not frames:
        return None
    return PositionData(frames, np.array(centers), np.array(boxes),
                        np.zeros(len(frames), bool))


def background_image(root: Path, max_frames: int = 41) -> np.ndarray:
    """The empty scene of a fixed camera: per-pixel median of the negative frames (the robot
    out of view), or, without negatives, of spin frames (the robot stands at several places,
    so each pixel shows it in a minority of them)."""
    pick: list[np.ndarray] = []
    for kind in ("negatives", "spins"):
        for ch in load_kind(root, kind):
            n = len(ch["stamp_ns"])
            step = max(1, n // 12) if kind == "spins" else 1
            pick += [ch | {"_i": i} for i in range(0, n, step)]  # type: ignore[operator]
        if len(pick) >= BACKGROUND_MIN_FRAMES:
            break
    if not pick:
        raise RuntimeError(f"{root}: no frames for the background")
    sel = [pick[i] for i in np.linspace(0, len(pick) - 1, min(max_frames, len(pick))).round()
           .astype(int)]
    frames = [cv2.imdecode(c["jpeg"][c["jpeg_off"][c["_i"]]:c["jpeg_off"][c["_i"] + 1]],
                           cv2.IMREAD_COLOR) for c in sel]
    return np.median(np.stack(frames), axis=0).astype(np.uint8)


class JpegFrames(Sequence):
    """Frames of chunks kept as their JPEG bytes, decoded on access (same pixels as
    :func:`relay.detector.collect.unpack_jpegs`)."""

    def __init__(self) -> None:
        self._blobs: list[np.ndarray] = []

    def add(self, chunk: dict[str, np.ndarray], idx: np.ndarray) -> None:
        data, off = chunk["jpeg"], chunk["jpeg_off"]
        self._blobs += [data[off[i]:off[i + 1]].copy() for i in idx]

    def extend(self, other: JpegFrames) -> None:
        self._blobs += other._blobs

    def __len__(self) -> int:
        return len(self._blobs)

    def __getitem__(self, i: int) -> np.ndarray:  # type: ignore[override] (no slices)
        return cv2.imdecode(self._blobs[i], cv2.IMREAD_COLOR)


def orient_data(root: Path, val_fraction: float, background: np.ndarray | None = None,
                **label_kw: Any) -> OrientData:
    """Walk chunks with heading labels from motion (frames without a label dropped).

    The held-out split is whole straight runs, spread over the walk (``val_fraction`` of
    the labelled frames): frames of one run share their label and look alike, so a split
    inside a run would leak. Frames stay JPEG until used (:class:`JpegFrames`): training
    reads each once (:func:`_orient_context`), and a long walk would not fit decoded.
    """
    frames: JpegFrames = JpegFrames()
    boxes, heading, val = [], [], []
    for ch in load_kind(root, "walk"):
        h = headings_from_segments(ch["det_center"], ch["stamp_ns"], ch["straight"],
                                   **label_kw)
        keep = np.nonzero(np.isfinite(h))[0]
        if not keep.size:
            continue
        frames.add(ch, keep)
        boxes.append(ch["det_box"][keep])
        heading.append(h[keep])
        val.append(keep)
    if not frames:
        raise RuntimeError(f"{root}: no heading labels in the walk chunks")
    return OrientData(frames, np.concatenate(boxes).astype(np.float64),
                      np.concatenate(heading), np.concatenate(_run_split(val, val_fraction)),
                      background)


def with_spin_headings(walk: OrientData, root: Path, model: DetectorModel,
                       val_fraction: float) -> OrientData:
    """The walk's orientation set plus the spin frames of ``root``, labelled by
    :func:`spin_headings` fitted to ``model``'s answers (spins recorded with their
    commanded turn, ``yaw_cmd``); each spin's last ``val_fraction`` of frames held out."""
    if not isinstance(walk.frames, JpegFrames):
        raise TypeError("with_spin_headings: the walk set's frames must be JpegFrames")
    frames = JpegFrames()
    frames.extend(walk.frames)
    boxes, heading, val = [walk.boxes], [walk.heading], [walk.val]
    for ch, labels in spin_heading_labels(root, model):
        frames.add(ch, np.arange(len(labels)))
        boxes.append(ch["boxes"].astype(np.float64))
        heading.append(labels)
        val.append(_split(len(labels), val_fraction))
    return OrientData(frames, np.concatenate(boxes), np.concatenate(heading),
                      np.concatenate(val), walk.background, walk.context)


def spin_heading_labels(root: Path, model: DetectorModel
                        ) -> list[tuple[dict[str, np.ndarray], np.ndarray]]:
    """(spin chunk, image heading of each frame) for the spins of ``root`` whose
    orientation-estimator answers (``model``'s, on crops of the labelled boxes) fit one
    local floor-to-image map over the commanded turn (:func:`spin_headings`)."""
    cfg = model.cfg
    det = Detector(model, "spin-labels")
    bg = det.background
    out = []
    for ch in load_kind(root, "spins"):
        if "yaw_cmd" not in ch:
            continue  # recorded without its commanded turn (an older or a hand-driven spin)
        est = np.array([det.heading_estimate(orientation_crop(
            f, bg, *crop_window(box, cfg.orient_margin, cfg.crop_pad), cfg)).heading
            for f, box in zip(unpack_jpegs(ch), ch["boxes"], strict=True)])
        fit = spin_headings(est, ch["yaw_cmd"])
        if fit is not None:
            out.append((ch, fit.labels))
    return out


def _run_split(runs: list[np.ndarray], frac: float) -> list[np.ndarray]:
    """Held-out masks, one per chunk, over its labelled frames: whole runs (arrays of
    labelled frame indices) go to the held-out set while it holds less than ``frac`` of the
    labelled frames seen so far, so it spreads over the walk."""
    out, total, held = [], 0, 0
    for keep in runs:
        v = np.zeros(len(keep), bool)
        starts = np.r_[0, np.nonzero(np.diff(keep) > 1)[0] + 1, len(keep)]
        for a, b in itertools.pairwise(starts):
            total += b - a
            if held < frac * total - 0.5 * (b - a):
                v[a:b] = True
                held += b - a
        out.append(v)
    return out


# -- loss helpers -------------------------------------------------------------------------------

def focal_loss(logit: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet penalty-reduced focal loss, normalised by the number of robots (>= 1)."""
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_l = -torch.log(p) * (1 - p) ** 2 * pos
    neg_l = -torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * (1 - pos)
    return (pos_l.sum() + neg_l.sum()) / pos.sum().clamp(min=1.0)


def _wait(event: threading.Event) -> None:
    """Wait for ``event`` in short waits, so that a Ctrl-C is taken at once however the
    platform's locks take signals."""
    while not event.wait(0.05):
        pass


class Cancelled(RuntimeError):
    """A training loop stopped because the work beside it failed or was interrupted."""


class _CpuShares:
    """This process's CPU time, shared out equally among the training loops running at the
    same time: each loop's budget (:class:`_Loop`) counts its share, so a net trained beside
    another (:func:`train_position_and_refiner`) gets about the CPU time it gets alone (the
    batch builders' threads are in the process's time; an equal split is exact when the
    two cost alike). Where a budget binds, two nets trained at once are then not bit for
    bit those trained one after the other; bounded by steps (the demo) they are."""

    def __init__(self, clock: Callable[[], float] = time.process_time) -> None:
        self.clock = clock
        self.lock = threading.Lock()
        self.running: dict[int, float] = {}  # loop -> its CPU s so far
        self.last = clock()
        self.ids = itertools.count()

    def _advance(self) -> None:
        now = self.clock()
        if self.running:
            part = (now - self.last) / len(self.running)
            for k in self.running:
                self.running[k] += part
        self.last = now

    @contextlib.contextmanager
    def share(self) -> Iterator[Callable[[], float]]:
        """A loop's CPU clock (s since it started) while the ``with`` block runs."""
        with self.lock:
            self._advance()
            key = next(self.ids)
            self.running[key] = 0.0

        def used() -> float:
            with self.lock:
                self._advance()
                return self.running[key]

        try:
            yield used
        finally:
            with self.lock:
                self._advance()
                del self.running[key]


_CPU = _CpuShares()


class _Batches:
    """``make(step)`` for steps 1..n, in order; made ahead on a thread of its own when
    ``ahead`` (one batch queued and the next being built: numpy, OpenCV and torch let go of
    the interpreter in their heavy parts, so batches are built while the steps before them
    train), else when asked for. The same batches either way: only this class calls
    ``make``, in step order (a loop that stops early leaves up to two made and unused).
    Use as a context manager: leaving stops the thread (early stopping, an error, an
    interrupt)."""

    def __init__(self, make: Callable[[int], Any], n: int, ahead: bool) -> None:
        self.make, self.n, self.ahead = make, n, ahead
        self.queue: queue.Queue[tuple[int, Any, BaseException | None]] = queue.Queue(1)
        self.stop = threading.Event()
        self.done = threading.Event()  # the thread's end (see train_position_and_refiner)
        self.thread: threading.Thread | None = None

    def __enter__(self) -> _Batches:
        if self.ahead:
            self.thread = threading.Thread(target=self._fill, name="batches", daemon=True)
            self.thread.start()
        return self

    def _fill(self) -> None:
        try:
            for step in range(1, self.n + 1):
                try:
                    item: tuple[int, Any, BaseException | None] = (step, self.make(step),
                                                                   None)
                except BaseException as exc:  # handed to the loop, which raises it
                    item = (step, None, exc)
                while not self.stop.is_set():
                    try:
                        self.queue.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self.stop.is_set() or item[2] is not None:
                    return
        finally:
            self.done.set()

    def get(self, step: int) -> Any:
        if self.thread is None:
            return self.make(step)
        got, batch, exc = self.queue.get()
        if exc is not None:
            raise exc
        assert got == step, (got, step)
        return batch

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        if self.thread is not None:
            _wait(self.done)


class _Loop:
    """Steps, evaluation, early stopping and time budget for one model.

    The budget is CPU time of this process, not wall time: on a machine shared with other
    work a model gets about the same training as on an idle one, and on an idle machine
    with one thread the two are the same. About: a step costs more CPU time when other
    processes share the caches and memory, so a budget that binds (it also shortens the
    learning-rate schedule, which follows the larger of the step and the time fraction)
    trains differently under load. Where repeatable models matter, bound by steps and keep
    the budget out of reach (as ``relay demo`` does).
    """

    def __init__(self, name: str, params: Any, s: TrainSettings, cb: Callback | None,
                 ema: float = 0.0, cancel: threading.Event | None = None):
        self.name, self.s, self.cb = name, s, cb or print_progress
        self.cancel = cancel  # set: stop with Cancelled at the next step
        self.opt = torch.optim.AdamW(params, lr=s.lr, weight_decay=s.weight_decay)
        self.ema = ema  # decay of the weight average evaluated and kept (0: none)
        self.t0 = time.perf_counter()

    def run(self, module: torch.nn.Module, batch_fn: Callable[[int], Any],
            loss_fn: Callable[[Any], torch.Tensor], eval_fn: Callable[[], dict[str, float]],
            key: str) -> dict[str, float]:
        """Train ``module`` on ``loss_fn(batch_fn(step))`` for steps 1, 2, ...: the batches
        are made in step order, on a thread of their own when the install runs its work
        side by side (:func:`side_by_side`), so the same batches either way."""
        module.to(memory_format=torch.channels_last)  # as _to_input's batches
        average = _WeightAverage(module, self.ema) if self.ema > 0 else None
        with _CPU.share() as cpu, _Batches(batch_fn, self.s.max_steps,
                                           side_by_side(self.s.threads)) as batches:
            return self._steps(module, batches, loss_fn, eval_fn, key, average, cpu)

    def _steps(self, module: torch.nn.Module, batches: _Batches,
               loss_fn: Callable[[Any], torch.Tensor], eval_fn: Callable[[], dict[str, float]],
               key: str, average: _WeightAverage | None, cpu: Callable[[], float]
               ) -> dict[str, float]:
        s = self.s
        best, best_state, bad, info = math.inf, None, 0, {}
        step = 0
        for step in range(1, s.max_steps + 1):
            if self.cancel is not None and self.cancel.is_set():
                raise Cancelled(f"{self.name}: cancelled at step {step}")
            frac = min(1.0, max(step / s.max_steps, cpu() / s.max_seconds))
            for g in self.opt.param_groups:
                g["lr"] = s.lr * min(1.0, step / s.warmup_steps) * (
                    0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
            module.train()
            loss = loss_fn(batches.get(step))
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            if average is not None:
                average.update()
            last = frac >= 1.0 or step == s.max_steps
            if step % s.eval_every == 0 or last:
                module.eval()
                trained = average.swap_in(module) if average is not None else None
                with torch.no_grad():
                    info = eval_fn()
                info = {"loss": float(loss.detach()), **info}
                self.cb(self.name, step, s.max_steps, info)
                if info[key] < best - 1e-6:
                    best, bad = info[key], 0
                    best_state = {k: v.detach().clone() for k, v in module.state_dict().items()}
                else:
                    bad += 1
                if trained is not None:
                    module.load_state_dict(trained)
                if bad >= s.patience or last:
                    break
        if best_state is not None:
            module.load_state_dict(best_state)
        module.to(memory_format=torch.contiguous_format)  # what inference and saving expect
        return {f"{self.name}_best_{key}": best, f"{self.name}_steps": step,
                f"{self.name}_s": round(time.perf_counter() - self.t0, 1),
                f"{self.name}_cpu_s": round(cpu(), 1)}


class _WeightAverage:
    """Exponential moving average of a module's floating-point weights and buffers, with a
    warm-up (decay ``min(decay, (1 + n) / (10 + n))`` after n updates) so that the first
    steps' weights do not linger in it."""

    def __init__(self, module: torch.nn.Module, decay: float) -> None:
        self.decay, self.n = decay, 0
        # The state dict's tensors share storage with the module's: the optimiser's steps
        # and load_state_dict (in place) show in them, so they are taken once.
        live = module.state_dict()
        self.names = [k for k, v in live.items() if v.dtype.is_floating_point]
        self.live = [live[k] for k in self.names]
        self.state = {k: v.detach().clone() for k, v in live.items()}
        self.average = [self.state[k] for k in self.names]

    @torch.no_grad()
    def update(self) -> None:
        d = min(self.decay, (1 + self.n) / (10 + self.n))
        self.n += 1
        torch._foreach_mul_(self.average, d)
        torch._foreach_add_(self.average, self.live, alpha=1 - d)

    def swap_in(self, module: torch.nn.Module) -> dict[str, torch.Tensor]:
        """Load the average into ``module``; returns the trained weights to load back."""
        trained = {k: v.detach().clone() for k, v in module.state_dict().items()}
        module.load_state_dict(self.state)
        return trained


# -- position net ---------------------------------------------------------------------------------

def _position_batch(data: PositionData, idx: np.ndarray, cfg: DetectorConfig, patch: int,
                    rng: np.random.Generator, small: list[np.ndarray], augment: bool
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Patches of downscaled frames with heatmap / regression targets at stride cells."""
    sc, st = cfg.scale, cfg.stride
    g = patch // st
    imgs = np.empty((len(idx), patch, patch, 3), np.uint8)
    heat = np.zeros((len(idx), g, g), np.float32)
    reg = np.zeros((len(idx), 6, g, g), np.float32)
    mask = np.zeros((len(idx), g, g), np.float32)
    yy, xx = np.mgrid[0:g, 0:g]
    for b, i in enumerate(idx):
        img = small[i]
        c = (data.centers[i] + 0.5) / sc - 0.5  # full-res px -> input px (pixel centres)
        has = bool(np.isfinite(c).all())
        zoom = rng.uniform(0.85, 1.2) if augment else 1.0
        if has and rng.random() > 0.15:
            # Put the robot somewhere in the patch, away from its rim.
            pos = rng.uniform(0.2 * patch, 0.8 * patch, 2) if augment else np.full(2, patch / 2)
        else:
            pos = None
        if pos is not None:
            tx, ty = pos[0] - zoom * c[0], pos[1] - zoom * c[1]
        else:
            tx = -rng.uniform(0, img.shape[1] * zoom - patch)
            ty = -rng.uniform(0, img.shape[0] * zoom - patch)
        flip = augment and rng.random() < 0.5
        m = np.array([[zoom, 0, tx], [0, zoom, ty]])
        out = cv2.warpAffine(img, m, (patch, patch), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)
        if flip:
            out = out[:, ::-1]
        imgs[b] = out
        if not has:
            continue
        u, v = m @ np.array([c[0], c[1], 1.0])
        box = data.boxes[i]
        ext = np.array([data.centers[i][0] - box[0], data.centers[i][1] - box[1],
                        box[2] - data.centers[i][0], box[3] - data.centers[i][1]]) * zoom
        if flip:
            u = patch - 1 - u
            ext = ext[[2, 1, 0, 3]]
        # Output cell (ix, iy) centre in input px is (ix + 0.5) * st - 0.5.
        fu, fv = (u + 0.5) / st - 0.5, (v + 0.5) / st - 0.5
        if not (0 <= fu < g - 0.5 and 0 <= fv < g - 0.5):
            continue
        sig = max(0.7, 0.12 * max(ext[1] + ext[3], ext[0] + ext[2]) / (sc * st))
        heat[b] = np.exp(-((xx - fu) ** 2 + (yy - fv) ** 2) / (2 * sig ** 2))
        ix, iy = round(fu), round(fv)
        heat[b, iy, ix] = 1.0
        cell = cfg.cell
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                jx, jy = ix + dx, iy + dy
                if 0 <= jx < g and 0 <= jy < g:
                    reg[b, 0, jy, jx] = fu - jx
                    reg[b, 1, jy, jx] = fv - jy
                    reg[b, 2:, jy, jx] = np.log(np.maximum(ext, 0.5) / cell)
                    mask[b, jy, jx] = 1.0 if (dx, dy) == (0, 0) else 0.3
    x = photometric(imgs, rng) if augment else imgs.astype(np.float32)
    return _to_input(x), torch.from_numpy(heat), torch.from_numpy(reg), torch.from_numpy(mask)


def _position_loss(out: torch.Tensor, heat: torch.Tensor, reg: torch.Tensor,
                   mask: torch.Tensor) -> torch.Tensor:
    lh = focal_loss(out[:, 0], heat)
    m = mask[:, None]
    n = mask.sum().clamp(min=1.0)
    lo = (F.smooth_l1_loss(out[:, 1:3], reg[:, :2], reduction="none", beta=0.1) * m).sum() / n
    le = (F.smooth_l1_loss(out[:, 3:7], reg[:, 2:], reduction="none", beta=0.1) * m).sum() / n
    return lh + lo + 0.5 * le


def train_position(model: DetectorModel, data: PositionData, s: TrainSettings,
                   cb: Callback | None = None,
                   cancel: threading.Event | None = None) -> dict[str, float]:
    """Train model.position on spin + negative frames; metrics on held-out frames. Raises
    :class:`Cancelled` at the next step once ``cancel`` is set."""
    cfg = model.cfg
    rng = np.random.default_rng([s.seed, 21])
    small = [downscale(f, cfg) for f in data.frames]
    pos = np.nonzero(~data.val & np.isfinite(data.centers[:, 0]))[0]
    neg = np.nonzero(~data.val & ~np.isfinite(data.centers[:, 0]))[0]
    val = np.nonzero(data.val)[0]

    def batch_fn(_step: int) -> tuple[torch.Tensor, ...]:
        nn_ = round(s.batch * s.neg_share) if neg.size else 0
        idx = np.r_[rng.choice(pos, s.batch - nn_), rng.choice(neg, nn_) if nn_ else []]
        return _position_batch(data, idx.astype(int), cfg, s.patch, rng, small, True)

    def loss_fn(batch: tuple[torch.Tensor, ...]) -> torch.Tensor:
        x, h, r, m = batch
        return _position_loss(model.position(x), h, r, m)

    def eval_fn() -> dict[str, float]:
        return evaluate_position(model, data, val, small)

    return _Loop("position", model.position.parameters(), s, cb, cancel=cancel).run(
        model.position, batch_fn, loss_fn, eval_fn, "val_score")


def evaluate_position(model: DetectorModel, data: PositionData, idx: np.ndarray,
                      small: list[np.ndarray] | None = None) -> dict[str, float]:
    """Coarse (PositionNet only) held-out metrics: centre error (px), miss / false rates."""
    from relay.detector.model import decode_position

    cfg = model.cfg
    errs, miss, false, npos, nneg = [], 0, 0, 0, 0
    for i in idx:
        img = small[i] if small is not None else downscale(data.frames[i], cfg)
        peak, c, _ = decode_position(model.position(to_tensor(img)[None]), cfg)
        if np.isfinite(data.centers[i, 0]):
            npos += 1
            if peak < cfg.heat_threshold:
                miss += 1
            else:
                errs.append(float(np.linalg.norm(c - data.centers[i])))
        else:
            nneg += 1
            false += peak >= cfg.heat_threshold
    med = float(np.median(errs)) if errs else math.inf
    miss_r = miss / max(npos, 1)
    false_r = false / max(nneg, 1)
    # One number for early stopping: px error plus heavy penalties for misses / falses.
    return {"val_center_px": med, "val_miss": miss_r, "val_false": false_r,
            "val_score": min(med, 50.0) + 100 * miss_r + 100 * false_r}


# -- refiner ---------------------------------------------------------------------------------------

def _refiner_batch(data: PositionData, idx: np.ndarray, cfg: DetectorConfig,
                   rng: np.random.Generator, augment: bool, jitter: float = 0.12,
                   background: np.ndarray | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Crops around (jittered) boxes: targets centre + box (crop-normalised), objectness.
    The crops are masked by ``background`` (the empty scene) when the config says so."""
    n = cfg.crop
    imgs = np.empty((len(idx), n, n, 3), np.uint8)
    masked = cfg.refine_mask and background is not None
    bgs = np.empty_like(imgs) if masked else None  # the empty scene's crops, for the mask
    flips = np.zeros(len(idx), bool)
    tgt = np.zeros((len(idx), 6), np.float32)
    obj = np.zeros(len(idx), np.float32)
    ref_boxes = data.boxes[np.isfinite(data.boxes[:, 0])]
    for b, i in enumerate(idx):
        f = data.frames[i]
        box = data.boxes[i]
        has = bool(np.isfinite(box[0]))
        far = has and augment and rng.random() < 0.15
        if has and not far:
            cu, cv_, side = crop_window(box, cfg.coarse_margin, cfg.crop_pad)
            if augment:
                cu += rng.normal(0, jitter) * side
                cv_ += rng.normal(0, jitter) * side
                side *= math.exp(rng.normal(0, jitter))
        else:
            rb = ref_boxes[rng.integers(len(ref_boxes))] if len(ref_boxes) else \
                np.array([0, 0, 30.0, 50.0])
            _, _, side = crop_window(rb, cfg.coarse_margin, cfg.crop_pad)
            side *= math.exp(rng.normal(0, 0.2))
            for _ in range(20):
                cu, cv_ = rng.uniform(0, f.shape[1]), rng.uniform(0, f.shape[0])
                if not has or np.hypot(cu - data.centers[i, 0], cv_ - data.centers[i, 1]) > side:
                    break
        # As refiner_crop, masked below for the whole batch at once.
        imgs[b] = crop_square(f, cu, cv_, side, n)
        if bgs is not None:
            bgs[b] = crop_square(background, cu, cv_, side, n)
        flip = flips[b] = augment and rng.random() < 0.5
        if has and not far:
            c = (data.centers[i] - (cu, cv_)) / side
            bx = (box - (cu, cv_, cu, cv_)) / side
            if flip:
                c[0] = -c[0]
                bx = np.array([-bx[2], bx[1], -bx[0], bx[3]])
            tgt[b] = np.r_[c, bx]
            # Objectness: the robot centre is well inside the crop.
            obj[b] = float(np.abs(c).max() < 0.3)
    if bgs is not None:
        imgs = mask_crops(imgs, bgs, cfg)
    imgs[flips] = imgs[flips, :, ::-1]  # the mirrored samples (masking first, as before)
    x = photometric(imgs, rng) if augment else imgs.astype(np.float32)
    return _to_input(x), torch.from_numpy(tgt), torch.from_numpy(obj)


def _refiner_loss(out: torch.Tensor, tgt: torch.Tensor, obj: torch.Tensor) -> torch.Tensor:
    m = obj[:, None]
    n = obj.sum().clamp(min=1.0)
    lc = (F.smooth_l1_loss(out[:, :2], tgt[:, :2], reduction="none", beta=0.01) * m).sum() / n
    lb = (F.smooth_l1_loss(out[:, 2:6], tgt[:, 2:], reduction="none", beta=0.01) * m).sum() / n
    lo = F.binary_cross_entropy_with_logits(out[:, 6], obj)
    return 20 * lc + 5 * lb + lo


def train_refiner(model: DetectorModel, data: PositionData, s: TrainSettings,
                  cb: Callback | None = None,
                  cancel: threading.Event | None = None) -> dict[str, float]:
    """Train model.refiner on crops from spin and negative frames (masked by the model's
    background when the config says so: set it first), for ``s.refiner_steps`` steps
    (``s.max_steps`` when 0). ``cancel``: as :func:`train_position`."""
    s = dataclasses.replace(s, max_steps=s.steps_of("refiner"), refiner_steps=0)
    cfg = model.cfg
    bg = model.known_background()
    if cfg.refine_mask and bg is None:
        raise ValueError("train_refiner: refine_mask needs the model's background set first")
    rng = np.random.default_rng([s.seed, 31])
    tr = np.nonzero(~data.val)[0]
    vrng = np.random.default_rng([s.seed, 32])
    val = np.nonzero(data.val)[0]
    # A fixed, jittered validation batch (same crops at every evaluation).
    vx, vt, vo = _refiner_batch(data, val, cfg, vrng, augment=True, jitter=0.08,
                                background=bg)

    def batch_fn(_step: int) -> tuple[torch.Tensor, ...]:
        return _refiner_batch(data, rng.choice(tr, s.batch), cfg, rng, True, background=bg)

    def loss_fn(batch: tuple[torch.Tensor, ...]) -> torch.Tensor:
        x, t, o = batch
        return _refiner_loss(model.refiner(x), t, o)

    def eval_fn() -> dict[str, float]:
        out = model.refiner(vx)
        sides = _sides(data, val, cfg)
        pos = vo > 0.5
        err = (out[:, :2] - vt[:, :2]).norm(dim=1).numpy() * sides
        p = torch.sigmoid(out[:, 6]) >= cfg.obj_threshold
        med = float(np.median(err[pos.numpy()])) if pos.any() else math.inf
        wrong = float((p != pos).float().mean())
        return {"val_center_px": med, "val_obj_wrong": wrong, "val_score": med + 20 * wrong}

    return _Loop("refiner", model.refiner.parameters(), s, cb, cancel=cancel).run(
        model.refiner, batch_fn, loss_fn, eval_fn, "val_score")


class _JointProgress:
    """The progress of trainings running at once as one stage (``"position + refiner"``):
    a progress bar shows one stage at a time. Their evaluations' figures are prefixed by
    the net's name."""

    def __init__(self, cb: Callback, totals: dict[str, int]) -> None:
        self.cb, self.totals = cb, dict(totals)
        self.done = dict.fromkeys(totals, 0)
        self.stage = " + ".join(totals)
        self.lock = threading.Lock()
        self._report({})

    def _report(self, info: dict[str, float]) -> None:
        self.cb(self.stage, sum(self.done.values()), sum(self.totals.values()), info)

    def of(self, name: str) -> Callback:
        def report(_stage: str, step: int, total: int, info: dict[str, float]) -> None:
            with self.lock:
                self.totals[name], self.done[name] = total, step
                self._report({f"{name}_{k}": v for k, v in info.items() if k != "loss"})
        return report

    def finish(self, name: str) -> None:
        """``name`` ended (early stopping ends it before its last step)."""
        with self.lock:
            self.done[name] = self.totals[name]

    def complete(self) -> None:
        with self.lock:
            self._report({})


def train_position_and_refiner(model: DetectorModel, data: PositionData, s: TrainSettings,
                               cb: Callback | None = None) -> dict[str, float]:
    """:func:`train_position` and :func:`train_refiner`; at the same time, the refiner on a
    thread of its own, when the install runs its work side by side (:func:`side_by_side`;
    torch's threads set to :func:`task_threads` by the caller). The refiner learns from the
    labelled boxes, not from the position net, and the two nets share no weights, so the
    nets are the same either way. An error or interrupt in one stops the other (at its
    next step) and is raised. Progress: stages ``position`` then ``refiner``, or one stage
    ``position + refiner`` (:class:`_JointProgress`)."""
    cb = cb or print_progress
    totals = {"position": s.max_steps, "refiner": s.steps_of("refiner")}
    if not side_by_side(s.threads):
        cb("position", 0, totals["position"], {})
        out = train_position(model, data, s, cb)
        cb("refiner", 0, totals["refiner"], {})
        return {**out, **train_refiner(model, data, s, cb)}
    joint = _JointProgress(cb, totals)
    cancel = threading.Event()
    refined: list[dict[str, float] | BaseException] = []

    # Waited for with an event, not Thread.join: on Python 3.11 a Ctrl-C that interrupts
    # join() marks the thread stopped while it runs on, and a second join() returns at once.
    finished = threading.Event()

    def refine() -> None:
        try:
            refined.append(train_refiner(model, data, s, joint.of("refiner"), cancel))
            joint.finish("refiner")
        except BaseException as exc:
            refined.append(exc)
            cancel.set()
        finally:
            finished.set()

    thread = threading.Thread(target=refine, name="refiner", daemon=True)
    thread.start()
    try:
        try:
            out = train_position(model, data, s, joint.of("position"), cancel)
            joint.finish("position")
        except Cancelled:
            out = {}  # the refiner failed: its error is raised below
        _wait(finished)
        thread.join()
    except BaseException:  # also an interrupt while waiting for the refiner to end
        cancel.set()
        _wait(finished)
        raise
    if isinstance(refined[0], BaseException):
        raise refined[0]
    joint.complete()
    return {**out, **refined[0]}


def _sides(data: PositionData, idx: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    out = np.ones(len(idx))
    for k, i in enumerate(idx):
        if np.isfinite(data.boxes[i, 0]):
            out[k] = crop_window(data.boxes[i], cfg.coarse_margin, cfg.crop_pad)[2]
    return out


# -- orientation -------------------------------------------------------------------------------

CONTEXT = 1.5  # orientation crops are cut from cached crops this much larger


def _orient_context(data: OrientData, cfg: DetectorConfig) -> np.ndarray:
    """(N, m, m, 3) uint8 crops around every labelled box, CONTEXT times the orientation
    crop's side at the same px per crop px, masked as at inference. Masking (a median and a
    dilation per crop) is done once here instead of for every augmented sample. The crops
    are kept in ``data.context``; those already there for the same settings are reused."""
    side_px = cfg.orientation_side
    m = round(side_px * CONTEXT)
    masked = cfg.orient_mask and data.background is not None
    key = (m, side_px, cfg.orient_margin, cfg.crop_pad, masked, cfg.mask_lo, cfg.mask_hi)
    out = np.empty((len(data.boxes), m, m, 3), np.uint8)
    have = 0
    if data.context is not None:
        made_key, made_boxes, made_bg, made = data.context
        n = len(made)
        if made_key == key and made_bg is data.background and n <= len(out) and \
                np.array_equal(made_boxes, data.boxes[:n], equal_nan=True):
            have = n
            out[:have] = made
    for i in range(have, len(data.boxes)):
        cu, cv_, side = crop_window(data.boxes[i], cfg.orient_margin, cfg.crop_pad)
        crop = crop_square(data.frames[i], cu, cv_, side * m / side_px, m)
        if masked:
            bgc = crop_square(data.background, cu, cv_, side * m / side_px, m)
            crop = mask_crop(crop, bgc, cfg)
        out[i] = crop
    data.context = (key, data.boxes.copy(), data.background, out)
    return out


def _orient_batch(data: OrientData, idx: np.ndarray, cfg: DetectorConfig,
                  rng: np.random.Generator, augment: bool, context: np.ndarray | None = None,
                  rotate: float = 0.0, squash: float = 0.0,
                  blur: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Orientation crops (jittered in place, scale and mirror when augmenting) and labels.

    With ``context`` (from :func:`_orient_context`) crops are resampled from the cached
    larger crops, and also turned by up to ``rotate`` rad with the label turned alike: a
    walk labels only as many distinct headings as it has straight runs, and small turns of
    the (background-free) crop fill the gaps between them. ``squash`` and ``blur``: see
    :class:`TrainSettings` (``orient_squash``, ``orient_blur``).
    """
    n = cfg.orientation_side
    imgs = np.empty((len(idx), n, n, 3), np.uint8)
    ang = np.empty(len(idx), np.float64)
    for b, i in enumerate(idx):
        a = data.heading[i]
        du = dv = rot = 0.0
        zoom = sq = 1.0
        if augment:
            du, dv = rng.normal(0, 0.04, 2)
            zoom = math.exp(rng.normal(0, 0.06))
            if context is not None:
                rot = rng.uniform(-rotate, rotate)
                if squash > 0:
                    sq = math.exp(rng.uniform(-squash, squash))
        if context is not None:
            m = context.shape[1]
            # Output px p shows context px q = mc + shift + zoom * R(-rot) (p - nc): the
            # content turns by +rot, and so does its heading (u right, v down).
            cr, sr = zoom * math.cos(rot), zoom * math.sin(rot)
            # Then squashed: output v = sq * turned v, so the heading's dv scales by sq.
            lin = np.array([[cr, sr / sq], [-sr, cr / sq]])
            t = np.array([du * n, dv * n]) + (m / 2 - 0.5) - lin @ np.full(2, n / 2 - 0.5)
            crop = cv2.warpAffine(context[i], np.c_[lin, t], (n, n), flags=cv2.INTER_LINEAR |
                                  cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
            a = math.atan2(sq * math.sin(a + rot), math.cos(a + rot))
        else:
            cu, cv_, side = crop_window(data.boxes[i], cfg.orient_margin, cfg.crop_pad)
            crop = orientation_crop(data.frames[i], data.background, cu + du * side,
                                    cv_ + dv * side, side * zoom, cfg)
        if augment and blur > 1 and rng.random() < 0.5:
            low = max(4, round(n / rng.uniform(1.0, blur)))
            crop = cv2.resize(cv2.resize(crop, (low, low), interpolation=cv2.INTER_AREA),
                              (n, n), interpolation=cv2.INTER_LINEAR)
        if augment and rng.random() < 0.5:
            crop = crop[:, ::-1]  # mirror: (du, dv) -> (-du, dv)
            a = math.pi - a
        imgs[b] = crop
        ang[b] = wrap_angle(a)
    x = photometric(imgs, rng) if augment else imgs.astype(np.float32)
    return _to_input(x), torch.from_numpy(ang)


def _orient_loss(out: torch.Tensor, ang: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Soft-label cross entropy over circular bins + L1 on the true bin's residual."""
    w = 2 * math.pi / n_bins
    centres = torch.as_tensor(bin_centres(n_bins))
    d = torch.remainder(ang[:, None] - centres[None] + math.pi, 2 * math.pi) - math.pi
    soft = torch.softmax(-(d / w) ** 2 / (2 * 0.6 ** 2), 1).float()
    ce = -(soft * F.log_softmax(out[:, :n_bins], 1)).sum(1).mean()
    k = d.abs().argmin(1)
    res = out[:, n_bins:].gather(1, k[:, None])[:, 0]
    return ce + 2 * F.smooth_l1_loss(res, (d.gather(1, k[:, None])[:, 0] / w).float(),
                                     beta=0.05)


ORIENT_FAILED_DEG = 30.0  # held-out median heading error above this: the run did not learn


def _reinit(module: torch.nn.Module) -> None:
    for m in module.modules():
        if m is not module and hasattr(m, "reset_parameters"):
            m.reset_parameters()  # convolutions, linear layers, batch norm (stats too)


def train_orientation(model: DetectorModel, data: OrientData, s: TrainSettings,
                      cb: Callback | None = None, attempts: int = 3,
                      restart: bool = True) -> dict[str, float]:
    """Train model.orientation on walk crops with heading-from-motion labels.

    The estimator starts from weights drawn from the seed, so an install is repeatable (on
    the same number of threads: torch's float sums differ with it). A
    few starts never leave the "every heading equally likely" plateau within the budget
    (held-out median error near 90 deg); such a run is started again from other weights, up
    to ``attempts`` runs in all, and the best run is kept. ``restart=False``: one run that
    goes on from the estimator's current weights (the second stage, with spin labels).
    Each run takes ``s.orientation_steps`` steps (``s.max_steps`` when 0).
    """
    s = dataclasses.replace(s, max_steps=s.steps_of("orientation"), orientation_steps=0)
    cfg = model.cfg
    tr = np.nonzero(~data.val)[0]
    val = np.nonzero(data.val)[0]
    if not tr.size or not val.size:
        raise RuntimeError("orientation: need training and held-out labelled frames")
    context = _orient_context(data, cfg)
    vx, va = _orient_batch(data, val, cfg, np.random.default_rng([s.seed, 42]), augment=False,
                           context=context)

    def eval_fn() -> dict[str, float]:
        pred = decode_heading(model.orientation(vx), cfg.n_bins).double()
        e = np.degrees(np.abs(wrap_angle((pred - va).numpy())))
        return {"val_heading_med_deg": float(np.median(e)),
                "val_heading_p95_deg": float(np.percentile(e, 95)),
                "val_score": float(np.median(e) + 0.2 * np.percentile(e, 95))}

    best: tuple[float, dict[str, torch.Tensor], dict[str, float]] | None = None
    for attempt in range(attempts if restart else 1):
        rng = np.random.default_rng([s.seed, 41, attempt, int(restart)])
        torch.manual_seed(s.seed + 2 + 1000 * attempt)
        if restart:
            _reinit(model.orientation)

        def batch_fn(_step: int, rng: np.random.Generator = rng
                     ) -> tuple[torch.Tensor, torch.Tensor]:
            return _orient_batch(data, rng.choice(tr, s.batch), cfg, rng, True, context,
                                 math.radians(s.orient_rotate_deg), s.orient_squash,
                                 s.orient_blur)

        def loss_fn(batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
            x, a = batch
            return _orient_loss(model.orientation(x), a, cfg.n_bins)

        out = _Loop("orientation", model.orientation.parameters(), s, cb,
                    ema=s.orient_ema).run(
            model.orientation, batch_fn, loss_fn, eval_fn, "val_score")
        model.orientation.eval()
        with torch.no_grad():
            med = eval_fn()["val_heading_med_deg"]
        if best is None or out["orientation_best_val_score"] < best[0]:
            state = {k: v.detach().clone() for k, v in model.orientation.state_dict().items()}
            best = (out["orientation_best_val_score"], state, out)
        if med <= ORIENT_FAILED_DEG:
            break
    assert best is not None
    model.orientation.load_state_dict(best[1])
    return {**best[2], "orientation_attempts": attempt + 1}


def train_with_spin_headings(model: DetectorModel, root: Path, walk: OrientData,
                             s: TrainSettings, cb: Callback | None = None) -> dict[str, float]:
    """The second stage of orientation training: the estimator trained on the walk labels
    the spins (:func:`spin_heading_labels`), and goes on training on walk and spin frames
    for half the budget. Spins at five places show every heading there, which the walk's
    few straight runs through each place do not. Nothing to do without usable spins."""
    data = with_spin_headings(walk, root, model, s.val_fraction)
    walk.context = None  # its crops live on at the start of data's
    n_spin = len(data.heading) - len(walk.heading)
    info: dict[str, float] = {"spin_heading_frames": n_spin}
    if n_spin <= 0:
        return info
    half = dataclasses.replace(s, max_steps=max(s.steps_of("orientation") // 2, 1),
                               orientation_steps=0, max_seconds=s.max_seconds / 2)
    out = train_orientation(model, data, half, cb, restart=False)
    info.update({k.replace("orientation_", "orientation_spins_"): v for k, v in out.items()})
    return info


def train_orientation_stages(model: DetectorModel, root: Path, walk: OrientData,
                             s: TrainSettings, cb: Callback | None = None,
                             between: Callable[[], None] | None = None) -> dict[str, float]:
    """Both stages of orientation training, as an install runs them: on the walk's labels
    (:func:`train_orientation`), then on walk and spins (:func:`train_with_spin_headings`).
    ``between`` runs between the two (the installer's progress bar)."""
    metrics = train_orientation(model, walk, s, cb)
    if between is not None:
        between()
    metrics.update(train_with_spin_headings(model, root, walk, s, cb))
    return metrics


# -- whole install ---------------------------------------------------------------------------------

# -- the score threshold ---------------------------------------------------------------------------
#
# An under-trained detector can fire on the same spot of an empty scene in every frame (a
# doorway, a chair). The install has frames of the empty scene (the negatives) and of the
# robot (spins, walk), so it sets each camera's threshold between the two.

NEG_MARGIN = 1.5  # the threshold sits this many times above the best empty-scene score ...
POS_SHARE = 0.5  # ... but at most this share of the robot's low scores (2nd percentile)
# Part of the position step's inputs (a change redoes the install from it): 2, the refiner's
# crop masked; 3, the orientation crop 48 px (its net is made with the position step's).
POSITION_VERSION = 3
CALIBRATION_VERSION = 1  # part of the orientation step's inputs: a change re-calibrates


def calibrate_min_score(model: DetectorModel, root: Path, max_positives: int = 150,
                        seed: int = 0) -> tuple[DetectorConfig, dict[str, float]]:
    """The model's config with ``min_score`` set from this camera's frames without the robot
    (``negatives`` chunks) and with it (``spins``, and the walk's frames where the robot was
    followed, up to ``max_positives`` in all), and the figures that chose it."""
    cfg = dataclasses.replace(model.cfg, min_score=0.0)
    model.cfg = cfg
    det = Detector(model, "calibration")
    neg = [det.detect(f, with_heading=False) for ch in load_kind(root, "negatives")
           for f in unpack_jpegs(ch)]
    neg_max = max((o.score for o in neg if o.seen), default=0.0)
    # The candidates as (chunk, frame index): every spin frame, the walk frames where the
    # robot was followed. Only the picked ones are decoded.
    where = [(ch, i) for ch in load_kind(root, "spins") for i in range(len(ch["stamp_ns"]))]
    where += [(ch, i) for ch in load_kind(root, "walk") for i in np.flatnonzero(ch["seen"])]
    rng = np.random.default_rng([seed, 83])
    pick = rng.choice(len(where), min(len(where), max_positives), replace=False) \
        if where else []
    pos = [det.detect(unpack_jpegs(ch, [i])[0], with_heading=False)
           for ch, i in (where[k] for k in pick)]
    pos_scores = np.array([o.score for o in pos if o.seen])
    pos_low = float(np.percentile(pos_scores, 2)) if len(pos_scores) else 0.0
    threshold = min(NEG_MARGIN * neg_max, POS_SHARE * pos_low) if neg_max > 0 else 0.0
    cfg = dataclasses.replace(cfg, min_score=round(threshold, 4))
    model.cfg = cfg
    info = {"score_neg_n": len(neg), "score_neg_false": sum(o.seen for o in neg),
            "score_neg_max": round(neg_max, 4), "score_pos_n": len(pos),
            "score_pos_p02": round(pos_low, 4), "min_score": cfg.min_score,
            "score_pos_below": int((pos_scores < cfg.min_score).sum()),
            "score_neg_false_after": sum(o.seen and o.score >= cfg.min_score for o in neg)}
    return cfg, info


def install_camera(world: Any, cam: str, root: Path, checkpoint: Path,
                   collect: CollectSettings | None = None, train: TrainSettings | None = None,
                   cfg: DetectorConfig | None = None, cb: Callback | None = None,
                   log: Callable[[str], None] = print) -> dict[str, Any]:
    """Spins, negatives, position + refiner training, walks, orientation training and the
    checkpoint, for one camera. Returns the summary (also stored in the checkpoint)."""
    collect = collect or CollectSettings()
    train = train or TrainSettings()
    torch.set_num_threads(task_threads(train.threads))
    spec = world.scenario.camera(cam)
    cfg = cfg or DetectorConfig(frame_w=spec.width, frame_h=spec.height_px)
    root = Path(root)
    t0 = time.perf_counter()
    summary: dict[str, Any] = {"camera": cam}
    summary.update(collect_spins(world, cam, root, collect))
    summary.update(collect_negatives(world, cam, root, collect))
    summary["collect_spins_s"] = round(time.perf_counter() - t0, 1)
    log(f"camera {cam}: spins + negatives in {summary['collect_spins_s']} s")
    torch.manual_seed(train.seed)  # the starting weights: a repeatable install
    model = DetectorModel(cfg)
    background = background_image(root)
    model.set_background(background)
    pdata = position_data(root, train.val_fraction, train.paste_frames, train.seed)
    metrics: dict[str, Any] = train_position_and_refiner(model, pdata, train, cb)
    del pdata
    det = Detector(model, cam)
    summary.update(collect_walk(world, cam, root, det, collect,
                                ahead=side_by_side(train.threads)))
    log(f"camera {cam}: walk of {collect.walk_frames} frames in {summary['walk_s']} s")
    odata = orient_data(root, train.val_fraction, background)
    summary["heading_labels"] = len(odata.heading)
    metrics.update(train_orientation_stages(model, root, odata, train, cb))
    cfg, calibration = calibrate_min_score(model, root, seed=train.seed)
    metrics.update(calibration)
    summary["install_s"] = round(time.perf_counter() - t0, 1)
    save_checkpoint(checkpoint, model, cfg, cam, summary, metrics)
    return {**summary, **metrics}


__all__ = ["REFINE_OUT", "Cancelled", "TrainSettings", "calibrate_min_score",
           "install_camera", "orient_data", "position_data", "side_by_side", "task_threads",
           "train_orientation", "train_orientation_stages", "train_position",
           "train_position_and_refiner", "train_refiner"]
