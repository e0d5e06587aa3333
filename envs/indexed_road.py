"""A highway-env :class:`Road` with the same trajectories and less work per frame at traffic scale.

highway-env's ``Road.neighbour_vehicles`` computes every vehicle's lane coordinates for each
query (a vehicle's leader and follower, once or more per vehicle per frame: O(n^2) per frame),
and ``Road.step`` runs the collision test on all pairs. :class:`IndexedRoad` keeps both
results exactly and does less:

- **Lanes sorted once per frame.** During :meth:`IndexedRoad.act` (when vehicles decide and
  nobody moves) the first query on a lane computes every entity's coordinates on it once,
  with the lane's own ``local_coordinates`` and ``on_lane`` (the stock code's arithmetic),
  and sorts them; each query is then a bisection. Ties are broken as the stock loop breaks
  them (the last of equal leaders, the first of equal followers, in road order). Outside
  ``act`` the stock search runs.
- **Closest lane by a cheap prefilter.** :class:`IndexedNetwork` computes the stock lane
  distance (lateral and longitudinal offset plus heading difference) of every straight lane
  in plain float arithmetic; the stock per-lane computation decides only between lanes
  within rounding of the best one.
- **A vectorised distance prefilter.** Pairs of vehicles farther apart than the stock
  sphere test's bound (plus a millimetre, far above rounding) cannot collide and are
  skipped; the rest go through the stock ``handle_collisions`` in the stock order, so
  impacts and crash flags are set exactly as before.

Roads with fewer than :data:`INDEX_FROM` vehicles keep the stock search and collision loop,
which cost less there than building the index.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right

import numpy as np
from highway_env.road.lane import AbstractLane, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.objects import Landmark, RoadObject

PREFILTER_MARGIN = 1e-3  # [m] added to the sphere bound so rounding never drops a pair the stock test keeps
CLOSEST_LANE_TOLERANCE = 1e-6  # [] relative: lanes this close to the best get the stock comparison
INDEX_FROM = 8  # vehicles: on emptier roads the stock searches cost less than building the index


class IndexedNetwork(RoadNetwork):
    """Drop-in :class:`RoadNetwork` with a cheaper closest-lane search on straight lanes, same answers."""

    def __init__(self) -> None:
        super().__init__()
        self._table: _StraightLanes | None = None

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        key = tuple(map(id, self.lanes_list()))
        if self._table is None or self._table.key != key:  # built once, rebuilt if lanes are added
            self._table = _StraightLanes(key, self.lanes_dict())
        found = self._table.closest(position, heading)
        return super().get_closest_lane_index(position, heading) if found is None else found


class _StraightLanes:
    """The geometry of a network's lanes as plain floats, when they are all straight."""

    def __init__(self, key: tuple, lanes: dict[LaneIndex, AbstractLane]) -> None:
        self.key = key
        self.indexes = list(lanes)
        self.lanes = list(lanes.values())
        straight = bool(self.lanes) and all(type(lane) is StraightLane for lane in self.lanes)
        self.rows = [_plain_geometry(lane) for lane in self.lanes] if straight else None

    def closest(self, position: np.ndarray, heading: float | None) -> LaneIndex | None:
        """The lane ``RoadNetwork.get_closest_lane_index`` picks, or None to leave it to that search.

        Scalar float arithmetic (a few numpy calls per lane cost more than the lanes) gives
        each lane's stock distance up to rounding; the stock computation decides among the
        lanes within tolerance of the best.
        """
        if self.rows is None:
            return None
        px, py = float(position[0]), float(position[1])
        h = None if heading is None else float(heading)
        distances = []
        for x0, y0, ux, uy, lx, ly, length, lane_heading in self.rows:
            dx, dy = px - x0, py - y0
            s = dx * ux + dy * uy
            d = abs(dx * lx + dy * ly) + max(s - length, 0.0) + max(-s, 0.0)
            if h is not None:
                d += abs((h - lane_heading + math.pi) % (2 * math.pi) - math.pi)
            distances.append(d)
        if not all(d == d for d in distances):  # NaN: leave it to the stock search
            return None
        best = min(distances)
        tolerance = CLOSEST_LANE_TOLERANCE * (1.0 + abs(best))
        candidates = [k for k, d in enumerate(distances) if d <= best + tolerance]
        if len(candidates) == 1:
            return self.indexes[candidates[0]]
        exact = [self.lanes[k].distance_with_heading(position, heading) for k in candidates]
        return self.indexes[candidates[int(np.argmin(exact))]]


def _plain_geometry(lane: StraightLane) -> tuple[float, ...]:
    """(start x, y, direction x, y, lateral direction x, y, length, heading) as Python floats."""
    return tuple(map(float, (*lane.start, *lane.direction, *lane.direction_lateral, lane.length, lane.heading)))


