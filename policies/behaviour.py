"""Anomaly behaviours: what an acting driver does between onset and end, and its labels.

A behaviour is attached to one :class:`~policies.driver.NormalDriver` (the *acting*
vehicle), which drives normally until ``onset`` [s] and hands control to the behaviour
until ``onset + duration``. Writing a new one is a subclass plus registration::

    @register
    class SuddenBraking(Behaviour):
        name = "sudden_braking"            # snake_case, unique
        layouts = ("following", "overtake") # scene layouts it makes sense in (envs.layouts)

        def control(self, driver):          # called every simulation frame while active
            return {"steering": steer_along(driver, driver.lane), "acceleration": -6.0 * self.intensity}

Hooks, all optional but ``control``: ``start``/``stop`` (once, at onset and end; e.g. to
change IDM parameters and return ``None`` from ``control`` so the IDM keeps driving),
``dynamics`` (replace the vehicle's state integration, e.g. a slip model), ``label``.
``partner`` is the scene's designated neighbour (victim, leader...), or None. ``ego`` (an
:class:`EgoPlacement`) says where a closed-loop ego starts so that the behaviour endangers it.

A hook of a behaviour outside this package that raises, or a ``control`` command that is not
usable, becomes a :class:`BehaviourError` naming the class, the hook and what was wrong (the
simulator's caller adds where it happened); a built-in behaviour's exception keeps its type
and traceback, as any bug of this project.
"""

from __future__ import annotations

import math
import re
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

#: per-row label codes (MAAD's major label), the one definition (``saber_sim.data.schema`` uses these)
NORMAL, ABNORMAL, IGNORE = 0, 1, 2
IGNORE_BEFORE = 0.4  # [s] the ignore band starts this long before onset
IGNORE_AFTER = 0.6  # [s] and ends this long after it

#: MAAD minor-label codes of its eleven anomaly classes; plug-ins get 11 ("else").
MAAD_CODES: dict[str, int] = {
    "aggressive_overtaking": 0,
    "pushing_aside": 1,
    "right_spreading": 2,
    "left_spreading": 3,
    "tailgating": 4,
    "thwarting": 5,
    "off_road": 6,
    "staggering": 7,
    "skidding": 8,
    "wrong_way": 9,
    "aggressive_reeving": 10,
}
MAAD_ELSE = 11


PLACEMENT_SLOTS = ("partner", "subject")


DEFAULT_AHEAD = (-40.0, -25.0)  # [m] an ego placement's longitudinal range when it gives neither ahead nor meet
MAX_SPEED_OFFSET = 15.0  # [m/s] largest speed offset of an ego placement, either way


