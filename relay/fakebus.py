"""In-memory stand-ins for the network, for unit tests of operators.

* :class:`FakeBus` implements :class:`relay.bus.Bus` in one process: several runners may share
  one FakeBus as if it were a router. Delivery is synchronous in the publisher's thread.
* :class:`OperatorHarness` drives one operator without threads or a runner loop: feed it
  messages, fire its timers, ask its queryables, and read back what it published.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from relay import messages
from relay.bus import AliveCallback, QueryCallback, QueryRequest, SampleCallback
from relay.keyexpr import intersects
from relay.keys import Keys


@dataclass
class _Entry:
    key_expr: str
    callback: Any
    bus: FakeBus
    table: list[_Entry]
    on_undeclare: Callable[[], None] | None = None

    def undeclare(self) -> None:
        with self.bus._lock:
            if self in self.table:
                self.table.remove(self)
        if self.on_undeclare:
            self.on_undeclare()


@dataclass
class FakeBus:
    """A whole Zenoh network in one process; records every publication."""

    published: list[tuple[str, bytes]] = field(default_factory=list)
    _subs: list[_Entry] = field(default_factory=list)
    _queryables: list[_Entry] = field(default_factory=list)
    _tokens: list[_Entry] = field(default_factory=list)
    _watchers: list[_Entry] = field(default_factory=list)
    _lock: threading.RLock = field(default_factory=threading.RLock)
    closed: bool = False

    def publish(self, key: str, payload: bytes, *, latest_only: bool,
                bulk: bool = False) -> None:
        with self._lock:
            self.published.append((key, payload))
            targets = [e for e in self._subs if intersects(e.key_expr, key)]
        for entry in targets:
            entry.callback(key, payload)

    def subscribe(self, key_expr: str, callback: SampleCallback, *,
                  direct: bool = True) -> _Entry:
        return self._add(self._subs, key_expr, callback)

    def serve(self, key_expr: str, callback: QueryCallback) -> _Entry:
        return self._add(self._queryables, key_expr, callback)

    def query(self, selector: str, timeout_s: float = 2.0) -> list[tuple[str, bytes]]:
        key, _, params = selector.partition("?")
        replies: list[tuple[str, bytes]] = []
        finished = threading.Event()
        with self._lock:
            targets = [e for e in self._queryables if intersects(e.key_expr, key)]
        def reply(k: str, p: bytes) -> None:
            if not intersects(k, key):  # as Zenoh refuses such a reply
                raise ValueError(f"reply on {k} does not match the query {key}")
            replies.append((k, p))

        for entry in targets:
            finished.clear()
            entry.callback(QueryRequest(
                key=key, parameters=params,
                reply=reply,
                reply_err=lambda _text: None,
                done=finished.set,
            ))
            finished.wait(timeout_s)
        return replies

    def token(self, key: str) -> _Entry:
        entry = self._add(self._tokens, key, None)
        self._notify(key, True)
        entry.on_undeclare = lambda: self._notify(key, False)
        return entry

    def alive(self, key_expr: str, timeout_s: float = 2.0) -> list[str]:
        with self._lock:
            return sorted(e.key_expr for e in self._tokens if intersects(key_expr, e.key_expr))

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> _Entry:
        entry = self._add(self._watchers, key_expr, callback)
        for key in self.alive(key_expr):
            callback(key, True)
        return entry

    def has_subscribers(self, key: str) -> bool:
        with self._lock:
            return any(intersects(e.key_expr, key) for e in self._subs)

    def wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        return self.has_subscribers(key)  # delivery is synchronous: nothing to wait for

    def close(self) -> None:
        self.closed = True

    def decoded(self, key_expr: str = "**") -> list[tuple[str, Any]]:
        """Publications whose key matches ``key_expr``, decoded."""
        return [(k, messages.decode(p)) for k, p in self.published if intersects(key_expr, k)]

    def _add(self, table: list[_Entry], key_expr: str, callback: Any) -> _Entry:
        entry = _Entry(key_expr, callback, self, table)
        with self._lock:
            table.append(entry)
        return entry

    def _notify(self, key: str, alive: bool) -> None:
        with self._lock:
            targets = [e for e in self._watchers if intersects(e.key_expr, key)]
        for entry in targets:
            entry.callback(key, alive)


class OperatorHarness:
    """Run one operator's handlers synchronously (dora's MockNode, for Robot-Relay)."""

    def __init__(self, operator: Any, *, keys: Keys | None = None, ident: str = "test") -> None:
        from relay.runtime import Context, is_operator

        self.keys = keys or Keys()
        self.ctx = Context(keys=self.keys, role=getattr(operator, "role", "operator"),
                           ident=ident, forbid_sim=is_operator(operator))
        self.operator = operator
        operator.setup(self.ctx)
        self.outputs: list[tuple[str, Any]] = []

    def send(self, key: str, msg: Any) -> list[tuple[str, Any]]:
        """Deliver ``msg`` (a message, or raw bytes to test bad input) on ``key``."""
        payload = msg if isinstance(msg, bytes | bytearray) else messages.encode(msg)
        out: list[tuple[str, Any]] = []
        for sub in self.ctx.subscriptions:
            if intersects(sub.key_expr, key):
                out.extend(self.ctx.deliver(sub, key, bytes(payload)))
        self.outputs.extend(out)
        return out

    def tick(self, name: str | None = None) -> list[tuple[str, Any]]:
        """Fire every timer (or the one whose handler is named ``name``) once."""
        out: list[tuple[str, Any]] = []
        for timer in self.ctx.timers:
            if name is None or timer.handler.__name__ == name:
                out.extend(self.ctx.fire(timer))
        self.outputs.extend(out)
        return out

    def ask(self, selector: str) -> list[tuple[str, Any]]:
        key, _, params = selector.partition("?")
        out: list[tuple[str, Any]] = []
        for serve in self.ctx.served:
            if intersects(serve.key_expr, key):
                out.extend(self.ctx.answer(serve, key, params))
        return out

    @property
    def stop_code(self) -> int | None:
        return self.ctx.stop_code
