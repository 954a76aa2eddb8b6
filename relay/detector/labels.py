"""Labels with almost no manual work: labelled spins and heading from motion.

Labelled spins. The robot turns in place (it does not translate), so a person draws the box
only on the first and last frame of a spin and the boxes in between are interpolated
linearly (:func:`interpolate_boxes`). The box of a turning robot changes a little with its
heading (the mast moves round); linear interpolation ignores that, which is the price of
two labels per spin.

Label file for real cameras (JSON, UTF-8), one per camera::

    {
      "version": 1,
      "camera": "7",                 # camera id, non-empty string
      "width": 640, "height": 480,   # px, resolution the boxes refer to
      "spins": [
        {
          "frames": ["spin0/000000.jpg", "spin0/000001.jpg", ...],
          "first_box": [x0, y0, x1, y1],      # px, drawn on frames[0]
          "last_box": [x0, y0, x1, y1],       # px, drawn on frames[-1]
          "first_center": [u, v],             # optional, px: the robot's centre point
          "last_center": [u, v]               # optional; both default to the box centre
        }
      ]
    }

``frames`` lists image files (paths relative to the label file) or integer frame indices
into a recording, in capture order, at least two. Boxes are continuous pixel coordinates
(a box covering pixel columns a..b spans a - 0.5 .. b + 0.5) with x0 < x1, y0 < y1, inside
[0, width] x [0, height]. The centre is the point the detector reports as the robot's
position (in the simulator: the projection of the base centre at the top of the base); a
person clicks it, or leaves it out and gets the box centre. Negatives (frames with no robot)
are listed as ``"negatives": [file or index, ...]`` (optional).

Heading from motion. While the robot drives straight, consecutive detected centres move
along the robot's image-space heading; :func:`headings_from_track` turns a track of
detections into heading labels (atan2(dv, du), radians, u right, v down).

Heading of a spin. A walk crosses each place in few directions; a spin shows the robot at
every heading at one place. The turn is known as commanded (up to the base's scale error),
and at one image point the floor-to-image map is, locally, a linear map J of directions, so
image heading = direction of J (cos yaw, sin yaw): three numbers per spin (J up to scale)
and the turn's scale, fitted to a heading estimator's answers over the spin's frames
(:func:`spin_headings`). Three full turns give hundreds of answers for four numbers, so the
fit's labels are far better than the answers it was fitted to.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

LABEL_VERSION = 1


class LabelError(ValueError):
    """A label file or label value is invalid; the message starts with the field path."""


Box = tuple[float, float, float, float]


def interpolate_boxes(first_box: Box | np.ndarray, last_box: Box | np.ndarray,
                      n_frames: int) -> np.ndarray:
    """(n_frames, 4) boxes linearly interpolated from the first to the last frame (px).

    Row 0 equals ``first_box`` and row n-1 equals ``last_box``; n_frames == 1 gives the
    first box. Works for any per-frame vector (e.g. (u, v) centres).
    """
    if n_frames < 1:
        raise LabelError(f"n_frames: must be >= 1, got {n_frames}")
    a = np.asarray(first_box, np.float64)
    b = np.asarray(last_box, np.float64)
    if a.shape != b.shape:
        raise LabelError(f"last_box: shape {b.shape} differs from first_box {a.shape}")
    if n_frames == 1:
        return a[None].copy()
    t = np.linspace(0.0, 1.0, n_frames)[:, None]
    return (1.0 - t) * a[None] + t * b[None]


@dataclass(frozen=True)
class SpinLabel:
    """One labelled spin: frames in capture order and the person's two labels (px)."""

    frames: tuple[str | int, ...]
    first_box: Box
    last_box: Box
    first_center: tuple[float, float]
    last_center: tuple[float, float]

    def boxes(self) -> np.ndarray:
        """(N, 4) interpolated boxes, one per frame."""
        return interpolate_boxes(self.first_box, self.last_box, len(self.frames))

    def centers(self) -> np.ndarray:
        """(N, 2) interpolated centres, one per frame."""
        return interpolate_boxes(self.first_center, self.last_center, len(self.frames))


