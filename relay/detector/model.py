"""The per-camera robot detector: networks, checkpoints and inference.

Three small CNNs, trained per camera from scratch (no downloaded weights):

1. :class:`PositionNet`, CenterNet-style on the whole frame downscaled to ``in_w x in_h``
   (default 160x120, a quarter of 640x480): a centre heatmap, a sub-cell offset and the box
   extents around the centre, at ``stride`` 2 (one output cell = 8 full-resolution px).
   It finds the robot; it is not precise.
2. :class:`CropNet` as a refiner, on a ``crop x crop`` (64x64) full-resolution crop around
   the coarse box, scale-normalised: the centre and box to about a pixel, and an
   objectness logit that rejects false peaks. It sees the robot on grey, as the
   orientation estimator does (below).
3. :class:`CropNet` as orientation estimator on the refined box crop (``orient_crop``,
   48x48: near robots are downscaled into it, far ones are seen at about their own
   resolution; 0 = ``crop``, as checkpoints from before the field): image heading as
   ``n_bins`` (36) bin classification plus a per-bin residual, after Ruiz et al.,
   "Fine-grained head pose estimation without keypoints" (HopeNet), with circular bins.
   Its crop shows the robot on neutral grey: the camera is fixed, so the empty scene
   (median of frames without the robot, stored in the checkpoint) is subtracted
   (:func:`mask_crop`). The heading is the mean of the estimates for the crop and for its
   mirror image.

Conventions: frames are BGR uint8 HxWx3 at the camera's resolution; pixels u right, v down,
centres at integers; boxes (x0, y0, x1, y1) continuous px; heading atan2(dv, du) radians.
A crop is a square of side ``S`` full-res px centred at (cu, cv); crop-normalised
coordinates are ((u - cu) / S, (v - cv) / S), in [-0.5, 0.5] inside the crop.

Checkpoints carry their config, camera id, data summary and metrics (nanoGPT style) and
are written atomically.
"""

from __future__ import annotations

import dataclasses
import io
import math
from copy import deepcopy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from relay.atomic import write_atomic

CHECKPOINT_FORMAT = "robot-relay-detector"
CHECKPOINT_VERSION = 2  # 2: the background image in the state dict


class DetectorError(RuntimeError):
    """A checkpoint that cannot be used (missing, corrupt, incompatible) or bad input."""


