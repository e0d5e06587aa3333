"""Ego policies for closed-loop runs: the one protocol (:class:`Ego`), passive, and reactive to warnings.

The built-in egos drive the agent-controlled ego of :class:`~envs.divided_highway.DividedHighwayEnv`
(``"ego": "agent"``) through highway-env's ``ContinuousAction`` (:data:`CONTINUOUS`): at every
policy step they set the acceleration [m/s2] and the steering angle [rad] of a kinematic
vehicle, held for the step. They steer along a *target lane* of their own carriageway with the
normal drivers' lane-keeping law (:func:`policies.control.steer_along`); a lane change is a new
target lane, kept on the vehicle as ``target_lane_index`` (as highway-env's controlled vehicles
keep theirs: what a behaviour watching the ego's intention reads, like an indicator). They read
the road and the ego from the env and get, as an input, the ids of the vehicles they are warned
about (``warned``): an alarm rule's output for a detector-driven ego, the ground truth for an
oracle. They never run a detector. An id is the road vehicle whose
``vid`` equals it (saber-sim drivers); the ego itself and vehicles without a ``vid`` are never
reacted to. The ego's wanted speed is the env's ``ego_cruise_speed`` [m/s] where it has one (the
speed the ego's placement gives it), else ``cruise_speed``.

Geometry is measured in the frame of the ego's current lane: ``s`` along it, ``r`` across it
[m]. A vehicle is *in a lane* when its centre lies within half a lane width of that lane's
centre line, whatever its carriageway or heading (a wrong-way driver in the ego's lane counts).

Normal driving (:class:`PassiveEgo`, and :class:`ReactiveEgo` while warned about nothing) is
lane keeping with adaptive cruise control and overtaking, within an ACC's comfort bounds
(``comfort_brake``, ``comfort_acceleration``):

1. acceleration: the least of the speed term ``KP_SPEED (v_wanted - v)`` and, with a leader in
   the lane (a vehicle ahead driving the lane's way: like an ACC, normal driving does not brake
   for oncoming traffic), the constant-time-gap term ``GAP_GAIN (gap - time_headway v) + SPEED_GAIN (v_leader - v)``
   (``gap`` the bumper gap [m], speeds along the lane [m/s]);
2. overtake: a leader within ``overtake_gap`` [m] drives at least ``overtake_margin`` [m/s]
   slower than the cruise speed, the lane to the left (same carriageway) is free
   (:meth:`PassiveEgo.lane_free`) and no lane change is under way (the ego is within ``SETTLED``
   [m] of its target lane's centre line): that lane becomes the target.

The ego holds its lane otherwise (no keep-right move): it stays where the scene placed it.

Reaction (:class:`ReactiveEgo`), to the nearest warned vehicle within ``react_range`` [m] along
the lane, with the full authority of :data:`ACCELERATION_RANGE` and no overtaking. A lane it moves
to must be *clear* (:meth:`ReactiveEgo.lane_clear`), a stricter test than normal driving's free
lane: no body overlapping the lane at a bumper gap below ``lane_change_gap`` [m] (a car straddling
the line counts in both lanes), no vehicle in it closing in on the ego, from behind or ahead, so
fast that braking at ``comfort_brake`` would not stop the closing before the bodies meet (the
follower braking only from ``LANE_ENTRY`` [s] on, when the ego's centre is across the line, and a
car ahead going on slowing as it slows now, to a stop at most: :func:`least_gap`), and the
threat's body reaching into it neither in ``horizon`` nor when the ego draws level with it. The vehicle is
a *threat* when its body, projected at its lateral closing speed for ``horizon`` [s], comes within
``reach`` [m] of the ego's sideways (:func:`relative`); a warned vehicle that is no threat leaves
normal driving unchanged but for the overtaking. A threat the ego has reacted to stays warned for
``hold`` [s] after its last warning, as a driver keeps watching a car it was warned about: a car
that ends its manoeuvre astride a line, where normal driving's cruise control (which follows cars
by their centre) does not see it, is still held back from. The reaction to a threat follows its
geometry:

1. oncoming (heading against the ego, closing): **move away** to the clear lane of the ego's
   carriageway furthest, by at least ``LATERAL_MARGIN`` [m], from where the threat will be
   sideways when they meet; if the lane the ego is in or heads for still meets it, **brake to a
   stop**;
2. ahead (lengthwise clear, in front): **hold back**: follow it with ``react_headway`` [s],
   whatever lane it is in, never passing it, braking as hard as needed to stay ``MIN_GAP`` [m]
   behind it (``closing^2 / (2 (gap - MIN_GAP))``); while closing in on it, also **move away** to
   a clear lane as in rule 1, from where it will be in ``horizon`` (a car crossing the ego's lane
   in front of it is passed behind);
3. beside (overlapping lengthwise): **move away** to a clear lane of the ego's carriageway on the
   far side of it; where there is none, **get clear lengthwise** the quicker way, ahead at the
   full acceleration of :data:`ACCELERATION_RANGE` or behind at its full braking: a warned vehicle
   beside can be across the line within a second. Ahead is timed at the current passing speed (a
   car chasing the ego, a pusher aligning with it, may match its acceleration), behind at full
   braking from it (:func:`clearing_time`; none brakes harder than the ego does): an ego passing
   a slower car drives on past it, one level with a car drops behind;
4. behind (lengthwise clear, in the back): **let pass**: a threat closing in in the ego's lane
   moves the ego away to a clear neighbour lane (as in rule 1) where normal driving would not
   brake for a leader (a tailgater may follow it there), once per threat (one that follows it
   there is not run from again); else normal driving, overtaking included.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from highway_env import utils

from policies.control import MAX_STEERING, steer_along

#: [m/s] the protocol's default action config's DiscreteMetaAction target speeds, 1 m/s apart; its SLOWER
#: lowers the target to one below the current speed, which brakes at about 1.5 m/s2
TARGET_SPEEDS = tuple(float(v) for v in range(0, 41))
#: [m/s2] the built-in egos' braking (an emergency stop on dry asphalt) and acceleration authority
ACCELERATION_RANGE = (-8.0, 4.0)
SPEED_RANGE = (0.0, 40.0)  # [m/s] no reversing; highway-env's top speed
#: the built-in egos' action config: [acceleration, steering] scaled to [-1, 1]
CONTINUOUS = {
    "type": "ContinuousAction",
    "acceleration_range": list(ACCELERATION_RANGE),
    "steering_range": [-MAX_STEERING, MAX_STEERING],
    "speed_range": list(SPEED_RANGE),
}
CRUISE_SPEED = 25.0  # [m/s] an ego's wanted speed where the scene gives none
KP_SPEED = 1 / 0.6  # [1/s] speed term of normal driving (highway-env's controlled vehicles' gain)
GAP_GAIN = 0.25  # [1/s2] constant-time-gap term: acceleration per metre of gap error
SPEED_GAIN = 0.75  # [1/s] and per m/s slower than the leader
LATERAL_MARGIN = 1.0  # [m] a lane change away must gain at least this much lateral distance
MIN_GAP = 2.0  # [m] the least bumper gap a reacting ego keeps to a threat lengthwise
SETTLED = 0.5  # [m] a lane change is over once the ego is this close to its target lane's centre line
#: [s] a move to a neighbour lane takes the ego's centre across the line in two policy steps at 5 Hz; until then
#: neither its cruise control nor the new lane's cars behind it follow the other
LANE_ENTRY = 0.4


def in_lane(lane, position: np.ndarray) -> bool:
    """Whether a centre ``position`` [m] lies within half a lane width of ``lane``'s centre line."""
    s, r = lane.local_coordinates(position)
    return abs(r) < lane.width_at(s) / 2