@dataclass(frozen=True)
class EgoPlacement:
    """Where a closed-loop ego starts so that a behaviour endangers it (read by :mod:`envs.divided_highway`).

    ``slot="partner"``: the ego drives the scene partner's slot (its start, lane and desired
    speed) and the behaviour acts on it (``Behaviour.partner`` is the ego). ``slot="subject"``:
    the ego starts relative to the acting vehicle, in one of ``lanes``: offsets from the acting
    vehicle's lane, +1 to its right, -1 to its left, 0 its own lane (one that exists is drawn;
    if none does, the acting vehicle is moved to a lane where one does), or, with ``oncoming``,
    the lane ids of the opposite carriageway (0 next to the divider), heading towards the acting
    vehicle. It drives at, and wants, the acting vehicle's start speed (oncoming: its desired
    speed) plus ``speed_offset`` [m/s], drawn uniformly.
    Where it is at the scheduled onset, assuming constant speeds from the start on, is one of:

    * ``ahead`` [m], drawn uniformly: how far it is ahead of the acting vehicle along the acting
      vehicle's direction of travel (negative: behind);
    * ``meet`` [s], drawn uniformly: how long after onset it comes level with the acting vehicle
      (centres level along the road), a time-to-conflict: it needs a closing speed, a
      ``speed_offset`` range on one side of 0 (positive: the ego catches up from behind;
      negative: the acting vehicle catches up with it) or ``oncoming``.

    Neither given: ``ahead`` is :data:`DEFAULT_AHEAD` (following it). ``layouts`` are the scene
    layouts of closed-loop episodes (None: the behaviour's own).
    """

    slot: str = "subject"
    lanes: tuple[int, ...] = (0,)
    ahead: tuple[float, float] | None = None  # [m] at the scheduled onset; None: meet, or DEFAULT_AHEAD
    oncoming: bool = False
    layouts: tuple[str, ...] | None = None
    speed_offset: tuple[float, float] = (0.0, 0.0)  # [m/s] the ego's speed over the acting vehicle's
    meet: tuple[float, float] | None = None  # [s] after the scheduled onset, the ego level with the acting vehicle

    def __post_init__(self) -> None:
        if self.slot not in PLACEMENT_SLOTS:
            raise ValueError(f"EgoPlacement.slot must be one of {PLACEMENT_SLOTS}, got {self.slot!r}")
        if not self.lanes or not all(isinstance(x, int) and not isinstance(x, bool) for x in self.lanes):
            raise ValueError(f"EgoPlacement.lanes must be a non-empty tuple of ints, got {self.lanes!r}")
        for name, unit in (("ahead", "m"), ("speed_offset", "m/s"), ("meet", "s")):
            if getattr(self, name) is not None and not _finite_range(getattr(self, name)):
                raise ValueError(
                    f"EgoPlacement.{name} must be a finite (low, high) range [{unit}], got {getattr(self, name)!r}"
                )
        if max(map(abs, self.speed_offset)) > MAX_SPEED_OFFSET:
            raise ValueError(
                f"EgoPlacement.speed_offset must lie within +-{MAX_SPEED_OFFSET:g} m/s, got {self.speed_offset!r}"
            )
        if self.meet is not None:
            self._check_meet()
        if self.slot == "partner" and (self.meet is not None or self.speed_offset != (0.0, 0.0)):
            raise ValueError("EgoPlacement: a partner-slot ego drives the partner's slot; give no meet or speed_offset")
        if self.layouts is not None and not self.layouts:
            raise ValueError("EgoPlacement.layouts must name at least one layout, or be None")

    def _check_meet(self) -> None:
        if self.ahead is not None:
            raise ValueError("EgoPlacement: give ahead [m] or meet [s], not both")
        if self.meet[0] < 0:
            raise ValueError(f"EgoPlacement.meet must be >= 0 s after onset, got {self.meet!r}")
        lo, hi = self.speed_offset
        if not self.oncoming and lo <= 0 <= hi:
            raise ValueError(
                f"EgoPlacement.meet needs a closing speed: a speed_offset range on one side of 0 or oncoming, "
                f"got speed_offset {self.speed_offset!r}"
            )

    def to_dict(self) -> dict:
        return {
            "slot": self.slot,
            "lanes": list(self.lanes),
            "ahead": None if self.ahead is None else list(self.ahead),
            "oncoming": self.oncoming,
            "layouts": None if self.layouts is None else list(self.layouts),
            "speed_offset": list(self.speed_offset),
            "meet": None if self.meet is None else list(self.meet),
        }

    @classmethod
    def from_dict(cls, d: dict) -> EgoPlacement:
        def pair(key: str, default=None):
            value = d.get(key, default)
            return None if value is None else tuple(value)

        return cls(
            d["slot"],
            tuple(d["lanes"]),
            pair("ahead"),
            bool(d["oncoming"]),
            pair("layouts"),
            pair("speed_offset", (0.0, 0.0)),
            pair("meet"),
        )


def _finite_range(pair) -> bool:
    """Whether ``pair`` is ``(low, high)`` of finite numbers with ``low <= high``."""
    return (
        isinstance(pair, (tuple, list))
        and len(pair) == 2
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in pair)
        and pair[0] <= pair[1]
    )


