"""Fixtures: a real Zenoh router per test, client buses on it, child processes."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from support import Children, Router

from relay.bus import ZenohBus, ZenohOptions


@pytest.fixture
def router() -> Iterator[Router]:
    r = Router()
    yield r
    r.close()


@pytest.fixture
def make_bus(router: Router) -> Iterator[Callable[[], ZenohBus]]:
    """Open client buses on the test router; each is closed at teardown if still open."""
    buses: list[ZenohBus] = []

    def make() -> ZenohBus:
        bus = ZenohBus.open(ZenohOptions(mode="client", connect=(router.endpoint,),
                                         multicast_scouting=False), "test")
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        if not bus.session.is_closed():
            bus.close()


@pytest.fixture
def children() -> Iterator[Children]:
    c = Children()
    yield c
    c.close()