def overlaps_lane(lane, vehicle, at: np.ndarray | None = None) -> bool:
    """Whether ``vehicle``'s body (or its body moved to ``at`` [m]) reaches into ``lane`` sideways, its centre within
    half a lane and half a body width of the lane's centre line: a car straddling a line is in both lanes."""
    s, r = lane.local_coordinates(vehicle.position if at is None else at)
    return abs(r) < (lane.width_at(s) + vehicle.WIDTH) / 2


def clearing_time(distance: float, speed: float, acceleration: float) -> float:
    """[s] until a relative displacement of ``distance`` [m] is covered from relative ``speed`` [m/s] at constant
    ``acceleration`` [m/s2] > 0 (0 where it already is)."""
    if distance <= 0:
        return 0.0
    return (-speed + math.sqrt(speed**2 + 2 * acceleration * distance)) / acceleration


def least_gap(
    gap: float, speed: float, brake: float, leader_speed: float, leader_brake: float, latency: float = 0.0
) -> float:
    """[m] the least bumper gap to a leader ``gap`` [m] ahead while the follower, at ``speed`` [m/s], holds it for
    ``latency`` [s] and then brakes at ``brake`` [m/s2] > 0, and the leader slows at ``leader_brake`` [m/s2] >= 0
    from ``leader_speed`` [m/s], each to a stop at most. A leader at a constant speed, or not driving the lane's
    way, goes on at it: the follower brakes until the speeds are equal."""
    if latency > 0:  # the gap is concave in time while the follower holds its speed: least at an end
        later = gap + _braked(leader_speed, leader_brake, latency) - speed * latency
        slowed = max(leader_speed - leader_brake * latency, 0.0) if leader_speed > 0 else leader_speed
        return min(gap, least_gap(later, speed, brake, slowed, leader_brake))
    closing = speed - leader_speed
    if leader_brake <= 0 or leader_speed <= 0:
        return gap - closing**2 / (2 * brake) if closing > 0 else gap
    stop = max(speed, 0.0) / brake
    times = [0.0, stop]  # after the follower's stop the gap only grows
    if brake != leader_brake:
        level = closing / (brake - leader_brake)  # the speeds are equal, both still moving
        if 0 < level < min(stop, leader_speed / leader_brake):
            times.append(level)
    return min(gap + _braked(leader_speed, leader_brake, t) - _braked(speed, brake, t) for t in times)