class Behaviour:
    """Base class of anomaly behaviours (see the module docstring)."""

    name: ClassVar[str] = ""
    #: scene layouts this behaviour can act in; the subject slot becomes the acting vehicle
    layouts: ClassVar[tuple[str, ...]] = ("side_by_side", "overtake", "overtaken", "following", "opposite")
    #: [s] range of the behaviour's duration when the scene does not fix it
    duration_range: ClassVar[tuple[float, float]] = (2.0, 4.0)
    #: whether the behaviour stays in control until the episode ends (e.g. wrong-way)
    until_end: ClassVar[bool] = False
    #: [s] latest sensible onset, for behaviours bound to a manoeuvre early in the scene (None: any)
    latest_onset: ClassVar[float | None] = None
    #: where a closed-loop ego starts to be endangered (default: 25-40 m behind the acting vehicle in its lane)
    ego: ClassVar[EgoPlacement] = EgoPlacement()
    #: whether the behaviour drives backwards on purpose: its commands may take the speed below 0 even where
    #: the drivers' ``behaviour_min_speed`` stops other behaviours' braking at a standstill
    reverses: ClassVar[bool] = False

    def __init__(self, intensity: float, onset: float, duration: float, rng: np.random.Generator) -> None:
        if not 0.0 <= intensity <= 1.0:
            raise ValueError(f"{self.name}: intensity must be in [0, 1], got {intensity}")
        if onset < 0 or duration <= 0:
            raise ValueError(f"{self.name}: need onset >= 0 and duration > 0, got {onset}, {duration}")
        self.intensity = float(intensity)
        self.onset = float(onset)
        self.duration = float(duration)
        self.rng = rng
        self.partner = None
        self._started = False
        self._stopped = False

    @property
    def maad_code(self) -> int:
        return MAAD_CODES.get(self.name, MAAD_ELSE)

    @property
    def end(self) -> float:
        """[s] time at which the behaviour hands control back (inf for ``until_end``)."""
        return np.inf if self.until_end else self.onset + self.duration

    def active(self, t: float) -> bool:
        return self.onset <= t < self.end

    def ensure_started(self, driver) -> None:
        if not self._started:
            self._started = True
            self.start(driver)

    def ensure_stopped(self, driver) -> None:
        if self._started and not self._stopped:
            self._stopped = True
            self.stop(driver)

    # -- hooks ---------------------------------------------------------------------------
    def start(self, driver) -> None:
        """Called once at onset."""

    def stop(self, driver) -> None:
        """Called once when the behaviour ends (not for ``until_end`` behaviours)."""

    def control(self, driver) -> dict | None:
        """``{"steering": [rad], "acceleration": [m/s2]}`` this frame, or None to drive normally."""
        raise NotImplementedError

    def dynamics(self, driver, dt: float) -> bool:
        """Integrate the driver's state over ``dt`` [s] and return True, or return False for the default."""
        return False

    @classmethod
    def ready(cls, driver, partner) -> bool:
        """Whether the scene is in the situation this behaviour starts from (checked from the scheduled onset on).

        The generator runs the scene normally first and moves the onset to the first
        recorded step, at or after the scheduled one, where this holds. Default: always.
        """
        return True

    def label(self, t: float) -> int:
        """Label of the acting vehicle at time ``t`` [s]: ignore around onset, abnormal until the end."""
        if self.onset - IGNORE_BEFORE <= t < self.onset + IGNORE_AFTER:
            return IGNORE
        if self.onset + IGNORE_AFTER <= t < self.end:
            return ABNORMAL
        return NORMAL


class UnknownBehaviourError(ValueError):
    """No behaviour is registered under the name asked for (a user's mistake, not a bug)."""


class BehaviourError(Exception):
    """A behaviour's hook raised or returned something unusable: the behaviour's fault, not the simulator's."""

    def __init__(self, behaviour: str, hook: str, problem: str) -> None:
        super().__init__(behaviour, hook, problem)
        self.behaviour, self.hook, self.problem = behaviour, hook, problem

    def __str__(self) -> str:
        return f"behaviour {self.behaviour}: {self.hook}() {self.problem}"


def describe(behaviour: type[Behaviour] | Behaviour) -> str:
    """``'name' (module.Class)`` of a behaviour class or instance, for messages."""
    cls = behaviour if isinstance(behaviour, type) else type(behaviour)
    return f"{getattr(cls, 'name', '')!r} ({cls.__module__}.{cls.__qualname__})"


def _built_in(behaviour: type[Behaviour] | Behaviour) -> bool:
    cls = behaviour if isinstance(behaviour, type) else type(behaviour)
    return cls.__module__.split(".")[0] == __name__.split(".")[0]


