"""Shared machinery of the built-in anomaly behaviours.

:class:`Anomaly` adds to :class:`~policies.behaviour.Behaviour` what most behaviours need:
the intensity scale, the lane the acting vehicle occupied at onset (by position alone, so
it stays fixed however far the vehicle drifts), position-only lane lookups of any vehicle,
and commands that steer along a lane while a longitudinal controller keeps clear of the
vehicle ahead in the vehicle's own direction of travel.

Longitudinal commands are built from the two terms of the Intelligent Driver Model: a
free-road term (or any other desired acceleration) plus the IDM interaction term with the
leader, which is <= 0 and makes every behaviour brake for what is in front of it.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.road import LaneIndex
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from policies.behaviour import Behaviour
from policies.control import lane_by_position, lane_indexes, speed_toward, steer_along

ACC = IDMVehicle.COMFORT_ACC_MAX  # [m/s2] IDM acceleration scale
BRAKE = -IDMVehicle.COMFORT_ACC_MIN  # [m/s2] IDM comfortable deceleration
ACC_MAX = IDMVehicle.ACC_MAX  # [m/s2] bound of every longitudinal command
LANE_MARGIN = 1.0  # [m] a vehicle counts as in a lane within half its width plus this (as highway-env)
LENGTH = Vehicle.LENGTH  # [m]
#: layouts for behaviours of a single driver: no neighbour level with it in the next lane at the start
SINGLE_DRIVER_LAYOUTS = ("following", "overtake", "overtaken", "opposite")


def free_acceleration(speed: float, target_speed: float) -> float:
    """IDM free-road term [m/s2] towards ``target_speed`` [m/s]."""
    return ACC * (1.0 - (max(speed, 0.0) / utils.not_zero(target_speed)) ** IDMVehicle.DELTA)


def interaction(speed: float, gap: float, closing: float, time_headway: float, jam_gap: float) -> float:
    """IDM interaction term [m/s2] (<= 0) for a leader ``gap`` [m] ahead (centre to centre).

    ``closing`` [m/s] is how fast the gap shrinks, ``time_headway`` [s] the desired time gap
    and ``jam_gap`` [m] the desired centre distance at standstill.
    """
    wanted = jam_gap + max(0.0, speed * time_headway + speed * closing / (2.0 * np.sqrt(ACC * BRAKE)))
    return -ACC * (wanted / utils.not_zero(max(gap, 0.0))) ** 2


def gap_along(rear: Vehicle, front: Vehicle) -> float:
    """[m] how far ``front`` is ahead of ``rear`` along ``front``'s lane (centre to centre, by position)."""
    lane = front.road.network.get_lane(lane_by_position(front.road.network, front.position))
    return lane.local_coordinates(front.position)[0] - lane.local_coordinates(rear.position)[0]


