"""The normal driver: IDM + MOBIL with per-driver parameters and human-like fluctuation.

Every driver draws its own desired speed, time headway, jam gap, politeness and keep-right
bias, and carries two Ornstein-Uhlenbeck processes (non-periodic, mean-reverting): one on
its desired speed, one on its lateral position in the lane. Optional parts of the population
make it drive more as people do: a human lane change (a minimum-jerk path of the lateral offset
over a duration drawn per lane change, :class:`LaneChangePath`), a first lane-change decision
at any moment of the scene, slowdowns (the desired speed ramps down to a lower one, is held,
and ramps back: the slow traffic and braking waves ahead of a recorded scene, :class:`Slowdown`)
and braking that ends at a standstill. All draws come from the driver's own
``numpy.random.Generator``, spawned from the episode's seeded stream.

An anomaly :class:`~policies.behaviour.Behaviour` attached to a driver takes over its
control (and optionally its dynamics) between onset and end; outside that window the
driver drives normally.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass
from statistics import NormalDist

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from policies.behaviour import BehaviourError, describe, hook_errors
from policies.control import steer_along

#: command key -> largest magnitude a vehicle can act on: a wheel angle beyond 90 degrees is not
#: steering [rad]; 100 m/s2 (10 g) is far beyond any car's braking or acceleration [m/s2]
COMMAND_LIMITS = {"steering": math.pi / 2, "acceleration": 100.0}


def checked_command(behaviour, command) -> dict | None:
    """``command`` if None or ``{"steering": rad, "acceleration": m/s2}`` of finite numbers; else a BehaviourError."""
    if command is None:
        return None
    expected = (
        "expected {'steering': rad, 'acceleration': m/s2} of finite numbers within "
        f"+-{COMMAND_LIMITS['steering']:.4g} rad and +-{COMMAND_LIMITS['acceleration']:g} m/s2, "
        "or None to drive normally"
    )
    if not isinstance(command, dict) or sorted(command) != sorted(COMMAND_LIMITS):
        shown = f"keys {sorted(map(str, command))}" if isinstance(command, dict) else f"a {type(command).__name__}"
        raise BehaviourError(describe(behaviour), "control", f"returned {shown}; {expected}")
    bad = {k: v for k, v in command.items() if not (_finite_number(v) and abs(v) <= COMMAND_LIMITS[k])}
    if bad:
        raise BehaviourError(describe(behaviour), "control", f"returned {bad}; {expected}")
    return command


def _finite_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


_PAIRS = ("speed_range", "jam_gap", "politeness", "lane_change_duration_range", "slowdown_speed", "slowdown_hold")
_POSITIVE = (
    "speed_mean",
    "speed_range",
    "headway_median",
    "jam_gap",
    "lane_change_gain_median",
    "speed_fluctuation_tau",
    "lateral_fluctuation_tau",
    "lane_change_duration_range",
    "slowdown_speed",
    "slowdown_hold",
    "slowdown_rate",
)
_NON_NEGATIVE = (
    "speed_std",
    "headway_log_std",
    "politeness",
    "lane_change_gain_log_std",
    "speed_fluctuation",
    "lateral_fluctuation",
    "lane_change_duration_log_std",
)
#: optional parts of the population: a switch field (None: the part is off) and the fields it brings;
#: a part that is off is left out of :meth:`DriverDistribution.to_dict`, so configs written without it
#: (the v2 presets') still mean what they meant
_PARTS = {
    "lateral_speed_limit": (),
    "min_speed": (),
    "behaviour_min_speed": (),
    "first_decision": (),
    "lane_change_duration": ("lane_change_duration_log_std", "lane_change_duration_range"),
    "slowdown_interval": ("slowdown_speed", "slowdown_hold", "slowdown_rate"),
}
#: switch fields that may be 0 (the others must be > 0)
_ZERO_ALLOWED = ("min_speed", "behaviour_min_speed")
#: how each field is set on the command line, for error messages
_OPTIONS = {
    "lateral_speed_limit": "--lateral-speed-limit",
    "lane_change_duration": "--lane-change-duration",
    "lane_change_duration_range": "--lane-change-duration",
}


@dataclass(frozen=True)
class DriverDistribution:
    """Population of normal drivers: the figures behind the training distribution.

    Defaults follow naturalistic highway statistics (free-flow speed spread ~10 % of the
    mean; desired time gaps 1-2 s; lane-keeping lateral deviation SDLP ~0.2-0.3 m); the
    optional parts (a switch field that is None turns one off) are off by default.
    """

    speed_mean: float = 23.0  # [m/s] desired speed mean (MAAD: <= ~5 m per 0.2 s step)
    speed_std: float = 2.0  # [m/s] spread of desired speed between drivers
    speed_range: tuple[float, float] = (17.0, 28.0)  # [m/s] clip of desired speed
    headway_median: float = 1.5  # [s] desired time gap, log-normal median
    headway_log_std: float = 0.25  # [] log-normal shape of the time gap
    jam_gap: tuple[float, float] = (8.0, 12.0)  # [m] IDM jam distance incl. car length, uniform
    politeness: tuple[float, float] = (0.0, 0.5)  # [] MOBIL politeness, uniform
    keep_right: float = 0.3  # [m/s2] MOBIL bias towards the right lane (Kesting et al. 2007: 0.3)
    lane_change_gain_median: float = 0.3  # [m/s2] MOBIL threshold, log-normal median (drivers differ
    lane_change_gain_log_std: float = 0.5  # [] in how eagerly they overtake)
    speed_fluctuation: float = 0.6  # [m/s] stationary std of the desired-speed OU process
    speed_fluctuation_tau: float = 6.0  # [s] its time constant
    lateral_fluctuation: float = 0.2  # [m] stationary std of the lateral-offset OU process
    lateral_fluctuation_tau: float = 2.5  # [s] its time constant
    #: [m/s] the largest lateral speed the steering asks for, which sets how long a lane change takes
    #: (at 1 m/s a 4 m lane takes about 4-5 s, near people's 5-6 s); None: highway-env's controller,
    #: unbounded (most of a lane crossed within about 1.6 s, at up to 5 m/s)
    lateral_speed_limit: float | None = None
    #: [m/s] the lowest speed a driver's braking reaches (0: it stops at a standstill); None: highway-env's
    #: kinematics, in which a car braking hard behind a stopped one rolls backwards
    min_speed: float | None = None
    #: [m/s] the lowest speed an anomaly behaviour's commands reach (0: its braking ends at a standstill) unless
    #: the behaviour reverses on purpose (``Behaviour.reverses``); None: unbounded, so a behaviour's gap controller
    #: behind a braking car rolls its own car backwards
    behaviour_min_speed: float | None = None
    #: [s] human lane change: median duration of the whole manoeuvre (start of the lateral movement to
    #: settled in the new lane), drawn per lane change from a log-normal truncated to the range; the
    #: lateral offset follows a minimum-jerk path (peak lateral speed 1.875 lane widths over the duration);
    #: None: highway-env's controller (most of a lane crossed within about 1.6 s)
    lane_change_duration: float | None = None
    lane_change_duration_log_std: float = 0.35  # [] log-normal shape of the lane-change duration
    lane_change_duration_range: tuple[float, float] = (3.0, 12.0)  # [s] its bounds
    #: [s] a driver's first lane-change decision comes U(0, this) after it appears, then one every second:
    #: a scene begins at any moment of its drivers' deliberation, so its lane changes spread over the
    #: episode; None: highway-env's one-second cycle from the start (a scene's lane changes begin in its
    #: first second)
    first_decision: float | None = None
    #: [s] slowdowns: mean time between the starts of a driver's slowdowns (a Poisson process); None: none
    slowdown_interval: float | None = None
    slowdown_speed: tuple[float, float] = (4.0, 16.0)  # [m/s] the desired speed drops to U(low, high)
    slowdown_hold: tuple[float, float] = (2.0, 8.0)  # [s] and is held there for U(low, high)
    slowdown_rate: float = 1.5  # [m/s2] how fast the desired speed ramps down and back up

    def __post_init__(self) -> None:
        values = asdict(self)
        bad = [
            k
            for k in _PARTS
            if values[k] is not None
            and not (_finite_number(values[k]) and (values[k] > 0 or (k in _ZERO_ALLOWED and values[k] == 0)))
        ]
        bad += [k for k, v in values.items() if k not in (*_PAIRS, *_PARTS) and not _finite_number(v)]
        bad += [
            k
            for k in _PAIRS
            if not (
                isinstance(values[k], (tuple, list))
                and len(values[k]) == 2
                and all(map(_finite_number, values[k]))
                and values[k][0] <= values[k][1]
            )
        ]
        if not bad:
            bad = [k for k in _POSITIVE if np.min(values[k]) <= 0]
            bad += [k for k in _NON_NEGATIVE if np.min(values[k]) < 0]
        if bad:
            got = ", ".join(f"{k}={values[k]!r}" for k in bad)
            raise ValueError(f"invalid driver distribution: {'; '.join(map(_range_of, bad))} (got {got})")

    def sample(self, rng: np.random.Generator) -> DriverParams:
        lo, hi = self.speed_range
        return DriverParams(
            desired_speed=float(np.clip(rng.normal(self.speed_mean, self.speed_std), lo, hi)),
            time_headway=float(self.headway_median * np.exp(rng.normal(0.0, self.headway_log_std))),
            jam_gap=float(rng.uniform(*self.jam_gap)),
            politeness=float(rng.uniform(*self.politeness)),
            keep_right=self.keep_right,
            lane_change_gain=float(
                self.lane_change_gain_median * np.exp(rng.normal(0.0, self.lane_change_gain_log_std))
            ),
            speed_fluctuation=self.speed_fluctuation,
            speed_fluctuation_tau=self.speed_fluctuation_tau,
            lateral_fluctuation=self.lateral_fluctuation,
            lateral_fluctuation_tau=self.lateral_fluctuation_tau,
            lateral_speed_limit=self.lateral_speed_limit,
            min_speed=self.min_speed,
            behaviour_min_speed=self.behaviour_min_speed,
            first_decision=self.first_decision,
            lane_change=None
            if self.lane_change_duration is None
            else (self.lane_change_duration, self.lane_change_duration_log_std, *self.lane_change_duration_range),
            slowdown=None
            if self.slowdown_interval is None
            else (self.slowdown_interval, *self.slowdown_speed, *self.slowdown_hold, self.slowdown_rate),
        )

    def to_dict(self) -> dict:
        """The fields, without the optional parts that are off (see ``_PARTS``): a config without them means
        they are off, so the configs of presets that do not use them do not change."""
        values = asdict(self)
        for switch, fields in _PARTS.items():
            if values[switch] is None:
                for key in (switch, *fields):
                    del values[key]
        return values


def _range_of(key: str) -> str:
    """What ``key`` of a :class:`DriverDistribution` accepts, for a one-line error."""
    name = f"{key} ({_OPTIONS[key]})" if key in _OPTIONS else key
    if key in _PARTS:
        least = ">= 0" if key in _ZERO_ALLOWED else "> 0"
        return f"{name} must be a finite number {least}, or None to leave its part of the population out"
    bound = " > 0" if key in _POSITIVE else " >= 0" if key in _NON_NEGATIVE else ""
    if key in _PAIRS:
        return f"{name} must be a (low, high) pair of finite numbers{bound} with low <= high"
    return f"{name} must be a finite number{bound}"


@dataclass(frozen=True)
class DriverParams:
    """One driver's parameters (see :class:`DriverDistribution` for units)."""

    desired_speed: float
    time_headway: float
    jam_gap: float
    politeness: float
    keep_right: float
    lane_change_gain: float
    speed_fluctuation: float
    speed_fluctuation_tau: float
    lateral_fluctuation: float
    lateral_fluctuation_tau: float
    lateral_speed_limit: float | None = None
    min_speed: float | None = None  # [m/s]
    behaviour_min_speed: float | None = None  # [m/s]
    first_decision: float | None = None  # [s]
    #: human lane change: (median [s], log std [], low [s], high [s]) of its duration; None: highway-env's
    lane_change: tuple[float, float, float, float] | None = None
    #: slowdowns: (mean interval [s], low and high speed [m/s], shortest and longest hold [s], ramp [m/s2])
    slowdown: tuple[float, float, float, float, float, float] | None = None


