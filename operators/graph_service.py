"""Graph service: learns, holds, persists and serves the camera handover graph.

``relay run graph [--graph-file relay-state/graph.json] [--log relay-state/codetect.log]
[--mask-dir masks] [--virtual FILE]``

* Learning. Co-detections (``codetect/*/*``, plus the co-detection log read once at start,
  duplicates dropped by their frame sequence numbers) are grouped by camera pair; every
  ``rebuild_period_s`` the pairs that received new co-detections are clustered again
  (:func:`relay.handover.edges_between`) and their edges replaced. Clearances come from the
  drivable masks ``mask_dir/<cam>.png`` (a virtual camera: ``mask_dir/<id>.png`` if present,
  else its physical camera's mask inside its polygon); a missing mask is looked for again
  on every rebuild. Virtual splits add edges between the parts at their interface.
* Incremental install: a camera is a node from its first co-detection or liveliness token
  on; nothing has to restart.
* Persistence: the graph file is rewritten atomically on every change and loaded at start.
* Availability: a camera is available while its liveliness token ``cam/<cam>/alive`` is
  present (camera edges and the simulator declare one per camera); when it goes the node
  is marked unavailable and keeps its edges, and becomes available when it returns.
  ``--no-track-availability`` treats every camera as available.
* Queries (one queryable on ``graph/**``):
  ``graph`` the whole graph (CameraGraph JSON; ``?format=msgpack`` for the codec's msgpack),
  ``graph/node/<cam>`` one camera (availability, neighbours), ``graph/edge/<a>/<b>`` one
  edge, ``graph/edge/<a>/*`` the edges out of a camera (any key expression works: every
  matching item is a reply). A query that matches nothing, an unknown camera, an unknown
  parameter or format gets an error reply that says so.
* Every change is published as a :class:`~relay.messages.GraphUpdate` on ``graph/update``.
"""

from __future__ import annotations

import collections
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from relay import messages, runtime
from relay.bus import QueryRequest, answer_query, undeclare_all
from relay.camgraph import CamGraph, edge_json
from relay.codetect_store import StoreError, read_records
from relay.config import require_finite, setting
from relay.drivable import DrivableError, load_mask
from relay.handover import HandoverSettings, clearance_map, edges_between, pair_row
from relay.keyexpr import intersects
from relay.keys import KeySpaceError
from relay.messages import CoDetection, GraphUpdate
from relay.virtual import VirtualConfig, load_virtual

FORMATS = ("json", "msgpack")


class QueryError(ValueError):
    """A query the service cannot answer; the text is the error reply."""


# The clustering defaults are HandoverSettings' own: one place, which both the service and
# relay.handover's direct callers (tests, benchmarks, replays of a log) use.
_HANDOVER = HandoverSettings()


@dataclass(frozen=True)
class GraphServiceSettings:
    graph_file: str = setting("relay-state/graph.json", "graph file, loaded at start and "
                                                        "rewritten atomically on changes")
    log: str = setting("relay-state/codetect.log",
                       "co-detection log read once at start ('' = none)")
    mask_dir: str = setting("masks", "directory of <cam>.png drivable masks (clearances)")
    virtual: str = setting("", "virtual-camera json5 file ('' = none)")
    cameras: tuple[str, ...] = setting((), "cameras that are nodes from the start")
    eps_px: float = setting(
        _HANDOVER.eps_px, "cluster radius in the joint pixel space of two cameras (px)")
    min_neighbors: int = setting(
        _HANDOVER.min_neighbors, "pairs within eps_px that make a core pair (DBSCAN)")
    min_support: int = setting(
        _HANDOVER.min_support, "co-detections a cluster needs before it gives edges")
    min_clearance_px: float = setting(
        _HANDOVER.min_clearance_px, "a handover point needs this clearance in both cameras "
                                    "(px; to obstacles, and to the image border less the "
                                    "robot's half-size)")
    clearance_share: float = setting(
        _HANDOVER.clearance_share, "the handover point is the most central co-detection with "
                                   "at least this share of its cluster's best clearance "
                                   "(1 = the one with the best clearance)")
    rebuild_period_s: float = setting(1.0, "how often new co-detections are clustered (s)")
    track_availability: bool = setting(True, "follow the cameras' liveliness tokens")

    def __post_init__(self) -> None:
        require_finite(self, "rebuild_period_s", above=0.0, unit=" s")
        self.handover()  # validates the clustering settings

    def handover(self) -> HandoverSettings:
        return HandoverSettings(eps_px=self.eps_px, min_neighbors=self.min_neighbors,
                                min_support=self.min_support,
                                min_clearance_px=self.min_clearance_px,
                                clearance_share=self.clearance_share)