class Anomaly(Behaviour):
    """Base of the built-in behaviours: intensity scale, onset lane and lane-following commands.

    At onset it records the lane the vehicle occupies (``lane_index``/``lane``, by position)
    and makes it the driver's target lane, so normal driving resumes there.
    """

    def scaled(self, mild: float, severe: float) -> float:
        """This behaviour's value of a parameter that goes linearly from ``mild`` (intensity 0) to ``severe`` (1)."""
        return mild + (severe - mild) * self.intensity

    def start(self, driver) -> None:
        self.lane_network = driver.road.network
        self.all_lanes = [(ix, self.lane_network.get_lane(ix)) for ix in lane_indexes(self.lane_network)]
        self.lane_index = self.lane_of(driver)
        self.lane = driver.road.network.get_lane(self.lane_index)
        driver.target_lane_index = self.lane_index
        self._clock = driver.clock

    def tick(self, driver) -> float:
        """[s] since the previous call (or onset): the time step of stateful controllers."""
        dt, self._clock = driver.clock - self._clock, driver.clock
        return dt

    def elapsed(self, driver) -> float:
        """[s] since onset."""
        return driver.clock - self.onset

    def lane_of(self, vehicle: Vehicle) -> LaneIndex:
        """Lane a vehicle occupies, by position alone (no heading term)."""
        return lane_by_position(vehicle.road.network, vehicle.position)

    def lane_beside(self, lane_index: LaneIndex, side: int) -> LaneIndex:
        """Adjacent lane of the same carriageway, ``side`` +1 to the right, -1 to the left."""
        a, b, i = lane_index
        j = i + side
        if not 0 <= j < len(self.lane_network.graph[a][b]):
            raise ValueError(f"{self.name}: no lane {'right' if side > 0 else 'left'} of {lane_index}")
        return a, b, j

    def along(self, vehicle: Vehicle) -> tuple[float, float]:
        """(longitudinal, lateral) coordinates [m] of a vehicle on the onset lane."""
        return self.lane.local_coordinates(vehicle.position)

    def steer(self, driver, lane_index: LaneIndex, lateral: float = 0.0, reverse: bool = False) -> float:
        """Steering [rad] along ``lane_index`` at ``lateral`` [m]; the lane becomes the driver's target lane."""
        driver.target_lane_index = lane_index
        return steer_along(driver, driver.road.network.get_lane(lane_index), lateral, reverse)

    def leader(self, driver, lane_index: LaneIndex) -> tuple[float, float] | None:
        """(gap [m] centre to centre, closing speed [m/s]) of the nearest vehicle ahead in a lane.

        "Ahead" is in the driver's own direction of travel along the lane (against the lane
        for a wrong-way driver); vehicles behind it are ignored.
        """
        lane = driver.road.network.get_lane(lane_index)
        s, _ = lane.local_coordinates(driver.position)
        direction = lane.direction if np.cos(driver.heading - lane.heading_at(s)) >= 0 else -lane.direction
        best = None
        for v in driver.road.vehicles:
            if v is driver:
                continue
            s_v, r_v = lane.local_coordinates(v.position)
            gap = float(np.dot(v.position - driver.position, direction))
            if abs(r_v) <= lane.width_at(s_v) / 2 + LANE_MARGIN and gap > 0 and (best is None or gap < best[0]):
                best = (gap, float(np.dot(driver.velocity - v.velocity, direction)))
        return best

    def braking(
        self, driver, lanes: list[LaneIndex], time_headway: float | None = None, jam_gap: float | None = None
    ) -> float:
        """Strongest IDM interaction term [m/s2] over the leaders in ``lanes`` (0 with none).

        Headway [s] and jam gap [m] default to the driver's own.
        """
        th = driver.params.time_headway if time_headway is None else time_headway
        s0 = driver.params.jam_gap if jam_gap is None else jam_gap
        terms = [
            interaction(driver.speed, gap, closing, th, s0)
            for gap, closing in filter(None, (self.leader(driver, ix) for ix in lanes))
        ]
        return min(terms, default=0.0)

    def cruise(self, driver, lane_index: LaneIndex, target_speed: float | None = None, lateral: float = 0.0) -> dict:
        """Command that follows ``lane_index`` at ``lateral`` [m] with the IDM towards ``target_speed`` [m/s].

        The target speed defaults to the driver's desired speed; headway and jam gap are its own.
        """
        speed = driver.params.desired_speed if target_speed is None else target_speed
        acc = free_acceleration(driver.speed, speed) + self.braking(driver, self.lanes_ahead(driver, lane_index))
        return self.command(driver, lane_index, lateral, acc)

    def push(self, driver, lane_index: LaneIndex, target_speed: float, limit: float, lateral: float = 0.0) -> dict:
        """Command that follows ``lane_index`` and reaches ``target_speed`` [m/s] at up to ``limit`` [m/s2].

        Unlike :meth:`cruise` the speed is reached hard and fast, still braking for the
        leaders in the lanes the car heads for or overlaps, with an aggressive 0.3 s headway.
        """
        acc = speed_toward(driver, target_speed, limit=limit) + self.braking(
            driver, self.lanes_ahead(driver, lane_index), time_headway=0.3, jam_gap=LENGTH + 2.0
        )
        return self.command(driver, lane_index, lateral, acc)

    def command(
        self, driver, lane_index: LaneIndex, lateral: float, acceleration: float, reverse: bool = False
    ) -> dict:
        """The action dict: steering along ``lane_index`` (see :meth:`steer`), acceleration bounded to +-6 m/s2."""
        return {
            "steering": self.steer(driver, lane_index, lateral, reverse),
            "acceleration": float(np.clip(acceleration, -ACC_MAX, ACC_MAX)),
        }

    def lanes_ahead(self, driver, lane_index: LaneIndex) -> list[LaneIndex]:
        """Lanes whose leaders matter while heading for ``lane_index``: it and every lane the body overlaps."""
        covered = [
            ix
            for ix, lane in self.all_lanes
            if abs(lane.local_coordinates(driver.position)[1]) < lane.width_at(0.0) / 2 + driver.WIDTH / 2
        ]
        return list(dict.fromkeys([lane_index, *covered]))


class PartnerAnomaly(Anomaly):
    """A behaviour that acts on the scene's partner (``self.partner``)."""

    def start(self, driver) -> None:
        if self.partner is None:
            raise ValueError(f"{self.name} acts on a partner vehicle; the scene has none")
        super().start(driver)

    def ahead_of_partner(self, driver) -> float:
        """[m] centre distance from the partner forward to the driver (negative: the partner is ahead)."""
        return self.along(driver)[0] - self.along(self.partner)[0]
