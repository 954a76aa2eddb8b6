"""Image-space navigation fields for steering a robot inside one camera's image.

Conventions (every function here): pixel coordinates are ``(u, v)`` with ``u`` to the right
and ``v`` down, the centre of pixel ``(col, row)`` at ``(col, row)``; arrays are indexed
``[v, u]``. A drivable mask is ``HxW`` uint8, 255 where the robot centre may stand; every
other value is an obstacle, and so is everything outside the image.

Two fields share :class:`Field`:

* :class:`PotentialField` is the paper's (Sec. "Low-Level Planner & Controller"):
  ``U = w_att * sqrt(|p - goal|) + w_rep * R(p)`` with ``R = 1 / d_obs`` where the distance to
  the nearest obstacle ``d_obs < cutoff`` and 0 beyond. It has local minima (a wall between
  robot and goal) and orbits (a radial field far from obstacles), which is what the paper
  reports as its failure modes.
* :class:`GeodesicField` is the fix the paper names as future work: the travel cost from each
  pixel to the goal inside the drivable region (a minimum-cost path on a 16-connected grid,
  cost per unit length ``1 + k * max(0, 1/clearance - 1/cutoff)`` so paths keep off walls).
  Its only minimum is the goal, so it routes around corners such as an L-shaped corridor.

Neither imports transport or visualisation code; operators wrap them.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from functools import cache
from typing import Final

import cv2
import numpy as np

from relay.config import require_finite, setting

__all__ = [
    "Field",
    "FieldError",
    "GeodesicField",
    "GeodesicSettings",
    "GoalNotDrivableError",
    "GoalOutsideImageError",
    "InvalidMaskError",
    "PotentialField",
    "PotentialSettings",
    "clearance_map",
    "drivable_at",
    "make_field",
    "pixel_values",
]

Points = np.ndarray  # (N, 2) float, rows (u, v) in px

_GOAL_EPS_PX: Final = 0.5  # closer than this the descent direction is undefined (None)
_SEED_CELLS: Final = 2.5  # goal neighbourhood seeded / steered straight, in solver cells
_RTOL: Final = 1e-3  # solver stops once a sweep improves no value by more than 0.1 %
_BIG: Final = 1e8  # stands in for an infinite edge cost inside prefix sums (see _sweep)
_WINDOW_CELLS: Final = 8  # half-size (solver cells) of the exact solve around the goal


class FieldError(ValueError):
    """A field cannot be built from this mask and goal; the message says why."""


class InvalidMaskError(FieldError):
    """The drivable mask is not a 2-D uint8 array with at least one drivable pixel."""


class GoalOutsideImageError(FieldError):
    """The goal pixel lies outside the image."""


class GoalNotDrivableError(FieldError):
    """The goal pixel is an obstacle in the drivable mask."""


# --------------------------------------------------------------------------------- settings


@dataclasses.dataclass(frozen=True)
class PotentialSettings:
    """Weights of the paper's potential field, per camera (validated on construction)."""

    attractive_weight: float = setting(
        1.0, "weight of sqrt(distance to goal in px); value units per sqrt(px)")
    repulsive_weight: float = setting(
        40.0, "weight of 1/(distance to nearest obstacle in px); value units times px")
    repulsive_cutoff_px: float = setting(
        30.0, "obstacles farther than this (px) exert no repulsion")

    def __post_init__(self) -> None:
        require_finite(self, "attractive_weight", above=0)
        require_finite(self, "repulsive_weight", at_least=0)
        require_finite(self, "repulsive_cutoff_px", above=1, unit=" px")


@dataclasses.dataclass(frozen=True)
class GeodesicSettings:
    """Parameters of the geodesic field, per camera (validated on construction)."""

    downscale: int = setting(
        4, "solve on a grid this many px per cell (1, 2, 4 or 8); refined automatically "
           "where the coarse grid would close a passage the full mask has")
    clearance_weight_px: float = setting(
        6.0, "k in cost = 1 + k*max(0, 1/clearance - 1/cutoff); px; 0 = shortest paths")
    clearance_cutoff_px: float = setting(
        40.0, "clearance (px) beyond which travel costs no extra")
    lookahead_px: float = setting(
        4.0, "a direction whose point this far ahead (px) is an obstacle is turned aside")

    def __post_init__(self) -> None:
        if self.downscale not in (1, 2, 4, 8):
            raise ValueError("downscale must be 1, 2, 4 or 8")
        require_finite(self, "clearance_weight_px", at_least=0)
        require_finite(self, "clearance_cutoff_px", above=1, unit=" px")
        if not (math.isfinite(self.lookahead_px) and 0 < self.lookahead_px <= 50):
            raise ValueError("lookahead_px must be in (0, 50] px")


# ---------------------------------------------------------------------------------- helpers