@contextmanager
def hook_errors(behaviour: type[Behaviour] | Behaviour, hook: str) -> Iterator[None]:
    """Turn an exception raised by a plug-in behaviour's ``hook`` into a :class:`BehaviourError` (see the module)."""
    try:
        yield
    except BehaviourError:
        raise
    except Exception as err:
        if _built_in(behaviour):
            raise
        frame = traceback.extract_tb(err.__traceback__)[-1]
        where = f" at {Path(frame.filename).name}:{frame.lineno}"
        raise BehaviourError(describe(behaviour), hook, f"raised {type(err).__name__}: {err}{where}") from err


def call_hook(behaviour: type[Behaviour] | Behaviour, hook: str, *args):
    """``getattr(behaviour, hook)(*args)`` under :func:`hook_errors`."""
    with hook_errors(behaviour, hook):
        return getattr(behaviour, hook)(*args)


REGISTRY: dict[str, type[Behaviour]] = {}
SNAKE_CASE = re.compile(r"[a-z][a-z0-9]*(_[a-z0-9]+)*")  # a behaviour's name


def qualified_name(cls: type) -> str:
    """``module.QualName`` of a class: how a behaviour is told apart from another of the same name."""
    return f"{cls.__module__}.{cls.__qualname__}"


def register(cls: type[Behaviour]) -> type[Behaviour]:
    """Class decorator: validate a behaviour class and make it available by its ``name``.

    The one home of the rules a behaviour class must follow; each broken rule is a
    ``TypeError`` or ``ValueError`` of one line naming the fix. A name another class holds is
    refused; registering the same class again is a no-op. The scene layouts it names are the
    env's to check (``envs.layouts.get_layout``).
    """
    _check_class(cls)
    taken = REGISTRY.get(cls.name)
    if taken is not None and qualified_name(taken) != qualified_name(cls):
        raise ValueError(
            f"behaviour name {cls.name!r} is taken by {qualified_name(taken)}; give {cls.__name__} another name"
        )
    REGISTRY[cls.name] = cls
    return cls


def _check_class(cls) -> None:
    if not (isinstance(cls, type) and issubclass(cls, Behaviour)) or cls is Behaviour:
        raise TypeError(f"{cls!r} is not a Behaviour subclass; subclass policies.behaviour.Behaviour")
    name = cls.name
    if not isinstance(name, str) or not SNAKE_CASE.fullmatch(name) or name == "normal":
        raise ValueError(
            f"name must be a snake_case string other than 'normal', got {name!r}; "
            f"set e.g. name = {re.sub(r'(?<!^)(?=[A-Z])', '_', cls.__name__).lower()!r}"
        )
    if cls.control is Behaviour.control:
        raise TypeError(
            f"{cls.__name__} does not implement control(driver); return "
            "{'steering': rad, 'acceleration': m/s2} (or None to drive normally)"
        )
    layouts = cls.layouts
    if not isinstance(layouts, (tuple, list)) or not layouts or not all(isinstance(x, str) for x in layouts):
        raise ValueError(
            f"layouts must be a non-empty tuple of layout names, got {layouts!r}; e.g. layouts = ('following',)"
        )
    placement = cls.ego
    if not isinstance(placement, EgoPlacement):
        raise TypeError(
            f"ego must be a policies.behaviour.EgoPlacement, got {placement!r}; e.g. "
            "ego = EgoPlacement(lanes=(0,), ahead=(-40.0, -25.0)) for an ego following it"
        )
    off = [x for x in placement.layouts or () if x not in layouts]
    if off:
        raise ValueError(
            f"ego.layouts {off} are not among the behaviour's layouts {list(layouts)}; "
            "choose closed-loop layouts it acts in"
        )
    span = cls.duration_range
    if not (_finite_range(span) and span[0] > 0):
        raise ValueError(f"duration_range must be (low, high) seconds with 0 < low <= high, got {span!r}")


def get_behaviour(name: str) -> type[Behaviour]:
    """The registered behaviour class ``name``; a clear error lists the valid choices."""
    import policies.anomalies  # noqa: F401  (registers the built-in behaviours)

    try:
        return REGISTRY[name]
    except KeyError:
        raise UnknownBehaviourError(f"unknown behaviour {name!r}; choose from {sorted(REGISTRY)}") from None