@dataclass(frozen=True)
class DetectorConfig:
    """Architecture and inference settings; stored in every checkpoint."""

    frame_w: int = 640  # px, camera resolution the detector expects
    frame_h: int = 480
    in_w: int = 160  # px, PositionNet input (frame downscaled)
    in_h: int = 120
    stride: int = 2  # PositionNet output stride, in input px
    pos_channels: tuple[int, int, int] = (16, 32, 48)  # PositionNet widths per scale
    crop: int = 64  # px, side of the CropNet input
    crop_channels: tuple[int, int, int, int] = (16, 32, 48, 64)
    orient_crop: int = 48  # px, side of the orientation estimator's input (0: crop)
    n_bins: int = 36  # orientation bins over 360 deg
    coarse_margin: float = 1.4  # refiner crop side = coarse_margin * box max side + pad
    orient_margin: float = 1.25  # orientation crop side = orient_margin * max side + pad
    crop_pad: float = 8.0  # px, added to crop sides (small boxes need context)
    heat_threshold: float = 0.1  # PositionNet peak below this -> not seen (the refiner's
    # objectness rejects false peaks, so this is low: far robots on unseen floor peak low)
    obj_threshold: float = 0.5  # refiner objectness below this -> not seen
    min_score: float = 0.0  # score (peak * objectness) below this -> not seen; set per
    # camera by the install above what its frames without the robot score (a doorway, a
    # chair that looks like the robot to an under-trained detector)
    refine_mask: bool = True  # the refiner, too, sees the robot on grey: spins show it at
    # five places, and a refiner that sees the floor learns "the centre is by that tile"
    # there and is off by a few px elsewhere. False in checkpoints from before the field.
    orient_mask: bool = True  # orientation sees the robot on grey (background subtracted)
    orient_mirror: bool = True  # average the heading of the crop and of its mirror image
    mask_lo: float = 6.0  # grey levels of |frame - background| where the mask starts ...
    mask_hi: float = 18.0  # ... and where it is fully on

    def validate(self) -> None:
        if self.frame_w % self.in_w or self.frame_h % self.in_h:
            raise DetectorError(f"config: frame {self.frame_w}x{self.frame_h} must be a "
                                f"multiple of the input {self.in_w}x{self.in_h}")
        if self.in_w % (4 * self.stride) or self.in_h % (4 * self.stride):
            raise DetectorError("config: input size must be a multiple of 4 * stride")
        if self.crop % 16 or self.n_bins < 4:
            raise DetectorError("config: crop must be a multiple of 16 and n_bins >= 4")
        if self.orient_crop < 0 or self.orient_crop % 16:
            raise DetectorError("config: orient_crop must be 0 or a multiple of 16")

    @property
    def orientation_side(self) -> int:
        """px, side of the orientation estimator's input crop."""
        return self.orient_crop or self.crop

    @property
    def scale(self) -> float:
        """Full-resolution px per PositionNet input px."""
        return self.frame_w / self.in_w

    @property
    def cell(self) -> float:
        """Full-resolution px per PositionNet output cell."""
        return self.scale * self.stride

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DetectorConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise DetectorError(f"config: unknown fields {sorted(unknown)}")
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        kw.setdefault("refine_mask", False)  # what checkpoints before the field did
        kw.setdefault("orient_crop", 0)  # ... and this
        try:
            cfg = cls(**kw)
        except TypeError as e:
            raise DetectorError(f"config: {e}") from None
        cfg.validate()
        return cfg


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, dilation, dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class PositionNet(nn.Module):
    """Frame (B, 3, in_h, in_w) -> (B, 7, in_h/stride, in_w/stride) at stride 2.

    Channels: 0 heatmap logit of the robot centre; 1-2 offset (du, dv) of the centre from
    the cell centre, in cells; 3-6 log(extent / cell) of the box left, top, right, bottom of
    the centre (extent in full-res px).
    """

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        c1, c2, c3 = cfg.pos_channels
        self.stem = nn.Sequential(_conv(3, c1, 2), _conv(c1, c1))        # H/2  (60x80)
        self.down = nn.Sequential(_conv(c1, c2, 2), _conv(c2, c2))       # H/4  (30x40)
        self.ctx = nn.Sequential(_conv(c2, c3, 2), _conv(c3, c3, 1, 2))  # H/8  (15x20)
        self.up2 = _conv(c3 + c2, c2)                                    # H/4
        self.up1 = _conv(c2 + c1, c1)                                    # H/2
        self.head = nn.Conv2d(c1, 7, 1)
        with torch.no_grad():  # CenterNet prior: start with a low heatmap everywhere
            self.head.bias.zero_()
            self.head.bias[0] = -4.0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.stem(x)
        b = self.down(a)
        c = self.ctx(b)
        b = self.up2(torch.cat([b, F.interpolate(c, size=b.shape[-2:])], 1))
        a = self.up1(torch.cat([a, F.interpolate(b, size=a.shape[-2:])], 1))
        return self.head(a)


class CropNet(nn.Module):
    """Crop (B, 3, side, side) -> (B, n_out): four stride-2 stages, flattened, two linear
    layers (``side`` defaults to ``cfg.crop``, 64; the shapes below are for 64)."""

    def __init__(self, cfg: DetectorConfig, n_out: int, side: int = 0):
        super().__init__()
        c = cfg.crop_channels
        cells = (side or cfg.crop) // 16
        self.body = nn.Sequential(
            _conv(3, c[0], 2), _conv(c[0], c[0]),   # 32x32
            _conv(c[0], c[1], 2), _conv(c[1], c[1]),  # 16x16
            _conv(c[1], c[2], 2), _conv(c[2], c[2]),  # 8x8
            _conv(c[2], c[3], 2))                     # 4x4
        # Flatten the 4x4 map instead of pooling it away: position in the crop is the answer.
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(c[3] * cells * cells, 128),
                                nn.ReLU(inplace=True), nn.Linear(128, n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.body(x))


