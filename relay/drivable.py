"""Drivable region of one camera from one installer prompt point, and its storage.

Pure logic (numpy / OpenCV), no transport. The paper prompts Segment Anything with one
pixel on the floor; the default backend here needs no weights. It fits a floor model to the
pixels around the prompt: chromaticity (B/sum, R/sum, invariant to the multiplicative
shading of lighting gradients, ambient occlusion and vignetting) and brightness relative to
a smooth polynomial fit over the floor grown so far. It grows the prompt's connected region
of pixels close to that model, refitting a few times, bridging thin dark lines (grout,
plank seams) for connectivity. Pixels far from the model seed "obstacle", and a marker
watershed places the boundary in the ambiguous band between on the strongest edge. Floor
darkened by contact shading (ambient occlusion next to walls and furniture) keeps its
chromaticity and is grown into as floor. Thin dark lines are closed away first; the median
of several frames suppresses sensor noise and a robot that moves between them. Specks are
opened away, the component holding the prompt is kept and small holes are filled.

One surface is followed per prompt, so another room's floor seen through a doorway (other
colour and texture) is found by a second step, :func:`_openings`: regions grown just outside
the floor are added where they meet it without contact shading on either side, beyond it
and away from the image border (a threshold, not a wall or an object standing on the floor).
Several prompts (one per floor surface) can also be given; the mask is their union.

Masks are HxW uint8, 255 = drivable, 0 = obstacle. Pixels: u right, v down, (u, v) order.
:class:`SamBackend` uses ``segment_anything`` with a checkpoint the user supplies; it never
downloads anything.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from relay.atomic import write_atomic

MASK_FORMAT = "robot-relay/drivable"
MASK_VERSION = 1
FURTHER_SEED_RADIUS_PX = 6  # px, seed disk of prompts after the first (see segment_drivable)


class DrivableError(ValueError):
    """A drivable region cannot be computed, loaded or stored; the message says why."""


@dataclass(frozen=True)
class DrivableSettings:
    """Tuning of the default region-growing backend (pixel units refer to the full image)."""

    line_px: int = 5  # px, closing kernel: dark texture lines thinner than this vanish
    blur_px: int = 5  # px, median filter aperture (odd) after closing
    seed_radius_px: int = 20  # px, disk around the prompt whose colour defines the floor
    light_sigma_min: float = 8.0  # grey levels (0..255), floor on the floor's brightness spread
    chroma_sigma_min: float = 1.2  # chromaticity x 1000 (B/sum, R/sum), floor on its spread
    core_k: float = 2.5  # floor spreads: a pixel this close to the floor model seeds floor
    background_k: float = 4.0  # floor spreads: a pixel this far from it seeds obstacle
    dark_frac: float = 0.45  # share: a pixel this much darker than the floor fit is obstacle
    shade_frac: float = 0.35  # share: floor-coloured pixels up to this much darker are floor
    bridge_px: int = 9  # px, dark lines thinner than this do not split the floor
    iterations: int = 4  # refits of the floor model on the region grown so far
    refine_px: int = 4  # px, band around the grown boundary that the watershed may move
    open_px: int = 5  # px, opening kernel removing specks and one-pixel bridges
    max_hole_frac: float = 0.01  # share of the image: holes smaller than this are filled
    min_area_frac: float = 0.02  # share of the image: a smaller region means a bad prompt
    # Openings (floor of another room through a doorway, see _openings); 0 = off.
    opening_max_frac: float = 0.3  # share of the prompt's region: larger candidates are walls
    opening_shade: float = 0.9  # floor beside an opening keeps this share of its brightness
    opening_band: float = 0.9  # a candidate's edge at the opening keeps this share
    opening_min_px: int = 20  # px of a candidate within 3 px of the floor: a real interface

    def __post_init__(self) -> None:
        for name in ("line_px", "blur_px", "seed_radius_px", "refine_px", "open_px",
                     "bridge_px", "iterations"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 0:
                raise ValueError(f"{name}: must be an integer >= 0, got {getattr(self, name)!r}")
        if self.blur_px and self.blur_px % 2 == 0:
            raise ValueError(f"blur_px: must be odd or 0, got {self.blur_px}")
        if self.seed_radius_px < 1:
            raise ValueError(f"seed_radius_px: must be >= 1, got {self.seed_radius_px}")
        for name in ("light_sigma_min", "chroma_sigma_min", "core_k", "background_k"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        if self.opening_min_px < 1:
            raise ValueError(f"opening_min_px: must be >= 1, got {self.opening_min_px}")
        for name in ("opening_shade", "opening_band"):
            if not 0 < getattr(self, name) <= 1.5:
                raise ValueError(f"{name}: must be in (0, 1.5], got {getattr(self, name)!r}")
        for name in ("max_hole_frac", "min_area_frac", "dark_frac", "opening_max_frac",
                     "shade_frac"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"{name}: must be in [0, 1), got {getattr(self, name)!r}")


class Backend(Protocol):
    """Anything that turns one BGR image and a prompt pixel into a raw 0/255 mask."""

    name: str

    def segment(self, image_bgr: np.ndarray, prompt_uv: tuple[float, float]) -> np.ndarray:
        ...


# ---------------------------------------------------------------------------------------
# Inputs.


def _frames(image_bgr: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
    """One HxWx3 uint8 image: the image itself or the per-pixel median of several frames."""
    frames = [image_bgr] if isinstance(image_bgr, np.ndarray) else list(image_bgr)
    if not frames:
        raise DrivableError("no image given")
    shape = frames[0].shape
    for f in frames:
        if not isinstance(f, np.ndarray) or f.dtype != np.uint8 or f.ndim != 3 or \
                f.shape[2] != 3 or f.shape != shape:
            raise DrivableError("images must be HxWx3 uint8 BGR arrays of one size, got "
                                f"{getattr(f, 'shape', type(f))} {getattr(f, 'dtype', '')}")
    if len(frames) == 1:
        return frames[0]
    # The median over frames drops noise and anything (the robot) that moves between them.
    return np.median(np.stack(frames), axis=0).astype(np.uint8)


def _prompt_px(prompt_uv: Sequence[float], width: int, height: int) -> tuple[int, int]:
    try:
        u, v = float(prompt_uv[0]), float(prompt_uv[1])
    except (TypeError, ValueError, IndexError):
        raise DrivableError(f"prompt must be (u, v) pixels, got {prompt_uv!r}") from None
    if not (np.isfinite(u) and np.isfinite(v)) or not (-0.5 <= u < width - 0.5) or \
            not (-0.5 <= v < height - 0.5):
        raise DrivableError(f"prompt ({u}, {v}) is outside the {width}x{height} image")
    return round(u), round(v)


# ---------------------------------------------------------------------------------------
# Default backend: chromaticity-gated, gradient-limited region growing.


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


class RegionGrowBackend:
    """Weight-free segmentation seeded at the prompt (see the module docstring)."""

    name = "region"

    def __init__(self, settings: DrivableSettings | None = None):
        self.settings = settings or DrivableSettings()

    def segment(self, image_bgr: np.ndarray, prompt_uv: tuple[float, float]) -> np.ndarray:
        s = self.settings
        h, w = image_bgr.shape[:2]
        pu, pv = _prompt_px(prompt_uv, w, h)
        img = image_bgr
        if s.line_px > 1:
            img = cv2.morphologyEx(img, cv2.MORPH_CLOSE, _disk(s.line_px // 2))
        if s.blur_px > 1:
            img = cv2.medianBlur(img, s.blur_px)
        f = img.astype(np.float32)
        total = f.sum(axis=2) + 3.0
        light = total / 3.0
        # Blue and red chromaticity (x1000): shading, occlusion and vignetting scale all
        # three channels alike and leave it unchanged; floors and walls differ in it.
        ab = np.stack([f[..., 0] / total, f[..., 2] / total], axis=-1) * 1000.0
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
        uu, vv = uu / w - 0.5, vv / h - 0.5
        region = np.zeros((h, w), np.uint8)
        cv2.circle(region, (pu, pv), s.seed_radius_px, 255, -1)
        region_ok = bridged = region
        for _ in range(s.iterations):
            sel = region > 0
            # Brightness is compared with a smooth fit over the floor grown so far, so that
            # vignetting and lighting gradients across the floor do not stop the growth.
            fit = _fit_smooth(light, uu, vv, sel)
            resid = light - fit
            sd_l = max(float(np.median(np.abs(resid[sel]))) * 1.4826, s.light_sigma_min)
            ref = np.median(ab[sel], axis=0)
            sd_ab = np.maximum(np.median(np.abs(ab[sel] - ref), axis=0) * 1.4826,
                               s.chroma_sigma_min)
            chroma = (np.abs(ab - ref) / sd_ab).max(axis=2)
            dist = np.maximum(np.abs(resid) / sd_l, chroma)
            # Contact shading (ambient occlusion next to walls and furniture) darkens the
            # floor without changing its chromaticity: such pixels are floor too.
            shaded = (chroma <= s.core_k) & (resid < 0) & (light >= fit * (1 - s.shade_frac))
            core = np.where((dist <= s.core_k) | shaded, 255, 0).astype(np.uint8)
            core = cv2.morphologyEx(core, cv2.MORPH_OPEN, _disk(1))
            # Bridge thin dark lines (wide grout near the camera) for connectivity only.
            linked = _component_at(cv2.morphologyEx(core, cv2.MORPH_CLOSE,
                                                    _disk(s.bridge_px // 2)), pu, pv)
            core &= linked
            if not core.any():
                break
            region = region_ok = core
            bridged = linked
        region = region_ok
        # Obstacle seeds: wrong chromaticity, much brighter, or darker than ambient
        # occlusion can make floor; thin lines (grout) are opened away so they stay unknown.
        chroma_far = (np.abs(ab - ref) / sd_ab).max(axis=2) > s.background_k
        bg = chroma_far | (resid > s.background_k * sd_l) | (light < fit * (1 - s.dark_frac))
        bg = cv2.morphologyEx(bg.astype(np.uint8), cv2.MORPH_OPEN, _disk(s.bridge_px // 2))
        markers = np.zeros((h, w), np.int32)
        markers[bg > 0] = 1
        markers[region > 0] = 2
        cv2.watershed(img, markers)
        # The watershed may split the floor along wide grout; the bridged core rejoins it.
        grown = np.where((markers == 2) | (bridged > 0), 255, 0).astype(np.uint8)
        if s.refine_px > 0:
            grown = _watershed_refine(img, grown, s.refine_px)
        if s.open_px > 1:
            grown = cv2.morphologyEx(grown, cv2.MORPH_OPEN, _disk(s.open_px // 2))
        return grown


def _fit_smooth(values: np.ndarray, uu: np.ndarray, vv: np.ndarray,
                sel: np.ndarray) -> np.ndarray:
    """Least-squares polynomial in (u, v) fitted to ``values`` over ``sel``, everywhere.

    The degree grows with the support (constant, plane, quadratic) so that a small seed
    never extrapolates a steep gradient across the image.
    """
    n = int(np.count_nonzero(sel))
    deg = 0 if n < 3000 else 1 if n < 30000 else 2
    terms = [np.ones_like(uu)]
    if deg >= 1:
        terms += [uu, vv]
    if deg >= 2:
        terms += [uu * uu, uu * vv, vv * vv]
    basis = np.stack(terms, axis=-1)
    idx = np.flatnonzero(sel)[:: max(1, n // 20000)]  # a subsample is plenty for 6 terms
    coef, *_ = np.linalg.lstsq(basis.reshape(-1, len(terms))[idx], values.ravel()[idx],
                               rcond=None)
    return basis @ coef.astype(np.float32)


def _watershed_refine(img: np.ndarray, mask: np.ndarray, band: int) -> np.ndarray:
    """Let a marker watershed place the boundary on the strongest edge within ``band`` px."""
    k = _disk(band)
    inner = cv2.erode(mask, k)
    outer = cv2.dilate(mask, k)
    markers = np.zeros(mask.shape, np.int32)
    markers[outer == 0] = 1
    markers[inner > 0] = 2
    cv2.watershed(img, markers)
    return np.where(markers == 2, 255, 0).astype(np.uint8)


def _fill_holes(mask: np.ndarray, max_frac: float) -> np.ndarray:
    """Fill enclosed background components smaller than max_frac of the image."""
    if max_frac <= 0:
        return mask
    inv = (mask == 0).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    h, w = mask.shape
    limit = max_frac * h * w
    out = mask.copy()
    for i in range(1, n):
        x, y, bw, bh, area = stats[i]
        touches = x == 0 or y == 0 or x + bw == w or y + bh == h
        if not touches and area < limit:
            out[labels == i] = 255
    return out


def _component_at(mask: np.ndarray, pu: int, pv: int) -> np.ndarray:
    _, labels = cv2.connectedComponents((mask > 0).astype(np.uint8), connectivity=8)
    lab = labels[pv, pu]
    if lab == 0:
        return np.zeros_like(mask)
    return np.where(labels == lab, 255, 0).astype(np.uint8)


def _openings(img: np.ndarray, floor: np.ndarray, s: DrivableSettings) -> np.ndarray:
    """Floor of other rooms seen through openings of the prompt's region ``floor``.

    A region grower follows one floor surface; another room's floor beyond a doorway has
    another colour and texture. What tells it from a wall or a piece of furniture beside
    the floor is contact shading: anything standing on the floor darkens the floor next to
    it (ambient occlusion) and has a dark base (skirting, plinth), while floor continuing
    through an opening has neither. Candidates are grown (same backend, small seed) from
    points 8 px outside the region where the floor's edge is not darkened; one is kept when
    it touches the region along at least ``opening_min_px`` px and at least its own width
    (a threshold, not a corner) without a darker band on
    either side (``opening_shade`` on the floor side, ``opening_band`` on its own), lies
    beyond the interface (its centroid 10 px or more above it in the image, as farther floor
    is for a camera looking down at it), does not reach the image border (walls and the
    ceiling do) and is smaller than ``opening_max_frac`` of the region. Returns the union of
    the kept candidates.
    """
    h, w = floor.shape
    out = np.zeros((h, w), np.uint8)
    if s.opening_max_frac <= 0:
        return out
    s_close = _disk(s.line_px // 2) if s.line_px > 1 else np.ones((1, 1), np.uint8)
    light = cv2.medianBlur(cv2.morphologyEx(img, cv2.MORPH_CLOSE, s_close), 5) \
        .astype(np.float32).mean(axis=2)
    inside = floor > 0
    to_floor = cv2.distanceTransform((~inside).astype(np.uint8), cv2.DIST_L2, 5)
    in_floor = cv2.distanceTransform(np.pad(inside.astype(np.uint8), 1), cv2.DIST_L2,
                                     5)[1:-1, 1:-1]
    # Brightness relative to a smooth fit over the floor's interior: lighting gradients and
    # vignetting cancel, contact shading at the floor's edge remains.
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    fit = _fit_smooth(light, uu / w - 0.5, vv / h - 0.5, inside & (in_floor > 6))
    rel = light / np.maximum(fit, 1.0)
    edge = inside & (in_floor <= 4)

    def local_mean(values: np.ndarray, sel: np.ndarray, k: int) -> np.ndarray:
        num = cv2.blur(np.where(sel, values, 0).astype(np.float32), (k, k))
        return num / np.maximum(cv2.blur(sel.astype(np.float32), (k, k)), 1e-6)

    shade = local_mean(rel, edge, 31)  # floor-side shading near each seed
    ring = (to_floor > 7) & (to_floor <= 8)
    ys, xs = np.nonzero(ring & (shade >= s.opening_shade))
    if not len(ys):
        return out
    grower = RegionGrowBackend(dataclasses.replace(s, seed_radius_px=5))
    covered = inside.copy()
    max_area = s.opening_max_frac * np.count_nonzero(inside)
    near_floor = to_floor <= 4
    for i in np.random.default_rng(0).permutation(len(ys)):  # fixed order: deterministic
        y, x = int(ys[i]), int(xs[i])
        if covered[y, x]:
            continue
        covered[max(y - 4, 0):y + 5, max(x - 4, 0):x + 5] = True
        try:
            grown = grower.segment(img, (float(x), float(y)))
        except DrivableError:
            continue
        cand = _component_at(np.where(inside, 0, grown).astype(np.uint8), x, y) > 0
        if not cand.any():
            continue
        covered |= cand
        area = int(np.count_nonzero(cand))
        interface = cand & near_floor
        cols = np.flatnonzero(cand.any(axis=0))
        if area > max_area or np.count_nonzero(interface) < max(
                s.opening_min_px, cols[-1] - cols[0] + 1):
            continue  # too big for a doorway, or touching the floor at a corner only
        if cand[:3].any() or cand[-3:].any() or cand[:, :3].any() or cand[:, -3:].any():
            continue  # reaches the image border: a wall, the ceiling, a big object
        if np.nonzero(cand)[0].mean() > np.nonzero(interface)[0].mean() - 10:
            continue  # not beyond the interface (the face of something on the floor)
        to_cand = cv2.distanceTransform((~cand).astype(np.uint8), cv2.DIST_L2, 5)
        floor_side = float(np.median(rel[inside & (to_cand <= 4)]))
        far = cand & (to_floor > 8) & (to_floor < 24)
        own_side = (np.median(light[interface])
                    / max(float(np.median(light[far] if far.any() else light[cand])), 1.0))
        if floor_side >= s.opening_shade and own_side >= s.opening_band:
            out[cand] = 255
    return out


def _prompt_list(prompt_uv: Sequence[float] | Sequence[Sequence[float]]) -> list[Sequence[float]]:
    """One (u, v) prompt or a sequence of them, as a list of (u, v)."""
    try:
        many = len(prompt_uv) > 0 and all(hasattr(p, "__len__") for p in prompt_uv)  # type: ignore[arg-type]
    except TypeError:
        raise DrivableError(f"prompt must be (u, v) pixels, got {prompt_uv!r}") from None
    return list(prompt_uv) if many else [prompt_uv]  # type: ignore[list-item]


def segment_drivable(image_bgr: np.ndarray | Sequence[np.ndarray],
                     prompt_uv: Sequence[float] | Sequence[Sequence[float]],
                     settings: DrivableSettings | None = None,
                     backend: Backend | None = None) -> np.ndarray:
    """Drivable mask (HxW uint8, 255 = drivable) of one camera from its prompt pixel(s).

    ``image_bgr`` is one BGR uint8 frame or several frames of the same view (their median
    is used). ``prompt_uv`` is one (u, v) pixel on the floor, or several (one per floor
    surface the camera sees, e.g. another room's floor through a doorway: a region grower
    follows one surface); the mask is the union of their regions. Each region is the one
    8-connected region that contains its prompt, with holes smaller than ``max_hole_frac``
    of the image filled. Raises :class:`DrivableError` for a prompt outside the image, or
    one whose region is smaller than ``min_area_frac`` of the image (a tenth of it for a
    further prompt: a prompt on an obstacle or on an edge).
    """
    s = settings or DrivableSettings()
    img = _frames(image_bgr)
    h, w = img.shape[:2]
    be = backend or RegionGrowBackend(s)
    mask = np.zeros((h, w), np.uint8)
    for index, prompt in enumerate(_prompt_list(prompt_uv)):
        pu, pv = _prompt_px(prompt, w, h)
        if mask[pv, pu]:
            continue  # already inside the region of an earlier prompt
        # A further prompt usually marks a small patch (floor through a doorway): a seed
        # disk as large as the first one's would take in the walls around it.
        seg = be if index == 0 or not isinstance(be, RegionGrowBackend) else \
            RegionGrowBackend(dataclasses.replace(be.settings, seed_radius_px=min(
                be.settings.seed_radius_px, FURTHER_SEED_RADIUS_PX)))
        raw = seg.segment(img, (float(pu), float(pv)))
        if raw.shape != (h, w):
            raise DrivableError(f"backend {be.name} returned a {raw.shape} mask for a "
                                f"{w}x{h} image")
        if raw[pv, pu] == 0:
            raise DrivableError(f"prompt ({pu}, {pv}) is not inside the region backend "
                                f"{be.name} found; is it on the floor?")
        region = _fill_holes(_component_at(raw, pu, pv), s.max_hole_frac)
        area = int(np.count_nonzero(region))
        # A further prompt may mark a small patch (floor seen through a doorway).
        min_frac = s.min_area_frac if index == 0 else s.min_area_frac / 10
        if area < min_frac * h * w:
            raise DrivableError(f"region grown from prompt ({pu}, {pv}) covers only {area} "
                                f"px ({100 * area / (h * w):.2f}% of the image, below "
                                f"{100 * min_frac:.1f}%); is the prompt on an "
                                "obstacle?")
        mask |= region
    if isinstance(be, RegionGrowBackend):
        mask |= _openings(img, mask, be.settings)
        mask = _fill_holes(mask, s.max_hole_frac)
    return mask


# ---------------------------------------------------------------------------------------
# Segment Anything backend (only with a user-supplied checkpoint).


class SamBackend:
    """Segment Anything prompted with one positive point, from a local checkpoint file.

    ``model_type`` is the registry key matching the checkpoint (``vit_h``, ``vit_l`` or
    ``vit_b``). Nothing is downloaded: a missing package or an unreadable checkpoint raises
    :class:`DrivableError` at construction.
    """

    name = "sam"

    def __init__(self, checkpoint_path: str | os.PathLike[str], model_type: str = "vit_h",
                 device: str = "cpu"):
        path = Path(checkpoint_path)
        try:
            import segment_anything  # optional dependency, imported lazily
        except ImportError as e:
            raise DrivableError("the Segment Anything backend needs the segment_anything "
                                f"package (pip install segment-anything): {e}") from None
        if not path.is_file():
            raise DrivableError(f"SAM checkpoint {path} does not exist or is not a file")
        if not os.access(path, os.R_OK):
            raise DrivableError(f"SAM checkpoint {path} is not readable")
        registry = segment_anything.sam_model_registry
        if model_type not in registry:
            raise DrivableError(f"unknown SAM model type {model_type!r}; "
                                f"known: {', '.join(sorted(registry))}")
        try:
            model = registry[model_type](checkpoint=str(path))
            model.to(device=device)
        except Exception as e:  # torch raises many types for a bad file; report them all
            raise DrivableError(f"cannot load SAM checkpoint {path} as {model_type}: "
                                f"{type(e).__name__}: {e}") from None
        self.model_type = model_type
        self.predictor = segment_anything.SamPredictor(model)

    def segment(self, image_bgr: np.ndarray, prompt_uv: tuple[float, float]) -> np.ndarray:
        self.predictor.set_image(np.ascontiguousarray(image_bgr[..., ::-1]))  # wants RGB
        masks, scores, _ = self.predictor.predict(
            point_coords=np.array([prompt_uv], np.float32), point_labels=np.array([1]),
            multimask_output=True)
        best = masks[int(np.argmax(scores))]
        return np.where(best, 255, 0).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# Storage and wire encoding.


@dataclass(frozen=True)
class RobotWidth:
    """The robot's half-width in the image as a line in the image row: ``a + b * v`` px at
    row ``v`` (a fixed camera over a flat floor sees the robot grow linearly down the view)."""

    a: float
    b: float

    def at(self, v: np.ndarray | float) -> np.ndarray | float:
        return np.maximum(self.a + self.b * np.asarray(v, np.float64), 0.0)

    def scaled(self, share: float) -> RobotWidth:
        """``share`` of this width at every row (a planning margin's)."""
        return RobotWidth(share * self.a, share * self.b)

    @classmethod
    def fit(cls, centers: np.ndarray, boxes: np.ndarray) -> RobotWidth:
        """Least-squares line through (centre row, box half-width) of labelled boxes, e.g.
        an install's spins (N x 2 centres, N x 4 boxes x0 y0 x1 y1, px)."""
        c, b = np.asarray(centers, np.float64), np.asarray(boxes, np.float64)
        ok = np.isfinite(c).all(1) & np.isfinite(b).all(1)
        v, half = c[ok, 1], (b[ok, 2] - b[ok, 0]) / 2
        if len(v) < 2 or np.ptp(v) < 1.0:
            if not len(v):
                raise DrivableError("no labelled boxes to measure the robot's width from")
            return cls(float(np.median(half)), 0.0)  # one row seen: a constant width
        slope, icpt = np.polyfit(v, half, 1)
        return cls(float(icpt), float(slope))


def erode_for_robot(mask: np.ndarray, width: RobotWidth, extra_px: float = 2.0) -> np.ndarray:
    """Where the robot's detected centre may go in a mask of the visible floor: pixels at
    least the robot's half-width at their row (plus ``extra_px``) from the nothing-floor,
    so its body stays clear of walls and furniture (near the camera the robot is wide, far
    away narrow; one fixed margin is too little near and closes far doorways)."""
    free = (np.asarray(mask) > 0).astype(np.uint8)
    dist = cv2.distanceTransform(free, cv2.DIST_L2, 5)
    rows = np.arange(free.shape[0], dtype=np.float64)[:, None]
    return np.where(dist >= width.at(rows) + extra_px, 255, 0).astype(np.uint8)


def encode_mask_png(mask: np.ndarray) -> bytes:
    """PNG bytes of a 0/255 mask (for CameraInfo.drivable_png); any nonzero is drivable."""
    if not isinstance(mask, np.ndarray) or mask.ndim != 2 or mask.size == 0:
        raise DrivableError(f"mask must be a non-empty HxW array, got "
                            f"{getattr(mask, 'shape', type(mask))}")
    binary = np.where(mask > 0, 255, 0).astype(np.uint8)
    ok, buf = cv2.imencode(".png", binary, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise DrivableError("PNG encoding of the mask failed")
    return buf.tobytes()


def decode_mask_png(data: bytes) -> np.ndarray:
    """HxW uint8 0/255 mask from PNG bytes; DrivableError if they are not a PNG image."""
    if not data:
        raise DrivableError("empty drivable mask payload")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DrivableError(f"drivable mask payload ({len(data)} bytes) is not a PNG image")
    return np.where(img > 127, 255, 0).astype(np.uint8)


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The JSON metadata file stored next to a mask PNG (``mask.png`` -> ``mask.json``)."""
    return Path(path).with_suffix(".json")


def save_mask(path: str | os.PathLike[str], mask: np.ndarray, meta: dict[str, Any]) -> None:
    """Store a mask as PNG plus a JSON sidecar, each written atomically.

    ``meta`` should hold ``cam`` (camera id), ``prompt`` ([u, v] px) and ``backend``; the
    image size, format version and ``created_ns`` (wall clock, ns) are added. The PNG is
    written last so that a present PNG always has its sidecar.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    png = encode_mask_png(mask)
    side = {**meta, "format": MASK_FORMAT, "version": MASK_VERSION,
            "width": int(mask.shape[1]), "height": int(mask.shape[0]),
            "created_ns": int(meta.get("created_ns", time.time_ns()))}
    try:
        write_atomic(sidecar_path(p), json.dumps(side, indent=1, sort_keys=True).encode())
        write_atomic(p, png)
    except OSError as e:
        raise DrivableError(f"cannot store drivable mask {p}: {e}") from None


def load_mask(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, Any]]:
    """(mask, meta) stored by :func:`save_mask`; DrivableError if missing or corrupt."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise DrivableError(f"drivable mask {p} does not exist") from None
    except OSError as e:
        raise DrivableError(f"cannot read drivable mask {p}: {e}") from None
    try:
        mask = decode_mask_png(data)
    except DrivableError as e:
        raise DrivableError(f"drivable mask {p} is corrupt: {e}") from None
    try:
        meta = json.loads(sidecar_path(p).read_text())
    except FileNotFoundError:
        raise DrivableError(f"drivable mask {p} has no sidecar {sidecar_path(p)}") from None
    except (OSError, ValueError) as e:
        raise DrivableError(f"sidecar {sidecar_path(p)} is corrupt: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != MASK_FORMAT:
        raise DrivableError(f"sidecar {sidecar_path(p)} is not a {MASK_FORMAT} file")
    if (meta.get("width"), meta.get("height")) != (mask.shape[1], mask.shape[0]):
        raise DrivableError(f"drivable mask {p} is {mask.shape[1]}x{mask.shape[0]} but its "
                            f"sidecar says {meta.get('width')}x{meta.get('height')}")
    return mask, meta
