import copy
from pathlib import Path

import json5
import pytest

from edge.sim.scenario import (
    ScenarioError,
    load_scenario,
    parse_scenario,
    polygon_is_simple,
    shipped_scenarios,
)
from edge.sim.world import World

DEFAULT = json5.loads((Path(__file__).parents[2] / "edge/sim/scenarios/default.json5").read_text())


def test_at_least_three_scenarios_ship():
    assert len(shipped_scenarios()) >= 3


@pytest.mark.parametrize("path", shipped_scenarios(), ids=lambda p: p.stem)
def test_shipped_scenarios_load_and_prompts_are_on_drivable_floor(path):
    sc = load_scenario(path)
    world = World.from_scenario(sc)
    for cam in sc.cameras:
        u, v = cam.prompt
        assert world.drivable_mask(cam.id)[round(v), round(u)] == 255, cam.id


def test_default_matches_paper_setup(default_scenario):
    sc = default_scenario
    assert [c.id for c in sc.cameras] == ["3", "4", "5", "6", "7", "8"]
    assert len([r for r in sc.rooms if r.id != "corridor"]) == 3
    for cam in sc.cameras:
        assert 2.2 <= cam.height <= 3.0
        assert 30 <= round(cam.pitch * 180 / 3.141592653589793) <= 70
    assert any(abs(c.roll) > 0 for c in sc.cameras)
    assert len({round(c.yaw, 2) for c in sc.cameras}) == len(sc.cameras)
    assert {v.id for v in sc.camera("5").virtual} == {"5a", "5b"}
    assert len({r.floor.texture for r in sc.rooms}) == len(sc.rooms)
    assert sc.robot.radius == 0.175


def _mutate(path, value=None, delete=False):
    data = copy.deepcopy(DEFAULT)
    *parents, last = path
    node = data
    for key in parents:
        node = node[key]
    if delete:
        del node[last]
    else:
        node[last] = value
    return data


@pytest.mark.parametrize(
    ("path", "value", "delete", "message"),
    [
        (["cameras", 2, "fov_deg"], 200, False,
         "cameras[2].fov_deg: must be in (10, 170), got 200"),
        (["cameras", 0, "height"], None, True, "cameras[0].height: missing required field"),
        (["cameras", 1, "pitch_deg"], "steep", False, "cameras[1].pitch_deg: must be a number"),
        (["cameras", 0, "zoom"], 2, False, "cameras[0].zoom: unknown key"),
        (["cameras", 3, "id"], "3", False, "cameras[3].id: duplicate id '3'"),
        (["cameras", 0, "prompt"], [700, 100], False, "cameras[0].prompt: must be inside"),
        (["rooms", 1, "polygon"], [[0, 0], [1, 1], [1, 0], [0, 1]], False,
         "rooms[1].polygon: must be a simple"),
        (["rooms", 0, "floor", "texture"], "marble", False, "rooms[0].floor.texture: must be one"),
        (["walls", 2, "openings"], [[5, 4]], False, "walls[2].openings[0]: must satisfy"),
        (["furniture", 0, "color"], [300, 0, 0], False, "furniture[0].color[0]: must be in"),
        (["robot", "max_linear"], True, False, "robot.max_linear: must be a number"),
        (["sensor", "jpeg_quality"], 0, False, "sensor.jpeg_quality: must be in [1, 100]"),
        (["lighting", "flux"], 1, False, "lighting.flux: unknown key"),
        (["cameras"], [], False, "cameras: needs at least 1"),
    ],
)
def test_bad_inputs_name_the_field(path, value, delete, message):
    with pytest.raises(ScenarioError) as e:
        parse_scenario(_mutate(path, value, delete))
    assert str(e.value).startswith(message), str(e.value)


def test_unknown_top_level_key_and_non_object():
    with pytest.raises(ScenarioError, match=r"^colour: unknown key"):
        parse_scenario({**DEFAULT, "colour": 1})
    with pytest.raises(ScenarioError, match="must be an object"):
        parse_scenario([1, 2])


def test_world_rejects_start_in_collision_and_camera_in_wall():
    with pytest.raises(ScenarioError, match=r"^robot\.start: pose collides"):
        World.from_scenario(parse_scenario(_mutate(["robot", "start"], {"x": 7.2, "y": -2.9})))
    with pytest.raises(ScenarioError, match=r"cameras\[0\].position"):
        World.from_scenario(parse_scenario(_mutate(["cameras", 0, "position"], [4.6, -2])))


def test_polygon_is_simple():
    assert polygon_is_simple([(0, 0), (2, 0), (2, 1), (1, 0.5), (0, 1)])
    assert not polygon_is_simple([(0, 0), (1, 1), (1, 0), (0, 1)])
    assert not polygon_is_simple([(0, 0), (1, 0), (2, 0)])
