"""Virtual cameras: one physical camera split into named parts by a polygon per part.

Pure logic (numpy, OpenCV for polygon rasterising; no transport). The paper split camera 5,
which saw an L-shaped corridor corner, into 5a and 5b. Each part is a graph node of its own
with its own drivable region (the physical mask inside the part's polygon); a detection of
the physical camera belongs to the first part whose polygon contains its centre (none when
it lies outside every part); and the split adds handover edges between parts that touch,
at the drivable interface pixel farthest from any obstacle of the physical view.

Configuration, a json5 file validated on load (errors name the field)::

    // virtual.json5: camera "5" sees the corridor corner; 5a the horizontal arm, 5b the
    // vertical one. Polygons are [u, v] pixels of the physical image (>= 3 vertices);
    // ids are camera names (one key chunk), unique across the file and different from
    // every physical camera id; a physical camera is split into >= 2 parts.
    {
      cameras: {
        "5": [
          { id: "5a", polygon: [[0, 0], [400, 0], [200, 479], [0, 479]] },
          { id: "5b", polygon: [[400, 0], [639, 0], [639, 479], [200, 479]] },
        ],
      },
    }
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import json5
import numpy as np

from relay.handover import clearance_map, sample_clearance
from relay.keys import KeySpaceError, check_name
from relay.messages import HandoverEdge


class VirtualConfigError(ValueError):
    """A virtual-camera configuration that cannot be used; the message names the field."""


@dataclass(frozen=True)
class Part:
    id: str
    polygon: tuple[tuple[float, float], ...]  # u, v px in the physical image

    def contains(self, u: float, v: float) -> bool:
        contour = np.asarray(self.polygon, np.float32).reshape(-1, 1, 2)
        return cv2.pointPolygonTest(contour, (float(u), float(v)), False) >= 0

    def fill(self, height: int, width: int) -> np.ndarray:
        """HxW bool: pixels inside (or on) the polygon."""
        out = np.zeros((height, width), np.uint8)
        pts = np.rint(np.asarray(self.polygon, float)).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(out, [pts], 1)
        cv2.polylines(out, [pts], True, 1)
        return out > 0


@dataclass(frozen=True)
class VirtualConfig:
    """Splits by physical camera id; a camera not listed is its own (only) node."""

    splits: Mapping[str, tuple[Part, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        seen: dict[str, str] = {}
        for cam, parts in self.splits.items():
            if len(parts) < 2:
                raise VirtualConfigError(f"cameras.{cam}: a split needs at least 2 parts")
            for part in parts:
                if part.id in self.splits:
                    raise VirtualConfigError(f"cameras.{cam}: part id {part.id!r} is also a "
                                             "physical camera id")
                if part.id in seen:
                    raise VirtualConfigError(f"cameras.{cam}: part id {part.id!r} is already "
                                             f"a part of camera {seen[part.id]}")
                seen[part.id] = cam

    @property
    def physical(self) -> dict[str, str]:
        """part id -> physical camera id."""
        return {p.id: cam for cam, parts in self.splits.items() for p in parts}

    def nodes_of(self, cam: str) -> tuple[str, ...]:
        """Graph nodes that a physical camera stands for."""
        parts = self.splits.get(cam)
        return tuple(p.id for p in parts) if parts else (cam,)

    def physical_of(self, node: str) -> str:
        return self.physical.get(node, node)

    def map(self, cam: str, u: float, v: float) -> str | None:
        """The node that sees pixel (u, v) of physical camera ``cam`` (None: no part)."""
        parts = self.splits.get(cam)
        if not parts:
            return cam
        return next((p.id for p in parts if p.contains(u, v)), None)

    def part(self, node: str) -> Part | None:
        cam = self.physical.get(node)
        if cam is None:
            return None
        return next(p for p in self.splits[cam] if p.id == node)

    def part_mask(self, node: str, physical_mask: np.ndarray) -> np.ndarray:
        """The drivable region of a node: the physical mask inside the part's polygon."""
        part = self.part(node)
        if part is None:
            return physical_mask
        h, w = physical_mask.shape
        return np.where((physical_mask > 0) & part.fill(h, w), 255, 0).astype(np.uint8)

    def interface_edges(self, cam: str, physical_mask: np.ndarray) -> list[HandoverEdge]:
        """Handover edges between the parts of ``cam`` that share drivable floor.

        The interface of parts p and q is the drivable pixels within 1 px of both polygons;
        its pixel of largest clearance in the physical mask is the handover point of
        p -> q and q -> p (the same pixel: the physical camera sees the robot throughout).
        Support is the number of interface pixels.
        """
        parts = self.splits.get(cam, ())
        if not parts:
            return []
        h, w = physical_mask.shape
        drivable = physical_mask > 0
        clear = clearance_map(physical_mask)
        kernel = np.ones((3, 3), np.uint8)
        grown = {p.id: cv2.dilate(p.fill(h, w).astype(np.uint8), kernel) > 0 for p in parts}
        out: list[HandoverEdge] = []
        for i, p in enumerate(parts):
            for q in parts[i + 1:]:
                interface = grown[p.id] & grown[q.id] & drivable
                vv, uu = np.nonzero(interface)
                if uu.size == 0:
                    continue
                clearance = sample_clearance(clear, np.c_[uu, vv])
                best = int(np.argmax(clearance))
                point = (float(uu[best]), float(vv[best]))
                c = float(clearance[best])
                keep = np.linspace(0, uu.size - 1, min(uu.size, 200)).round().astype(int)
                pixels = tuple((float(a), float(b)) for a, b in zip(uu[keep], vv[keep],
                                                                       strict=True))
                out.append(HandoverEdge(p.id, q.id, point, point, int(uu.size), c, c, pixels))
                out.append(HandoverEdge(q.id, p.id, point, point, int(uu.size), c, c, pixels))
        return out


