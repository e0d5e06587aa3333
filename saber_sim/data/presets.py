"""Versioned dataset presets. A published preset is frozen: changing one, or changing what the
generator writes for it, means a new version.

Version 2 (all presets): lane nodes at the centre of the next 5 m block (:mod:`saber_sim.data.lanes`);
version 1 put them at the block's start boundary, so the front node came arbitrarily close to
the vehicle once per block and ``L_t`` then hid the lane's direction. Scenes are unchanged.

``maad-v2`` matches MAAD's scale: 80 normal train scenes (16 more for validation), two
interacting vehicles, 25-127 steps at 5 Hz; its test split has 5 episodes per anomaly class
and 25 normal ones (80 scenes, MAAD has 66), so that normal frames make up about as large a
share as in MAAD's test split (~85 %).

``maad100x-v2`` is ``maad-v2`` with every episode count times 100 (17,600 episodes, the same
class balance and scene distributions); :func:`scaled` makes such a version of any preset.
It starts at version 2, the lane nodes of every current preset.

Version 3 (``maad-v3``, ``tiny-v3``, ``traffic-v3``, ``maad4x-v4``, ``maad100x-v3``: every family
with normal drivers): the normal drivers drive as people do (:data:`HUMAN_DRIVERS`: human lane
changes whose decisions spread over the episode, slowdowns, lane keeping of 0.2-0.3 m SDLP,
braking that ends at a standstill). ``maad-v3`` also scales each anomaly class's duration as
calibrated with CVM against MAAD's per-class figures (:data:`CLASS_DURATION_SCALE_V3`) and has 80
normal test episodes, so that normal frames stay ~85 % of its test split; ``maad4x-v4`` and
``maad100x-v3`` are it times 4 and 100, ``tiny-v3`` and ``traffic-v3`` their v2 with the v3 drivers.

Version 4 (``maad-v4``, ``tiny-v4``, ``traffic-v4``, ``maad4x-v5``, ``maad100x-v4``): an anomaly behaviour's
braking ends at a standstill as a driver's does (:data:`STOPPING_DRIVERS`), unless the behaviour reverses on
purpose. In version 3 a pushing-aside car's gap controller, level with a partner that brakes hard, rolled
its car backwards at up to several m/s in every pushing-aside episode, and into the braking partner.
Nothing else changes: normal episodes, the other classes' episodes, and therefore the training and
validation splits, are those of version 3 byte for byte.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from envs.config import MIN_SPAWN_GAP, background_capacity, drivers, road_geometry
from envs.road import RoadGeometry
from policies.behaviour import MAAD_CODES, Behaviour, get_behaviour
from policies.driver import DriverDistribution
from saber_sim.util.errors import UserError, user_errors
from saber_sim.util.limits import check_plan

MAAD_CLASSES: tuple[str, ...] = tuple(MAAD_CODES)
COUNTS = ("train_episodes", "val_episodes", "test_normal_episodes", "test_per_class")  # episode counts of a preset


@dataclass(frozen=True)
class Preset:
    """Everything that defines a generated dataset besides the seed."""

    name: str
    version: int
    train_episodes: int
    val_episodes: int
    test_normal_episodes: int
    test_per_class: int  # anomaly episodes per behaviour in the test split
    behaviours: tuple[str, ...] = MAAD_CLASSES
    intensity: tuple[float, float] = (0.3, 1.0)  # [] drawn uniformly per anomaly episode
    #: [s] range of the behaviour's active part; None uses each behaviour's own ``duration_range``
    behaviour_duration: tuple[float, float] | None = None
    duration_scale: float = 1.0  # [] multiplies the drawn active duration (calibrated per preset)
    #: [] behaviour name -> the scale of its active duration, in place of ``duration_scale`` (calibrated per class)
    class_duration_scale: dict[str, float] = field(default_factory=dict)
    episode_duration: tuple[float, float] = (5.0, 25.4)  # [s] 25-127 steps at 5 Hz
    onset: tuple[float, float] = (3.0, 14.0)  # [s] anomaly onset range (capped by a behaviour's latest_onset)
    tail: tuple[float, float] = (1.0, 8.0)  # [s] normal driving after a finite behaviour ends
    background_vehicles: int = 0
    background_range: float = 400.0  # [m]
    simulation_frequency: int = 15  # [Hz]
    policy_frequency: int = 5  # [Hz]
    block: float = 5.0  # [m] lane-node block length
    road: RoadGeometry = field(default_factory=RoadGeometry)
    drivers: DriverDistribution = field(default_factory=DriverDistribution)

    @property
    def id(self) -> str:
        return f"{self.name}-v{self.version}"

    @property
    def episodes(self) -> int:
        """Episodes of a dataset of the preset, every split."""
        return (
            self.train_episodes
            + self.val_episodes
            + self.test_normal_episodes
            + self.test_per_class * len(self.behaviours)
        )

    @property
    def dt(self) -> float:
        """[s] recording step."""
        return 1.0 / self.policy_frequency

    def active_duration(self, cls: type[Behaviour], rng: np.random.Generator) -> float:
        """[s] an anomaly's active duration, drawn from ``rng``: from the preset's range or the behaviour's,
        times the behaviour's scale."""
        scale = self.class_duration_scale.get(cls.name, self.duration_scale)
        return float(rng.uniform(*(self.behaviour_duration or cls.duration_range))) * scale

    def validate(self) -> Preset:
        """``self`` if every field is usable, else a one-line :class:`~saber_sim.util.errors.UserError` naming it."""
        counts = {k: getattr(self, k) for k in COUNTS}
        bad = [k for k, v in counts.items() if not _integer(v) or v < 0]
        if bad:
            raise UserError(f"episode counts must be non-negative integers, got {bad} = {[counts[k] for k in bad]}")
        lo, hi = _pair("intensity", self.intensity)
        if not 0.0 <= lo <= hi <= 1.0:
            raise UserError(f"intensity range must satisfy 0 <= low <= high <= 1, got {self.intensity}")
        if not 0 < _pair("episode_duration", self.episode_duration)[0] <= self.episode_duration[1]:
            raise UserError(f"episode_duration must be a positive (low, high) range, got {self.episode_duration}")
        scales = {"duration_scale": self.duration_scale, **self.class_duration_scale}
        scale_ok = isinstance(self.class_duration_scale, dict) and all(_finite(v) and v > 0 for v in scales.values())
        if not scale_ok or (
            self.behaviour_duration is not None
            and not 0 < _pair("behaviour_duration", self.behaviour_duration)[0] <= self.behaviour_duration[1]
        ):
            raise UserError(f"behaviour durations must be positive, got {self.behaviour_duration} x {scales}")
        onset, tail = _pair("onset", self.onset), _pair("tail", self.tail)
        if (
            not 0 <= onset[0] <= onset[1]
            or not 0 <= tail[0] <= tail[1]
            or onset[1] + tail[1] + 1.0 > self.episode_duration[1]
        ):
            raise UserError(
                f"onset range {self.onset} and tail {self.tail} must be (low, high) ranges >= 0 that leave at least "
                f"1 s of anomaly within the longest episode ({self.episode_duration[1]} s)"
            )
        for key in ("simulation_frequency", "policy_frequency"):
            if not _integer(getattr(self, key)) or getattr(self, key) < 1:
                raise UserError(f"{key} must be an integer >= 1 [Hz], got {getattr(self, key)!r}")
        if self.simulation_frequency % self.policy_frequency:
            raise UserError(
                "simulation_frequency must be a multiple of policy_frequency "
                f"(got {self.simulation_frequency} and {self.policy_frequency})"
            )
        if not (_finite(self.block) and self.block > 0):
            raise UserError(f"block must be a finite length > 0 [m], got {self.block!r}")
        if not isinstance(self.road, RoadGeometry) or not isinstance(self.drivers, DriverDistribution):
            raise UserError("road must be a RoadGeometry and drivers a DriverDistribution")
        with user_errors():
            road_geometry(asdict(self.road))
        if not (_finite(self.background_range) and self.background_range > 0):
            raise UserError(f"background_range must be a finite distance > 0 [m], got {self.background_range!r}")
        most = background_capacity(self.road, self.background_range)
        if not _integer(self.background_vehicles) or not 0 <= self.background_vehicles <= most:
            raise UserError(
                f"background_vehicles must be an integer from 0 to {most} (what fits {MIN_SPAWN_GAP:g} m apart in "
                f"every lane of the first {min(self.background_range, self.road.length):g} m), "
                f"got {self.background_vehicles!r}"
            )
        if not isinstance(self.behaviours, tuple) or len(set(self.behaviours)) != len(self.behaviours):
            raise UserError(f"behaviours must be a tuple of distinct names, got {self.behaviours!r}")
        with user_errors():
            for b in [*self.behaviours, *self.class_duration_scale]:
                get_behaviour(b)
        check_plan(
            self.episodes,
            f"a dataset of preset {self.id}",
            "ask for fewer (generate --scale and the episode counts, stress --episodes and --normal-episodes), "
            "or make several datasets with other seeds",
        )
        return self

    def to_dict(self) -> dict:
        """The fields as JSON types; those added after version 2 only where set, so v2's configs stay as written."""
        values = {**asdict(self), "drivers": self.drivers.to_dict()}
        return {k: v for k, v in values.items() if not (k in _LATER and v == _LATER[k])}