def _check_exits(exits: np.ndarray | None, free: np.ndarray) -> np.ndarray:
    """Exits as an (N, 3) float array of rows (u, v, cost to go >= 0 px), only those on
    drivable pixels; FieldError for a malformed array."""
    if exits is None:
        return np.zeros((0, 3))
    a = np.asarray(exits, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or not np.isfinite(a).all() or (a[:, 2] < 0).any():
        raise FieldError("exits must be rows (u, v, cost to go >= 0 px), all finite")
    return a[drivable_at(free, a[:, :2])]


def _check_inputs(mask: np.ndarray, goal: tuple[float, float]) -> tuple[np.ndarray, float, float]:
    if not isinstance(mask, np.ndarray) or mask.ndim != 2 or mask.dtype != np.uint8:
        raise InvalidMaskError("drivable mask must be a 2-D uint8 array (255 = drivable)")
    h, w = mask.shape
    if h < 2 or w < 2:
        raise InvalidMaskError(f"drivable mask too small: {w}x{h}")
    u, v = float(goal[0]), float(goal[1])
    if not (math.isfinite(u) and math.isfinite(v)):
        raise GoalOutsideImageError(f"goal ({u}, {v}) is not finite")
    if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
        raise GoalOutsideImageError(f"goal ({u:.1f}, {v:.1f}) is outside the {w}x{h} image")
    if mask[round(v), round(u)] != 255:
        raise GoalNotDrivableError(f"goal ({u:.1f}, {v:.1f}) is on an obstacle of the mask")
    return (mask == 255).astype(np.uint8), u, v


def clearance_map(free: np.ndarray) -> np.ndarray:
    """Euclidean distance (px, float32) from each pixel to the nearest obstacle pixel or to
    just outside the image border; 0 on obstacles. ``free`` is 0/1 or 0/255 uint8."""
    padded = cv2.copyMakeBorder(free, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def _bilinear(arr: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample ``arr[y, x]`` bilinearly at float coordinates (clamped to the array)."""
    h, w = arr.shape
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.minimum(x.astype(np.intp), w - 2) if w > 1 else np.zeros_like(x, np.intp)
    y0 = np.minimum(y.astype(np.intp), h - 2) if h > 1 else np.zeros_like(y, np.intp)
    fx, fy = x - x0, y - y0
    a, b = arr[y0, x0], arr[y0, x0 + 1]
    c, d = arr[y0 + 1, x0], arr[y0 + 1, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _as_points(points: np.ndarray | list[tuple[float, float]]) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError("points must have shape (N, 2) with rows (u, v)")
    return p


def _pixel_index(mask: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inside-image flags, row, col) of the pixels containing points ``p``."""
    h, w = mask.shape
    col = np.rint(p[:, 0]).astype(np.intp)
    row = np.rint(p[:, 1]).astype(np.intp)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & np.isfinite(p).all(axis=1)
    return inside, np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)


def pixel_values(arr: np.ndarray, p: np.ndarray, outside: float = np.nan) -> np.ndarray:
    """Per point (rows u, v px): ``arr``'s value at the pixel containing it (float), or
    ``outside`` for a point off the image or not finite."""
    inside, row, col = _pixel_index(arr, np.asarray(p, np.float64).reshape(-1, 2))
    return np.where(inside, arr[row, col].astype(np.float64), outside)


def drivable_at(mask: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Per point (rows u, v px): inside the image on a drivable (non-zero) pixel of
    ``mask`` (0/1 or 0/255), the pixel being the one containing the point."""
    inside, row, col = _pixel_index(mask, np.asarray(p, np.float64).reshape(-1, 2))
    return inside & (mask[row, col] > 0)  # per-frame path: no float copy as pixel_values


# ------------------------------------------------------------------------------ interface


class Field(ABC):
    """An image-space navigation field towards one goal pixel.

    ``value`` decreases towards the goal; ``direction`` is the unit descent vector (du, dv)
    in image coordinates, ``None`` at the goal (closer than 0.5 px), outside the image or
    where the goal cannot be reached. Coordinates are sub-pixel and sampled bilinearly.
    """

    def __init__(self, free: np.ndarray, goal: tuple[float, float]) -> None:
        self._free = free  # HxW uint8, 1 = drivable
        self.goal: tuple[float, float] = goal
        self.clearance_px: np.ndarray = clearance_map(free)
        #: (N, 2) u, v px: further places the travel ends at besides the goal (none here;
        #: a geodesic field's exits, see GeodesicField)
        self.ends: np.ndarray = np.zeros((0, 2))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the image in px."""
        return self._free.shape  # type: ignore[return-value]

    @property
    def free(self) -> np.ndarray:
        """HxW bool, True where drivable."""
        return self._free > 0

    @property
    @abstractmethod
    def values(self) -> np.ndarray:
        """HxW float array of field values for visualisation (inf where unreachable)."""

    @abstractmethod
    def values_at(self, points: np.ndarray) -> np.ndarray:
        """Field values at (N, 2) points (u, v); inf outside the image or unreachable."""

    @abstractmethod
    def directions(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) unit descent vectors (du, dv) at (N, 2) points (u, v); NaN rows where
        :meth:`direction` would return ``None``."""

    def value(self, u: float, v: float) -> float:
        """Field value at pixel (u, v); inf outside the image or where unreachable."""
        return float(self.values_at(np.array([[u, v]]))[0])

    def direction(self, u: float, v: float) -> tuple[float, float] | None:
        """Unit descent vector (du, dv) at (u, v), or None (goal, outside, unreachable)."""
        d = self.directions(np.array([[u, v]], dtype=np.float64))[0]
        return None if np.isnan(d[0]) else (float(d[0]), float(d[1]))

    def clearance(self, u: float, v: float) -> float:
        """Distance (px) from (u, v) to the nearest obstacle or image border; 0 outside."""
        return float(self.clearances(np.array([[u, v]]))[0])

    def clearances(self, points: np.ndarray) -> np.ndarray:
        """:meth:`clearance` at (N, 2) points (u, v), px; 0 outside the image."""
        return pixel_values(self.clearance_px, points, outside=0.0)

    def goal_distance(self, u: float, v: float) -> float:
        """Straight-line image distance (px) from (u, v) to the goal."""
        return math.hypot(u - self.goal[0], v - self.goal[1])


# ------------------------------------------------------------------------ potential field


class PotentialField(Field):
    """The paper's attractive/repulsive potential field, without any fix.

    ``U(p) = w_att * sqrt(r) + w_rep / d`` for ``d < cutoff`` (else ``w_att * sqrt(r)``),
    ``r`` = px distance to the goal, ``d`` = px distance to the nearest obstacle or the image
    border (clipped at 0.5 px so obstacles stay finite). The repulsion jumps by
    ``w_rep / cutoff`` at the cutoff, as in the paper's description; the descent direction
    uses the analytic gradient on each side, so the jump adds no spike. Descent direction is
    ``-grad U`` normalised, with the attractive part evaluated exactly at the sub-pixel point.
    """

    def __init__(self, mask: np.ndarray, goal: tuple[float, float],
                 settings: PotentialSettings | None = None) -> None:
        free, u, v = _check_inputs(mask, goal)
        super().__init__(free, (u, v))
        self.settings = settings or PotentialSettings()
        s = self.settings
        d = np.maximum(self.clearance_px, 0.5)
        inside = d < s.repulsive_cutoff_px
        self._rep = np.where(inside, s.repulsive_weight / d, 0.0).astype(np.float32)
        gy, gx = np.gradient(d)
        k = np.where(inside, -s.repulsive_weight / (d * d), 0.0).astype(np.float32)
        self._rep_gx = k * gx  # d(repulsion)/du, value units per px
        self._rep_gy = k * gy
        self._values: np.ndarray | None = None

    @property
    def values(self) -> np.ndarray:
        if self._values is None:
            h, w = self.shape
            vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
            r = np.hypot(uu - self.goal[0], vv - self.goal[1])
            self._values = self.settings.attractive_weight * np.sqrt(r) + self._rep
        return self._values

    def values_at(self, points: np.ndarray) -> np.ndarray:
        p = _as_points(points)
        inside, _, _ = _pixel_index(self._free, p)
        r = np.hypot(p[:, 0] - self.goal[0], p[:, 1] - self.goal[1])
        val = self.settings.attractive_weight * np.sqrt(r) + _bilinear(self._rep, p[:, 0], p[:, 1])
        return np.where(inside, val, np.inf)

    def directions(self, points: np.ndarray) -> np.ndarray:
        p = _as_points(points)
        inside, _, _ = _pixel_index(self._free, p)
        du, dv = p[:, 0] - self.goal[0], p[:, 1] - self.goal[1]
        r = np.hypot(du, dv)
        with np.errstate(divide="ignore", invalid="ignore"):
            # d sqrt(r)/dp = (p - g) / (2 r^1.5)
            ka = self.settings.attractive_weight / (2.0 * r**1.5)
            gx = ka * du + _bilinear(self._rep_gx, p[:, 0], p[:, 1])
            gy = ka * dv + _bilinear(self._rep_gy, p[:, 0], p[:, 1])
            n = np.hypot(gx, gy)
            out = np.stack([-gx / n, -gy / n], axis=1)
        bad = ~inside | (r < _GOAL_EPS_PX) | ~(n > 0)
        out[bad] = np.nan
        return out


# ------------------------------------------------------------------------- geodesic solver

# Steps (drow, dcol) of the 16-connected grid (each also taken backwards) and, for each,
# the cells a straight segment crosses besides its ends, as offsets from the end cell; a
# step is blocked when any of them is an obstacle, so paths never cut a corner.
_STEPS: Final = (
    ((0, 1), ()),
    ((1, 0), ()),
    ((1, 1), ((-1, 0), (0, -1))),
    ((1, -1), ((-1, 0), (0, 1))),
    ((1, 2), ((-1, -1), (0, -1))),
    ((1, -2), ((-1, 1), (0, 1))),
    ((2, 1), ((-1, -1), (-1, 0))),
    ((2, -1), ((-1, 1), (-1, 0))),
)


@cache
def _line_order(h: int, w: int, a: int, b: int) -> np.ndarray:
    """Flat indices of all ``h*w`` grid cells ordered line by line along step (a, b), each
    line in stepping order (cell ``t + 1`` is cell ``t`` plus (a, b))."""
    rows, cols = np.mgrid[0:h, 0:w]
    if a == 0:  # horizontal: one line per row, position = column
        t, key = cols.ravel(), rows.ravel()
    else:
        t = (rows // a).ravel()
        # c - b*t lies in [-|b|h, w + |b|h]: offset the residue classes of r mod a apart
        key = ((rows % a) * (w + 2 * abs(b) * h + 1) + (cols - b * (rows // a))).ravel()
    return np.lexsort((t, key)).astype(np.intp)


def _shift(arr: np.ndarray, dr: int, dc: int, fill: float) -> np.ndarray:
    """``out[r, c] = arr[r - dr, c - dc]`` (``fill`` where that is outside)."""
    h, w = arr.shape
    out = np.full_like(arr, fill)
    out[max(dr, 0):h + min(dr, 0), max(dc, 0):w + min(dc, 0)] = \
        arr[max(-dr, 0):h - max(dr, 0), max(-dc, 0):w - max(dc, 0)]
    return out


def _geodesic(cost: np.ndarray, seed: np.ndarray, max_sweeps: int = 100,
              tol: float = 1e-6, rtol: float = 0.0,
              blocked: list[np.ndarray] | None = None) -> np.ndarray:
    """Minimum travel cost from the seeded cells over a 16-connected grid.

    ``cost`` (cost per cell length, inf = obstacle), ``seed`` (initial values, inf where
    not a source). Each sweep relaxes every straight line of every step direction in both
    senses at once: along a line with edge costs ``c_i`` and prefix sums ``C``,
    ``d_i = C_i + min_{j<=i}(d_j - C_j)`` is one ``minimum.accumulate``. Sweeps repeat until
    nothing changes (a path that turns k times settles in about k sweeps). Blocked edges
    carry ``_BIG`` rather than inf so prefix sums stay finite; anything >= ``_BIG / 2``
    crossed a blocked edge and is reset to inf. ``blocked`` (one bool array per step of
    ``_STEPS``, True at the step's end cell) replaces the crossed-cell rule when given.
    """
    h, w = cost.shape
    cost = cost.astype(np.float64)  # prefix sums reach ~1e12: float32 would lose the costs
    d = seed.ravel().astype(np.float64)
    lines = []
    top = 0.0
    free = np.isfinite(cost).ravel()
    for i, ((a, b), crossed) in enumerate(_STEPS):
        edge = 0.5 * (cost + _shift(cost, a, b, np.inf)) * math.hypot(a, b)
        if blocked is not None:
            edge = np.where(blocked[i], np.inf, edge)
        else:
            for dr, dc in crossed:
                edge = np.where(np.isinf(_shift(cost, -dr, -dc, np.inf)), np.inf, edge)
        order = _line_order(h, w, a, b)
        # All lines of one direction back to back: the first cell of each line has no
        # predecessor (edge = _BIG), so one 1-D scan relaxes every line at once.
        # Obstacle cells are left out of the scan: the free cell after an obstacle run has
        # an edge from an obstacle (_BIG), which keeps the runs apart, and the scan costs
        # only the free cells.
        order = order[free[order]]
        edge = np.where(np.isinf(edge), _BIG, edge)
        csum = np.cumsum(edge.ravel()[order])
        lines.append((order, csum))
        top = max(top, float(csum[-1]))
    # Prefix sums make last-bit noise of their magnitude: stop once no cell improves by
    # more than that (or tol).
    tol = max(tol, 8.0 * float(np.finfo(np.float64).eps) * top)
    n_free = int(np.count_nonzero(free))
    g, f = np.empty(n_free), np.empty(n_free)
    before, change = np.empty_like(d), np.empty_like(d)
    for _ in range(max_sweeps):
        before[:] = d
        for order, csum in lines:  # preallocated buffers: this loop is the whole cost
            np.take(d, order, out=g)
            np.subtract(g, csum, out=f)
            np.minimum.accumulate(f, out=f)
            f += csum
            np.minimum(g, f, out=g)
            np.add(g, csum, out=f)
            rev = f[::-1]  # backward: d_i = min_{j>=i}(d_j + C_j) - C_i
            np.minimum.accumulate(rev, out=rev)
            f -= csum
            np.minimum(g, f, out=g)
            d[order] = g
        # Converged when no cell improved by more than tol or rtol of its value.
        with np.errstate(invalid="ignore"):  # inf - inf where nothing reached yet
            np.subtract(before, d, out=change)
            if not (change > np.maximum(tol, rtol * d)).any():
                break
    out = d.reshape(h, w)
    out[out >= _BIG / 2] = np.inf
    return out


def _coarse_graph(component: np.ndarray, s: int, hc: int,
                  wc: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """Free cells and blocked steps of the ``s`` px solver grid (see GeodesicField._solve).

    Cell (r, c) has its centre at pixel ``(s*c + (s-1)/2, s*r + (s-1)/2)``; a step of
    ``_STEPS`` is blocked when a point of the segment between the two centres, sampled
    every half pixel, lies on an obstacle pixel or outside the image. Every sample is at a
    fixed pixel offset from its cell, so each is one strided slice of the padded mask.
    """
    pad = 2 * s + 1
    h, w = component.shape
    obstacle = np.ones((hc * s + 2 * pad, wc * s + 2 * pad), bool)
    obstacle[pad:pad + h, pad:pad + w] = component == 0

    def at(dr: int, dc: int) -> np.ndarray:
        r0, c0 = pad + dr, pad + dc
        return obstacle[r0:r0 + s * hc:s, c0:c0 + s * wc:s]

    half = s // 2  # the central pixel: floor(centre + 0.5)
    cfree = ~at(half, half)
    blocked = []
    for (a, b), _ in _STEPS:
        n = math.ceil(2 * s * math.hypot(a, b)) + 1
        hit = np.zeros((hc, wc), bool)
        for t in np.linspace(0.0, 1.0, n):
            hit |= at(math.floor(s / 2 - a * s * t), math.floor(s / 2 - b * s * t))
        blocked.append(hit)
    return cfree, blocked


# ------------------------------------------------------------------------- geodesic field


class GeodesicField(Field):
    """Minimum travel cost to the goal inside the drivable region (no local minima).

    Solved on a grid of ``downscale`` px cells (a visibility graph on cell centres): a cell
    is free when its central pixel is, and a step between two cells is allowed only when the
    full-resolution segment between their centres is free, so coarse paths are real free
    polylines and a passage narrower than a cell stays open while a chain of centres fits
    through it. Cost per px of travel is ``1 + k * max(0, 1/c - 1/cutoff)`` with ``c`` the
    full-resolution clearance (px) averaged over the cell. The goal's neighbourhood is
    seeded from an exact full-resolution solve in a window of 8 cells around it (a goal in
    a corner or a narrow spot need not touch a free cell). If the coarse grid still cuts
    off part of the goal's region with room in it (clearance >= 1.5 cells), it is solved
    again at half the cell size, down to 1 px (slower: see benchmarks/bench_field.py).
    Values are in px-equivalent travel cost; cells the goal cannot reach are filled
    with their nearest reachable value plus a steep penalty so the gradient leads back to
    the reachable region, while pixels of other free components than the goal's are
    unreachable (value inf, direction None).

    ``exits`` (rows u, v, cost to go px) are further places the travel may end: each is a
    source with its cost to go instead of 0, so the value is the least of the travel to the
    goal and, over the exits, the travel to one plus its cost. A handover step uses them
    for the overlap with the next camera, each exit costed by the next camera's own field,
    so that the robot crosses where the whole way is shortest (see operators/controller.py).

    Direction: within ``2.5 * downscale`` px of the goal, with a free straight line, the unit
    vector to the goal (exact sub-pixel goal); where the 4x4 cells around a point are all
    reached and obstacle-free, ``-grad`` of the bilinearly sampled value; elsewhere (next to
    obstacles, in passages narrower than a cell) the direction to the visible neighbouring
    cell centre that minimises its value plus the travel cost to it. Either is turned aside
    (by the smallest of +-15..90 degrees) if the point ``lookahead_px``
    ahead is an obstacle while the robot's pixel is free.
    """

    def __init__(self, mask: np.ndarray, goal: tuple[float, float],
                 settings: GeodesicSettings | None = None,
                 exits: np.ndarray | None = None) -> None:
        free, u, v = _check_inputs(mask, goal)
        super().__init__(free, (u, v))
        self.settings = settings or GeodesicSettings()
        self.exits = _check_exits(exits, free)
        _, labels = cv2.connectedComponents(free, connectivity=8)
        self._labels = labels
        self._goal_label = int(labels[round(v), round(u)])
        component = (labels == self._goal_label).astype(np.uint8)
        s = self.settings.downscale
        while True:
            solved = self._solve(component, s)
            if solved is not None or s == 1:
                break
            s //= 2
        if solved is None:  # cannot happen at s = 1 (the goal pixel is free): defensive
            raise FieldError("geodesic field could not be solved")
        self.scale: int = s  # px per solver cell actually used
        self.grid: np.ndarray = solved  # solver-cell values, filled (see class docstring)
        gy, gx = np.gradient(solved)
        self._gx, self._gy = gx / s, gy / s  # value per px
        # Points whose four bilinear cells are all reached use the smooth gradient; the
        # others (next to obstacles and in passages narrower than a cell) step to a visible
        # neighbouring cell centre instead, since filled values there mean nothing.
        # The gradient at a point reads cells -1..+2 around its bilinear cell (central
        # differences), hence the 4x4 erosion; a cell holding any obstacle pixel (a wall
        # thinner than a cell, values of both sides mixed) is not interior either.
        clean = self._reached.copy()
        if s > 1:
            hc, wc = solved.shape
            pad = np.zeros((hc * s, wc * s), np.uint8)
            pad[:component.shape[0], :component.shape[1]] = component * 255
            clean &= cv2.resize(pad, (wc, hc), interpolation=cv2.INTER_AREA) == 255
        self._interior = cv2.erode(clean.astype(np.uint8), np.ones((4, 4), np.uint8),
                                   anchor=(1, 1)) > 0
        self._values: np.ndarray | None = None
        # The exits the travel ends at: those where the field's value is (within a cell's
        # travel) their own cost to go, so no cheaper way leads on through them. A robot
        # the descent brings to one has arrived (goal_distance), as at the goal.
        if len(self.exits):
            at = self.values_at(self.exits[:, :2])  # inf: unreachable, never an end
            self.ends = self.exits[np.isfinite(at) & (at >= self.exits[:, 2] - s), :2]

    def goal_distance(self, u: float, v: float) -> float:
        """Straight-line image distance (px) from (u, v) to the nearest place the travel
        ends: the goal, or an exit no cheaper way leads on through (``ends``)."""
        d = super().goal_distance(u, v)
        if len(self.ends):
            d = min(d, float(np.hypot(self.ends[:, 0] - u, self.ends[:, 1] - v).min()))
        return d

    def _solve(self, component: np.ndarray, s: int) -> np.ndarray | None:
        """Filled solver-grid values at ``s`` px per cell, or None if that grid loses part
        of the goal's component or has no free cell next to the goal."""
        h, w = component.shape
        hc, wc = -(-h // s), -(-w // s)
        if s == 1:
            cfree = touched = component.astype(bool)  # touched: unused at s = 1
            clear = self.clearance_px
        else:
            # A cell is free when its central pixel is, and a step between two cells is
            # allowed only when the full-resolution segment between their centres is free:
            # coarse paths are real free polylines, and a passage narrower than a cell
            # stays open as long as a chain of cell centres fits through it.
            cfree, blocked = _coarse_graph(component, s, hc, wc)
            # Cells holding a pixel with >= 1.5 s px clearance (a strip that wide always
            # contains whole free cells): those must stay reachable, or the grid closed a
            # passage leading to room the robot can use.
            roomy = ((self.clearance_px >= 1.5 * s) & (component > 0)).astype(np.uint8) * 255
            touched = cv2.resize(roomy, (wc, hc), interpolation=cv2.INTER_AREA) > 0
            clear = cv2.resize(self.clearance_px, (wc, hc), interpolation=cv2.INTER_AREA)
        k, cut = self.settings.clearance_weight_px, self.settings.clearance_cutoff_px
        with np.errstate(divide="ignore"):
            extra = k * np.maximum(0.0, 1.0 / np.maximum(clear, 0.5) - 1.0 / cut)
        cost = np.where(cfree, 1.0 + extra, np.inf)
        seed = self._seed(cfree, cost, s)
        if seed is None:
            return None
        if len(self.exits):
            self._seed_exits(seed, cfree, cost, s)
        dist = _geodesic(cost * s, seed, rtol=_RTOL, blocked=None if s == 1 else blocked)
        reach = np.isfinite(dist)
        if s > 1:
            # Every such cell must be reachable or next to a reachable cell; slivers thinner
            # than a cell may be lost (their pixels descend to the nearest reachable cell).
            near = cv2.dilate(reach.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            if (touched & ~near).sum() > 0:
                return None
        self._reached = reach  # kept for the visibility step near obstacles (directions)
        unreached = (~reach).astype(np.uint8)
        if unreached.any():
            gap, lab = cv2.distanceTransformWithLabels(
                unreached, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
            src = np.flatnonzero(reach.ravel())  # label k -> k-th reachable cell (raster)
            finite = dist[reach]
            penalty = 4.0 * s * float(cost[reach].max())  # per cell away from the region
            fill = finite[np.clip(lab.ravel() - 1, 0, len(src) - 1)].reshape(hc, wc)
            dist = np.where(reach, dist, fill + penalty * gap)
        return dist

    def _seed_exits(self, seed: np.ndarray, cfree: np.ndarray, cost: np.ndarray,
                    s: int) -> None:
        """Lower ``seed`` at the cells of the exits to their cost to go plus the straight
        travel cost from the exit to the cell centre (exits on blocked cells are skipped)."""
        u, v, to_go = self.exits.T
        col = np.clip(np.floor((u + 0.5) / s), 0, cfree.shape[1] - 1).astype(np.intp)
        row = np.clip(np.floor((v + 0.5) / s), 0, cfree.shape[0] - 1).astype(np.intp)
        ok = cfree[row, col]
        row, col, u, v, to_go = row[ok], col[ok], u[ok], v[ok], to_go[ok]
        offset = np.hypot((col + 0.5) * s - 0.5 - u, (row + 0.5) * s - 0.5 - v)
        np.minimum.at(seed, (row, col), to_go + cost[row, col] * offset)

    def _seed(self, cfree: np.ndarray, cost: np.ndarray, s: int) -> np.ndarray | None:
        """Initial solver-grid values: the exact travel cost (px) from the sub-pixel goal to
        the free cells near it, or None if no free cell near the goal is reachable.

        At ``s`` = 1 the goal's neighbours get their straight-line cost. On a coarse grid a
        goal in a corner or a narrow spot may touch no whole free cell, so a full-resolution
        solve in a window around the goal gives the cost to each cell's central pixel;
        overestimates (paths leaving the window) are lowered by the coarse solve itself.
        """
        hc, wc = cfree.shape
        gu, gv = self.goal
        seed = np.full((hc, wc), np.inf)
        if s == 1:
            r0, c0 = round(gv), round(gu)
            rr, cc = np.mgrid[max(r0 - 1, 0):min(r0 + 2, hc), max(c0 - 1, 0):min(c0 + 2, wc)]
            rr, cc = rr.ravel(), cc.ravel()
            pick = cfree[rr, cc]
            rr, cc = rr[pick], cc[pick]
            dist = np.hypot(cc - gu, rr - gv)
            seed[rr, cc] = cost[rr, cc] * dist
            return seed if np.isfinite(seed).any() else None
        h, w = self.shape
        half = _WINDOW_CELLS * s
        # A fixed window size (shifted to stay inside the image) keeps one cached line
        # order for every goal.
        size_h, size_w = min(h, 2 * half + 1), min(w, 2 * half + 1)
        top = int(np.clip(round(gv) - half, 0, h - size_h))
        left = int(np.clip(round(gu) - half, 0, w - size_w))
        win = (slice(top, top + size_h), slice(left, left + size_w))
        free = self._free[win] > 0
        clear = self.clearance_px[win]
        k, cut = self.settings.clearance_weight_px, self.settings.clearance_cutoff_px
        fine_cost = np.where(free, 1.0 + k * np.maximum(
            0.0, 1.0 / np.maximum(clear, 0.5) - 1.0 / cut), np.inf)
        fine_seed = np.full(free.shape, np.inf)
        r0, c0 = round(gv) - top, round(gu) - left
        rr, cc = np.mgrid[max(r0 - 1, 0):min(r0 + 2, size_h), max(c0 - 1, 0):min(c0 + 2, size_w)]
        rr, cc = rr.ravel(), cc.ravel()
        pick = free[rr, cc]
        rr, cc = rr[pick], cc[pick]
        fine_seed[rr, cc] = fine_cost[rr, cc] * np.hypot(cc + left - gu, rr + top - gv)
        fine = _geodesic(fine_cost, fine_seed, rtol=_RTOL)
        # Each coarse cell whose central pixel lies in the window's inner part.
        crow = np.arange(hc) * s + s // 2 - top
        ccol = np.arange(wc) * s + s // 2 - left
        rows = np.flatnonzero((crow >= 0) & (crow < size_h))
        cols = np.flatnonzero((ccol >= 0) & (ccol < size_w))
        if not len(rows) or not len(cols):
            return None
        # Exact cell centres are half a pixel off the central pixel for even s.
        yy, xx = np.meshgrid(crow[rows] - 0.5, ccol[cols] - 0.5, indexing="ij")
        with np.errstate(invalid="ignore"):
            sub = _bilinear(fine, xx.ravel(), yy.ravel()).reshape(xx.shape)
        centre = np.ix_(crow[rows] + top, ccol[cols] + left)
        inner = np.hypot(*np.meshgrid(crow[rows] + top - gv, ccol[cols] + left - gu,
                                      indexing="ij")) <= half - s
        ok = np.isfinite(sub) & cfree[np.ix_(rows, cols)] & inner & (self._free[centre] > 0)
        block = seed[np.ix_(rows, cols)]
        block[ok] = sub[ok]
        seed[np.ix_(rows, cols)] = block
        return seed if np.isfinite(seed).any() else None

    @property
    def values(self) -> np.ndarray:
        if self._values is None:
            h, w = self.shape
            up = cv2.resize(self.grid.astype(np.float32), (w, h),
                            interpolation=cv2.INTER_LINEAR)
            self._values = np.where(self._unreachable_pixels(), np.inf, up)
        return self._values

    def _unreachable_pixels(self) -> np.ndarray:
        return (self._labels != 0) & (self._labels != self._goal_label)

    def _cell(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.scale
        return (p[:, 0] + 0.5) / s - 0.5, (p[:, 1] + 0.5) / s - 0.5

    def _unreachable(self, p: np.ndarray) -> np.ndarray:
        inside, row, col = _pixel_index(self._free, p)
        lab = self._labels[row, col]
        return ~inside | ((lab != 0) & (lab != self._goal_label))

    def values_at(self, points: np.ndarray) -> np.ndarray:
        p = _as_points(points)
        x, y = self._cell(p)
        return np.where(self._unreachable(p), np.inf, _bilinear(self.grid, x, y))

    def directions(self, points: np.ndarray) -> np.ndarray:
        p = _as_points(points)
        x, y = self._cell(p)
        gx, gy = _bilinear(self._gx, x, y), _bilinear(self._gy, x, y)
        n = np.hypot(gx, gy)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.stack([-gx / n, -gy / n], axis=1)
        flat = ~(n > 1e-9)
        if flat.any():  # on a ridge or plateau: step to the lowest of 16 neighbours
            out[flat] = self._lowest_neighbour(p[flat])
        xi = np.clip(np.floor(x), 0, self.grid.shape[1] - 1).astype(np.intp)
        yi = np.clip(np.floor(y), 0, self.grid.shape[0] - 1).astype(np.intp)
        edge = ~self._interior[yi, xi] & drivable_at(self._free, p)
        if edge.any():
            out[edge] = self._visible_step(p[edge], out[edge])

        to_goal = np.array(self.goal) - p
        r = np.hypot(to_goal[:, 0], to_goal[:, 1])
        near = (r < _SEED_CELLS * self.scale) & (r >= _GOAL_EPS_PX)
        if near.any():
            ok = self._segment_free(p[near], np.array(self.goal))
            idx = np.flatnonzero(near)[ok]
            out[idx] = to_goal[idx] / r[idx, None]

        out = self._avoid(p, out)
        out[self._unreachable(p) | (r < _GOAL_EPS_PX)] = np.nan
        return out

    def _visible_step(self, p: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """Unit vectors from each point to the reached cell centre within 2.5 cells that
        minimises its value plus the straight travel cost to it over a free segment
        (``fallback`` rows where no centre is visible)."""
        s = self.scale
        hc, wc = self.grid.shape
        x, y = self._cell(p)
        offs = np.arange(-2, 4)
        cr = np.floor(y)[:, None, None].astype(np.intp) + offs[None, :, None]
        cc = np.floor(x)[:, None, None].astype(np.intp) + offs[None, None, :]
        cr, cc = np.broadcast_arrays(cr, cc)
        cr, cc = cr.reshape(len(p), -1), cc.reshape(len(p), -1)
        ok = (cr >= 0) & (cr < hc) & (cc >= 0) & (cc < wc)
        crc, ccc = np.clip(cr, 0, hc - 1), np.clip(cc, 0, wc - 1)
        ok &= self._reached[crc, ccc]
        centre = np.stack([(ccc + 0.5) * s - 0.5, (crc + 0.5) * s - 0.5], axis=-1)
        delta = centre - p[:, None, :]
        dist = np.hypot(delta[..., 0], delta[..., 1])
        ok &= (dist >= 0.5 * s) & (dist <= 2.5 * s)  # a nearer centre would be overshot
        clear = self.clearances(p)
        k, cut = self.settings.clearance_weight_px, self.settings.clearance_cutoff_px
        step_cost = 1.0 + k * np.maximum(0.0, 1.0 / np.maximum(clear, 0.5) - 1.0 / cut)
        score = np.where(ok, self.grid[crc, ccc] + step_cost[:, None] * dist, np.inf)
        out = fallback.copy()
        for i in range(len(p)):  # few points per call; check candidates best first
            for j in np.argsort(score[i]):
                if not np.isfinite(score[i, j]):
                    break
                n = max(2, math.ceil(2 * dist[i, j]) + 1)
                t = np.linspace(0.0, 1.0, n)[:, None]
                if drivable_at(self._free, p[i] + t * delta[i, j]).all():
                    out[i] = delta[i, j] / dist[i, j]
                    break
        return out

    def _lowest_neighbour(self, p: np.ndarray) -> np.ndarray:
        ang = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
        dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        step = float(self.scale)
        cand = p[:, None, :] + step * dirs[None, :, :]
        x, y = self._cell(cand.reshape(-1, 2))
        vals = _bilinear(self.grid, x, y).reshape(len(p), 16)
        return dirs[np.argmin(vals, axis=1)]

    def _segment_free(self, p: np.ndarray, goal: np.ndarray) -> np.ndarray:
        t = np.linspace(0.0, 1.0, 9)[None, :, None]
        pts = p[:, None, :] + t * (goal[None, None, :] - p[:, None, :])
        return drivable_at(self._free, pts.reshape(-1, 2)).reshape(len(p), -1).all(axis=1)

    def _avoid(self, p: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Turn directions whose look-ahead point is an obstacle by the smallest angle that
        clears it (robots at free pixels only; from an obstacle pixel any way out is fine)."""
        la = self.settings.lookahead_px
        valid = np.isfinite(out).all(axis=1)
        blocked = valid & drivable_at(self._free, p) & ~drivable_at(self._free, p + la * out)
        if not blocked.any():
            return out
        idx = np.flatnonzero(blocked)
        best = out[idx].copy()
        done = np.zeros(len(idx), bool)
        for deg in (15, -15, 30, -30, 45, -45, 60, -60, 75, -75, 90, -90):
            c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
            rot = np.stack([c * out[idx, 0] - s * out[idx, 1],
                            s * out[idx, 0] + c * out[idx, 1]], axis=1)
            ok = ~done & drivable_at(self._free, p[idx] + la * rot)
            best[ok] = rot[ok]
            done |= ok
        out[idx] = best
        return out


def make_field(kind: str, mask: np.ndarray, goal: tuple[float, float],
               settings: PotentialSettings | GeodesicSettings | None = None,
               exits: np.ndarray | None = None) -> Field:
    """Build a field by name: ``"potential"`` (the paper's) or ``"geodesic"`` (which alone
    takes ``exits``: see :class:`GeodesicField`)."""
    if kind == "potential":
        if exits is not None and len(exits):
            raise FieldError("only the geodesic field takes exits")
        if settings is not None and not isinstance(settings, PotentialSettings):
            raise TypeError("potential field needs PotentialSettings")
        return PotentialField(mask, goal, settings)
    if kind == "geodesic":
        if settings is not None and not isinstance(settings, GeodesicSettings):
            raise TypeError("geodesic field needs GeodesicSettings")
        return GeodesicField(mask, goal, settings, exits)
    raise ValueError(f"unknown field kind {kind!r}; known: potential, geodesic")