def parse_virtual(data: Any, where: str = "virtual config") -> VirtualConfig:
    """Validate a decoded configuration (see the module docstring for the format)."""
    if not isinstance(data, dict):
        raise VirtualConfigError(f"{where}: expected a map with 'cameras'")
    unknown = sorted(set(data) - {"cameras"})
    if unknown:
        raise VirtualConfigError(f"{where}: unknown field(s) {', '.join(unknown)}")
    cameras = data.get("cameras", {})
    if not isinstance(cameras, dict):
        raise VirtualConfigError(f"{where}: cameras: expected a map camera id -> parts")
    splits: dict[str, tuple[Part, ...]] = {}
    for cam, parts in cameras.items():
        path = f"cameras.{cam}"
        _name(cam, path)
        if not isinstance(parts, list):
            raise VirtualConfigError(f"{path}: expected a list of parts")
        parsed = []
        for i, part in enumerate(parts):
            ppath = f"{path}[{i}]"
            if not isinstance(part, dict) or set(part) != {"id", "polygon"}:
                raise VirtualConfigError(f"{ppath}: expected {{id, polygon}}")
            _name(part["id"], f"{ppath}.id")
            parsed.append(Part(part["id"], _polygon(part["polygon"], f"{ppath}.polygon")))
        splits[cam] = tuple(parsed)
    return VirtualConfig(splits)


def load_virtual(path: str | Path) -> VirtualConfig:
    """Read and validate a virtual-camera json5 file."""
    p = Path(path)
    try:
        data = json5.loads(p.read_text())
    except FileNotFoundError:
        raise VirtualConfigError(f"virtual camera file {p} does not exist") from None
    except (ValueError, OSError) as exc:
        raise VirtualConfigError(f"virtual camera file {p}: not valid json5: {exc}") from None
    return parse_virtual(data, str(p))


def _name(value: Any, path: str) -> None:
    try:
        check_name(value, "camera id")
    except KeySpaceError as exc:
        raise VirtualConfigError(f"{path}: {exc}") from None


def _polygon(value: Any, path: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, list) or len(value) < 3:
        raise VirtualConfigError(f"{path}: expected a list of >= 3 [u, v] points")
    out = []
    for i, point in enumerate(value):
        if (not isinstance(point, list) or len(point) != 2
                or not all(isinstance(x, int | float) and not isinstance(x, bool)
                           and math.isfinite(x) for x in point)):
            raise VirtualConfigError(f"{path}[{i}]: expected [u, v] finite pixel numbers")
        out.append((float(point[0]), float(point[1])))
    area = cv2.contourArea(np.asarray(out, np.float32).reshape(-1, 1, 2))
    if area <= 0:
        raise VirtualConfigError(f"{path}: the polygon encloses no area")
    return tuple(out)
