"""A straight divided highway, two lanes per direction, with normal drivers and one optional anomaly.

Coordinates and the lane graph are described in :mod:`envs.road`. A scene is two
interacting drivers placed by a layout (:mod:`envs.layouts`), optionally background
traffic, and, for anomaly scenes, a behaviour (:mod:`policies.anomalies`) attached to the
layout's subject. Every recorded vehicle is a :class:`~policies.driver.NormalDriver`.

``"ego": "driver"`` makes the subject highway-env's controlled vehicle (its actions are
ignored: it drives itself, so it is a driver of the scene like any other). ``"ego": "agent"``
adds an agent-controlled ego in the eastbound carriageway that is not recorded.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.road.road import Road

from envs.layouts import NORMAL_LAYOUTS, Slot, get_layout
from envs.road import RoadGeometry, build_network, edge_of
from policies.behaviour import get_behaviour
from policies.driver import DriverDistribution, NormalDriver

MIN_SPAWN_GAP = 25.0  # [m] between background vehicles in one lane at spawn


class DividedHighwayEnv(AbstractEnv):
    """Divided highway scenario; see the module docstring."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "observation": {"type": "Kinematics"},
                "action": {"type": "DiscreteMetaAction"},
                "simulation_frequency": 15,  # [Hz]
                "policy_frequency": 5,  # [Hz] recording rate: ~5 m per step at highway speed
                "duration": 20.0,  # [s]
                "road": asdict(RoadGeometry()),  # see envs.road.RoadGeometry for units
                "drivers": DriverDistribution().to_dict(),  # see policies.driver.DriverDistribution
                "scene": {
                    "layout": None,  # a name from envs.layouts.LAYOUTS; None draws a normal layout
                    "behaviour": None,  # an anomaly behaviour name; None is a normal scene
                    "intensity": 0.5,  # [0, 1] mild to severe
                    "onset": 3.0,  # [s]
                    "behaviour_duration": None,  # [s]; None draws from the behaviour's range
                },
                "background_vehicles": 0,  # extra normal drivers on both carriageways
                "background_range": 400.0,  # [m] from each carriageway's start where they spawn
                "ego": "driver",  # "driver" or "agent" (see the module docstring)
                "collision_reward": -1.0,
                "reward_speed_range": [20, 30],  # [m/s]
                "screen_width": 900,  # [px]
                "screen_height": 200,  # [px]
                "centering_position": [0.3, 0.5],
                "scaling": 4.0,
            }
        )
        return config

    # -- scene ---------------------------------------------------------------------------
    @property
    def geometry(self) -> RoadGeometry:
        return RoadGeometry(**self.config["road"])

    def _reset(self) -> None:
        self._create_road()
        self._create_vehicles()

    def _create_road(self) -> None:
        self.road = Road(
            network=build_network(self.geometry),
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
        )

    def _create_vehicles(self) -> None:
        geo = self.geometry
        pop = DriverDistribution(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in self.config["drivers"].items()}
        )
        scene = dict(self.config["scene"])
        rng = self.np_random
        layout = scene["layout"] or NORMAL_LAYOUTS[int(rng.integers(len(NORMAL_LAYOUTS)))]
        subject_rng, partner_rng, behaviour_rng, background_rng = rng.spawn(4)
        a, b = pop.sample(subject_rng), pop.sample(partner_rng)
        subject_slot, partner_slot = get_layout(layout)(rng, geo, float(self.config["duration"]), a, b)
        self.road.vehicles = []
        subject = self._spawn(subject_slot, subject_rng, vid=0)
        partner = self._spawn(partner_slot, partner_rng, vid=1)
        self.scene = {
            "layout": layout,
            "behaviour": "normal",
            "intensity": 0.0,
            "onset": None,
            "duration": None,
            "acting_vid": None,
            "partner_vid": 1,
        }
        if scene["behaviour"] is not None:
            cls = get_behaviour(scene["behaviour"])
            if layout not in cls.layouts:
                raise ValueError(f"behaviour {cls.name!r} does not act in layout {layout!r}; use one of {cls.layouts}")
            duration = scene["behaviour_duration"] or float(behaviour_rng.uniform(*cls.duration_range))
            behaviour = cls(float(scene["intensity"]), float(scene["onset"]), duration, behaviour_rng)
            behaviour.partner = partner
            subject.attach(behaviour)
            self.scene.update(
                behaviour=cls.name,
                intensity=behaviour.intensity,
                onset=behaviour.onset,
                duration=duration,
                acting_vid=0,
            )
        self._spawn_background(background_rng, pop, first_vid=2)
        if self.config["ego"] == "agent":
            self._spawn_agent_ego(rng)
        elif self.config["ego"] == "driver":
            self.controlled_vehicles = [subject]
        else:
            raise ValueError(f"config 'ego' must be 'driver' or 'agent', got {self.config['ego']!r}")

    def _spawn(self, slot: Slot, rng: np.random.Generator, vid: int) -> NormalDriver:
        edge = edge_of(slot.direction)
        lane_index = (*edge, slot.lane_id)
        lane = self.road.network.get_lane(lane_index)
        v = NormalDriver(
            self.road,
            lane.position(slot.s, 0.0),
            lane.heading_at(slot.s),
            slot.speed,
            slot.params,
            rng,
            vid,
            target_lane_index=lane_index,
        )
        self.road.vehicles.append(v)
        return v

    def _free(self, lane, s: float, gap: float = MIN_SPAWN_GAP) -> bool:
        """Whether a vehicle fits at ``s`` on ``lane``: ``gap`` [m] from others in that lane, clear of the rest."""
        for v in self.road.vehicles:
            s_v, r_v = lane.local_coordinates(v.position)
            in_lane = abs(r_v) < lane.width_at(s_v) / 2
            if abs(s_v - s) < (gap if in_lane else 2 * v.LENGTH):
                return False
        return True

    def _spawn_background(self, rng: np.random.Generator, pop: DriverDistribution, first_vid: int) -> None:
        geo = self.geometry
        span = min(float(self.config["background_range"]), geo.length)
        vid = first_vid
        for _ in range(int(self.config["background_vehicles"])):
            for _attempt in range(50):
                direction = int(rng.choice([1, -1]))
                lane_id = int(rng.integers(geo.lanes_per_direction))
                s = float(rng.uniform(0.0, span))
                lane = self.road.network.get_lane((*edge_of(direction), lane_id))
                if self._free(lane, s):
                    driver_rng = rng.spawn(1)[0]
                    self._spawn(Slot(direction, lane_id, s, pop.sample(driver_rng)), driver_rng, vid)
                    vid += 1
                    break
            else:
                raise ValueError(
                    f"could not place {self.config['background_vehicles']} background vehicles in "
                    f"{span:.0f} m; lower 'background_vehicles' or raise 'background_range'"
                )

    def _spawn_agent_ego(self, rng: np.random.Generator) -> None:
        geo = self.geometry
        lane_index = (*edge_of(+1), geo.lanes_per_direction - 1)
        lane = self.road.network.get_lane(lane_index)
        for _attempt in range(100):
            s = float(rng.uniform(20.0, 200.0))
            if self._free(lane, s):
                break
        else:
            raise ValueError("no free spot for the agent ego; lower the traffic")
        ego = self.action_type.vehicle_class(self.road, lane.position(s, 0.0), lane.heading_at(s), 22.0)
        ego.vid = -1
        ego.recorded = False
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]

    # -- stepping ------------------------------------------------------------------------
    def advance(self) -> None:
        """One policy step of the simulation with no action and no observation (for recording)."""
        self.time += 1 / self.config["policy_frequency"]
        self._simulate(None)

    def _reward(self, action) -> float:
        if self.vehicle.crashed:
            return float(self.config["collision_reward"])
        forward = self.vehicle.speed * np.cos(self.vehicle.heading - self.vehicle.lane.heading_at(0.0))
        return float(np.clip(utils.lmap(forward, self.config["reward_speed_range"], [0, 1]), 0, 1))

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed)

    def _is_truncated(self) -> bool:
        return self.time >= self.config["duration"]