@dataclass(frozen=True)
class LabelFile:
    camera: str
    width: int
    height: int
    spins: tuple[SpinLabel, ...]
    negatives: tuple[str | int, ...] = ()
    root: Path | None = None  # directory that relative frame paths refer to


def _num(v: Any, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise LabelError(f"{path}: must be a finite number, got {v!r}")
    return float(v)


def _box(v: Any, path: str, width: int, height: int) -> Box:
    if not isinstance(v, list | tuple) or len(v) != 4:
        raise LabelError(f"{path}: must be [x0, y0, x1, y1], got {v!r}")
    x0, y0, x1, y1 = (_num(x, f"{path}[{i}]") for i, x in enumerate(v))
    if not (x0 < x1 and y0 < y1):
        raise LabelError(f"{path}: needs x0 < x1 and y0 < y1, got {list(v)}")
    if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
        raise LabelError(f"{path}: outside the {width}x{height} image, got {list(v)}")
    return (x0, y0, x1, y1)


def _point(v: Any, path: str, width: int, height: int) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise LabelError(f"{path}: must be [u, v], got {v!r}")
    u, w = _num(v[0], f"{path}[0]"), _num(v[1], f"{path}[1]")
    if not (-0.5 <= u <= width - 0.5 and -0.5 <= w <= height - 0.5):
        raise LabelError(f"{path}: outside the {width}x{height} image, got {list(v)}")
    return (u, w)


def _frame_list(v: Any, path: str, min_len: int) -> tuple[str | int, ...]:
    if not isinstance(v, list) or len(v) < min_len:
        raise LabelError(f"{path}: must be a list of at least {min_len} frames")
    for i, f in enumerate(v):
        ok = (isinstance(f, str) and f) or (isinstance(f, int) and not isinstance(f, bool)
                                            and f >= 0)
        if not ok:
            raise LabelError(f"{path}[{i}]: must be a file name or a frame index >= 0, "
                             f"got {f!r}")
    return tuple(v)


def _keys(d: dict, path: str, allowed: set[str], required: set[str]) -> None:
    for k in d:
        if k not in allowed:
            raise LabelError(f"{path}.{k}: unknown field" if path else f"{k}: unknown field")
    for k in sorted(required):
        if k not in d:
            raise LabelError(f"{path}.{k}: missing" if path else f"{k}: missing")


def parse_labels(data: Any, root: Path | None = None) -> LabelFile:
    """Validate a decoded label document; LabelError names the offending field."""
    if not isinstance(data, dict):
        raise LabelError("label file: top level must be an object")
    _keys(data, "", {"version", "camera", "width", "height", "spins", "negatives"},
          {"version", "camera", "width", "height", "spins"})
    if data["version"] != LABEL_VERSION:
        raise LabelError(f"version: unsupported {data['version']!r}, expected {LABEL_VERSION}")
    cam = data["camera"]
    if not isinstance(cam, str) or not cam:
        raise LabelError(f"camera: must be a non-empty string, got {cam!r}")
    size = []
    for k in ("width", "height"):
        v = data[k]
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 16384:
            raise LabelError(f"{k}: must be an integer in 1..16384, got {v!r}")
        size.append(v)
    width, height = size
    spins_raw = data["spins"]
    if not isinstance(spins_raw, list) or not spins_raw:
        raise LabelError("spins: must be a non-empty list")
    spins = []
    for i, s in enumerate(spins_raw):
        p = f"spins[{i}]"
        if not isinstance(s, dict):
            raise LabelError(f"{p}: must be an object")
        _keys(s, p, {"frames", "first_box", "last_box", "first_center", "last_center"},
              {"frames", "first_box", "last_box"})
        frames = _frame_list(s["frames"], f"{p}.frames", 2)
        b0 = _box(s["first_box"], f"{p}.first_box", width, height)
        b1 = _box(s["last_box"], f"{p}.last_box", width, height)
        if ("first_center" in s) != ("last_center" in s):
            raise LabelError(f"{p}: give both first_center and last_center or neither")
        if "first_center" in s:
            c0 = _point(s["first_center"], f"{p}.first_center", width, height)
            c1 = _point(s["last_center"], f"{p}.last_center", width, height)
        else:
            c0 = ((b0[0] + b0[2]) / 2, (b0[1] + b0[3]) / 2)
            c1 = ((b1[0] + b1[2]) / 2, (b1[1] + b1[3]) / 2)
        spins.append(SpinLabel(frames, b0, b1, c0, c1))
    neg = _frame_list(data.get("negatives", []), "negatives", 0)
    return LabelFile(cam, width, height, tuple(spins), neg, root)


def load_labels(path: str | Path) -> LabelFile:
    """Read and validate a label file; LabelError (with the file name) on any problem."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LabelError(f"{path}: no such label file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LabelError(f"{path}: not a readable JSON file ({e})") from None
    try:
        return parse_labels(data, path.parent)
    except LabelError as e:
        raise LabelError(f"{path}: {e}") from None


def label_document(camera: str, width: int, height: int, spins: list[dict],
                   negatives: list[str | int] | None = None) -> dict:
    """A label document in the file format above (validated), e.g. for json.dump."""
    doc = {"version": LABEL_VERSION, "camera": camera, "width": width, "height": height,
           "spins": spins}
    if negatives:
        doc["negatives"] = list(negatives)
    parse_labels(doc)
    return doc


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angle(s) wrapped to [-pi, pi) (radians)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _track_arrays(centres: np.ndarray, stamps: np.ndarray, straight_mask: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three per-frame arrays of a walk track as float/float/bool, shapes checked."""
    c = np.asarray(centres, np.float64)
    t = np.asarray(stamps, np.float64)
    s = np.asarray(straight_mask, bool)
    n = len(c)
    if c.shape != (n, 2) or t.shape != (n,) or s.shape != (n,):
        raise ValueError(f"centres (N, 2), stamps (N,), straight_mask (N,); got {c.shape}, "
                         f"{t.shape}, {s.shape}")
    return c, t, s


def headings_from_track(centres: np.ndarray, stamps: np.ndarray, straight_mask: np.ndarray,
                        min_step_px: float = 0.8, window: int = 9,
                        max_turn_deg: float = 10.0, max_resid_px: float = 2.0,
                        max_gap_factor: float = 2.5) -> np.ndarray:
    """Image-space heading labels (rad, atan2(dv, du)) from a track of detected centres.

    centres: (N, 2) detected (u, v) px, NaN where not seen. stamps: (N,) capture stamps
    (any monotonic unit, e.g. ns). straight_mask: (N,) True where the robot was commanded
    to drive straight forward (the walker knows its commands). Returns (N,) headings, NaN
    where no label is given.

    Frame i is labelled from the ``window`` frames centred on it (odd, >= 3) when all are
    seen, straight, and evenly stamped (no gap above ``max_gap_factor`` times the median
    step). The direction is the principal axis of those centres, signed by time order. A
    label is rejected when the mean step is below ``min_step_px`` (too little motion for
    detection noise), when the two half-windows differ by more than ``max_turn_deg`` (a
    turn or the curve while coming out of one) or when the centres leave the fitted line by
    more than ``max_resid_px`` RMS (a bad detection).
    """
    c, t, s = _track_arrays(centres, stamps, straight_mask)
    n = len(c)
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window: must be odd and >= 3, got {window}")
    out = np.full(n, np.nan)
    if n < window:
        return out
    h = window // 2
    good = s & np.isfinite(c).all(1)
    dt = np.diff(t)
    med = float(np.median(dt)) if dt.size else 0.0
    if med <= 0:
        return out
    gap_ok = np.r_[dt <= max_gap_factor * med, True]  # gap_ok[i]: step i -> i+1 is fine
    cos_turn = math.cos(math.radians(max_turn_deg))
    for i in range(h, n - h):
        sl = slice(i - h, i + h + 1)
        if not good[sl].all() or not gap_ok[i - h:i + h].all():
            continue
        p = c[sl]
        q = p - p.mean(0)
        _, sv, vt = np.linalg.svd(q, full_matrices=False)
        d = vt[0]
        if np.dot(p[-1] - p[0], d) < 0:
            d = -d
        span = float(np.dot(p[-1] - p[0], d))
        if span / (window - 1) < min_step_px:
            continue
        if sv[1] / math.sqrt(window) > max_resid_px:
            continue
        a, b = p[h] - p[0], p[-1] - p[h]
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        if na == 0 or nb == 0 or np.dot(a, b) / (na * nb) < cos_turn:
            continue
        out[i] = math.atan2(d[1], d[0])
    return out


def headings_from_segments(centres: np.ndarray, stamps: np.ndarray, straight_mask: np.ndarray,
                           min_frames: int = 6, min_span_px: float = 8.0,
                           max_resid_px: float = 1.5, max_turn_deg: float = 6.0,
                           max_gap_factor: float = 2.5) -> np.ndarray:
    """Image-space heading labels (rad) from whole straight runs of a track.

    Same inputs and output as :func:`headings_from_track`. A robot driving straight on the
    floor moves along a 3-D line, and a pinhole camera maps a line to a line, so its image
    heading is one constant along the whole run. Each run of consecutive frames that are
    seen, straight and evenly stamped gets one robust line fit (total least squares, points
    more than 3 robust sigmas off the line dropped, refitted), signed by time order; every
    inlier frame of the run is labelled with it. Fitting dozens of frames instead of a short
    window divides the effect of detection noise on the label by the run's length.

    A run is rejected when it has fewer than ``min_frames`` inliers, its inliers span less
    than ``min_span_px`` along the line, their RMS distance from it exceeds
    ``max_resid_px``, or the directions of its two halves differ by more than
    ``max_turn_deg`` (it was not straight after all, e.g. a collision turned it).
    """
    c, t, s = _track_arrays(centres, stamps, straight_mask)
    n = len(c)
    if min_frames < 3:
        raise ValueError(f"min_frames: must be >= 3, got {min_frames}")
    out = np.full(n, np.nan)
    if n < min_frames:
        return out
    good = s & np.isfinite(c).all(1)
    dt = np.diff(t)
    med = float(np.median(dt)) if dt.size else 0.0
    if med <= 0:
        return out
    # A run breaks at a frame that is not good or at a stamp gap.
    brk = np.r_[True, dt > max_gap_factor * med] | ~good
    cos_turn = math.cos(math.radians(max_turn_deg))
    i = 0
    while i < n:
        if not good[i]:
            i += 1
            continue
        j = i + 1
        while j < n and not brk[j]:
            j += 1
        idx = np.arange(i, j)
        i = j
        if len(idx) < min_frames:
            continue
        d, inl = _robust_line(c[idx])
        keep = idx[inl]
        if len(keep) < min_frames:
            continue
        p = c[keep]
        along = (p - p.mean(0)) @ d
        if np.dot(p[-1] - p[0], d) < 0:
            d, along = -d, -along
        if along.max() - along.min() < min_span_px:
            continue
        resid = (p - p.mean(0)) @ np.array([-d[1], d[0]])
        if math.sqrt(float(np.mean(resid ** 2))) > max_resid_px:
            continue
        h = len(keep) // 2
        if h >= 3:
            d1, _ = _robust_line(p[:h], iterations=0)
            d2, _ = _robust_line(p[h:], iterations=0)
            if abs(float(np.dot(d1, d2))) < cos_turn:
                continue
        out[keep] = math.atan2(d[1], d[0])
    return out


def _robust_line(p: np.ndarray, iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Unit direction of the total-least-squares line through points (M, 2), and the inlier
    mask after ``iterations`` rounds of dropping points > 3 robust sigmas (>= 0.5 px) off."""
    inl = np.ones(len(p), bool)
    d = np.array([1.0, 0.0])
    for it in range(iterations + 1):
        q = p[inl]
        if len(q) < 2:
            break
        m = q.mean(0)
        _, _, vt = np.linalg.svd(q - m, full_matrices=False)
        d = vt[0]
        if it == iterations:
            break
        r = np.abs((p - m) @ np.array([-d[1], d[0]]))
        sigma = 1.4826 * float(np.median(r[inl]))
        inl = r <= max(3.0 * sigma, 0.5)
    return d, inl


TRUNCATE = math.radians(30)  # an estimate further than this from the fit is an outlier


@dataclass(frozen=True)
class SpinFit:
    labels: np.ndarray  # (N,) rad, image heading of every frame of the spin
    scale: float  # real turn / commanded turn
    median_err_deg: float  # of the estimates the fit was made from, against the labels
    inlier_share: float  # estimates within 30 deg of the labels
    condition: float  # ratio of J's singular values (1: the floor seen from above)


def spin_headings(estimates: np.ndarray, yaw: np.ndarray,
                  scales: np.ndarray | None = None, min_inliers: float = 0.5,
                  max_condition: float = 25.0) -> SpinFit | None:
    """Image headings over a spin from noisy per-frame estimates (rad, NaN: none) and the
    commanded yaw of each frame (rad, from the spin's start), or None when they do not fit
    one local map (fewer than ``min_inliers`` of the estimates within 30 deg, or a
    degenerate map). See the module docstring.

    For each turn scale on a grid, J (2x2, up to scale) solves e_i x (J u_i) = 0 (u_i the
    commanded direction, e_i the estimated one) by weighted least squares, reweighted
    three times so that outliers and front/back flips (which satisfy the cross product too)
    do not pull it; J's sign is the one most estimates agree with.
    """
    est = np.asarray(estimates, np.float64)
    yaw = np.asarray(yaw, np.float64)
    ok = np.isfinite(est)
    if ok.sum() < 12:
        return None
    e = np.c_[np.cos(est[ok]), np.sin(est[ok])]

    def fit(s: float) -> tuple[float, np.ndarray]:
        u = np.c_[np.cos(s * yaw[ok]), np.sin(s * yaw[ok])]
        a = np.c_[-e[:, 1:] * u, e[:, :1] * u]  # rows: coefficients of J11 J12 J21 J22
        w = np.ones(len(a))
        for _ in range(4):
            j = np.linalg.svd(a * np.sqrt(w)[:, None], full_matrices=False)[2][-1]
            p = u @ j.reshape(2, 2).T
            axis = np.abs(np.arcsin(np.clip((p[:, 0] * e[:, 1] - p[:, 1] * e[:, 0]) / np.maximum(
                np.linalg.norm(p, axis=1), 1e-12), -1, 1)))  # error mod pi
            w = 1.0 / (1.0 + (axis / 0.15) ** 2)
        jm = j.reshape(2, 2)
        if np.sum(np.einsum("ij,ij->i", p, e)) < 0:
            jm = -jm
        err = np.abs(wrap_angle(np.arctan2(*(u @ jm.T)[:, ::-1].T) - est[ok]))
        return float(np.mean(np.minimum(err, TRUNCATE) ** 2)), jm  # truncated quadratic

    coarse = np.linspace(0.85, 1.15, 61) if scales is None else np.asarray(scales)
    s = min(coarse, key=lambda x: fit(float(x))[0])
    step = float(np.min(np.diff(coarse))) if len(coarse) > 1 else 0.0
    s = min(np.linspace(s - step, s + step, 21), key=lambda x: fit(float(x))[0])
    _cost, jm = fit(float(s))
    sv = np.linalg.svd(jm, compute_uv=False)
    cond = float(sv[0] / max(sv[1], 1e-12))
    u_all = np.c_[np.cos(s * yaw), np.sin(s * yaw)] @ jm.T
    labels = np.arctan2(u_all[:, 1], u_all[:, 0])
    err = np.abs(wrap_angle(labels[ok] - est[ok]))
    inliers = float(np.mean(err < TRUNCATE))
    if inliers < min_inliers or cond > max_condition:
        return None
    return SpinFit(labels, float(s), math.degrees(float(np.median(err))), inliers, cond)