def truncated_lognormal(median: float, log_std: float, low: float, high: float, rng: np.random.Generator) -> float:
    """One draw of a log-normal (``median``, ``log_std``) truncated to [``low``, ``high``]: by its inverse CDF, one
    uniform draw from ``rng``, so the stream advances the same whatever the value."""
    u = float(rng.uniform())
    if log_std == 0:
        return float(np.clip(median, low, high))
    unit = NormalDist()
    a, b = (unit.cdf((math.log(x) - math.log(median)) / log_std) for x in (low, high))
    z = unit.inv_cdf(min(max(a + u * (b - a), 1e-12), 1 - 1e-12))
    return float(np.clip(median * math.exp(log_std * z), low, high))


@dataclass(frozen=True)
class LaneChangePath:
    """A minimum-jerk path of the lateral offset [m] from a start (``offset``, lateral ``speed`` [m/s], no
    lateral acceleration) to 0 with no speed or acceleration, over ``duration`` [s] from driver time ``start``."""

    start: float  # [s]
    duration: float  # [s]
    offset: float  # [m]
    speed: float = 0.0  # [m/s]

    def at(self, clock: float) -> tuple[float, float]:
        """(offset [m], lateral speed [m/s]) of the path at driver time ``clock``: (0, 0) once it is over."""
        t = min(max(clock - self.start, 0.0), self.duration)
        x0, v0, d = self.offset, self.speed, self.duration
        c3 = (-10 * x0 - 6 * v0 * d) / d**3
        c4 = (15 * x0 + 8 * v0 * d) / d**4
        c5 = (-6 * x0 - 3 * v0 * d) / d**5
        offset = x0 + v0 * t + c3 * t**3 + c4 * t**4 + c5 * t**5
        speed = v0 + 3 * c3 * t**2 + 4 * c4 * t**3 + 5 * c5 * t**4
        return offset, speed

    def over(self, clock: float) -> bool:
        return clock >= self.start + self.duration