def _braked(speed: float, brake: float, t: float) -> float:
    """[m] covered in ``t`` [s] braking at ``brake`` [m/s2] >= 0 from ``speed`` [m/s], standing once stopped (a
    speed <= 0 or no braking: covered at that speed)."""
    if brake <= 0 or speed <= 0:
        return speed * t
    t = min(t, speed / brake)
    return speed * t - brake * t**2 / 2


def _along(lane, vehicle) -> tuple[float, float]:
    """``(s, v_s)``: position along ``lane`` [m] and speed along its direction [m/s]."""
    s, _ = lane.local_coordinates(vehicle.position)
    heading = lane.heading_at(s)
    return float(s), float(vehicle.velocity @ np.array([np.cos(heading), np.sin(heading)]))


def leader(road, ego, lane=None) -> tuple[Any, float] | None:
    """The nearest vehicle ahead of ``ego`` in ``lane`` (default: the ego's) driving the lane's way, and the bumper
    gap [m] to it (vehicles heading against the lane are skipped, as an ACC's target selection does)."""
    lane = ego.lane if lane is None else lane
    s_ego, _ = _along(lane, ego)
    best = None
    for v in road.vehicles:
        if v is ego or not in_lane(lane, v.position):
            continue
        s, v_s = _along(lane, v)
        if s > s_ego and v_s >= 0:
            gap = s - s_ego - (ego.LENGTH + v.LENGTH) / 2
            if best is None or gap < best[1]:
                best = (v, gap)
    return best


