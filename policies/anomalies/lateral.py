"""Lateral anomalies: spreading over a lane line."""
from __future__ import annotations

from policies.behaviour import Behaviour, register
from policies.control import speed_toward, steer_along


class _Spreading(Behaviour):
    """Straddle a lane line: drive with the centre offset by half a lane (intensity scales 0.3-0.6 lanes)."""

    side = +1  # +1 right, -1 left (lane lateral axis points right)

    def control(self, driver):
        lane = driver.road.network.get_lane(driver.lane_index)
        offset = self.side * lane.width_at(0.0) * (0.3 + 0.3 * self.intensity)
        return {"steering": steer_along(driver, lane, offset),
                "acceleration": speed_toward(driver, driver.params.desired_speed)}


@register
class RightSpreading(_Spreading):
    name = "right_spreading"
    side = +1


@register
class LeftSpreading(_Spreading):
    name = "left_spreading"
    side = -1