@dataclass(frozen=True)
class Slowdown:
    """The desired speed [m/s] ramped at ``rate`` [m/s2] from ``speed`` down to ``low``, held ``hold`` [s] and
    ramped back, from driver time ``start`` [s]."""

    start: float  # [s]
    speed: float  # [m/s]
    low: float  # [m/s]
    hold: float  # [s]
    rate: float  # [m/s2]

    def desired_speed(self, clock: float) -> float:
        drop = max(self.speed - self.low, 0.0)
        ramp = drop / self.rate
        t = clock - self.start
        return self.speed - min(self.rate * t, drop, max(0.0, drop - self.rate * (t - ramp - self.hold)))

    def over(self, clock: float) -> bool:
        return clock >= self.start + 2 * max(self.speed - self.low, 0.0) / self.rate + self.hold


class OrnsteinUhlenbeck:
    """Mean-zero OU process with stationary std ``sigma`` and time constant ``tau`` [s], exact updates."""

    def __init__(self, sigma: float, tau: float, rng: np.random.Generator) -> None:
        self.sigma, self.tau, self.rng = sigma, tau, rng
        self.value = float(rng.normal(0.0, sigma)) if sigma > 0 else 0.0

    def step(self, dt: float) -> float:
        if self.sigma > 0:
            a = np.exp(-dt / self.tau)
            self.value = a * self.value + self.sigma * np.sqrt(1 - a * a) * float(self.rng.normal())
        return self.value


