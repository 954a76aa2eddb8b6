"""Handover discovery: co-detection pairs between two cameras -> clusters -> handover edges.

Pure logic (numpy and OpenCV's distance transform; no transport). Section 3.4 of the paper:
while the robot walks, every moment it is seen by two cameras gives a pixel-to-pixel
identity (pixel in a, pixel in b). Between two cameras these pairs form one cluster per
place where the views overlap (two doorways give two clusters). Per cluster the handover
point is the pair farthest from its closest obstacle in either camera: the largest
``min(clearance in a, clearance in b)``. A camera's clearance at a pixel is the distance to
the nearest non-drivable pixel of its drivable mask or, less the robot's image extent
there (the farthest its detection box reaches from the centre, carried by the
co-detection), to the image border: a positive clearance means the robot is wholly inside
that view (a box cut by the border is smaller than the robot, so each candidate takes the
90th percentile of its neighbours' extents). An edge needs a handover point with at least
``min_clearance_px`` in both cameras (cameras without a mask are not held to it), so two
views that only ever see the robot cut by a border (partly visible at the edge of an
image) get no edge.

Clustering is DBSCAN in the joint 4-D space (u_a, v_a, u_b, v_b): a pair is a core pair
when at least ``min_neighbors`` pairs lie within ``eps_px`` of it, clusters are the
connected core pairs plus the pairs within reach of them, the rest is noise. A detector
outlier (a false box in one camera while the robot is elsewhere) pairs a wrong pixel with a
right one, lands far from every consistent pair in 4-D, and is dropped as noise. The chosen
point is a core pair refined to the median of its 4-D neighbours, so one noisy detection
cannot become the handover point either.

Pairs are first binned on a grid of ``eps_px / 3``: the neighbourhood search runs over
occupied bins (weighted by their counts), so minutes of co-detections at 10-30 fps cost
about as much as their spatial extent, not their number.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from relay.messages import CoDetection, Detection, HandoverEdge


class HandoverError(ValueError):
    """Pairs or masks that cannot be used; the message says which."""


@dataclass(frozen=True)
class HandoverSettings:
    eps_px: float = 24.0  # neighbourhood radius in the joint (a, b) pixel space, px
    min_neighbors: int = 4  # pairs within eps_px (itself included) that make a core pair
    min_support: int = 12  # pairs a cluster needs before it yields edges
    max_cluster_pixels: int = 200  # cluster pixels kept on an edge (an even sample)
    min_clearance_px: float = 5.0  # an edge's handover point needs this much in both cameras
    # The handover point is the most central of a cluster's pairs with at least this share
    # of its best clearance (min of the two cameras'); 1 = the pair with the best clearance.
    # The best clearance is often deep in a room beside a doorway, off the way through it:
    # camera 7's point sat 0.7 m into its room beside its door; the robot drove there and back.
    clearance_share: float = 0.5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.eps_px) and self.eps_px > 0):
            raise ValueError(f"eps_px must be finite and > 0 px, got {self.eps_px}")
        if not 0.0 <= self.clearance_share <= 1.0:
            raise ValueError(f"clearance_share must be in [0, 1], got {self.clearance_share}")
        if not np.isfinite(self.min_clearance_px):
            raise ValueError(f"min_clearance_px must be finite, got {self.min_clearance_px}")
        for name in ("min_neighbors", "min_support", "max_cluster_pixels"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class Cluster:
    """One overlap region between cameras ``cam_a`` and ``cam_b`` and its handover point."""

    cam_a: str
    cam_b: str
    support: int  # pairs in the cluster
    pixel_a: tuple[float, float]  # handover point in a, px
    pixel_b: tuple[float, float]  # the same robot position seen in b, px
    clearance_a: float  # px to the nearest obstacle or (less the robot) border; nan = no mask
    clearance_b: float
    pixels_a: np.ndarray  # (n, 2) every pair's pixel in a
    pixels_b: np.ndarray  # (n, 2)

    @property
    def score(self) -> float:
        """min of the two clearances; a camera without a mask does not count (inf)."""
        return float(_score(np.array([self.clearance_a]), np.array([self.clearance_b]))[0])

    def edges(self, max_pixels: int = 200) -> tuple[HandoverEdge, HandoverEdge]:
        """The directed edges a -> b and b -> a of this cluster (unknown clearance: 0)."""
        keep = _even_sample(len(self.pixels_a), max_pixels)
        ca, cb = (0.0 if np.isnan(c) else c for c in (self.clearance_a, self.clearance_b))
        h_ab = fit_homography(self.pixels_a, self.pixels_b)
        h_ba = invert_homography(h_ab)
        ab = HandoverEdge(self.cam_a, self.cam_b, self.pixel_a, self.pixel_b, self.support,
                          ca, cb, _pixels(self.pixels_a[keep]), h_ab if h_ba else ())
        ba = HandoverEdge(self.cam_b, self.cam_a, self.pixel_b, self.pixel_a, self.support,
                          cb, ca, _pixels(self.pixels_b[keep]), h_ba)
        return ab, ba


# ---------------------------------------------------------------------------------------------
# The plane of the detected centres (the top of the robot's base, parallel to the floor) seen
# by two pinhole cameras: pixel a -> pixel b is a homography. Fitted on a cluster's pairs, it
# tells where a target of camera b lies in camera a's image (off the image, possibly): the
# relay aims the robot at it through the overlap instead of at the handover point alone.

HOMOGRAPHY_MIN_PAIRS = 12  # pairs a fit needs (8 unknowns, noisy detections)
HOMOGRAPHY_RANSAC_PX = 4.0  # reprojection error (px in b) of an inlier pair
HOMOGRAPHY_MIN_INLIERS = 0.5  # share of the pairs the fit must explain
HOMOGRAPHY_MIN_SPREAD_PX = 5.0  # the pairs must span this much (px, std along both axes in a)


def fit_homography(pixels_a: np.ndarray, pixels_b: np.ndarray) -> tuple[float, ...]:
    """The 3x3 homography (row-major, 9 floats, ``|h[8]| = 1``) taking pixels of a to the
    same points in b, fitted robustly (RANSAC) on paired pixels, or ``()`` when the pairs
    do not determine one: too few, bunched together (a line or a spot), mostly outliers,
    or a map that folds the cluster over (a point behind one camera). Its sign makes
    ``w = h[6] u + h[7] v + h[8]`` positive at the pairs: points with ``w <= 0`` lie beyond
    the horizon of the map (:func:`map_point` refuses them)."""
    a = np.asarray(pixels_a, np.float64).reshape(-1, 2)
    b = np.asarray(pixels_b, np.float64).reshape(-1, 2)
    if len(a) != len(b) or len(a) < HOMOGRAPHY_MIN_PAIRS:
        return ()
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return ()
    spread = np.sqrt(np.linalg.eigvalsh(np.cov(a.T)))
    if spread[0] < HOMOGRAPHY_MIN_SPREAD_PX:  # the smaller axis: pairs along a line
        return ()
    h, inliers = cv2.findHomography(a, b, cv2.RANSAC, HOMOGRAPHY_RANSAC_PX, maxIters=2000,
                                    confidence=0.999)
    if h is None or inliers is None or inliers.mean() < HOMOGRAPHY_MIN_INLIERS:
        return ()
    if not np.isfinite(h).all() or abs(h[2, 2]) < 1e-12:
        return ()
    h = h / abs(h[2, 2])
    w = a @ h[2, :2] + h[2, 2]
    if not ((w > 0).all() or (w < 0).all()):  # the horizon crosses the cluster
        return ()
    if w[0] < 0:  # the same map; the sign that says which side of the horizon is seen
        h = -h
    return tuple(float(x) for x in h.ravel())


def invert_homography(h: tuple[float, ...]) -> tuple[float, ...]:
    """The inverse of a :func:`fit_homography` result (``()`` for ``()`` or a singular one)."""
    if len(h) != 9:
        return ()
    m = np.array(h, np.float64).reshape(3, 3)
    if abs(np.linalg.det(m)) < 1e-12:
        return ()
    inv = np.linalg.inv(m)  # keeps the sign convention: w > 0 on the seen side
    if not np.isfinite(inv).all() or abs(inv[2, 2]) < 1e-12:
        return ()
    return tuple(float(x) for x in (inv / abs(inv[2, 2])).ravel())


def map_points(h: tuple[float, ...], points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 2) px through homography ``h``: the mapped points (N, 2), NaN rows for a
    point on or beyond the horizon of the map (no image position in front of the camera),
    and the map's local scale there, px of the other image per px of this one
    (``sqrt(|det H| / w^3)``, from the Jacobian's determinant; NaN where not in front)."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    if len(h) != 9:
        return np.full_like(p, np.nan), np.full(len(p), np.nan)
    m = np.asarray(h, np.float64).reshape(3, 3)
    hom = np.c_[p, np.ones(len(p))] @ m.T
    w = hom[:, 2]
    front = np.isfinite(w) & (w > 1e-9)
    safe = np.where(front, w, 1.0)
    mapped = np.where(front[:, None], hom[:, :2] / safe[:, None], np.nan)
    scale = np.where(front, np.sqrt(np.abs(np.linalg.det(m)) / safe ** 3), np.nan)
    return mapped, scale


def map_point(h: tuple[float, ...], point: tuple[float, float]) -> tuple[float, float] | None:
    """``point`` (px) through homography ``h``; None without one, or for a point on or
    beyond the horizon of the map (no image position in front of the camera)."""
    mapped, _ = map_points(h, np.array([point], np.float64))
    x, y = (float(c) for c in mapped[0])
    return (x, y) if math.isfinite(x) and math.isfinite(y) else None


def clearance_map(mask: np.ndarray) -> np.ndarray:
    """HxW float32: px from each drivable pixel to the nearest non-drivable pixel (0 off the
    drivable region; the image border is handled by :func:`sample_clearance`)."""
    if not isinstance(mask, np.ndarray) or mask.ndim != 2 or mask.size == 0:
        raise HandoverError(f"a drivable mask must be a non-empty HxW array, got "
                            f"{getattr(mask, 'shape', type(mask))}")
    drivable = (mask > 0).astype(np.uint8)
    if drivable.all():  # no obstacle at all: only the border limits
        return np.full(mask.shape, np.float32(np.hypot(*mask.shape)))
    return cv2.distanceTransform(drivable, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def sample_clearance(clear: np.ndarray | None, pixels: np.ndarray,
                     extents: np.ndarray | None = None) -> np.ndarray:
    """Clearance at each (u, v): min(obstacle distance at the nearest pixel, distance to the
    image border less the robot's reach ``extents``, 0 when unknown); NaN without a map.
    """
    pixels = np.asarray(pixels, float).reshape(-1, 2)
    if clear is None:
        return np.full(len(pixels), np.nan)
    h, w = clear.shape
    iu = np.rint(pixels[:, 0]).astype(int)
    iv = np.rint(pixels[:, 1]).astype(int)
    inside = (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    out = np.zeros(len(pixels))
    out[inside] = clear[iv[inside], iu[inside]]
    # distance from the centre to the image's outer edge (pixel centres at integers)
    border = np.minimum.reduce([pixels[:, 0] + 0.5, pixels[:, 1] + 0.5,
                                w - 0.5 - pixels[:, 0], h - 0.5 - pixels[:, 1]])
    if extents is not None:
        border = border - np.asarray(extents, float).reshape(-1)
    return np.where(inside, np.minimum(out, border), 0.0)


def _score(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """min of two clearances, a camera without a mask (NaN) not counting."""
    return np.fmin(np.where(np.isnan(ca), np.inf, ca), np.where(np.isnan(cb), np.inf, cb))


def as_pairs(pairs: Iterable[Sequence[float]] | np.ndarray) -> np.ndarray:
    """(N, 6) float array of (u_a, v_a, u_b, v_b, extent_a, extent_b) from rows of 4 (no
    extents: 0) or 6 values; HandoverError for anything else."""
    arr = np.asarray(list(pairs) if not isinstance(pairs, np.ndarray) else pairs, float)
    if arr.size == 0:
        return np.zeros((0, 6))
    if arr.ndim != 2 or arr.shape[1] not in (4, 6):
        raise HandoverError(f"pairs must be (N, 4) rows of u_a, v_a, u_b, v_b (or N, 6 with "
                            f"the robot's reach in a and b); got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise HandoverError("pairs must be finite pixel coordinates")
    if arr.shape[1] == 4:
        arr = np.c_[arr, np.zeros((len(arr), 2))]
    return arr


def cluster_pairs(pairs: np.ndarray, settings: HandoverSettings = HandoverSettings()
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(labels, core): labels[i] = cluster index of pair i (0, 1, ... by decreasing size) or
    -1 for noise; core[i] = pair i is a core pair."""
    pairs = as_pairs(pairs)[:, :4]
    n = len(pairs)
    if n == 0:
        return np.zeros(0, int), np.zeros(0, bool)
    cell = settings.eps_px / 3.0
    bins, inverse, counts = np.unique(np.floor(pairs / cell).astype(np.int64), axis=0,
                                      return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    # Bin centres stand for their pairs (each within cell * sqrt(4) / 2 = cell of its
    # centre), so "within eps_px" holds to about +-2 cells.
    centres = (bins + 0.5) * cell
    reach = settings.eps_px
    m = len(bins)
    neighbours: list[np.ndarray] = []
    weight = np.zeros(m)
    sq = (centres ** 2).sum(1)
    for start in range(0, m, 256):
        block = centres[start:start + 256]
        d2 = sq[start:start + 256, None] + sq[None, :] - 2.0 * block @ centres.T
        near = d2 <= reach * reach + 1e-6
        weight[start:start + len(block)] = near @ counts
        neighbours.extend(np.nonzero(row)[0] for row in near)
    core_bin = weight >= settings.min_neighbors
    labels_bin = np.full(m, -1, int)
    next_label = 0
    for seed in np.nonzero(core_bin)[0]:
        if labels_bin[seed] >= 0:
            continue
        labels_bin[seed] = next_label
        stack = [seed]
        while stack:
            here = stack.pop()
            for other in neighbours[here]:
                if labels_bin[other] >= 0:
                    continue
                labels_bin[other] = next_label
                if core_bin[other]:  # border bins join but do not extend the cluster
                    stack.append(other)
        next_label += 1
    labels = labels_bin[inverse]
    if next_label:  # renumber by decreasing size so cluster 0 is the best supported
        sizes = np.bincount(labels[labels >= 0], minlength=next_label)
        order = np.argsort(-sizes, kind="stable")
        rank = np.empty(next_label, int)
        rank[order] = np.arange(next_label)
        labels = np.where(labels >= 0, rank[np.maximum(labels, 0)], -1)
    return labels, core_bin[inverse]


def find_clusters(cam_a: str, cam_b: str, pairs: np.ndarray,
                  clear_a: np.ndarray | None = None, clear_b: np.ndarray | None = None,
                  settings: HandoverSettings = HandoverSettings()) -> list[Cluster]:
    """Every cluster of ``pairs`` with at least ``min_support`` pairs, biggest first.

    ``pairs`` are rows (u_a, v_a, u_b, v_b) or (..., extent_a, extent_b) (see
    :func:`as_pairs`); ``clear_a`` / ``clear_b`` are :func:`clearance_map` of the two
    drivable masks. A cluster's handover point is its most central core pair (nearest the
    median of its pairs) among those whose clearance, the min of the two cameras', is at
    least ``clearance_share`` of the best and at least ``min_clearance_px``. A camera
    without a mask does not count in the clearance (without both, the most central core
    pair is chosen).
    """
    if cam_a == cam_b:
        raise HandoverError(f"pairs need two different cameras, got {cam_a!r} twice")
    pairs = as_pairs(pairs)
    labels, core = cluster_pairs(pairs, settings)
    out = []
    for label in range(int(labels.max(initial=-1)) + 1):
        members = np.nonzero(labels == label)[0]
        if len(members) < settings.min_support:
            continue
        out.append(_select(cam_a, cam_b, pairs, members, core, clear_a, clear_b, settings))
    return out


def _clearances(clear_a: np.ndarray | None, clear_b: np.ndarray | None, rows: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    return (sample_clearance(clear_a, rows[:, 0:2], rows[:, 4]),
            sample_clearance(clear_b, rows[:, 2:4], rows[:, 5]))


def _select(cam_a: str, cam_b: str, pairs: np.ndarray, members: np.ndarray,
            core: np.ndarray, clear_a: np.ndarray | None, clear_b: np.ndarray | None,
            settings: HandoverSettings) -> Cluster:
    cluster = pairs[members]
    candidates = cluster[core[members]]
    if len(candidates) == 0:  # cannot happen for a DBSCAN cluster; kept for safety
        candidates = cluster
    candidates = _robust_extents(candidates, cluster, settings.eps_px)
    score = _score(*_clearances(clear_a, clear_b, candidates))
    centre = np.median(cluster[:, :4], axis=0)
    offcentre = np.linalg.norm(candidates[:, :4] - centre, axis=1)
    # The most central pair with enough clearance (the best score, then the most central,
    # when none has: no mask, or every pair below min_clearance_px).
    top = float(score.max())
    enough = score >= max(settings.min_clearance_px, settings.clearance_share * top)
    best = (int(np.flatnonzero(enough)[np.argmin(offcentre[enough])]) if enough.any()
            else int(np.lexsort((offcentre, -score))[0]))
    # Refine to the median of the chosen pair's neighbourhood: one noisy detection does not
    # set the point, and the median of real pairs stays a consistent (a, b) identity.
    near = np.linalg.norm(cluster[:, :4] - candidates[best, :4], axis=1) <= settings.eps_px / 2
    point = np.median(cluster[near], axis=0)
    point[4:] = candidates[best, 4:]
    ca, cb = (float(c[0]) for c in _clearances(clear_a, clear_b, point[None]))
    if _score(np.array([ca]), np.array([cb]))[0] < score[best]:  # keep the pair itself
        point = candidates[best]
        ca, cb = (float(c[0]) for c in _clearances(clear_a, clear_b, point[None]))
    return Cluster(cam_a, cam_b, len(members), (float(point[0]), float(point[1])),
                   (float(point[2]), float(point[3])), ca, cb, cluster[:, 0:2].copy(),
                   cluster[:, 2:4].copy())


def _robust_extents(candidates: np.ndarray, cluster: np.ndarray, eps_px: float,
                    limit: int = 1500) -> np.ndarray:
    """Candidates with each extent replaced by the 90th percentile of the extents of the
    cluster's pairs within ``eps_px``: a box cut by the image border is smaller than the
    robot, and its neighbours further inside tell the robot's true size there."""
    out = candidates[_even_sample(len(candidates), limit)].copy()
    ref = cluster[_even_sample(len(cluster), limit)]
    d2 = ((out[:, None, :4] - ref[None, :, :4]) ** 2).sum(-1)
    near = d2 <= eps_px * eps_px
    for col in (4, 5):
        values = np.where(near, ref[None, :, col], -np.inf)
        count = near.sum(1)
        # the 90th percentile of each row's neighbours (rows sorted, -inf first)
        values.sort(axis=1)
        idx = values.shape[1] - count + np.floor(0.9 * np.maximum(count - 1, 0)).astype(int)
        robust = np.where(count > 0, values[np.arange(len(out)), np.minimum(
            idx, values.shape[1] - 1)], 0.0)
        out[:, col] = np.maximum(out[:, col], robust)
    return out


def edges_between(cam_a: str, cam_b: str, pairs: np.ndarray,
                  clear_a: np.ndarray | None = None, clear_b: np.ndarray | None = None,
                  settings: HandoverSettings = HandoverSettings()
                  ) -> tuple[list[HandoverEdge], list[Cluster]]:
    """The edges a -> b and b -> a and every cluster found.

    A cluster gives edges when it has ``min_support`` pairs and its handover point at least
    ``min_clearance_px`` in both cameras (a camera without a mask is not held to it). The
    graph holds one edge per direction: of several such clusters (two doorways) the one
    with the largest clearance score gives it, ties to the better supported one. All
    clusters are returned for inspection.
    """
    clusters = find_clusters(cam_a, cam_b, pairs, clear_a, clear_b, settings)
    usable = [c for c in clusters if c.score >= settings.min_clearance_px]
    if not usable:
        return [], clusters
    best = max(usable, key=lambda c: (c.score, c.support))
    return list(best.edges(settings.max_cluster_pixels)), clusters


def pair_row(p: CoDetection) -> tuple[tuple[str, str], tuple[float, ...]]:
    """((a, b) in sorted order, (u_a, v_a, u_b, v_b, extent_a, extent_b)) of a co-detection."""
    if p.cam_a <= p.cam_b:
        return (p.cam_a, p.cam_b), (*p.pixel_a, *p.pixel_b, p.extent_a, p.extent_b)
    return (p.cam_b, p.cam_a), (*p.pixel_b, *p.pixel_a, p.extent_b, p.extent_a)


def pairs_by_cameras(records: Iterable[CoDetection]) -> dict[tuple[str, str], np.ndarray]:
    """Co-detections grouped by unordered camera pair as :func:`as_pairs` arrays."""
    grouped: dict[tuple[str, str], list[tuple[float, ...]]] = {}
    for record in records:
        key, row = pair_row(record)
        grouped.setdefault(key, []).append(row)
    return {k: as_pairs(v) for k, v in grouped.items()}


def all_edges(pairs: Mapping[tuple[str, str], np.ndarray],
              clearances: Mapping[str, np.ndarray],
              settings: HandoverSettings = HandoverSettings()) -> list[HandoverEdge]:
    """Edges for every camera pair of ``pairs`` (a batch rebuild, as the evaluation does)."""
    out: list[HandoverEdge] = []
    for (a, b), arr in sorted(pairs.items()):
        edges, _clusters = edges_between(a, b, arr, clearances.get(a), clearances.get(b),
                                         settings)
        out.extend(edges)
    return out


def _even_sample(n: int, limit: int) -> np.ndarray:
    if n <= limit:
        return np.arange(n)
    return np.linspace(0, n - 1, limit).round().astype(int)


def _pixels(arr: np.ndarray) -> tuple[tuple[float, float], ...]:
    return tuple((round(float(u), 2), round(float(v), 2)) for u, v in arr)


# ---------------------------------------------------------------------------------------------
# Co-detection pairing: frames of different cameras are not synchronised, so each new seen
# detection is matched against the most recent seen detection of every other camera.


class NodeMap(Protocol):
    """Which graph node a detection belongs to (identity, or a virtual-camera split)."""

    def map(self, cam: str, u: float, v: float) -> str | None: ...

    def nodes_of(self, cam: str) -> tuple[str, ...]: ...


class NoSplit:
    """Every physical camera is one node."""

    def map(self, cam: str, u: float, v: float) -> str | None:
        return cam

    def nodes_of(self, cam: str) -> tuple[str, ...]:
        return (cam,)


@dataclass
class _Seen:
    cam: str  # physical camera
    seq: int
    stamp_ns: int
    pixel: tuple[float, float]
    score: float
    extent: float  # px, how far the detection box reaches from the centre (0 = no box)


def _reach(bbox: tuple[float, float, float, float], center: tuple[float, float]) -> float:
    """The farthest a box reaches from its centre pixel, in any of the four directions.

    The centre is the base's, so a robot with a mast reaches much further up than down:
    the largest reach, applied to every image border, keeps the whole robot in view.
    """
    (x0, y0, x1, y1), (u, v) = bbox, center
    return max(0.0, u - x0, x1 - u, v - y0, y1 - v)


class CoDetectionPairer:
    """Turns a stream of detections into :class:`~relay.messages.CoDetection` pairs.

    A seen detection of node n (its camera, or the virtual part containing its centre) is
    paired with the latest seen detection of every node of another physical camera whose
    capture stamp is within ``tolerance_ns``. A detection that is not seen (or scores below
    ``min_score``, or lies in no part of a split camera) clears its camera's nodes, so a
    robot that has left a view is not paired with its last position there. Detections
    older than the newest one of their camera are stale and ignored (``stale`` counts them).
    Pairs name their nodes in sorted order (``cam_a < cam_b``).
    """

    def __init__(self, tolerance_ns: int, min_score: float = 0.0,
                 nodes: NodeMap | None = None) -> None:
        if tolerance_ns < 0:
            raise ValueError(f"tolerance must be >= 0 ns, got {tolerance_ns}")
        self.tolerance_ns = int(tolerance_ns)
        self.min_score = float(min_score)
        self.nodes = nodes or NoSplit()
        self.latest: dict[str, _Seen] = {}  # node -> its latest seen detection
        self.newest_ns: dict[str, int] = {}  # physical camera -> newest stamp handled
        self.stale = 0

    def add(self, det: Detection) -> list[CoDetection]:
        if det.stamp_ns < self.newest_ns.get(det.cam, -1):
            self.stale += 1
            return []
        self.newest_ns[det.cam] = det.stamp_ns
        for node in self.nodes.nodes_of(det.cam):  # the robot is in one part at most
            self.latest.pop(node, None)
        if not det.seen or det.center is None or det.score < self.min_score:
            return []
        node = self.nodes.map(det.cam, *det.center)
        if node is None:
            return []
        extent = 0.0 if det.bbox is None else _reach(det.bbox, det.center)
        here = _Seen(det.cam, det.seq, det.stamp_ns, det.center, det.score, extent)
        out = []
        for other, there in sorted(self.latest.items()):
            if there.cam == det.cam or abs(there.stamp_ns - here.stamp_ns) > self.tolerance_ns:
                continue
            a, sa, b, sb = (node, here, other, there) if node < other else (
                other, there, node, here)
            out.append(CoDetection(
                stamp_ns=max(sa.stamp_ns, sb.stamp_ns), cam_a=a, cam_b=b, seq_a=sa.seq,
                seq_b=sb.seq, pixel_a=sa.pixel, pixel_b=sb.pixel,
                score=min(sa.score, sb.score), skew_ns=abs(sa.stamp_ns - sb.stamp_ns),
                extent_a=sa.extent, extent_b=sb.extent))
        self.latest[node] = here
        return out
