"""Record a live road into the dataset table, one row per vehicle per step."""

from __future__ import annotations

import copy
import weakref
from collections.abc import Callable, Sequence

import numpy as np
import pandas as pd

from envs.road import RoadGeometry
from policies.behaviour import BehaviourError, describe, hook_errors
from saber_sim.data.lanes import LaneGraph
from saber_sim.data.schema import ABNORMAL, IGNORE, NORMAL, conform


def recorded_vehicles(vehicles: Sequence) -> list:
    """The saber-sim drivers among ``vehicles`` (those marked ``recorded``)."""
    return [v for v in vehicles if getattr(v, "recorded", False)]


def own_ids(vehicles: Sequence) -> list[int]:
    """Each saber-sim driver's own ``vid``."""
    return [v.vid for v in vehicles]


class StableIds:
    """Vehicle ids for any highway-env road, stable while a vehicle is on it.

    A saber-sim driver keeps its own ``vid`` (>= 0); any other vehicle (highway-env's own
    traffic, an agent-controlled ego) gets the next id above every id given so far, in order
    of first appearance (road order), so the ids repeat across same-seed runs. Vehicles are
    held weakly: one removed from the road frees its entry.
    """

    def __init__(self) -> None:
        self._ids: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._next = 0

    def __call__(self, vehicles: Sequence) -> list[int]:
        new = [v for v in vehicles if v not in self._ids]
        if new:
            taken = set(self._ids.values())
            drivers = [v for v in new if getattr(v, "vid", -1) >= 0]
            for v in drivers:
                if v.vid in taken:
                    raise ValueError(f"vehicle id {v.vid} of a new driver is already taken; driver vids must be unique")
                self._ids[v] = v.vid
                taken.add(v.vid)
                self._next = max(self._next, v.vid + 1)
            for v in new:
                if v not in self._ids:
                    self._ids[v] = self._next
                    self._next += 1
        return [self._ids[v] for v in vehicles]

    def __deepcopy__(self, memo: dict) -> StableIds:
        """A copy whose ids follow the copies of the vehicles (weakref's own deep copy keeps the originals as keys)."""
        new = StableIds()
        memo[id(self)] = new
        new._ids = weakref.WeakKeyDictionary({copy.deepcopy(v, memo): i for v, i in self._ids.items()})
        new._next = self._next
        return new

    def __len__(self) -> int:
        """Vehicles holding an id (those still alive)."""
        return len(self._ids)


class Recorder:
    """Accumulates rows for the selected vehicles of ``road`` at each call of :meth:`record`.

    ``select(road.vehicles)`` picks the vehicles to record (default: the saber-sim drivers) and
    ``ids(vehicles)`` gives their ``vehicle_id`` (default: each driver's ``vid``). With a
    ``geometry``, vehicles outside ``[0, length]`` along the road have left the scene and are
    not recorded, and ``on_road`` is the paved surface of that geometry; without one (a road
    that is not saber-sim's divided highway) every selected vehicle is recorded and ``on_road``
    is the vehicle's own flag. ``vx, vy`` are position differences over ``dt`` from the
    previous step, or the simulator's velocity on a track's first row (a vehicle not recorded
    at the previous step), so tyre slip shows in them.
    """

    def __init__(
        self,
        road,
        geometry: RoadGeometry | None,
        dt: float,
        episode_id: int,
        block: float = 5.0,
        select: Callable[[Sequence], list] = recorded_vehicles,
        ids: Callable[[Sequence], list[int]] = own_ids,
    ) -> None:
        self.road = road
        self.geometry = geometry
        self.dt = dt
        self.episode_id = episode_id
        self.lanes = LaneGraph(road.network, block)
        self.select = select
        self.ids = ids
        self.last: dict[int, np.ndarray] = {}  #: positions of the previous step's vehicles [m], by id
        self._cols: dict[str, list] = {}
        self.steps = 0

    def vehicles(self) -> list:
        return self.select(self.road.vehicles)

    def rows(self, t: int) -> dict[str, np.ndarray] | None:
        """The columns of step ``t`` (time ``t * dt``) without storing them; None if no vehicle is in the scene."""
        vs = self.vehicles()
        if self.geometry is not None:
            vs = [v for v in vs if 0.0 <= v.position[0] <= self.geometry.length]
        if not vs:
            self.last = {}
            return None
        vids = self.ids(vs)
        pos = np.array([v.position for v in vs], dtype=float)
        vel = np.array(
            [(p - self.last[i]) / self.dt if i in self.last else v.velocity for v, i, p in zip(vs, vids, pos)]
        )
        self.last = dict(zip(vids, pos))
        nodes = self.lanes.nodes(pos)
        time_s = t * self.dt
        labels, behaviours, intensities = zip(*(self._label(v, time_s) for v in vs))
        on_road = self.geometry.on_paved(pos) if self.geometry is not None else [bool(v.on_road) for v in vs]
        cols = {
            "episode_id": np.full(len(vs), self.episode_id),
            "t": np.full(len(vs), t),
            "time_s": np.full(len(vs), time_s),
            "vehicle_id": vids,
            "x": pos[:, 0],
            "y": pos[:, 1],
            "vx": vel[:, 0],
            "vy": vel[:, 1],
            "heading": [_wrap(v.heading) for v in vs],
            "speed": [v.speed for v in vs],
            "on_road": on_road,
            "crashed": [bool(v.crashed) for v in vs],
            "lane_from": [ix[0] for ix in nodes.lane_index],
            "lane_to": [ix[1] for ix in nodes.lane_index],
            "lane_id": [ix[2] for ix in nodes.lane_index],
            "front_x": nodes.front[:, 0],
            "front_y": nodes.front[:, 1],
            "front_ok": nodes.front_ok,
            "left_x": nodes.left[:, 0],
            "left_y": nodes.left[:, 1],
            "left_ok": nodes.left_ok,
            "right_x": nodes.right[:, 0],
            "right_y": nodes.right[:, 1],
            "right_ok": nodes.right_ok,
            "label": labels,
            "behavior": behaviours,
            "intensity": intensities,
        }
        return {k: np.asarray(v) for k, v in cols.items()}

    def record(self, t: int) -> None:
        """Append the rows of step ``t`` (time ``t * dt``)."""
        cols = self.rows(t)
        if cols is None:
            return
        for k, v in cols.items():
            self._cols.setdefault(k, []).append(v)
        self.steps += 1

    @staticmethod
    def _label(v, time_s: float) -> tuple[int, str, float]:
        b = getattr(v, "behaviour", None)
        if b is None:
            return NORMAL, "normal", 0.0
        with hook_errors(b, "label"):
            label = IGNORE if v.crashed else b.label(time_s)
        if isinstance(label, bool) or label not in (NORMAL, ABNORMAL, IGNORE):
            raise BehaviourError(describe(b), "label", f"returned {label!r}; expected 0 normal, 1 abnormal or 2 ignore")
        return label, b.name, b.intensity

    def table(self) -> pd.DataFrame:
        """All recorded rows, in the dataset schema."""
        return conform(pd.DataFrame({k: np.concatenate(v) for k, v in self._cols.items()}))


def _wrap(angle: float) -> float:
    """Wrap to (-pi, pi]."""
    a = (angle + np.pi) % (2 * np.pi) - np.pi
    return float(np.pi if a == -np.pi else a)