def _times(preset: Preset, factor: int) -> dict[str, int]:
    """``preset``'s episode counts times ``factor``."""
    return {k: getattr(preset, k) * factor for k in COUNTS}


#: fields added after the v2 presets, with the values that mean what a config without them meant
_LATER = {"class_duration_scale": {}}


#: normal drivers as people drive (version 3): lane keeping with an SDLP of 0.2-0.3 m, human lane changes spread
#: over the episode, slowdowns, and braking that ends at a standstill
HUMAN_DRIVERS = DriverDistribution(
    lateral_fluctuation=0.25,
    lateral_fluctuation_tau=4.0,
    lane_change_duration=6.3,
    first_decision=15.0,
    slowdown_interval=60.0,
    slowdown_speed=(2.0, 16.0),
    min_speed=0.0,
)

#: version 4: the drivers of version 3, whose anomaly behaviours' braking ends at a standstill too
STOPPING_DRIVERS = replace(HUMAN_DRIVERS, behaviour_min_speed=0.0)

_V2 = {
    p.name: p
    for p in (
        Preset(
            "maad",
            2,
            train_episodes=80,
            val_episodes=16,
            test_normal_episodes=25,
            test_per_class=5,
            duration_scale=0.75,
        ),
        Preset(
            "tiny",
            2,
            train_episodes=6,
            val_episodes=3,
            test_normal_episodes=2,
            test_per_class=1,
            episode_duration=(5.0, 16.0),
            onset=(2.0, 3.0),
            tail=(0.4, 1.0),
            duration_scale=0.5,
        ),
        Preset(
            "traffic",
            2,
            train_episodes=40,
            val_episodes=8,
            test_normal_episodes=11,
            test_per_class=3,
            background_vehicles=28,
            road=RoadGeometry(length=1600.0),
            background_range=600.0,
        ),
        Preset(
            "maad4x",
            3,
            train_episodes=320,
            val_episodes=64,
            test_normal_episodes=100,
            test_per_class=20,
            duration_scale=0.75,
        ),
        Preset(
            "maad100x",
            2,
            train_episodes=8000,
            val_episodes=1600,
            test_normal_episodes=2500,
            test_per_class=500,
            duration_scale=0.75,
        ),
    )
}
#: [] the anomalies' duration scales of version 3, calibrated per class with CVM (benchmarks/calibrate.py)
CLASS_DURATION_SCALE_V3: dict[str, float] = {
    "aggressive_overtaking": 1.0,
    "pushing_aside": 3.0,
    "right_spreading": 0.5,
    "left_spreading": 0.5,
    "tailgating": 2.0,
    "thwarting": 0.75,
    "off_road": 3.0,
    "staggering": 2.0,
    "skidding": 1.5,
    "wrong_way": 1.0,
    "aggressive_reeving": 1.5,
}
#: 80 normal test episodes: the calibrated anomalies last longer, and normal frames stay ~85 % of the test split's
MAAD_V3 = replace(
    _V2["maad"],
    version=3,
    test_normal_episodes=80,
    drivers=HUMAN_DRIVERS,
    class_duration_scale=CLASS_DURATION_SCALE_V3,
)
MAAD_V4 = replace(MAAD_V3, version=4, drivers=STOPPING_DRIVERS)
PRESETS: dict[str, Preset] = {
    p.id: p
    for p in (
        *_V2.values(),
        # v2 kept its anomalies a third longer than maad-v2's (duration_scale 1.0); frozen as published
        Preset("maad4x", 2, train_episodes=320, val_episodes=64, test_normal_episodes=100, test_per_class=20),
        MAAD_V3,
        replace(_V2["tiny"], version=3, drivers=HUMAN_DRIVERS),
        replace(_V2["traffic"], version=3, drivers=HUMAN_DRIVERS),
        replace(MAAD_V3, name="maad4x", version=4, **_times(MAAD_V3, 4)),
        replace(MAAD_V3, name="maad100x", **_times(MAAD_V3, 100)),
        MAAD_V4,
        replace(_V2["tiny"], version=4, drivers=STOPPING_DRIVERS),
        replace(_V2["traffic"], version=4, drivers=STOPPING_DRIVERS),
        replace(MAAD_V4, name="maad4x", version=5, **_times(MAAD_V4, 4)),
        replace(MAAD_V4, name="maad100x", **_times(MAAD_V4, 100)),
    )
}

