"""Low-level controllers shared by the normal driver and the anomaly behaviours."""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

TAU_PURSUIT = 0.1  # [s] look-ahead time of the heading reference
KP_LATERAL = 1 / 0.6  # [1/s] lateral position gain
KP_HEADING = 1 / 0.2  # [1/s] heading gain
MAX_STEERING = np.pi / 3  # [rad]


def steer_along(
    vehicle: Vehicle,
    lane: AbstractLane,
    lateral: float = 0.0,
    reverse: bool = False,
    max_lateral_speed: float | None = None,
    lateral_speed: float = 0.0,
) -> float:
    """Steering angle [rad] that tracks ``lane`` at lateral offset ``lateral`` [m].

    ``reverse`` drives along the lane against its direction (wrong-way): the heading
    reference is turned by pi and the lateral offset is still measured in the lane's frame.
    A proportional lateral controller, plus ``lateral_speed`` [m/s] (how fast a moving
    reference offset moves), gives a lateral speed command (bounded by ``max_lateral_speed``
    [m/s] if given), converted to a heading reference, tracked by a proportional heading
    controller (as highway-env's).
    """
    s, r = lane.local_coordinates(vehicle.position)
    sign = -1.0 if reverse else 1.0
    speed = utils.not_zero(abs(vehicle.speed))
    lane_heading = lane.heading_at(s + sign * speed * TAU_PURSUIT) + (np.pi if reverse else 0.0)
    lateral_speed = lateral_speed - KP_LATERAL * (r - lateral)
    if max_lateral_speed is not None:
        lateral_speed = _clip(lateral_speed, -max_lateral_speed, max_lateral_speed)
    # Seen from a car going against the lane, the lane's lateral axis points to its left.
    heading_ref = lane_heading + sign * _clip(np.arcsin(_clip(lateral_speed / speed, -1, 1)), -np.pi / 4, np.pi / 4)
    return steering_for_heading(vehicle, heading_ref)


def steering_for_heading(vehicle: Vehicle, heading_ref: float) -> float:
    """Steering angle [rad] that turns the vehicle towards ``heading_ref`` [rad]."""
    speed = utils.not_zero(abs(vehicle.speed))
    heading_rate = KP_HEADING * utils.wrap_to_pi(heading_ref - vehicle.heading)
    slip = np.arcsin(_clip(vehicle.LENGTH / 2 / speed * heading_rate, -1, 1))
    return _clip(np.arctan(2 * np.tan(slip)), -MAX_STEERING, MAX_STEERING)


def speed_toward(vehicle: Vehicle, target_speed: float, gain: float = 1 / 0.6, limit: float = 6.0) -> float:
    """Proportional acceleration command [m/s2] towards ``target_speed`` [m/s], bounded by ``limit``."""
    return _clip(gain * (target_speed - vehicle.speed), -limit, limit)


def _clip(x: float, low: float, high: float) -> float:
    """``np.clip`` of a scalar as a Python float (NaN stays NaN), without numpy's per-call cost: these run every
    frame for every car."""
    return float(min(max(x, low), high))


def lane_by_position(network: RoadNetwork, position: np.ndarray) -> LaneIndex:
    """Index of the lane a position occupies, by position alone (highway-env's ``AbstractLane.distance``).

    Unlike ``RoadNetwork.get_closest_lane_index`` there is no heading term, which would put a
    wrong-way car near the divider on the other carriageway. ``saber_sim.data.lanes.LaneGraph``
    computes the same distance vectorised over vehicles.
    """
    return min(lane_indexes(network), key=lambda ix: network.get_lane(ix).distance(position))


def lane_indexes(network: RoadNetwork) -> list[LaneIndex]:
    """Every lane index of a road network, in graph order."""
    return [(a, b, i) for a, to in network.graph.items() for b, lanes in to.items() for i in range(len(lanes))]
