"""The camera graph as an operator follows it: asked for until the graph service answers,
then kept current by the service's pushed updates.

Operators that need the graph (the planner routes on it; the controller builds the fields
towards its handover points ahead) share this. It holds no transport of its own: it asks
through the operator's :class:`relay.runtime.Context`, so the same code runs on a real
session and on :class:`relay.fakebus.OperatorHarness`.
"""

from __future__ import annotations

from typing import Any

from relay.messages import CameraGraph, DecodeError, GraphUpdate, decode

__all__ = ["GraphClient", "parse_graph_reply"]


def parse_graph_reply(payload: bytes) -> CameraGraph:
    """A graph reply: JSON (the service's default) or a msgpack CameraGraph/GraphUpdate."""
    if payload[:1] in (b"{", b" ", b"\n"):
        return CameraGraph.from_json(payload)
    msg = decode(payload)
    if isinstance(msg, GraphUpdate):
        return msg.graph
    if isinstance(msg, CameraGraph):
        return msg
    raise DecodeError(f"expected a graph, got a {type(msg).__name__} message")


class GraphClient:
    """The newest graph revision seen: replies to :meth:`fetch` and updates given to
    :meth:`accept`; an older revision arriving late (a reply overtaken by an update) is
    ignored."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self.revision: int | None = None

    def fetch(self, ctx: Any) -> CameraGraph | None:
        """Ask the graph service (on ``ctx``'s bus) while no graph is known yet: its graph
        when it answered with a newer revision than known, else None. A reply that is not a
        graph is logged and skipped."""
        if self.revision is not None or ctx.bus is None:
            return None
        for key, payload in ctx.query(ctx.keys.graph(), None, self.timeout_s):
            try:
                graph = parse_graph_reply(payload)
            except DecodeError as exc:
                ctx.log.warning("graph reply on %s is not a graph: %s", key, exc)
                continue
            ctx.log.info("camera graph revision %d: %d cameras, %d handovers",
                         graph.revision, len(graph.nodes), len(graph.edges))
            return graph if self.accept(graph) else None
        return None

    def accept(self, graph: CameraGraph) -> bool:
        """Whether ``graph`` is at least as new as the newest seen (and is now that)."""
        if self.revision is not None and graph.revision < self.revision:
            return False
        self.revision = graph.revision
        return True