class NormalDriver(IDMVehicle):
    """IDM/MOBIL driver with its own parameters, fluctuations and an optional anomaly behaviour.

    ``vid`` is a stable id within the episode (spawn order); ``clock`` the time since spawn [s].
    """

    def __init__(
        self,
        road: Road,
        position,
        heading: float,
        speed: float,
        params: DriverParams,
        rng: np.random.Generator,
        vid: int,
        target_lane_index: LaneIndex | None = None,
    ) -> None:
        super().__init__(
            road,
            position,
            heading,
            speed,
            target_lane_index=target_lane_index,
            target_speed=params.desired_speed,
            timer=float(rng.uniform(0, self.LANE_CHANGE_DELAY)) if params.first_decision is None else None,
        )
        if params.first_decision is not None:  # MOBIL decides once the timer exceeds LANE_CHANGE_DELAY
            self.timer = self.LANE_CHANGE_DELAY - float(rng.uniform(0, params.first_decision))
        self.params = params
        self.rng = rng
        self.vid = vid
        self.clock = 0.0
        self.recorded = True
        self.behaviour = None
        self.TIME_WANTED = params.time_headway
        self.DISTANCE_WANTED = params.jam_gap
        self.POLITENESS = params.politeness
        self._speed_noise = OrnsteinUhlenbeck(params.speed_fluctuation, params.speed_fluctuation_tau, rng)
        self._lateral_noise = OrnsteinUhlenbeck(params.lateral_fluctuation, params.lateral_fluctuation_tau, rng)
        self.lateral_offset = self._lateral_noise.value  # [m] current lane-keeping offset
        self.lane_change_path: LaneChangePath | None = None  # the human lane change under way, if any
        self._steered_lane = self.target_lane_index  # the lane the human lane change last steered for
        self._handed_back: bool | None = None  # whether an acting behaviour handed control back (None: none acted)
        self._commanded = False  # whether the last act() applied a behaviour's command
        self.slowdown: Slowdown | None = None  # the slowdown under way, if any
        self._next_slowdown = self._slowdown_after(0.0)  # [s] driver time of the next slowdown's start

    def attach(self, behaviour) -> None:
        """Give this driver an anomaly behaviour (it drives normally until onset)."""
        self.behaviour = behaviour

    @property
    def acting(self) -> bool:
        """Whether the attached behaviour is in control now."""
        return self.behaviour is not None and self.behaviour.active(self.clock)

    def act(self, action: dict | str | None = None) -> None:
        if self.crashed:
            return
        if self.acting:
            self._handed_back = False
            with hook_errors(self.behaviour, "start"):
                self.behaviour.ensure_started(self)
            with hook_errors(self.behaviour, "control"):
                command = checked_command(self.behaviour, self.behaviour.control(self))
            self._commanded = command is not None
            if self._commanded:
                Vehicle.act(self, command)
                return
        elif self.behaviour is not None:
            self._commanded = False
            with hook_errors(self.behaviour, "stop"):
                self.behaviour.ensure_stopped(self)
            if self._handed_back is False:
                self._handed_back = True
                self._steered_lane = None  # back in control: a human lane change back to the lane's path
        self.target_speed = self.desired_speed() + self._speed_noise.value
        super().act()

    def desired_speed(self) -> float:
        """[m/s] the speed this driver wants now: its desired speed, or lower during a slowdown."""
        if self.params.slowdown is None:
            return self.params.desired_speed
        if self.slowdown is not None and self.slowdown.over(self.clock):
            self.slowdown = None
            self._next_slowdown = self._slowdown_after(self.clock)
        if self.slowdown is None and self.clock >= self._next_slowdown:
            _, low, high, shortest, longest, rate = self.params.slowdown
            self.slowdown = Slowdown(
                self.clock,
                self.params.desired_speed,
                float(self.rng.uniform(low, high)),
                float(self.rng.uniform(shortest, longest)),
                rate,
            )
        return self.params.desired_speed if self.slowdown is None else self.slowdown.desired_speed(self.clock)

    def _slowdown_after(self, clock: float) -> float:
        """[s] driver time of the next slowdown's start after ``clock`` (inf without slowdowns)."""
        if self.params.slowdown is None:
            return math.inf
        return clock + float(self.rng.exponential(self.params.slowdown[0]))

    def step(self, dt: float) -> None:
        self.clock += dt
        self._speed_noise.step(dt)
        self.lateral_offset = self._lateral_noise.step(dt)
        if self.acting:
            with hook_errors(self.behaviour, "dynamics"):
                integrated = self.behaviour.dynamics(self, dt)
            if integrated:
                self.timer += dt
                self._check_state("dynamics")
                self.on_state_update()
                return
        was = self.speed
        super().step(dt)
        floor = self._speed_floor()
        if floor is not None and self.speed < floor:
            # braking ends at a standstill, and a car left rolling backwards is stopped
            self.speed = min(floor, max(self.speed, was + abs(self.action["acceleration"]) * dt))
        if self.acting:
            self._check_state("control")

    def _speed_floor(self) -> float | None:
        """[m/s] the lowest speed this step may end at: the driver's own, or its behaviour's while that commands;
        None: unbounded."""
        if not self._commanded:
            return self.params.min_speed
        return None if self.behaviour.reverses else self.params.behaviour_min_speed

    def _check_state(self, hook: str) -> None:
        """A :class:`BehaviourError` if the acting behaviour left this vehicle's state non-finite."""
        state = (*np.asarray(self.position, dtype=float), float(self.heading), float(self.speed))
        if not np.isfinite(state).all():
            raise BehaviourError(
                describe(self.behaviour),
                hook,
                f"left the vehicle's position, heading or speed non-finite {state}; keep commands and states finite",
            )

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """Track the target lane at this driver's fluctuating lateral offset (along a human lane change's path)."""
        lane = self.road.network.get_lane(target_lane_index)
        offset, speed = self._lane_change_reference(target_lane_index, lane) if self.params.lane_change else (0, 0)
        return steer_along(
            self,
            lane,
            self.lateral_offset + offset,
            max_lateral_speed=self.params.lateral_speed_limit,
            lateral_speed=speed,
        )

    def _lane_change_reference(self, target_lane_index: LaneIndex, lane) -> tuple[float, float]:
        """(offset [m] beyond lane keeping, its rate [m/s]) of the human lane change: a new path from where the
        vehicle is whenever the target lane changes (or the driver takes back control from a behaviour)."""
        if target_lane_index != self._steered_lane:
            self._steered_lane = target_lane_index
            s, r = lane.local_coordinates(self.position)
            speed = self.speed * math.sin(self.heading - lane.heading_at(s))
            median, log_std, low, high = self.params.lane_change
            duration = truncated_lognormal(median, log_std, low, high, self.rng)
            self.lane_change_path = LaneChangePath(self.clock, duration, float(r) - self.lateral_offset, float(speed))
        if self.lane_change_path is None:
            return 0.0, 0.0
        return self.lane_change_path.at(self.clock)

    def change_lane_policy(self) -> None:
        """highway-env's MOBIL decisions, none while a human lane change is settling into its new lane."""
        settling = self.lane_change_path is not None and not self.lane_change_path.over(self.clock)
        if settling and self.lane_index == self.target_lane_index:
            return
        super().change_lane_policy()

    def mobil(self, lane_index: LaneIndex) -> bool:
        """Asymmetric MOBIL for keep-right traffic (overtaking on the left only).

        Moving right needs less gain and moving left more (the keep-right bias); a move to
        the left counts only the driver's own advantage, so a slow car never moves left to
        let a faster one pass on its right.
        """
        towards_right = lane_index[2] > self.lane_index[2]
        bias = self.params.keep_right if towards_right else -self.params.keep_right
        self.LANE_CHANGE_MIN_ACC_GAIN = self.params.lane_change_gain - bias
        self.POLITENESS = self.params.politeness if towards_right else 0.0
        return super().mobil(lane_index)
