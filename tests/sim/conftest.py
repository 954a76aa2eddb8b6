"""Shared fixtures for the simulator tests: the default world and a small test room."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import pytest

from edge.sim.scenario import Scenario, load_scenario, parse_scenario
from edge.sim.world import World

ROOM: dict[str, Any] = {
    "name": "test_room",
    "seed": 3,
    "rooms": [{"id": "room", "polygon": [[0, 0], [10, 0], [10, 6], [0, 6]],
               "floor": {"color": [150, 150, 150], "texture": "tiles"}}],
    "walls": [{"from": [0, 0], "to": [10, 0]}, {"from": [10, 0], "to": [10, 6]},
              {"from": [10, 6], "to": [0, 6]}, {"from": [0, 6], "to": [0, 0]}],
    "furniture": [{"id": "box", "center": [5, 3], "size": [1, 1], "height": 1.0,
                   "color": [200, 50, 50]}],
    "cameras": [{"id": "c", "position": [0.3, 3], "height": 1.6, "yaw_deg": 0,
                 "pitch_deg": 15, "fov_deg": 60, "prompt": [320, 400]}],
    "robot": {"start": {"x": 2, "y": 1.5}, "noise_linear_std": 0, "noise_angular_std": 0},
}


def room_scenario(**robot: Any) -> Scenario:
    """The test room, with robot fields overridden."""
    data = copy.deepcopy(ROOM)
    data["robot"].update(robot)
    return parse_scenario(data)


@pytest.fixture
def make_room() -> Callable[..., Scenario]:
    return room_scenario


@pytest.fixture(scope="session")
def default_scenario() -> Scenario:
    return load_scenario("default")


@pytest.fixture(scope="session")
def default_world(default_scenario: Scenario) -> World:
    return World.from_scenario(default_scenario)