#: unversioned names resolve to the latest version
LATEST = {p.name: p.id for p in sorted(PRESETS.values(), key=lambda p: p.version)}


def _integer(x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _finite(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def _pair(name: str, value) -> tuple[float, float]:
    """``value`` as a (low, high) pair of finite numbers, else a UserError."""
    if not isinstance(value, (tuple, list)) or len(value) != 2 or not all(map(_finite, value)):
        raise UserError(f"{name} must be a (low, high) pair of finite numbers, got {value!r}")
    return float(value[0]), float(value[1])


def scaled(preset: Preset, factor: int) -> Preset:
    """``preset`` with every episode count times ``factor``: the same class balance, ``factor`` times the episodes.

    Named ``<name>+x<factor>``, so it is never mistaken for a frozen preset.
    """
    if not _integer(factor) or factor < 1:
        raise UserError(f"--scale must be an integer >= 1, got {factor!r}")
    return replace(preset, name=f"{preset.name}+x{factor}", **_times(preset, factor)).validate()


def preset_from_config(config: dict) -> Preset:
    """A validated :class:`Preset` from a dataset meta's ``"config"`` (JSON: lists for tuples, dicts for parts)."""
    if not isinstance(config, dict):
        raise UserError(f"a generation config must be a JSON object, got {type(config).__name__}")
    unknown = sorted(set(config) - {f.name for f in fields(Preset)})
    if unknown:
        raise UserError(f"generation config has unknown fields {unknown}; it comes from another saber-sim version")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
    with user_errors("generation config: "):
        kw["road"] = road_geometry(config.get("road", {}))
        kw["drivers"] = drivers(config.get("drivers", {}))
        preset = Preset(**kw)
    return preset.validate()


def get_preset(name: str) -> Preset:
    """A preset by id (``maad-v2``) or name (``maad``, the latest version)."""
    key = LATEST.get(name, name)
    if key not in PRESETS:
        raise UserError(f"unknown preset {name!r}; choose from {sorted(PRESETS)} (or {sorted(LATEST)})")
    return PRESETS[key]


def customise_part(part: RoadGeometry | DriverDistribution, **changes):
    """A preset's ``road`` or ``drivers`` with the given (not None) fields changed, or None if nothing
    changes; a UserError if invalid."""
    changes = {k: v for k, v in changes.items() if v is not None}
    if not changes:
        return None
    with user_errors():
        return replace(part, **changes)


def customise(preset: Preset, **changes) -> Preset:
    """A preset with some fields changed, named ``+custom`` so it is never mistaken for the frozen one."""
    changes = {k: v for k, v in changes.items() if v is not None}
    if not changes:
        return preset
    name = preset.name if preset.name.endswith("+custom") else preset.name + "+custom"
    return replace(preset, name=name, **changes).validate()
