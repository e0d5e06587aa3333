"""Record a live divided-highway road into the dataset table, one row per vehicle per step."""
from __future__ import annotations

import numpy as np
import pandas as pd

from envs.road import RoadGeometry
from saber_sim.data.schema import ABNORMAL, IGNORE, NORMAL, conform
from saber_sim.lanes import LaneGraph


class Recorder:
    """Accumulates rows for the recorded vehicles of ``road`` at each call of :meth:`record`.

    Vehicles outside ``[0, length]`` along the road have left the scene and are not recorded.
    ``vx, vy`` are position differences over ``dt`` (the simulator's velocity on a vehicle's
    first row), so tyre slip shows in them.
    """

    def __init__(self, road, geometry: RoadGeometry, dt: float, episode_id: int, block: float = 5.0) -> None:
        self.road = road
        self.geometry = geometry
        self.dt = dt
        self.episode_id = episode_id
        self.lanes = LaneGraph(road.network, block)
        self._last: dict[int, np.ndarray] = {}
        self._cols: dict[str, list] = {}
        self.steps = 0

    def vehicles(self) -> list:
        return [v for v in self.road.vehicles if getattr(v, "recorded", False)]

    def record(self, t: int) -> None:
        """Append the rows of step ``t`` (time ``t * dt``)."""
        vs = [v for v in self.vehicles() if 0.0 <= v.position[0] <= self.geometry.length]
        if not vs:
            return
        pos = np.array([v.position for v in vs], dtype=float)
        vel = np.array(
            [(p - self._last[v.vid]) / self.dt if v.vid in self._last else v.velocity for v, p in zip(vs, pos)]
        )
        for v, p in zip(vs, pos):
            self._last[v.vid] = p.copy()
        nodes = self.lanes.nodes(pos)
        time_s = t * self.dt
        labels, behaviours, intensities = zip(*(self._label(v, time_s) for v in vs))
        cols = {
            "episode_id": np.full(len(vs), self.episode_id),
            "t": np.full(len(vs), t),
            "time_s": np.full(len(vs), time_s),
            "vehicle_id": [v.vid for v in vs],
            "x": pos[:, 0], "y": pos[:, 1], "vx": vel[:, 0], "vy": vel[:, 1],
            "heading": [_wrap(v.heading) for v in vs],
            "speed": [v.speed for v in vs],
            "on_road": self.geometry.on_paved(pos),
            "crashed": [bool(v.crashed) for v in vs],
            "lane_from": [ix[0] for ix in nodes.lane_index],
            "lane_to": [ix[1] for ix in nodes.lane_index],
            "lane_id": [ix[2] for ix in nodes.lane_index],
            "front_x": nodes.front[:, 0], "front_y": nodes.front[:, 1], "front_ok": nodes.front_ok,
            "left_x": nodes.left[:, 0], "left_y": nodes.left[:, 1], "left_ok": nodes.left_ok,
            "right_x": nodes.right[:, 0], "right_y": nodes.right[:, 1], "right_ok": nodes.right_ok,
            "label": labels, "behavior": behaviours, "intensity": intensities,
        }
        for k, v in cols.items():
            self._cols.setdefault(k, []).append(np.asarray(v))
        self.steps += 1

    @staticmethod
    def _label(v, time_s: float) -> tuple[int, str, float]:
        b = getattr(v, "behaviour", None)
        if b is None:
            return NORMAL, "normal", 0.0
        label = IGNORE if v.crashed else b.label(time_s)
        if label not in (NORMAL, ABNORMAL, IGNORE):
            raise ValueError(f"behaviour {b.name!r} returned label {label!r}; labels are 0, 1 or 2")
        return label, b.name, b.intensity

    def table(self) -> pd.DataFrame:
        """All recorded rows, in the dataset schema."""
        return conform(pd.DataFrame({k: np.concatenate(v) for k, v in self._cols.items()}))


def _wrap(angle: float) -> float:
    """Wrap to (-pi, pi]."""
    a = (angle + np.pi) % (2 * np.pi) - np.pi
    return float(np.pi if a == -np.pi else a)