@dataclass(frozen=True)
class Relative:
    """Another vehicle seen from the ego, in the frame of the ego's lane (both bodies as rectangles)."""

    ahead: float  # [m] its centre ahead of the ego's along the lane (negative: behind)
    right: float  # [m] its centre to the right of the ego's across the lane (negative: left)
    gap: float  # [m] bumper gap along the lane (negative: the bodies overlap lengthwise)
    side_gap: float  # [m] gap between the bodies across the lane (negative: they overlap sideways)
    speed: float  # [m/s] its speed along the lane
    closing: float  # [m/s] how fast the lengthwise distance shrinks
    side_closing: float  # [m/s] how fast the sideways distance shrinks
    oncoming: bool  # it heads against the ego's lane

    def side_gap_in(self, t: float) -> float:
        """[m] the sideways gap ``t`` [s] from now at the current lateral closing speed."""
        return self.side_gap - self.side_closing * t


def relative(lane, ego, other, at: np.ndarray | None = None) -> Relative:
    """``other`` seen from ``ego`` (or from an ego moved to position ``at`` [m]) in the frame of ``lane``."""
    s_e, r_e = lane.local_coordinates(ego.position if at is None else at)
    s_o, r_o = lane.local_coordinates(other.position)
    heading = lane.heading_at(s_e)
    along, across = np.array([np.cos(heading), np.sin(heading)]), np.array([-np.sin(heading), np.cos(heading)])
    yaw = other.heading - heading
    half_long = other.LENGTH / 2 * abs(np.cos(yaw)) + other.WIDTH / 2 * abs(np.sin(yaw))
    half_side = other.LENGTH / 2 * abs(np.sin(yaw)) + other.WIDTH / 2 * abs(np.cos(yaw))
    dv = other.velocity - ego.velocity
    ahead, right = float(s_o - s_e), float(r_o - r_e)
    return Relative(
        ahead=ahead,
        right=right,
        gap=abs(ahead) - half_long - ego.LENGTH / 2,
        side_gap=abs(right) - half_side - ego.WIDTH / 2,
        speed=float(other.velocity @ along),
        closing=-float(np.sign(ahead) * (dv @ along)),
        side_closing=-float(np.sign(right) * (dv @ across)),
        oncoming=bool(np.cos(yaw) < 0),
    )


def target_lane(vehicle) -> tuple:
    """The lane ``vehicle`` steers along: its ``target_lane_index`` (an ego's indicator), else the lane it is in."""
    return getattr(vehicle, "target_lane_index", None) or vehicle.lane_index


class Ego:
    """The protocol of every closed-loop ego: built-in, plug-in (``closed-loop --ego module:Class``) or learned.

    The closed loop drives each ego three times from the same start: unwarned, warned by a
    detector's alarms, and warned by the ground truth (the oracle). At every policy step it
    calls :meth:`act` with the env (whose ``unwrapped`` road and ego the policy may read) and
    ``warned``, the ids of the vehicles it is warned about, and ``scores``, the detector's
    per-vehicle scores of the step where there are any ({} unwarned and for the oracle).
    ``act`` returns an action of the env's action space, set by :attr:`action`. A policy's
    drive with nothing warned is its unwarned drive: with ``warned`` empty, ``act`` must act as
    unwarned, whatever ``scores`` holds (the closed loop reuses an unwarned drive for an
    alarm-warned one in which no alarm was raised, and drives alarm-warned ones as one until
    their first warning). Draw any randomness from ``env.unwrapped.np_random``.
    """

    name: ClassVar[str] = ""  #: snake_case, unique among the egos of a run
    #: the env's ``config["action"]`` this ego drives with
    action: ClassVar[dict[str, Any]] = {"type": "DiscreteMetaAction", "target_speeds": list(TARGET_SPEEDS)}
    #: ``act`` may be tried: it draws no randomness and changes nothing but this object's attributes and the
    #: controlled vehicle's ``target_lane_index``. The closed loop then tries each of a step's warnings on a copy of
    #: the ego and simulates the drives whose egos act alike (the same action, ego and target lane) as one.
    trial_acts: ClassVar[bool] = False

    def reset(self, env) -> None:
        """Called after every env reset, before the first :meth:`act` (per-episode state goes here)."""

    def config(self) -> dict[str, Any]:
        """What sets this ego's driving, JSON-ready (its plain number, string and flag attributes): drives recorded
        with another config are not reused for it."""
        return {k: v for k, v in vars(self).items() if isinstance(v, (bool, int, float, str))}

    def act(self, env, warned: Collection[int] = (), scores: Mapping[int, float] | None = None) -> Any:
        """The action of this step."""
        raise NotImplementedError