REFINE_OUT = 7  # centre (2), box x0 y0 x1 y1 (4), all crop-normalised; objectness logit (1)


class DetectorModel(nn.Module):
    """The three networks of one camera's detector."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.position = PositionNet(cfg)
        self.refiner = CropNet(cfg, REFINE_OUT)
        # bin logits, bin residuals
        self.orientation = CropNet(cfg, 2 * cfg.n_bins, cfg.orientation_side)
        # The empty scene (BGR uint8, HxWx3) for background subtraction; a buffer so that it
        # travels in the checkpoint's state dict. All zero until set_background().
        self.register_buffer("background", torch.zeros(cfg.frame_h, cfg.frame_w, 3,
                                                       dtype=torch.uint8))

    def set_background(self, image: np.ndarray) -> None:
        cfg = self.cfg
        if image.shape != (cfg.frame_h, cfg.frame_w, 3) or image.dtype != np.uint8:
            raise DetectorError(f"background: expected uint8 {cfg.frame_h}x{cfg.frame_w}x3, "
                                f"got {image.dtype} {image.shape}")
        self.background.copy_(torch.from_numpy(np.ascontiguousarray(image)))

    def background_image(self) -> np.ndarray:
        return self.background.numpy()

    def known_background(self) -> np.ndarray | None:
        """The empty scene, or None while it is unset (all zero)."""
        bg = self.background_image()
        return bg if bg.any() else None


# -- image preparation (shared by training and inference) -------------------------------

def to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (..., H, W, 3) BGR -> float (..., 3, H, W) in [-0.5, 0.5]."""
    t = torch.from_numpy(np.ascontiguousarray(images))
    return t.movedim(-1, -3).float().div_(255.0).sub_(0.5)


