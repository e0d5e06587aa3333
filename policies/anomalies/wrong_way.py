"""Wrong-way driving: crossing the divider and driving on against the oncoming lanes."""

from __future__ import annotations

import numpy as np
from highway_env.road.road import LaneIndex

from policies.anomalies.common import Anomaly, free_acceleration
from policies.behaviour import EgoPlacement, register
from policies.control import KP_LATERAL


def ramp(start: float, target: float, rate: float, elapsed: float) -> float:
    """Value moving from ``start`` towards ``target`` at ``rate`` [m/s] for ``elapsed`` [s], then holding."""
    step = rate * max(elapsed, 0.0)
    return target if abs(target - start) <= step else start + float(np.sign(target - start)) * step


@register
class WrongWay(Anomaly):
    """Cross the divider into the oncoming carriageway and drive on in its lane next to the divider.

    The driver keeps its direction of travel (no U-turn), so once across it drives against
    the lanes it occupies, until the episode ends (``until_end``). Its lateral reference
    moves from where it is at onset to the centre of the oncoming lane nearest to it at
    ``crossing_rate`` = 4 m/s (intensity 0) to 8 m/s (intensity 1); its speed goes to
    ``speed_factor`` = 0.75 to 1.0 times its desired speed. A custom controller is needed:
    it steers along the oncoming lane reversed, and its IDM looks ahead in its own
    direction of travel (it brakes for a vehicle coming towards it in its lane and ignores
    those behind it), which the stock IDM's leader search gets wrong.
    """

    name = "wrong_way"
    layouts = ("opposite_outer",)
    #: oncoming, in the lane next to the divider the driver crosses into, about 3-6 s before they meet
    ego = EgoPlacement(lanes=(0,), ahead=(140.0, 280.0), oncoming=True, layouts=("opposite_outer",))
    duration_range = (8.0, 16.0)  # [s] across after 1-1.5 s, then steadily against the traffic
    until_end = True

    @property
    def crossing_rate(self) -> float:
        """[m/s] lateral speed of the reference while crossing."""
        return self.scaled(4.0, 8.0)

    @property
    def speed_factor(self) -> float:
        """[] wrong-way speed over the driver's desired speed."""
        return self.scaled(0.75, 1.0)

    def start(self, driver) -> None:
        super().start(driver)
        self.target = self._oncoming_lane(driver)
        self._lateral0 = driver.road.network.get_lane(self.target).local_coordinates(driver.position)[1]

    def _oncoming_lane(self, driver) -> LaneIndex:
        """The lane nearest to the driver among those running against its direction."""
        candidates = [
            (abs(lane.local_coordinates(driver.position)[1]), ix)
            for ix, lane in self.all_lanes
            if np.cos(lane.heading_at(0.0) - driver.heading) < -0.5
        ]
        if not candidates:
            raise ValueError(f"{self.name}: the road has no lane in the opposite direction")
        return min(candidates)[1]

    def control(self, driver) -> dict:
        # The reference leads by the lateral controller's time constant, so the car moves at the rate at once.
        lateral = ramp(self._lateral0, 0.0, self.crossing_rate, self.elapsed(driver) + 1.0 / KP_LATERAL)
        acc = free_acceleration(driver.speed, self.speed_factor * driver.params.desired_speed)
        acc += self.braking(driver, self.lanes_ahead(driver, self.target))
        return self.command(driver, self.target, lateral, acc, reverse=True)
