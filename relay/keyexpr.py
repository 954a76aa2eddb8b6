"""Zenoh key-expression matching in pure Python (``*`` = one chunk, ``**`` = any chunks).

Used by the fake bus and by guards that must decide, without a Zenoh session, whether a
subscription could receive some key. Only the wildcard forms Robot-Relay builds are supported;
intra-chunk ``$*`` is treated as a literal.
"""

from __future__ import annotations

from functools import lru_cache


def intersects(a: str, b: str) -> bool:
    """True if some concrete key matches both key expressions."""
    return _intersects(tuple(a.split("/")), tuple(b.split("/")))


def matches(expr: str, key: str) -> bool:
    """True if the concrete ``key`` is matched by ``expr``."""
    return intersects(expr, key)


@lru_cache(maxsize=4096)
def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        rest = a or b
        return all(chunk == "**" for chunk in rest)
    if a[0] == "**":
        return _intersects(a[1:], b) or _intersects(a, b[1:])
    if b[0] == "**":
        return _intersects(a, b[1:]) or _intersects(a[1:], b)
    if a[0] == "*" or b[0] == "*" or a[0] == b[0]:
        return _intersects(a[1:], b[1:])
    return False