def downscale(frame: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """Full frame -> PositionNet input (INTER_AREA: averages, keeps thin parts visible)."""
    return cv2.resize(frame, (cfg.in_w, cfg.in_h), interpolation=cv2.INTER_AREA)


def crop_square(frame: np.ndarray, cu: float, cv_: float, side: float, out: int) -> np.ndarray:
    """out x out crop of side ``side`` px centred at (cu, cv_), bilinear, edges replicated.

    Crop pixel (i, j) centre samples full-res point (cu + (j + 0.5 - out/2) * side/out,
    cv_ + (i + 0.5 - out/2) * side/out).
    """
    s = side / out
    # Inverse of the docstring mapping: j = (u - cu) / s + out/2 - 0.5 (same for i, v).
    m = np.array([[1 / s, 0, out / 2 - 0.5 - cu / s],
                  [0, 1 / s, out / 2 - 0.5 - cv_ / s]], np.float64)
    return cv2.warpAffine(frame, m, (out, out), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def crop_window(box: np.ndarray | tuple, margin: float, pad: float) -> tuple[float, float,
                                                                            float]:
    """(cu, cv, side) px of the square crop around a box (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = (float(b) for b in box)
    side = margin * max(x1 - x0, y1 - y0) + pad
    return (x0 + x1) / 2, (y0 + y1) / 2, side


def mask_crop(crop: np.ndarray, bg_crop: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """The robot of a crop on neutral grey: pixels that differ from the empty scene kept.

    The orientation estimator sees no background, so it cannot learn "this patch of floor
    -> the heading the walk usually had here" (walks cross each place in few directions)
    and must read the robot itself. Exposure flicker is removed first: the crop's gain
    against the background is the ratio of their median brightness (the robot covers less
    than half of the crop). The mask ramps from ``mask_lo`` to ``mask_hi`` grey levels of difference
    and is dilated by a pixel so the silhouette edge survives.
    """
    return mask_crops(crop[None], bg_crop[None], cfg)[0]


BACKGROUND_MIN_FRAMES = 9  # negatives for the empty scene; fewer: spin frames join them


def empty_scene_known(data_summary: dict[str, Any]) -> bool:
    """Whether a checkpoint's empty scene is the median of frames without the robot (at
    least ``BACKGROUND_MIN_FRAMES`` negatives, as its data summary counts them). Made from
    spin frames instead, it may keep a faint robot where the spins stood, and the
    empty-scene gate (:meth:`Detector.is_empty_scene`) must not answer for it."""
    try:
        return int(data_summary.get("negatives") or 0) >= BACKGROUND_MIN_FRAMES
    except (TypeError, ValueError):
        return False


MASK_CHUNK = 8  # crops masked in one pass: more are slower (their arrays leave the cache)


def mask_crops(crops: np.ndarray, bg_crops: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """:func:`mask_crop` of each of a batch (B, h, w, 3) of crops, ``MASK_CHUNK`` at once."""
    if not len(crops):
        return crops.astype(np.uint8, copy=True)
    if len(crops) > MASK_CHUNK:
        return np.concatenate([_mask_chunk(crops[i:i + MASK_CHUNK], bg_crops[i:i + MASK_CHUNK],
                                           cfg) for i in range(0, len(crops), MASK_CHUNK)])
    return _mask_chunk(crops, bg_crops, cfg)


def _mask_chunk(crops: np.ndarray, bg_crops: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    # Written for speed (training masks tens of thousands of crops): channel sums as
    # integers, medians from a histogram and channel maxima pairwise give the same float32
    # values as the plain numpy reductions, four times faster; a few crops at once, faster
    # again (benchmarks/bench_mask_crop.py).
    f = crops.astype(np.float32)
    b = bg_crops.astype(np.float32)
    gain = (_median_brightness(crops) + np.float32(1.0)) / np.maximum(
        _median_brightness(bg_crops) + np.float32(1.0), np.float32(1.0))
    d = np.abs(f - gain[:, None, None, None] * b)
    diff = np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2])
    m = np.clip((diff - cfg.mask_lo) / max(cfg.mask_hi - cfg.mask_lo, 1e-3), 0.0, 1.0)
    for k in range(len(m)):
        m[k] = cv2.dilate(m[k], _DILATE_3x3)
    m = np.repeat(m[..., None], 3, axis=-1)  # the channels' own copy: a fast elementwise pass
    return (f * m + 128.0 * (1.0 - m)).astype(np.uint8)


_DILATE_3x3 = np.ones((3, 3), np.uint8)


def mask_crop_plain(crop: np.ndarray, bg_crop: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """:func:`mask_crop` in plain numpy reductions: the definition it must equal exactly
    (tests/test_detector_model.py), and its speed baseline (benchmarks/bench_mask_crop.py)."""
    f = crop.astype(np.float32)
    b = bg_crop.astype(np.float32)
    gain = float(np.median(f.sum(2) + 1.0) / max(np.median(b.sum(2) + 1.0), 1.0))
    diff = np.abs(f - gain * b).max(2)
    m = np.clip((diff - cfg.mask_lo) / max(cfg.mask_hi - cfg.mask_lo, 1e-3), 0.0, 1.0)
    m = cv2.dilate(m, _DILATE_3x3)[..., None]
    return (f * m + 128.0 * (1.0 - m)).astype(np.uint8)


def _median_brightness(images: np.ndarray) -> np.ndarray:
    """``np.median`` of each uint8 (h, w, 3) image's channel sums in a batch (B, h, w, 3),
    exactly, as float32 (B,): from their histograms (one bincount for the batch, each
    image's sums offset into bins of its own), the mean of the two middle values for an
    even count, as numpy takes it."""
    bins = 3 * 255 + 1
    sums = images[..., 0].astype(np.int32) + images[..., 1] + images[..., 2]
    count = len(sums)
    sums = sums.reshape(count, -1)
    n = sums.shape[1]
    hist = np.bincount((sums + bins * np.arange(count)[:, None]).ravel(),
                       minlength=bins * count).reshape(count, bins)
    cum = np.cumsum(hist, axis=1)
    # The k-th smallest (1-based) is the first bin whose cumulative count reaches k.
    lo = (cum < (n - 1) // 2 + 1).sum(axis=1)
    hi = (cum < n // 2 + 1).sum(axis=1)
    return ((lo + hi) / 2).astype(np.float32)


def background_crop(frame: np.ndarray, background: np.ndarray | None, cu: float, cv_: float,
                    side: float, cfg: DetectorConfig, masked: bool, out: int = 0) -> np.ndarray:
    """An ``out`` (default ``cfg.crop``) square crop, with the robot on grey
    (:func:`mask_crop`) when ``masked`` and the empty scene is known."""
    out = out or cfg.crop
    crop = crop_square(frame, cu, cv_, side, out)
    if masked and background is not None:
        crop = mask_crop(crop, crop_square(background, cu, cv_, side, out), cfg)
    return crop


def orientation_crop(frame: np.ndarray, background: np.ndarray | None, cu: float, cv_: float,
                     side: float, cfg: DetectorConfig) -> np.ndarray:
    """The orientation estimator's input crop (masked when the config says so)."""
    return background_crop(frame, background, cu, cv_, side, cfg, cfg.orient_mask,
                           cfg.orientation_side)


def refiner_crop(frame: np.ndarray, background: np.ndarray | None, cu: float, cv_: float,
                 side: float, cfg: DetectorConfig) -> np.ndarray:
    """The refiner's input crop (masked when the config says so)."""
    return background_crop(frame, background, cu, cv_, side, cfg, cfg.refine_mask)


def bin_centres(n_bins: int) -> np.ndarray:
    """Bin centre angles (rad) for bins of width 2 pi / n covering [-pi, pi)."""
    w = 2 * math.pi / n_bins
    return -math.pi + w * (np.arange(n_bins) + 0.5)


def decode_heading(out: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Orientation output (B, 2 n) -> heading (B,) rad: best bin centre + its residual.

    The residual is in bin widths; the result is wrapped to [-pi, pi).
    """
    logits, resid = out[:, :n_bins], out[:, n_bins:]
    k = logits.argmax(1)
    w = 2 * math.pi / n_bins
    centres = torch.as_tensor(bin_centres(n_bins), dtype=out.dtype)
    a = centres[k] + resid.gather(1, k[:, None])[:, 0].clamp(-1, 1) * w
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def decode_position(out: torch.Tensor, cfg: DetectorConfig) -> tuple[float, np.ndarray,
                                                                     np.ndarray]:
    """PositionNet output (1, 7, h, w) -> (peak score, centre (u, v), box) in full-res px."""
    heat = torch.sigmoid(out[0, 0])
    idx = int(torch.argmax(heat))
    _h, w = heat.shape
    iy, ix = divmod(idx, w)
    cell = cfg.cell
    o = out[0, :, iy, ix].numpy()
    # Output cell (ix, iy) covers input px [ix*stride, (ix+1)*stride); its centre in
    # full-res px is (ix + 0.5) * cell - 0.5.
    u = (ix + 0.5 + o[1]) * cell - 0.5
    v = (iy + 0.5 + o[2]) * cell - 0.5
    ext = np.exp(np.clip(o[3:7], -3, 4)) * cell
    box = np.array([u - ext[0], v - ext[1], u + ext[2], v + ext[3]])
    return float(heat[iy, ix]), np.array([u, v]), box


# -- inference ----------------------------------------------------------------------------

@dataclass(frozen=True)
class DetectorOutput:
    """The robot in one frame (full-res px, radians), or seen=False."""

    seen: bool
    bbox: tuple[float, float, float, float] | None = None
    center: tuple[float, float] | None = None
    heading: float | None = None
    score: float = 0.0  # in [0, 1]: heatmap peak times objectness
    extra: dict[str, float] = field(default_factory=dict, compare=False)


@dataclass(frozen=True)
class HeadingEstimate:
    heading: float  # rad, the estimator's answer
    crop: float  # rad, from the crop alone
    mirror: float  # rad, from its mirror image (mapped back)
    opposite_mass: float  # probability of the direction opposite ``heading`` (+- 45 deg)


def opposite_mass(probs: np.ndarray, heading: float) -> float:
    """Probability mass of the bins within a quarter turn (+- 45 deg) of heading + pi."""
    d = np.remainder(bin_centres(len(probs)) - heading, 2 * math.pi) - math.pi
    return float(probs[np.abs(d) <= math.pi / 4].sum())


def fuse_batch_norms(net: nn.Module) -> nn.Module:
    """``net`` with every ``_conv`` block's convolution and batch norm folded into one
    convolution, in place: the same function in eval mode, one layer less per block."""
    for name, child in net.named_children():
        if (isinstance(child, nn.Sequential) and len(child) == 3
                and isinstance(child[0], nn.Conv2d) and isinstance(child[1], nn.BatchNorm2d)):
            setattr(net, name, nn.Sequential(fuse_conv_bn_eval(child[0], child[1]), child[2]))
        else:
            fuse_batch_norms(child)
    return net


def inference_copy(net: nn.Module) -> nn.Module:
    """An eval-mode copy of ``net`` for inference: batch norms folded into the convolutions
    and the weights channels-last (the layout oneDNN runs fastest on CPU). Together about
    1.5x faster per frame on one core (benchmarks/bench_detector_operator.py); outputs agree
    with ``net``'s to float rounding. Feed it :func:`as_channels_last` inputs."""
    copy = fuse_batch_norms(deepcopy(net).eval())
    return copy.to(memory_format=torch.channels_last)


def as_channels_last(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last)


class Detector:
    """One camera's detector: BGR frame -> :class:`DetectorOutput` in full-res pixels.

    It runs on a snapshot of the model taken when it is made (:func:`inference_copy`, or the
    model itself with ``optimize=False``): training the model further does not change it."""

    def __init__(self, model: DetectorModel, camera_id: str = "", version: str = "",
                 optimize: bool = True, empty_scene_levels: float = 0.0):
        if not (math.isfinite(empty_scene_levels) and empty_scene_levels >= 0):
            raise DetectorError(f"empty_scene_levels must be >= 0, got {empty_scene_levels}")
        self.model = model.eval()
        self.cfg = model.cfg
        self.optimize = optimize
        if optimize:
            self._position, self._refiner, self._orientation = (
                inference_copy(net) for net in (model.position, model.refiner,
                                                model.orientation))
        else:
            self._position, self._refiner, self._orientation = (
                model.position, model.refiner, model.orientation)
        self.camera_id = camera_id
        self.version = version
        # Read once, not per frame (a scan of the whole image): the empty scene is set
        # before a detector is made from a model and does not change after.
        self.background = model.known_background()
        # The empty-scene gate (see detect): the empty scene as the position net sees it.
        self.empty_scene_levels = empty_scene_levels
        self._empty_small: np.ndarray | None = None
        if empty_scene_levels > 0 and self.background is not None:
            self._empty_small = downscale(self.background, self.cfg)
            self._empty_f32 = self._empty_small.astype(np.float32)
            self._empty_median = _median_brightness(self._empty_small[None])[0] + np.float32(1)

    @classmethod
    def load(cls, path: str | Path) -> Detector:
        ck = load_checkpoint(path)
        return cls(ck.model, ck.camera_id, ck.version)

    @torch.inference_mode()
    def detect(self, frame: np.ndarray, with_heading: bool = True) -> DetectorOutput:
        cfg = self.cfg
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise DetectorError(f"frame: expected uint8 HxWx3 BGR, got {frame.dtype} "
                                f"{frame.shape}")
        if frame.shape[:2] != (cfg.frame_h, cfg.frame_w):
            raise DetectorError(f"frame: {frame.shape[1]}x{frame.shape[0]} but the detector "
                                f"was trained for {cfg.frame_w}x{cfg.frame_h}")
        small = downscale(frame, cfg)
        if self._empty_small is not None and self.is_empty_scene(small):
            return DetectorOutput(False, extra={"empty_scene": 1.0})
        x = to_tensor(small)[None]
        peak, _c0, box0 = decode_position(self._position(self._input(x)), cfg)
        if peak < cfg.heat_threshold:
            return DetectorOutput(False, score=peak, extra={"peak": peak})
        cu, cv_, side = crop_window(box0, cfg.coarse_margin, cfg.crop_pad)
        bg = self.background
        crop = refiner_crop(frame, bg, cu, cv_, side, cfg)
        r = self._refiner(self._input(to_tensor(crop)[None]))[0].numpy()
        obj = 1.0 / (1.0 + math.exp(-float(r[6])))
        score = peak * obj
        if obj < cfg.obj_threshold or score < cfg.min_score:
            return DetectorOutput(False, score=score, extra={"peak": peak, "obj": obj})
        center = (cu + r[0] * side, cv_ + r[1] * side)
        x0, y0, x1, y1 = (cu + r[2] * side, cv_ + r[3] * side, cu + r[4] * side,
                          cv_ + r[5] * side)
        bbox = (min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1))
        heading = None
        extra: dict[str, float] = {}
        if with_heading:
            ou, ov, oside = crop_window(bbox, cfg.orient_margin, cfg.crop_pad)
            ocrop = orientation_crop(frame, bg, ou, ov, oside, cfg)
            est = self.heading_estimate(ocrop)
            heading = est.heading
            extra = {"opposite_mass": est.opposite_mass, "heading_crop": est.crop,
                     "heading_mirror": est.mirror}
        return DetectorOutput(True, tuple(float(b) for b in bbox),
                              (float(center[0]), float(center[1])), heading,
                              float(min(max(score, 0.0), 1.0)),
                              {"peak": peak, "obj": obj, **extra})

    def is_empty_scene(self, small: np.ndarray) -> bool:
        """Whether a downscaled frame (the position net's input) is the empty scene: no
        pixel differs from it by ``empty_scene_levels`` grey levels or more, after the
        frame's exposure is matched to it (the ratio of median brightness, as
        :func:`mask_crop`). A frame that passes is "not seen" without running the networks:
        a camera the robot is not in costs a fifth to a seventh of its detection
        (benchmarks/bench_empty_scene.py). The empty scenes of the default building's
        cameras differ from it by at most 12 levels (sensor noise, JPEG, flicker), a frame
        with the robot in view, part of it at the image edge or behind furniture too, by
        88 or more: the operator's default of 30 keeps a wide margin both ways. Use it only
        with an empty scene made from frames without the robot (:func:`empty_scene_known`).
        Anything else
        that differs from the empty scene (a person, moved furniture, a light switched on)
        only opens the gate. False when the gate is off."""
        difference = self.empty_scene_difference(small)
        return difference is not None and difference < self.empty_scene_levels

    def empty_scene_difference(self, small: np.ndarray) -> float | None:
        """The largest difference (grey levels) of a downscaled frame from the empty scene,
        its exposure matched, as :meth:`is_empty_scene` measures it; None when the gate
        is off."""
        if self._empty_small is None:
            return None
        med = _median_brightness(small[None])[0] + np.float32(1.0)
        gain = med / max(self._empty_median, np.float32(1.0))
        return float(np.abs(small.astype(np.float32) - gain * self._empty_f32).max())

    def _input(self, x: torch.Tensor) -> torch.Tensor:
        return as_channels_last(x) if self.optimize else x

    @torch.inference_mode()
    def heading_estimate(self, crop: np.ndarray) -> HeadingEstimate:
        """Heading (rad) of an orientation crop; with ``orient_mirror`` the mean direction of
        the crop's estimate and its mirror image's (mirroring maps heading a to pi - a).

        Also the probability the estimator gives the direction opposite that heading (its
        bin distribution, averaged over crop and mirror, within a quarter turn of the
        opposite): a heading track needs it to tell a front/back confusion from a
        confident answer.
        """
        cfg = self.cfg
        n = cfg.n_bins
        side = cfg.orientation_side
        if crop.shape != (side, side, 3):
            raise DetectorError(f"orientation crop: expected {side}x{side}x3, got {crop.shape}")
        if not cfg.orient_mirror:
            out = self._orientation(self._input(to_tensor(crop)[None]))
            a = float(decode_heading(out, n)[0])
            probs = torch.softmax(out[0, :n], 0).numpy()
            return HeadingEstimate(a, a, a, opposite_mass(probs, a))
        out = self._orientation(self._input(to_tensor(np.stack([crop, crop[:, ::-1]]))))
        a, b = decode_heading(out, n).tolist()
        b = math.pi - b
        p = torch.softmax(out[:, :n], 1).numpy()
        # Mirror bin k holds heading pi - centre_k, the centre of bin n/2 - 1 - k (n even).
        probs = (p[0] + p[1][(n // 2 - 1 - np.arange(n)) % n]) / 2 if n % 2 == 0 else p[0]
        h = math.atan2(math.sin(a) + math.sin(b), math.cos(a) + math.cos(b))
        return HeadingEstimate(h, a, b, opposite_mass(probs, h))

    def _heading(self, crop: np.ndarray) -> float:
        return self.heading_estimate(crop).heading

    def detection(self, frame: np.ndarray, cam: str, seq: int, stamp_ns: int) -> Any:
        """:class:`relay.messages.Detection` for one frame (seen or not), stamped as given."""
        from relay.messages import Detection

        o = self.detect(frame)
        return Detection(cam=cam, seq=seq, stamp_ns=stamp_ns, seen=o.seen, bbox=o.bbox,
                         center=o.center, heading=o.heading, score=o.score,
                         width=self.cfg.frame_w, height=self.cfg.frame_h,
                         detector=self.version)


# -- checkpoints ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Checkpoint:
    model: DetectorModel
    config: DetectorConfig
    camera_id: str
    data_summary: dict[str, Any]
    metrics: dict[str, Any]
    version: str  # "<camera>-<short hash of the weights>", reported in Detection.detector


def _weights_hash(state: dict[str, torch.Tensor]) -> str:
    import hashlib

    h = hashlib.sha1()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:10]


def save_checkpoint(path: str | Path, model: DetectorModel, config: DetectorConfig,
                    camera_id: str, data_summary: dict[str, Any],
                    metrics: dict[str, Any]) -> Path:
    """Write a checkpoint atomically (temp file in the same directory, fsync, os.replace).

    data_summary and metrics must be JSON-like (str, numbers, lists, dicts).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    blob = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "config": config.to_dict(), "camera_id": str(camera_id),
            "data_summary": data_summary, "metrics": metrics, "state_dict": state}
    buf = io.BytesIO()
    torch.save(blob, buf)
    write_atomic(path, buf.getvalue())
    return path


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint; DetectorError naming the file for missing, corrupt or incompatible."""
    path = Path(path)
    if not path.is_file():
        raise DetectorError(f"{path}: no checkpoint file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated/garbage files
        raise DetectorError(f"{path}: corrupt checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise DetectorError(f"{path}: not a robot-relay detector checkpoint")
    if blob.get("version") != CHECKPOINT_VERSION:
        raise DetectorError(f"{path}: checkpoint version {blob.get('version')!r}, this code "
                            f"reads {CHECKPOINT_VERSION}")
    for k in ("config", "camera_id", "data_summary", "metrics", "state_dict"):
        if k not in blob:
            raise DetectorError(f"{path}: checkpoint lacks {k!r}")
    try:
        cfg = DetectorConfig.from_dict(dict(blob["config"]))
    except DetectorError as e:
        raise DetectorError(f"{path}: {e}") from None
    model = DetectorModel(cfg)
    try:
        model.load_state_dict(blob["state_dict"], strict=True)
    except (RuntimeError, KeyError, TypeError) as e:
        raise DetectorError(f"{path}: weights do not fit the config ({e})") from None
    model.eval()
    cam = str(blob["camera_id"])
    return Checkpoint(model, cfg, cam, blob["data_summary"], blob["metrics"],
                      f"{cam}-{_weights_hash(blob['state_dict'])}")
