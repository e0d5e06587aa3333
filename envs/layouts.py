"""Scene layouts: where the two interacting drivers of a scene start, and how fast they want to go.

A layout returns two :class:`Slot` s, the *subject* (who may become the acting vehicle)
and its *partner* (the neighbour an anomaly acts on), and adjusts their desired speeds so
the named manoeuvre happens (MAAD's normal manoeuvres: side by side, overtaking on the
left, following, opposite-direction traffic). Longitudinal positions ``s`` are measured
along each lane from its start, i.e. in the lane's direction of travel.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from envs.road import RoadGeometry
from policies.driver import DriverParams


@dataclass(frozen=True)
class Slot:
    direction: int  # +1 eastbound, -1 westbound
    lane_id: int  # 0 = next to the divider
    s: float  # [m] along the lane, from its start
    params: DriverParams
    start_speed: float | None = None  # [m/s] initial speed; None: the desired speed

    @property
    def speed(self) -> float:
        """[m/s] initial speed."""
        return self.params.desired_speed if self.start_speed is None else self.start_speed


Layout = Callable[[np.random.Generator, RoadGeometry, float, DriverParams, DriverParams], tuple[Slot, Slot]]
START = (40.0, 120.0)  # [m] range of the subject's start along its lane


def _with_speed(p: DriverParams, speed: float) -> DriverParams:
    return replace(p, desired_speed=float(speed))


def side_by_side(rng, geo, duration, a, b) -> tuple[Slot, Slot]:
    """Same direction, adjacent lanes, a few metres apart, nearly equal speeds."""
    d = int(rng.choice([1, -1]))
    lanes = rng.permutation(2)
    s = rng.uniform(*START)
    b = _with_speed(b, a.desired_speed + rng.normal(0.0, 0.3))
    return Slot(d, int(lanes[0]), s, a), Slot(d, int(lanes[1]), s + rng.uniform(-6.0, 6.0), b)


def _leader_and_faster_follower(rng, geo, a: DriverParams, b: DriverParams):
    """A slower leader and a faster follower in the right lane, the follower at or beyond its desired gap.

    The follower starts a little faster than the leader (not at its desired speed), so it
    neither brakes hard for the gap it starts in nor has passed before the scene begins.
    """
    d = int(rng.choice([1, -1]))
    lane = geo.lanes_per_direction - 1  # keep right: the slower car is in the right lane
    s = rng.uniform(*START)
    slow = _with_speed(b, min(b.desired_speed, a.desired_speed) - rng.uniform(0.0, 1.0))
    fast = _with_speed(a, slow.desired_speed + rng.uniform(3.0, 6.0))
    start = slow.desired_speed + rng.uniform(0.0, 2.0)
    gap = (fast.jam_gap + fast.time_headway * start) * rng.uniform(1.1, 1.8)
    return d, lane, s, gap, fast, slow, start


def overtake(rng, geo, duration, a, b) -> tuple[Slot, Slot]:
    """The subject, faster, closes in from behind in the right lane and overtakes on the left."""
    d, lane, s, gap, fast, slow, start = _leader_and_faster_follower(rng, geo, a, b)
    return Slot(d, lane, s, fast, start), Slot(d, lane, s + gap, slow)


def overtaken(rng, geo, duration, a, b) -> tuple[Slot, Slot]:
    """The subject drives slower in the right lane and its partner overtakes it."""
    d, lane, s, gap, fast, slow, start = _leader_and_faster_follower(rng, geo, a, b)
    return Slot(d, lane, s + gap, slow), Slot(d, lane, s, fast, start)


def following(rng, geo, duration, a, b) -> tuple[Slot, Slot]:
    """The subject follows its partner in the same lane at its own time gap, content not to overtake."""
    d = int(rng.choice([1, -1]))
    lane = int(rng.integers(geo.lanes_per_direction))
    s = rng.uniform(*START)
    lead = b
    # IDM needs a desired speed above the leader's to close up to a normal gap; a high
    # lane-change threshold makes this driver one who follows and never changes lane.
    follow = replace(a, desired_speed=float(lead.desired_speed + rng.uniform(5.0, 8.0)), lane_change_gain=float("inf"))
    gap = a.jam_gap + follow.time_headway * lead.desired_speed * rng.uniform(1.0, 1.3)
    return Slot(d, lane, s, follow, lead.desired_speed), Slot(d, lane, s + gap, lead)


def _oncoming(rng, geo, duration, a, b, partner_lane: int) -> tuple[Slot, Slot]:
    d = int(rng.choice([1, -1]))
    lane = int(rng.integers(geo.lanes_per_direction))
    s = rng.uniform(*START)
    meet = rng.uniform(0.3, 0.8) * duration  # [s] when the two pass each other
    s_partner = geo.length - s - (a.desired_speed + b.desired_speed) * meet
    return Slot(d, lane, s, a), Slot(-d, partner_lane, max(s_partner, START[0]), b)


def opposite(rng, geo, duration, a, b) -> tuple[Slot, Slot]:
    """The two drive in opposite carriageways and pass each other mid-episode."""
    return _oncoming(rng, geo, duration, a, b, int(rng.integers(geo.lanes_per_direction)))


def opposite_outer(rng, geo, duration, a, b) -> tuple[Slot, Slot]:
    """As :func:`opposite`, the partner in the outer lane of its carriageway (away from the divider)."""
    return _oncoming(rng, geo, duration, a, b, geo.lanes_per_direction - 1)


LAYOUTS: dict[str, Layout] = {
    "side_by_side": side_by_side,
    "overtake": overtake,
    "overtaken": overtaken,
    "following": following,
    "opposite": opposite,
    "opposite_outer": opposite_outer,
}
#: the layouts of normal scenes, drawn uniformly
NORMAL_LAYOUTS = ("side_by_side", "overtake", "overtaken", "following", "opposite")


def get_layout(name: str) -> Layout:
    try:
        return LAYOUTS[name]
    except KeyError:
        raise ValueError(f"unknown layout {name!r}; choose from {sorted(LAYOUTS)}") from None
