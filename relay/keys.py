"""Every Zenoh key expression Robot-Relay uses, built and parsed in one place.

Layout under a site prefix (default ``relay``; ``--prefix`` selects another so that two sites
can share one Zenoh network)::

    <p>/cam/<cam>/frame          Frame (latest-only)
    <p>/cam/<cam>/detection      Detection
    <p>/cam/<cam>/info           queryable: CameraInfo
    <p>/cam/<cam>/alive          liveliness token: the camera's frames are being published
    <p>/codetect/<a>/<b>         CoDetection
    <p>/graph                    queryable: the handover graph (JSON)
    <p>/graph/edge/<a>/<b>       queryable: one handover edge (JSON)
    <p>/graph/node/<cam>         queryable: one camera of the graph (JSON)
    <p>/graph/update             GraphUpdate notifications
    <p>/robot/<rid>/goal         Goal
    <p>/robot/<rid>/traverse     Goal for a whole traversal (to the planner)
    <p>/robot/<rid>/plan         Plan
    <p>/robot/<rid>/cmd_vel      CmdVel
    <p>/robot/<rid>/status       Status
    <p>/alive/<role>/<id>        liveliness tokens
    <p>/stats/<role>/<id>        queryable: a process's counters (JSON)
    <p>/sim/**                   simulator only (ground truth, clock); never read by operators

A name (camera, robot, role, process id) is one key chunk: non-empty, no ``/``, no wildcard
characters ``* $ ? #``, no whitespace.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from relay.keyexpr import intersects

DEFAULT_PREFIX = "relay"
_NAME = re.compile(r"^[^/*$?#\s]+$")


class KeySpaceError(ValueError):
    """A name or key expression that does not fit the key space."""


def check_name(name: str, what: str = "name") -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise KeySpaceError(
            f"invalid {what} {name!r}: must be non-empty with no '/', '*', '$', '?', '#' "
            "or whitespace"
        )
    return name


@dataclass(frozen=True)
class ParsedKey:
    """What a concrete key means: ``kind`` is one of the names in :data:`KINDS`."""

    kind: str
    cam: str | None = None
    cam_b: str | None = None
    robot: str | None = None
    role: str | None = None
    ident: str | None = None


KINDS = (
    "frame", "detection", "info", "codetect", "graph", "graph_edge", "graph_update",
    "goal", "plan", "cmd_vel", "status", "alive", "stats", "sim",
    "cam_alive", "graph_node",
    "traverse",
)


@dataclass(frozen=True)
class Keys:
    """Key builder for one site prefix (which may span several chunks, e.g. ``site-a/relay``)."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        chunks = self.prefix.split("/")
        for chunk in chunks:
            check_name(chunk, "key prefix chunk")

    def _k(self, *chunks: str) -> str:
        return "/".join((self.prefix, *chunks))

    # --- cameras -------------------------------------------------------------------------
    def frame(self, cam: str = "*") -> str:
        return self._k("cam", _name_or_star(cam, "camera"), "frame")

    def detection(self, cam: str = "*") -> str:
        return self._k("cam", _name_or_star(cam, "camera"), "detection")

    def info(self, cam: str = "*") -> str:
        return self._k("cam", _name_or_star(cam, "camera"), "info")

    def cam_alive(self, cam: str = "*") -> str:
        """Liveliness token of one camera (a process may publish several cameras)."""
        return self._k("cam", _name_or_star(cam, "camera"), "alive")

    def codetect(self, cam_a: str = "*", cam_b: str = "*") -> str:
        return self._k("codetect", _name_or_star(cam_a, "camera"), _name_or_star(cam_b, "camera"))

    # --- graph ---------------------------------------------------------------------------
    def graph(self) -> str:
        return self._k("graph")

    def graph_edge(self, src: str = "*", dst: str = "*") -> str:
        return self._k("graph", "edge", _name_or_star(src, "camera"), _name_or_star(dst, "camera"))

    def graph_node(self, cam: str = "*") -> str:
        return self._k("graph", "node", _name_or_star(cam, "camera"))

    def graph_update(self) -> str:
        return self._k("graph", "update")

    # --- robots --------------------------------------------------------------------------
    def goal(self, robot: str = "*") -> str:
        return self._k("robot", _name_or_star(robot, "robot"), "goal")

    def traverse(self, robot: str = "*") -> str:
        """Traversal goals for the planner (the controllers take ``goal``)."""
        return self._k("robot", _name_or_star(robot, "robot"), "traverse")

    def plan(self, robot: str = "*") -> str:
        return self._k("robot", _name_or_star(robot, "robot"), "plan")

    def cmd_vel(self, robot: str = "*") -> str:
        return self._k("robot", _name_or_star(robot, "robot"), "cmd_vel")

    def status(self, robot: str = "*") -> str:
        return self._k("robot", _name_or_star(robot, "robot"), "status")

    # --- processes -----------------------------------------------------------------------
    def alive(self, role: str = "*", ident: str = "*") -> str:
        return self._k("alive", _name_or_star(role, "role"), _name_or_star(ident, "process id"))

    def alive_all(self) -> str:
        return self._k("alive", "**")

    def stats(self, role: str = "*", ident: str = "*") -> str:
        return self._k("stats", _name_or_star(role, "role"), _name_or_star(ident, "process id"))

    def sim(self, *chunks: str) -> str:
        """Simulator-only keys. Operators must never subscribe to these."""
        if not chunks:
            return self._k("sim", "**")
        return self._k("sim", *(check_name(c, "sim key chunk") if c not in ("*", "**") else c
                                for c in chunks))

    # --- parsing -------------------------------------------------------------------------
    def parse(self, key: str) -> ParsedKey:
        """Parse a concrete key under this prefix; raise :class:`KeySpaceError` otherwise."""
        head = self.prefix + "/"
        if not isinstance(key, str) or not key.startswith(head):
            raise KeySpaceError(f"key {key!r} is not under prefix {self.prefix!r}")
        parts = key[len(head):].split("/")
        for part in parts:
            check_name(part, "key chunk")
        match parts:
            case ["cam", cam, ("frame" | "detection" | "info") as kind]:
                return ParsedKey(kind, cam=cam)
            case ["cam", cam, "alive"]:
                return ParsedKey("cam_alive", cam=cam)
            case ["graph", "node", cam]:
                return ParsedKey("graph_node", cam=cam)
            case ["codetect", a, b]:
                return ParsedKey("codetect", cam=a, cam_b=b)
            case ["graph"]:
                return ParsedKey("graph")
            case ["graph", "update"]:
                return ParsedKey("graph_update")
            case ["graph", "edge", a, b]:
                return ParsedKey("graph_edge", cam=a, cam_b=b)
            case ["robot", rid, ("goal" | "plan" | "cmd_vel" | "status") as kind]:
                return ParsedKey(kind, robot=rid)
            case ["robot", rid, "traverse"]:
                return ParsedKey("traverse", robot=rid)
            case ["alive", role, ident]:
                return ParsedKey("alive", role=role, ident=ident)
            case ["stats", role, ident]:
                return ParsedKey("stats", role=role, ident=ident)
            case ["sim", *_rest] if _rest:
                return ParsedKey("sim")
        raise KeySpaceError(f"key {key!r} is not a Robot-Relay key")


def _name_or_star(name: str, what: str) -> str:
    return name if name == "*" else check_name(name, what)


def touches_sim(key_expr: str, prefix: str = DEFAULT_PREFIX) -> bool:
    """True if a key expression can receive simulator-only keys (used to guard operators)."""
    return intersects(key_expr, f"{prefix}/sim/**")