class IndexedRoad(Road):
    """Drop-in :class:`Road`: leader/follower search on lanes sorted per frame, prefiltered collisions."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._frame: _SortedLanes | None = None

    def act(self) -> None:
        if len(self.vehicles) < INDEX_FROM:
            return super().act()
        self._frame = _SortedLanes([o for o in self.vehicles + self.objects if not isinstance(o, Landmark)])
        try:
            super().act()
        finally:
            self._frame = None

    def neighbour_vehicles(self, vehicle, lane_index: LaneIndex = None):
        lane_index = lane_index or vehicle.lane_index
        if self._frame is None or not lane_index or self.neighbour_vehicles_connected_lanes:
            return super().neighbour_vehicles(vehicle, lane_index)
        return self._frame.neighbours(vehicle, self.network.get_lane(lane_index))

    def step(self, dt: float) -> None:
        if len(self.vehicles) < INDEX_FROM:
            return super().step(dt)
        for vehicle in self.vehicles:
            vehicle.step(dt)
        near = _near_pairs(self.vehicles, dt)
        for i, vehicle in enumerate(self.vehicles):
            for j in near[i]:
                vehicle.handle_collisions(self.vehicles[j], dt)
            for other in self.objects:
                vehicle.handle_collisions(other, dt)

    def __getstate__(self) -> dict:
        # A copy (deepcopy, pickle) never carries a frame's index: it would go stale as the copy moves.
        return {**self.__dict__, "_frame": None}


class _SortedLanes:
    """Per-frame entity coordinates along each queried lane, sorted by (s, road order)."""

    def __init__(self, entities: list) -> None:
        self.entities = entities
        self.lanes: dict[int, tuple[AbstractLane, list[float], list[int]]] = {}

    def _sorted(self, lane: AbstractLane) -> tuple[list[float], list[int]]:
        entry = self.lanes.get(id(lane))
        if entry is None:
            keyed = []
            for k, o in enumerate(self.entities):
                s, lat = lane.local_coordinates(o.position)
                if s == s and lane.on_lane(o.position, s, lat, margin=1):  # NaN never leads nor follows
                    keyed.append((s, k))
            keyed.sort()
            entry = (lane, [s for s, _ in keyed], [k for _, k in keyed])
            self.lanes[id(lane)] = entry
        return entry[1], entry[2]

    def neighbours(self, vehicle, lane: AbstractLane):
        """(leader, follower) of ``vehicle`` on ``lane``, as ``Road.neighbour_vehicles`` finds them."""
        s = lane.local_coordinates(vehicle.position)[0]
        if s != s:
            return None, None
        ss, ks = self._sorted(lane)
        ents = self.entities
        lo = bisect_left(ss, s)
        front = None
        j = lo
        while j < len(ss) and ents[ks[j]] is vehicle:
            j += 1
        if j < len(ss):
            last = bisect_right(ss, ss[j]) - 1  # the stock loop keeps the last of equal leaders
            front = ents[ks[last]] if ents[ks[last]] is not vehicle else ents[ks[last - 1]]
        rear = ents[ks[bisect_left(ss, ss[lo - 1])]] if lo > 0 else None  # and the first of equal followers
        return front, rear


def _stock_collisions(vehicle) -> bool:
    cls = type(vehicle)
    return cls.handle_collisions is RoadObject.handle_collisions and cls._is_colliding is RoadObject._is_colliding


def _near_pairs(vehicles: list, dt: float) -> list[np.ndarray]:
    """For each vehicle ``i``, the ``j > i`` (ascending) whose collision test can find anything.

    The stock test returns "no contact" when the centres are farther apart than
    ``(diagonal_i + diagonal_j) / 2 + speed_i * dt``; only those pairs are skipped, and only
    for vehicles that use the stock test.
    """
    n = len(vehicles)
    if n < 2:
        return [np.empty(0, dtype=int)] * n
    pos = np.array([v.position for v in vehicles], dtype=float)
    diag = np.array([v.diagonal for v in vehicles], dtype=float)
    reach = np.array([v.speed for v in vehicles], dtype=float) * dt
    delta = pos[:, None, :] - pos[None, :, :]
    dist = np.sqrt(delta[..., 0] ** 2 + delta[..., 1] ** 2)
    bound = (diag[:, None] + diag[None, :]) / 2 + reach[:, None] + PREFILTER_MARGIN
    near = ~(dist > bound)  # NaN positions or speeds stay in, as in the stock test
    near[~np.array([_stock_collisions(v) for v in vehicles])] = True
    near = np.triu(near, 1)
    return [np.flatnonzero(row) for row in near]
