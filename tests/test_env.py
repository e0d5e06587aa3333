"""The divided-highway scenario: registration, gymnasium API, geometry, normal traffic."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.layouts import LAYOUTS
from envs.road import RoadGeometry


def test_registered_on_import_and_passes_check_env():
    env = gym.make(envs.ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_carriageways_keep_right_and_lane_ids_grow_away_from_divider():
    env = envs.DividedHighwayEnv()
    env.reset(seed=0)
    net = env.road.network
    east = net.graph["e0"]["e1"]
    west = net.graph["w0"]["w1"]
    assert [lane.start[1] for lane in east] == [3.0, 7.0]
    assert [lane.start[1] for lane in west] == [-3.0, -7.0]
    assert all(lane.heading == 0.0 for lane in east)
    assert all(abs(lane.heading) == pytest.approx(np.pi) for lane in west)
    # no edge leads from the end of one carriageway into the other (no U-turn)
    assert "e1" not in net.graph and "w1" not in net.graph


def test_vehicle_at_road_end_keeps_its_direction():
    env = envs.DividedHighwayEnv(
        config={
            "duration": 10.0,
            "scene": {
                "layout": "following",
                "behaviour": None,
                "intensity": 0.0,
                "onset": 0.0,
                "behaviour_duration": None,
            },
        }
    )
    env.reset(seed=3)
    for v in env.road.vehicles:  # move everyone close to the end of its carriageway
        lane = env.road.network.get_lane(v.lane_index)
        s, r = lane.local_coordinates(v.position)
        v.position = lane.position(lane.length - 30.0 + (s % 10), r)
    for _ in range(25):
        env.advance()
    for v in env.road.vehicles:
        assert np.cos(v.heading - env.road.network.get_lane(v.target_lane_index).heading) > 0.9


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_layouts_spawn_two_drivers_that_drive_without_crashing(layout):
    env = envs.DividedHighwayEnv(
        config={
            "duration": 12.0,
            "scene": {"layout": layout, "behaviour": None, "intensity": 0.0, "onset": 0.0, "behaviour_duration": None},
        }
    )
    geo = RoadGeometry()
    crashes = 0
    for seed in range(3):
        env.reset(seed=seed)
        assert [v.vid for v in env.road.vehicles] == [0, 1]
        for _ in range(60):
            env.advance()
        crashes += sum(v.crashed for v in env.road.vehicles)
        on_road_length = [v.position for v in env.road.vehicles if 0 <= v.position[0] <= geo.length]
        assert geo.on_paved(np.array(on_road_length)).all()
    assert crashes == 0


def test_same_seed_same_scene_and_drivers_differ():
    env = envs.DividedHighwayEnv(config={"background_vehicles": 10})
    env.reset(seed=7)
    a = [(v.position.copy(), v.params) for v in env.road.vehicles]
    env.reset(seed=7)
    b = [(v.position.copy(), v.params) for v in env.road.vehicles]
    assert all(np.array_equal(p, q) and s == t for (p, s), (q, t) in zip(a, b))
    speeds = {round(p.desired_speed, 3) for _, p in a}
    assert len(speeds) == len(a)  # every driver draws its own parameters


def test_agent_ego_is_controlled_and_not_recorded():
    env = gym.make(envs.ENV_ID, config={"ego": "agent", "background_vehicles": 4})
    env.reset(seed=0)
    ego = env.unwrapped.vehicle
    assert ego.recorded is False and ego in env.unwrapped.road.vehicles
    _, _, terminated, truncated, info = env.step(1)
    assert "speed" in info and isinstance(terminated, bool)


def test_invalid_config_is_a_clear_error():
    with pytest.raises(ValueError, match="lane_width"):
        envs.DividedHighwayEnv(config={"road": {**RoadGeometry().__dict__, "lane_width": 0.0}}).reset(seed=0)
    with pytest.raises(ValueError, match="unknown layout"):
        envs.DividedHighwayEnv(
            config={
                "scene": {
                    "layout": "zigzag",
                    "behaviour": None,
                    "intensity": 0.0,
                    "onset": 0.0,
                    "behaviour_duration": None,
                }
            }
        ).reset(seed=0)
