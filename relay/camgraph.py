"""The camera handover graph: cameras as nodes (with availability), handover edges.

Pure logic (networkx; no transport). A :class:`CamGraph` wraps a ``networkx.DiGraph`` whose
nodes carry ``available`` (bool) and whose edges carry a :class:`relay.messages.HandoverEdge`
under ``edge``. It converts to and from :class:`relay.messages.CameraGraph` (the wire and
file form), persists atomically (:func:`relay.atomic.write_atomic`, the JSON of
``CameraGraph.to_json``) and exports GraphML (scalar attributes; cluster pixels as a JSON
string) or JSON. Every change bumps ``revision``.

Availability is state, not structure: a camera whose edge process goes away keeps its node
and edges (``available`` False), so the graph is whole again the moment it returns.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable
from pathlib import Path

import networkx as nx

from relay.atomic import write_atomic
from relay.keys import check_name
from relay.messages import CameraGraph, DecodeError, HandoverEdge

EXPORT_FORMATS = ("json", "graphml")


class GraphError(ValueError):
    """A graph file or request that cannot be used; the message says why."""


class CamGraph:
    def __init__(self) -> None:
        self.g = nx.DiGraph()
        self.revision = 0

    # --- changes (each returns True when something changed) -------------------------------
    def add_camera(self, cam: str, available: bool = True) -> bool:
        check_name(cam, "camera id")
        if cam in self.g:
            return self.set_available(cam, available) if available else False
        self.g.add_node(cam, available=available)
        self.revision += 1
        return True

    def set_available(self, cam: str, available: bool) -> bool:
        if cam not in self.g:
            raise GraphError(f"unknown camera {cam!r}")
        if self.g.nodes[cam]["available"] == available:
            return False
        self.g.nodes[cam]["available"] = available
        self.revision += 1
        return True

    def set_edges(self, cam_a: str, cam_b: str, edges: Iterable[HandoverEdge]) -> bool:
        """Replace the edges between ``cam_a`` and ``cam_b`` (both directions) by ``edges``."""
        new = {(e.src, e.dst): e for e in edges}
        for src, dst in new:
            if {src, dst} != {cam_a, cam_b}:
                raise GraphError(f"edge {src}->{dst} is not between {cam_a} and {cam_b}")
        for cam in (cam_a, cam_b):
            if cam not in self.g:
                self.add_camera(cam, available=False)
        changed = False
        for src, dst in ((cam_a, cam_b), (cam_b, cam_a)):
            old = self.edge(src, dst)
            edge = new.get((src, dst))
            if edge == old:
                continue
            changed = True
            if edge is None:
                self.g.remove_edge(src, dst)
            else:
                self.g.add_edge(src, dst, edge=edge)
        if changed:
            self.revision += 1
        return changed

    # --- reading --------------------------------------------------------------------------
    @property
    def cameras(self) -> list[str]:
        return sorted(self.g.nodes)

    def available(self, cam: str) -> bool:
        return bool(self.g.nodes[cam]["available"])

    def edge(self, src: str, dst: str) -> HandoverEdge | None:
        data = self.g.get_edge_data(src, dst)
        return None if data is None else data["edge"]

    def edges(self) -> list[HandoverEdge]:
        return [self.g.edges[e]["edge"] for e in sorted(self.g.edges)]

    def edges_from(self, cam: str) -> list[HandoverEdge]:
        if cam not in self.g:
            raise GraphError(f"unknown camera {cam!r}")
        return [self.g.edges[cam, dst]["edge"] for dst in sorted(self.g.successors(cam))]

    def node(self, cam: str) -> dict:
        """JSON-ready view of one camera: availability and its edges in and out."""
        if cam not in self.g:
            raise GraphError(f"unknown camera {cam!r}")
        return {"cam": cam, "available": self.available(cam),
                "out": sorted(self.g.successors(cam)), "in": sorted(self.g.predecessors(cam))}

    def usable(self) -> nx.DiGraph:
        """The subgraph a planner may use now: available cameras only."""
        return self.g.subgraph([c for c in self.g if self.available(c)]).copy()

    # --- messages ------------------------------------------------------------------------
    def to_message(self, stamp_ns: int = 0) -> CameraGraph:
        return CameraGraph(nodes=tuple(self.cameras), edges=tuple(self.edges()),
                           revision=self.revision, stamp_ns=stamp_ns,
                           unavailable=tuple(c for c in self.cameras if not self.available(c)))

    @classmethod
    def from_message(cls, msg: CameraGraph) -> CamGraph:
        graph = cls()
        off = set(msg.unavailable)
        for cam in msg.nodes:
            graph.g.add_node(check_name(cam, "camera id"), available=cam not in off)
        for e in msg.edges:
            graph.g.add_edge(e.src, e.dst, edge=e)
        graph.revision = msg.revision
        return graph

    # --- files ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str], stamp_ns: int = 0) -> None:
        """Write the graph atomically (a kill mid-write keeps the previous file)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(p, self.to_message(stamp_ns).to_json().encode())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> CamGraph:
        """Read a graph file; an absent file is an empty graph, a corrupt one GraphError."""
        p = Path(path)
        try:
            text = p.read_bytes()
        except FileNotFoundError:
            return cls()
        except OSError as exc:
            raise GraphError(f"cannot read graph file {p}: {exc}") from None
        try:
            return cls.from_message(CameraGraph.from_json(text))
        except (DecodeError, ValueError) as exc:
            raise GraphError(f"graph file {p} is not a usable graph: {exc}") from None

    def export(self, path: str | os.PathLike[str], fmt: str) -> None:
        write_atomic(Path(path), export_bytes(self.to_message(), fmt))


def export_bytes(msg: CameraGraph, fmt: str) -> bytes:
    """``msg`` as ``json`` (CameraGraph.to_json) or ``graphml`` bytes."""
    if fmt == "json":
        return msg.to_json().encode()
    if fmt != "graphml":
        raise GraphError(f"unknown export format {fmt!r}; use one of {', '.join(EXPORT_FORMATS)}")
    g = nx.DiGraph(revision=msg.revision)
    off = set(msg.unavailable)
    for cam in msg.nodes:
        g.add_node(cam, available=cam not in off)
    for e in msg.edges:
        g.add_edge(e.src, e.dst, src_u=e.src_px[0], src_v=e.src_px[1], dst_u=e.dst_px[0],
                   dst_v=e.dst_px[1], support=e.support, clearance_px=e.clearance_px,
                   dst_clearance_px=e.dst_clearance_px,
                   cluster_px=json.dumps([list(p) for p in e.cluster_px]))
    buf = io.BytesIO()
    nx.write_graphml(g, buf)
    return buf.getvalue()


def edge_json(edge: HandoverEdge) -> str:
    """One edge as JSON (the reply of the one-edge queryable)."""
    return json.dumps({"src": edge.src, "dst": edge.dst, "src_px": list(edge.src_px),
                       "dst_px": list(edge.dst_px), "support": edge.support,
                       "clearance_px": edge.clearance_px,
                       "dst_clearance_px": edge.dst_clearance_px,
                       "cluster_px": [list(p) for p in edge.cluster_px]}, sort_keys=True)