class PassiveEgo(Ego):
    """Normal driving that ignores warnings (the baseline); rules in the module docstring.

    Args:
        cruise_speed: [m/s] wanted speed where the env gives no ``ego_cruise_speed``.
        time_headway: [s] time gap kept to the leader.
        comfort_brake: [m/s2] strongest braking of normal driving (an ACC's bound).
        comfort_acceleration: [m/s2] strongest acceleration of normal driving.
        lane_change_gap: [m] a lane is free when no vehicle in it is within this distance
            along the road, ahead or behind, of the ego.
        overtake_gap: [m] a slower leader within this bumper gap is overtaken.
        overtake_margin: [m/s] how much slower than the cruise speed a leader must be.
    """

    name = "passive"
    action = CONTINUOUS
    trial_acts = True

    def __init__(
        self,
        cruise_speed: float = CRUISE_SPEED,
        time_headway: float = 1.5,
        comfort_brake: float = 3.5,
        comfort_acceleration: float = 2.0,
        lane_change_gap: float = 20.0,
        overtake_gap: float = 40.0,
        overtake_margin: float = 2.0,
    ) -> None:
        self.cruise_speed = cruise_speed
        self.time_headway = time_headway
        self.comfort_brake = comfort_brake
        self.comfort_acceleration = comfort_acceleration
        self.lane_change_gap = lane_change_gap
        self.overtake_gap = overtake_gap
        self.overtake_margin = overtake_margin

    def act(self, env, warned: Collection[int] = (), scores: Mapping[int, float] | None = None) -> np.ndarray:
        """This step's action; warnings are ignored."""
        return self.cruise(env.unwrapped)

    # -- shared rules -----------------------------------------------------------------------
    def command(self, env, acceleration: float, lane_index: tuple | None = None) -> np.ndarray:
        """The action that accelerates at ``acceleration`` [m/s2] and steers along ``lane_index``, which becomes the
        vehicle's ``target_lane_index`` (default: the target lane it has). Braking ends at a standstill: the ego
        never rolls backwards, as highway-env's kinematics would let a car braking hard do."""
        ego = env.vehicle
        acceleration = max(acceleration, -float(ego.speed) * env.config["policy_frequency"])
        ego.target_lane_index = lane_index or target_lane(ego)
        steering = steer_along(ego, env.road.network.get_lane(ego.target_lane_index))
        lo, hi = ACCELERATION_RANGE
        return np.clip(
            np.array([utils.lmap(acceleration, [lo, hi], [-1.0, 1.0]), steering / MAX_STEERING], np.float32), -1, 1
        )

    def wanted_speed(self, env) -> float:
        """[m/s] the env's ``ego_cruise_speed``, else ``cruise_speed``."""
        return float(getattr(env, "ego_cruise_speed", self.cruise_speed))

    def cruise(self, env, overtake: bool = True) -> np.ndarray:
        """Normal driving (rules 1-2; ``overtake=False``: rule 1 only)."""
        if overtake and not self.changing_lane(env) and self.slow_leader(env):
            left = self.neighbour_lanes(env)[0]
            if left is not None and self.lane_free(env, left):
                return self.drive_on(env, left)
        return self.drive_on(env)

    def drive_on(self, env, lane_index: tuple | None = None) -> np.ndarray:
        """The action of rule 1's acceleration, steering along ``lane_index`` (default: the target lane)."""
        return self.command(env, self.normal_acceleration(env), lane_index)

    def normal_acceleration(self, env) -> float:
        """[m/s2] rule 1 towards the wanted speed, within the comfort bounds."""
        ego = env.vehicle
        acc = KP_SPEED * (self.wanted_speed(env) - ego.speed)
        ahead = leader(env.road, ego)
        if ahead is not None:
            acc = min(acc, self.follow(ego.speed, ahead[1], _along(ego.lane, ahead[0])[1], self.time_headway))
        return float(np.clip(acc, -self.comfort_brake, self.comfort_acceleration))

    @staticmethod
    def follow(speed: float, gap: float, leader_speed: float, headway: float) -> float:
        """[m/s2] the constant-time-gap term: ``gap`` [m] and ``headway`` [s] behind a leader at ``leader_speed``."""
        return GAP_GAIN * (gap - headway * max(speed, 0.0)) + SPEED_GAIN * (leader_speed - speed)

    def slow_leader(self, env) -> bool:
        """Whether a leader within ``overtake_gap`` [m] drives ``overtake_margin`` [m/s] below the wanted speed."""
        ahead = leader(env.road, env.vehicle)
        if ahead is None or ahead[1] > self.overtake_gap:
            return False
        return _along(env.vehicle.lane, ahead[0])[1] < self.wanted_speed(env) - self.overtake_margin

    @staticmethod
    def changing_lane(env) -> bool:
        """Whether a lane change is under way: the ego is not yet within ``SETTLED`` [m] of its target lane's centre."""
        ego = env.vehicle
        return abs(env.road.network.get_lane(target_lane(ego)).local_coordinates(ego.position)[1]) > SETTLED

    @staticmethod
    def neighbour_lanes(env) -> tuple[tuple | None, tuple | None]:
        """Lane indices left (toward the divider) and right of the ego in its own carriageway, None at its edge."""
        _from, _to, lane_id = env.vehicle.lane_index
        n = len(env.road.network.graph[_from][_to])
        return (
            (_from, _to, lane_id - 1) if lane_id > 0 else None,
            (_from, _to, lane_id + 1) if lane_id < n - 1 else None,
        )

    def lane_free(self, env, lane_index: tuple) -> bool:
        """Whether no other vehicle in that lane is within ``lane_change_gap`` [m] along it of the ego."""
        lane = env.road.network.get_lane(lane_index)
        s_ego, _ = _along(lane, env.vehicle)
        return not any(
            v is not env.vehicle
            and in_lane(lane, v.position)
            and abs(_along(lane, v)[0] - s_ego) < self.lane_change_gap
            for v in env.road.vehicles
        )