@dataclass(frozen=True)
class Snapshot:
    """What queries read (from Zenoh threads): replaced whole, never mutated."""

    graph: messages.CameraGraph
    nodes: dict[str, dict]


class GraphService:
    role = "graph"

    def __init__(self, settings: GraphServiceSettings) -> None:
        self.settings = settings
        self.handover = settings.handover()
        self.virtual = load_virtual(settings.virtual) if settings.virtual else VirtualConfig()
        self.graph = CamGraph()
        self.pairs: dict[tuple[str, str], list[tuple[float, ...]]] = {}
        self.dirty: set[tuple[str, str]] = set()
        self.seen: set[tuple[str, str, int, int]] = set()
        self.clearances: dict[str, np.ndarray | None] = {}
        self.maskless: set[str] = set()  # nodes reported as having no mask yet
        self.interfaces_done: set[str] = set()  # split cameras whose interface edges exist
        self.alive_cams: set[str] = set()  # physical cameras with a token now
        self.alive_events: collections.deque[tuple[str, bool]] = collections.deque()
        self.stamp_ns = 0
        self.reasons: list[str] = []
        self.handles: list[Any] = []
        self.snapshot = Snapshot(self.graph.to_message(), {})
        self.published_revision = -1

    # --- wiring --------------------------------------------------------------------------
    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        s = self.settings
        self.graph = CamGraph.load(s.graph_file)
        track = s.track_availability and ctx.bus is not None
        for cam in self.graph.cameras:  # availability is re-learnt from tokens
            self.graph.set_available(cam, not track)
        for cam in s.cameras:
            for node in self.virtual.nodes_of(cam):
                self.graph.add_camera(node, available=not track)
        for cam, parts in self.virtual.splits.items():
            for part in parts:
                self.graph.add_camera(part.id, available=not track)
            self._interface(cam)
        if s.log:
            try:
                for record in read_records(s.log):
                    self._add_pair(record)
            except StoreError as exc:
                ctx.log.error("co-detection log not read: %s", exc)
        ctx.log.info("graph: %d cameras, %d edges from %s; %d co-detections from the log",
                     len(self.graph.cameras), len(self.graph.edges()), s.graph_file,
                     len(self.seen))
        ctx.subscribe(ctx.keys.codetect("*", "*"), CoDetection, self.on_codetect)
        ctx.every(s.rebuild_period_s, self.rebuild)
        expr = ctx.keys.graph() + "/**"
        if ctx.bus is not None:
            # Served on the transport thread from an immutable snapshot, so that a bad
            # query gets a real error reply (the runner's queryables only reply values).
            self.handles.append(ctx.bus.serve(expr, self._on_query))
            if track:
                self.handles.append(ctx.bus.watch_alive(ctx.keys.cam_alive("*"),
                                                        self._on_alive))
                ctx.every(0.05, self.follow_alive)
        else:  # OperatorHarness: the same answers through the runner's queryable path
            ctx.serve(expr, lambda key, params: self.answer(key, params))
        self._refresh()

    def on_start(self):
        return self._changes()

    def on_stop(self) -> None:
        undeclare_all(self.handles)
        self.handles.clear()

    # --- learning ------------------------------------------------------------------------
    def _add_pair(self, p: CoDetection) -> bool:
        ident = (p.cam_a, p.cam_b, p.seq_a, p.seq_b)
        if ident in self.seen:
            return False
        self.seen.add(ident)
        (a, b), row = pair_row(p)
        self.pairs.setdefault((a, b), []).append(row)
        self.dirty.add((a, b))
        self.stamp_ns = max(self.stamp_ns, p.stamp_ns)
        for cam in (a, b):
            if cam not in self.graph.g:
                self.graph.add_camera(cam, available=self._is_alive(cam))
                self.reasons.append(f"camera {cam} added")
        return True

    def on_codetect(self, key: str, pair: CoDetection) -> None:
        self._add_pair(pair)

    def rebuild(self):
        """Re-cluster the camera pairs with new co-detections; publish what changed."""
        for cam in self.virtual.splits:
            self._interface(cam)
        todo = sorted(self.dirty)
        self.dirty.clear()  # what a newly found mask marks dirty waits for the next rebuild
        for a, b in todo:
            edges, clusters = edges_between(a, b, np.asarray(self.pairs[(a, b)]),
                                            self._clearance(a), self._clearance(b),
                                            self.handover)
            if not edges:  # too little support yet: keep what the graph file had
                continue
            if self.graph.set_edges(a, b, edges):
                self.reasons.append(f"edges {a}-{b}: {len(edges)} from {len(clusters)} "
                                    f"cluster(s) of {len(self.pairs[(a, b)])} pairs")
        return self._changes()

    def _interface(self, cam: str) -> None:
        if cam in self.interfaces_done:
            return
        mask = self._mask(cam)
        if mask is None:
            return
        parts = [p.id for p in self.virtual.splits[cam]]
        edges = self.virtual.interface_edges(cam, mask)
        for i, a in enumerate(parts):
            for b in parts[i + 1:]:
                between = [e for e in edges if {e.src, e.dst} == {a, b}]
                if self.graph.set_edges(a, b, between):
                    self.reasons.append(f"interface edges {a}-{b}")
        self.interfaces_done.add(cam)

    def _mask(self, node: str) -> np.ndarray | None:
        folder = Path(self.settings.mask_dir)
        for name in dict.fromkeys((node, self.virtual.physical_of(node))):
            path = folder / f"{name}.png"
            if not path.exists():
                continue
            try:
                mask, _meta = load_mask(path)
            except DrivableError as exc:
                self.ctx.log.warning("camera %s: %s", node, exc)
                return None
            return mask if name == node else self.virtual.part_mask(node, mask)
        return None

    def _clearance(self, node: str) -> np.ndarray | None:
        if self.clearances.get(node) is None:  # absent or missing: look again
            mask = self._mask(node)
            self.clearances[node] = None if mask is None else clearance_map(mask)
            if mask is None and node not in self.maskless:
                self.maskless.add(node)
                self.ctx.log.warning("camera %s: no drivable mask in %s yet; its clearances "
                                     "count as 0 until one is stored", node,
                                     self.settings.mask_dir)
            elif mask is not None and node in self.maskless:
                self.maskless.discard(node)
                self.dirty.update(k for k in self.pairs if node in k)  # choose again
        return self.clearances[node]

    # --- availability --------------------------------------------------------------------
    def _on_alive(self, key: str, alive: bool) -> None:  # Zenoh thread: hand over only
        self.alive_events.append((key, alive))

    def follow_alive(self):
        while self.alive_events:
            key, alive = self.alive_events.popleft()
            try:
                parsed = self.ctx.keys.parse(key)
            except KeySpaceError:
                continue
            if parsed.kind != "cam_alive" or parsed.cam is None:
                continue
            cam = parsed.cam
            (self.alive_cams.add if alive else self.alive_cams.discard)(cam)
            for node in self.virtual.nodes_of(cam):
                if node not in self.graph.g:
                    self.graph.add_camera(node, available=alive)
                    self.reasons.append(f"camera {node} added")
                elif self.graph.set_available(node, alive):
                    self.reasons.append(f"camera {node} {'available' if alive else 'unavailable'}")
        return self._changes()

    def _is_alive(self, node: str) -> bool:
        if not (self.settings.track_availability and self.ctx.bus is not None):
            return True
        return self.virtual.physical_of(node) in self.alive_cams

    # --- publishing ----------------------------------------------------------------------
    def _refresh(self) -> messages.CameraGraph:
        msg = self.graph.to_message(self.stamp_ns)
        self.snapshot = Snapshot(msg, {c: self.graph.node(c) for c in self.graph.cameras})
        return msg

    def _changes(self):
        """Persist, refresh the query snapshot and publish one GraphUpdate if changed."""
        if self.graph.revision == self.published_revision:
            self.reasons.clear()
            return None
        reason = "; ".join(self.reasons) or "loaded"
        self.reasons.clear()
        self.published_revision = self.graph.revision
        msg = self._refresh()
        try:
            self.graph.save(self.settings.graph_file, self.stamp_ns)
        except OSError as exc:
            count = self.ctx.stats.bump(f"file:{self.settings.graph_file}", "handler_errors",
                                        str(exc))
            if count <= 3 or count % 100 == 0:
                self.ctx.log.error("graph not saved (#%d): %s", count, exc)
        self.ctx.log.info("graph revision %d: %s", msg.revision, reason)
        return self.ctx.keys.graph_update(), GraphUpdate(msg, reason)

    # --- queries -------------------------------------------------------------------------
    def _on_query(self, request: QueryRequest) -> None:  # Zenoh thread
        counter = f"query:{self.ctx.keys.graph()}/**"
        answer_query(request, lambda: self.answer(request.key, request.parameters), QueryError,
                     "graph service",
                     lambda kind, detail: self.ctx.stats.bump(counter, kind, detail))

    def answer(self, key_expr: str, parameters: str) -> list[tuple[str, bytes]]:
        """Replies to a query on ``key_expr`` (may hold wildcards); QueryError if none."""
        fmt = _format(parameters)
        snap = self.snapshot
        k = self.ctx.keys
        out: list[tuple[str, bytes]] = []
        if intersects(key_expr, k.graph()):
            body = (snap.graph.to_json().encode() if fmt == "json"
                    else messages.encode(snap.graph))
            out.append((k.graph(), body))
        for cam, node in snap.nodes.items():
            if intersects(key_expr, k.graph_node(cam)):
                out.append((k.graph_node(cam), _dump(node, fmt)))
        for e in snap.graph.edges:
            if intersects(key_expr, k.graph_edge(e.src, e.dst)):
                body = edge_json(e).encode() if fmt == "json" else _dump(
                    json.loads(edge_json(e)), fmt)
                out.append((k.graph_edge(e.src, e.dst), body))
        if not out:
            raise QueryError(self._why_nothing(key_expr, snap))
        return out

    def _why_nothing(self, key_expr: str, snap: Snapshot) -> str:
        head = self.ctx.keys.graph()
        known = ", ".join(snap.graph.nodes) or "none yet"
        rest = key_expr[len(head) + 1:].split("/") if key_expr.startswith(head + "/") else None
        if rest and rest[0] == "node" and len(rest) == 2:
            return f"unknown camera {rest[1]!r} (cameras: {known})"
        if rest and rest[0] == "edge" and len(rest) == 3:
            for cam in rest[1:]:
                if cam != "*" and cam not in snap.graph.nodes:
                    return f"unknown camera {cam!r} (cameras: {known})"
            return f"no handover edge {rest[1]} -> {rest[2]} (yet)"
        return (f"{key_expr} selects nothing of the graph; ask {head}, {head}/node/<cam>, "
                f"{head}/edge/<src>/<dst> or {head}/edge/<src>/*")


def _format(parameters: str) -> str:
    fmt = "json"
    for item in filter(None, parameters.replace("&", ";").split(";")):
        name, _, value = item.partition("=")
        if name != "format":
            raise QueryError(f"unknown query parameter {name!r}; the graph service takes "
                             f"format={'|'.join(FORMATS)}")
        if value not in FORMATS:
            raise QueryError(f"unknown format {value!r}; use one of {', '.join(FORMATS)}")
        fmt = value
    return fmt


def _dump(body: dict, fmt: str) -> bytes:
    if fmt == "json":
        return json.dumps(body, sort_keys=True).encode()
    return msgpack.packb(body, use_bin_type=True)


def main(argv: list[str] | None = None) -> int:
    # A corrupt graph file (GraphError, a ValueError) ends setup with a one-line error.
    return runtime.main(GraphService, argv, role="graph", settings=GraphServiceSettings,
                        description=__doc__)
