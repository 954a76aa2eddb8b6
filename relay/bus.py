"""The transport seen by the runtime: a small interface, a Zenoh implementation, a fake one.

The runtime never touches Zenoh directly; it talks to a :class:`Bus`. ``ZenohBus`` maps the
interface onto a Zenoh session; ``FakeBus`` (in :mod:`relay.fakebus`) is an in-memory bus for
unit tests. Payloads are bytes; encoding and decoding belong to the runtime.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

log = logging.getLogger("relay.bus")

#: callback(key, payload)
SampleCallback = Callable[[str, bytes], None]
#: callback(key, alive)
AliveCallback = Callable[[str, bool], None]


@dataclass
class QueryRequest:
    """One incoming query: answer with :meth:`reply` (any number of times), then :meth:`done`."""

    key: str  # the selector's key expression
    parameters: str  # the selector's parameters, e.g. "cam=3"
    reply: Callable[[str, bytes], None]
    reply_err: Callable[[str], None]
    done: Callable[[], None]


QueryCallback = Callable[[QueryRequest], None]


def answer_query(request: QueryRequest, answer: Callable[[], list[tuple[str, bytes]]],
                 expected: type[Exception], service: str,
                 count: Callable[[str, str], None]) -> None:
    """Reply to ``request`` with ``answer()``'s (key, payload) pairs. An ``expected`` error
    (a bad selector, an unknown camera) becomes an error reply with its message; any other
    exception an error reply naming ``service``, so a bug never leaves the querier waiting.
    ``count(kind, detail)`` records handled / decode_errors / handler_errors."""
    try:
        replies = answer()
    except expected as exc:
        request.reply_err(str(exc))
        count("decode_errors", str(exc))
    except Exception as exc:
        request.reply_err(f"{service} error: {type(exc).__name__}: {exc}")
        count("handler_errors", str(exc))
    else:
        for key, payload in replies:
            request.reply(key, payload)
        count("handled", "")
    finally:
        request.done()


class Handle(Protocol):
    def undeclare(self) -> None: ...


class Bus(Protocol):
    """What a process needs from the network."""

    def publish(self, key: str, payload: bytes, *, latest_only: bool,
                bulk: bool = False) -> None: ...

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle: ...

    def serve(self, key_expr: str, callback: QueryCallback) -> Handle: ...

    def query(self, selector: str, timeout_s: float = 2.0) -> list[tuple[str, bytes]]: ...

    def token(self, key: str) -> Handle: ...

    def alive(self, key_expr: str, timeout_s: float = 2.0) -> list[str]: ...

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> Handle: ...

    def has_subscribers(self, key: str) -> bool: ...

    def wait_for_subscribers(self, key: str, timeout_s: float) -> bool: ...

    def close(self) -> None: ...


class BusError(RuntimeError):
    """The network could not be reached or configured; the message is user-facing."""


# ---------------------------------------------------------------------------------------------
# Zenoh configuration: a json5 file per role plus --connect/--listen/--mode overrides.

ZENOH_MODES = ("peer", "client", "router")


def zenoh_config_dir() -> Path:
    """Where the shipped ``zenoh-config/*.json5`` files live."""
    env = os.environ.get("RELAY_ZENOH_CONFIG_DIR")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parents[1] / "zenoh-config"
    return here if here.is_dir() else Path.cwd() / "zenoh-config"


@dataclass(frozen=True)
class ZenohOptions:
    """How one process joins the Zenoh network (the standard flags of every command)."""

    config: str | None = None  # path of a json5 file; None = zenoh-config/<role>.json5 or <mode>
    mode: str | None = None  # peer | client | router; None = the file's mode
    connect: tuple[str, ...] = ()  # endpoints, e.g. tcp/192.168.1.10:7447
    listen: tuple[str, ...] = ()
    multicast_scouting: bool | None = None  # None = the file's setting

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in ZENOH_MODES:
            raise BusError(f"--mode must be one of {', '.join(ZENOH_MODES)}, got {self.mode!r}")
        for endpoint in (*self.connect, *self.listen):
            if "/" not in endpoint:
                raise BusError(f"endpoint {endpoint!r} must look like tcp/HOST:PORT")

    def resolve_file(self, role: str) -> Path | None:
        if self.config:
            path = Path(self.config)
            if not path.is_file():
                raise BusError(f"zenoh config file {path} does not exist")
            return path
        folder = zenoh_config_dir()
        for name in (role, self.mode or "client"):
            candidate = folder / f"{name}.json5"
            if candidate.is_file():
                return candidate
        return None

    def build(self, role: str) -> Any:
        import zenoh

        path = self.resolve_file(role)
        try:
            conf = zenoh.Config.from_file(str(path)) if path else zenoh.Config()
            if self.mode:
                conf.insert_json5("mode", json.dumps(self.mode))
            if self.connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
            if self.listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
            if self.multicast_scouting is not None:
                conf.insert_json5("scouting/multicast/enabled",
                                  json.dumps(self.multicast_scouting))
        except zenoh.ZError as exc:
            where = f" in {path}" if path else ""
            raise BusError(f"bad zenoh configuration{where}: {exc}") from None
        return conf


# ---------------------------------------------------------------------------------------------
# Zenoh implementation.


class ZenohBus:
    """A :class:`Bus` over one Zenoh session."""

    def __init__(self, session: Any) -> None:
        import zenoh

        self._z = zenoh
        self.session = session
        self._publishers: dict[tuple[str, bool, bool], Any] = {}

    @classmethod
    def open(cls, options: ZenohOptions, role: str) -> ZenohBus:
        import zenoh

        conf = options.build(role)
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as exc:
            text = str(exc).split(" at ", 1)[0]
            raise BusError(f"cannot join the Zenoh network: {text}") from None
        return cls(session)

    def _publisher(self, key: str, latest_only: bool, bulk: bool = True) -> Any:
        bulk = bulk or latest_only
        pub = self._publishers.get((key, latest_only, bulk))
        if pub is None:
            z = self._z
            # Images travel below commands: a 60 KB frame must not delay a cmd_vel.
            priority = z.Priority.DATA if bulk else z.Priority.INTERACTIVE_HIGH
            if latest_only:
                # Frames: drop under congestion rather than queue stale images.
                pub = self.session.declare_publisher(
                    key, congestion_control=z.CongestionControl.DROP,
                    reliability=z.Reliability.BEST_EFFORT, priority=priority, express=True)
            else:
                pub = self.session.declare_publisher(
                    key, congestion_control=z.CongestionControl.BLOCK,
                    reliability=z.Reliability.RELIABLE, priority=priority, express=True)
            self._publishers[key, latest_only, bulk] = pub
        return pub

    def publish(self, key: str, payload: bytes, *, latest_only: bool,
                bulk: bool = False) -> None:
        """``latest_only``: may be dropped under congestion; ``bulk``: large, low priority."""
        self._publisher(key, latest_only, bulk).put(payload)

    def subscribe(self, key_expr: str, callback: SampleCallback, *,
                  direct: bool = True) -> Handle:
        """``direct``: call ``callback`` on Zenoh's receive thread.

        Direct calls keep the arrival order across subscriptions (zenoh-python otherwise
        runs each subscription's callbacks on a thread of its own, so messages on different
        keys reach the caller in no fixed order), but the callback must be quick and must
        not publish: the runtime's only enqueues. Pass ``direct=False`` for anything else.
        """

        def on_sample(sample: Any) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        handler = self._z.handlers.Callback(on_sample, indirect=not direct)
        return self.session.declare_subscriber(key_expr, handler)

    def serve(self, key_expr: str, callback: QueryCallback) -> Handle:
        def on_query(query: Any) -> None:
            callback(QueryRequest(
                key=str(query.key_expr),
                parameters=str(query.parameters),
                reply=lambda key, payload: query.reply(key, payload),
                reply_err=lambda text: query.reply_err(text.encode()),
                done=query.drop,
            ))

        return self.session.declare_queryable(key_expr, on_query, complete=False)

    def query(self, selector: str, timeout_s: float = 2.0) -> list[tuple[str, bytes]]:
        replies = []
        for reply in self.session.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                replies.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            else:
                log.warning("query %s answered with an error: %s", selector,
                            reply.err.payload.to_string())
        return replies

    def token(self, key: str) -> Handle:
        return self.session.liveliness().declare_token(key)

    def alive(self, key_expr: str, timeout_s: float = 2.0) -> list[str]:
        return sorted(str(r.ok.key_expr) for r in
                      self.session.liveliness().get(key_expr, timeout=timeout_s)
                      if r.ok is not None)

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> Handle:
        put = self._z.SampleKind.PUT

        def on_sample(sample: Any) -> None:
            callback(str(sample.key_expr), sample.kind == put)

        return self.session.liveliness().declare_subscriber(key_expr, on_sample, history=True)

    def has_subscribers(self, key: str) -> bool:
        # The publisher stays declared, so its matching status follows the network.
        return bool(self._publisher(key, latest_only=True).matching_status.matching)

    def wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        """Block until some subscriber matches ``key`` (True) or the timeout passes (False).

        Uses the same publisher as :meth:`has_subscribers`, so once this returned True that
        one answers True at once too (a newly declared publisher learns its matches later).
        """
        matched = threading.Event()
        pub = self._publisher(key, latest_only=True)
        listener = pub.declare_matching_listener(
            lambda status: matched.set() if status.matching else None)
        try:
            return bool(pub.matching_status.matching) or matched.wait(timeout_s)
        finally:
            listener.undeclare()

    def close(self) -> None:
        for pub in self._publishers.values():
            with contextlib.suppress(self._z.ZError):
                pub.undeclare()
        self._publishers.clear()
        self.session.close()


def free_loopback_endpoint() -> str:
    """``tcp/127.0.0.1:<port>`` with a port that was free a moment ago (demos, tests)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def undeclare_all(handles: Sequence[Handle]) -> None:
    for handle in handles:
        try:
            handle.undeclare()
        except Exception as exc:  # closing must finish even if one entity is already gone
            log.debug("undeclare failed: %s", exc)