class ReactiveEgo(PassiveEgo):
    """Normal driving that reacts to the vehicles it is warned about; rules in the module docstring.

    Args (``driving``: :class:`PassiveEgo`'s, as keywords):
        react_headway: [s] time gap kept behind a threat ahead.
        react_range: [m] a warned vehicle further than this along the lane is ignored.
        reach: [m] a warned vehicle whose body comes this close sideways is a threat.
        horizon: [s] how far ahead sideways motion is projected.
        hold: [s] a threat the ego reacted to stays warned this long after its last warning.
    """

    name = "reactive"

    def __init__(
        self,
        react_headway: float = 2.5,
        react_range: float = 120.0,
        reach: float = 4.0,
        horizon: float = 1.5,
        hold: float = 2.0,
        **driving: float,
    ) -> None:
        super().__init__(**driving)
        self.react_headway = react_headway
        self.react_range = react_range
        self.reach = reach
        self.horizon = horizon
        self.hold = hold
        self._made_way: set[int] = set()  # ids of the threats behind the ego has moved out of the way of
        self._held: dict[int, float] = {}  # ids of the threats reacted to: [s] env time of their last warning

    def reset(self, env) -> None:
        self._made_way = set()
        self._held = {}

    def act(self, env, warned: Collection[int] = (), scores: Mapping[int, float] | None = None) -> np.ndarray:
        """This step's action, warned about the vehicles ``warned`` (ids)."""
        env = env.unwrapped
        ego = env.vehicle
        self._held = {vid: t for vid, t in self._held.items() if env.time - t <= self.hold}
        near = self.threats(env, {*warned, *self._held})
        if not near:
            return self.cruise(env)
        threat = min(near, key=lambda v: float(np.linalg.norm(v.position - ego.position)))
        rel = relative(ego.lane, ego, threat)
        if min(rel.side_gap, rel.side_gap_in(self.horizon)) >= self.reach:
            return self.cruise(env, overtake=False)
        if threat.vid in warned:
            self._held[threat.vid] = float(env.time)
        if rel.oncoming and rel.closing > 0:
            return self.avoid_oncoming(env, threat, rel)
        if rel.gap <= 0:
            return self.get_clear(env, threat, rel)
        if rel.ahead > 0:
            return self.hold_back(env, threat, rel)
        return self.let_pass(env, threat, rel)

    def threats(self, env, warned: Collection[int]) -> list:
        """Road vehicles (not the ego) among ``warned`` and within ``react_range`` [m] along the lane."""
        ego = env.vehicle
        if not warned:
            return []
        ids = set(warned)
        s_ego, _ = _along(ego.lane, ego)
        return [
            v
            for v in env.road.vehicles
            if v is not ego
            and getattr(v, "vid", None) is not None
            and v.vid >= 0
            and v.vid in ids
            and abs(_along(ego.lane, v)[0] - s_ego) <= self.react_range
        ]

    # -- the repertoire ----------------------------------------------------------------------
    def avoid_oncoming(self, env, threat, rel: Relative) -> np.ndarray:
        """Rule 1: move away from where the threat will be sideways when they meet, or brake to a stop."""
        when = min(max(rel.gap, 0.0) / rel.closing, self.horizon)
        lane_index = target_lane(env.vehicle)
        if not self.changing_lane(env):
            lane_index = self.away_lane(env, threat, when) or lane_index
        if self.side_gap_on(env, lane_index, threat, when) < LATERAL_MARGIN:
            return self.command(env, ACCELERATION_RANGE[0], lane_index)
        return self.drive_on(env, lane_index)

    def hold_back(self, env, threat, rel: Relative) -> np.ndarray:
        """Rule 2: follow the threat with ``react_headway``, braking as hard as needed to keep ``MIN_GAP``; and move
        away from it while closing in."""
        ego = env.vehicle
        acc = min(
            self.normal_acceleration(env),
            max(self.follow(ego.speed, rel.gap, rel.speed, self.react_headway), -self.comfort_brake),
        )
        if rel.closing <= 0:
            return self.command(env, acc)
        acc = min(acc, -(rel.closing**2) / (2 * max(rel.gap - MIN_GAP, 0.1)))
        return self.command(env, acc, None if self.changing_lane(env) else self.away_lane(env, threat, self.horizon))

    def get_clear(self, env, threat, rel: Relative) -> np.ndarray:
        """Rule 3: move away from a threat beside the ego, or get clear of it lengthwise the quicker way."""
        if not self.changing_lane(env):
            away = self.away_lane(env, threat, self.horizon)
            if away is not None:
                return self.drive_on(env, away)
        ego = env.vehicle
        brake, accelerate = ACCELERATION_RANGE
        passing = _along(ego.lane, ego)[1] - rel.speed  # [m/s] the ego's speed along the lane over the threat's
        clear_at = abs(rel.ahead) - rel.gap  # [m] the centre distance at which the bodies are clear lengthwise
        # a threat may match the ego's acceleration (a pusher aligning with it), but none brakes harder than it does
        ahead = (clear_at + rel.ahead) / passing if passing > 0 else math.inf
        behind = clearing_time(clear_at - rel.ahead, -passing, -brake)
        return self.command(env, accelerate if ahead < behind else brake)

    def let_pass(self, env, threat, rel: Relative) -> np.ndarray:
        """Rule 4: make way for a threat behind: out of its way, once, if it closes in in the ego's lane, to a lane
        where normal driving would not brake (braking in front of a car that may follow is what it must not do);
        else normal driving, overtaking included (a tailgater is no reason to stay behind a slow leader)."""
        if rel.side_gap < 0 and rel.closing > 0 and threat.vid not in self._made_way and not self.changing_lane(env):
            away = self.away_lane(env, threat, self.horizon)
            if away is not None and self.unhindered(env, away):
                self._made_way.add(threat.vid)
                return self.drive_on(env, away)
        return self.cruise(env)

    def unhindered(self, env, lane_index: tuple) -> bool:
        """Whether normal driving's constant-time-gap term would not brake for the leader in ``lane_index``."""
        ego = env.vehicle
        lane = env.road.network.get_lane(lane_index)
        ahead = leader(env.road, ego, lane)
        return ahead is None or self.follow(ego.speed, ahead[1], _along(lane, ahead[0])[1], self.time_headway) >= 0

    def away_lane(self, env, threat, t: float) -> tuple | None:
        """The clear neighbour lane furthest sideways from where ``threat`` will be in ``t`` [s], if it gains at least
        ``LATERAL_MARGIN`` [m] on the current lane; else None."""
        best, best_gap = None, relative(env.vehicle.lane, env.vehicle, threat).side_gap_in(t) + LATERAL_MARGIN
        for lane_index in self.neighbour_lanes(env):
            if lane_index is None or not self.lane_clear(env, lane_index, threat, t):
                continue
            gap = self.side_gap_on(env, lane_index, threat, t)
            if gap >= best_gap:
                best, best_gap = lane_index, gap
        return best

    def lane_clear(self, env, lane_index: tuple, threat, t: float) -> bool:
        """Whether the ego may move to ``lane_index`` away from ``threat``: no other vehicle whose body overlaps the
        lane is at a bumper gap below ``lane_change_gap`` [m] along it, or closes in on the ego faster than braking at
        ``comfort_brake`` stops before the bodies meet (one ahead going on slowing at its current deceleration);
        and the threat's body, moved on at its current velocity, reaches into it neither in ``t`` [s] nor when the
        ego draws level with it (now, beside the ego): a car ahead that leaves the lane before the ego gets there is
        passed behind."""
        ego = env.vehicle
        lane = env.road.network.get_lane(lane_index)
        rel = relative(ego.lane, ego, threat)
        level = 0.0 if rel.gap <= 0 else (rel.gap / rel.closing if rel.closing > 0 else t)  # [s]
        if any(overlaps_lane(lane, threat, threat.position + threat.velocity * dt) for dt in (t, min(level, t))):
            return False
        s_ego, v_ego = _along(lane, ego)
        for v in env.road.vehicles:
            if v is ego or v is threat or not overlaps_lane(lane, v):
                continue
            s, v_s = _along(lane, v)
            gap = abs(s - s_ego) - (ego.LENGTH + v.LENGTH) / 2
            # whoever follows brakes once the ego is in the lane; a car ahead goes on slowing as it does now
            if s < s_ego:
                least = least_gap(gap, v_s, self.comfort_brake, v_ego, 0.0, LANE_ENTRY)
            else:
                slowing = max(-v.action["acceleration"], 0.0)
                least = least_gap(gap, v_ego, self.comfort_brake, v_s, slowing, LANE_ENTRY)
            if gap < self.lane_change_gap or least < 0:
                return False
        return True

    @staticmethod
    def side_gap_on(env, lane_index: tuple, threat, t: float) -> float:
        """[m] the sideways gap to ``threat`` in ``t`` [s] of the ego moved onto the centre line of ``lane_index``."""
        ego = env.vehicle
        lane = env.road.network.get_lane(lane_index)
        centre = lane.position(lane.local_coordinates(ego.position)[0], 0.0)
        return relative(lane, ego, threat, at=centre).side_gap_in(t)
