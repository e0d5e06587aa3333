"""Geometry of the straight divided highway and its lane graph.

Coordinates are highway-env's: x along the road [m], y across it [m], **y pointing down on
screen**. Traffic keeps right: the eastbound carriageway (+x) lies at y > 0, the westbound
one (-x) at y < 0, the divider centred on y = 0. In highway-env a lane's lateral axis is its
direction rotated by +90 degrees, i.e. to the driver's right, so lane id 0 of each
carriageway is the fast lane next to the divider and higher ids lie further right.

Each carriageway is its own directed edge of the :class:`RoadNetwork` ("e0"->"e1" eastbound,
"w0"->"w1" westbound), so `next_lane` never turns a vehicle into the other direction.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork

EASTBOUND = ("e0", "e1")
WESTBOUND = ("w0", "w1")


@dataclass(frozen=True)
class RoadGeometry:
    """Dimensions of a straight divided highway."""

    length: float = 1000.0  # [m]
    lane_width: float = 4.0  # [m]
    lanes_per_direction: int = 2
    divider_width: float = 2.0  # [m] median between the carriageways
    shoulder_width: float = 2.5  # [m] paved strip beyond each outer lane edge
    speed_limit: float = 33.3  # [m/s]

    def __post_init__(self) -> None:
        checks = {
            "length": _number(self.length) and 0 < self.length < math.inf,
            "lane_width": _number(self.lane_width) and 0 < self.lane_width < math.inf,
            "lanes_per_direction": isinstance(self.lanes_per_direction, numbers.Integral)
            and self.lanes_per_direction >= 1,
            "divider_width": _number(self.divider_width) and 0 <= self.divider_width < math.inf,
            "shoulder_width": _number(self.shoulder_width) and 0 <= self.shoulder_width < math.inf,
            "speed_limit": _number(self.speed_limit) and 0 < self.speed_limit < math.inf,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(
                f"invalid road geometry {bad}: length, lane_width and speed_limit must be finite numbers > 0, "
                f"lanes_per_direction an integer >= 1, divider and shoulder widths finite and >= 0 (got {asdict(self)})"
            )

    def lane_centre_y(self, direction: int, lane_id: int) -> float:
        """|y| of a lane centre grows away from the divider; sign by carriageway (+1 east, -1 west)."""
        return direction * (self.divider_width / 2 + self.lane_width * (lane_id + 0.5))

    @property
    def paved_half_width(self) -> float:
        """[m] from y = 0 to the outer edge of a shoulder."""
        return self.divider_width / 2 + self.lane_width * self.lanes_per_direction + self.shoulder_width

    def on_paved(self, positions: np.ndarray) -> np.ndarray:
        """Whether each (x, y) position lies on the paved surface (lanes, shoulders, divider)."""
        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        return (np.abs(p[:, 1]) <= self.paved_half_width) & (p[:, 0] >= 0) & (p[:, 0] <= self.length)


def _number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def edge_of(direction: int) -> tuple[str, str]:
    """Lane-graph edge of a carriageway: +1 eastbound, -1 westbound."""
    return EASTBOUND if direction > 0 else WESTBOUND


def build_network(geometry: RoadGeometry, network_class: type[RoadNetwork] = RoadNetwork) -> RoadNetwork:
    """The lane graph: one directed edge per carriageway, lanes numbered from the divider out."""
    net = network_class()
    n = geometry.lanes_per_direction
    c, s, none = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    for direction in (+1, -1):
        start_x, end_x = (0.0, geometry.length) if direction > 0 else (geometry.length, 0.0)
        for k in range(n):
            y = geometry.lane_centre_y(direction, k)
            left = c if k == 0 else s
            right = c if k == n - 1 else none
            lane = StraightLane(
                [start_x, y],
                [end_x, y],
                width=geometry.lane_width,
                line_types=(left, right),
                speed_limit=geometry.speed_limit,
            )
            net.add_lane(*edge_of(direction), lane)
    return net
