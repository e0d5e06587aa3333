"""Versioned dataset presets. A published preset is frozen: changing one, or changing what the
generator writes for it, means a new version.

Version 2 (all presets): lane nodes at the centre of the next 5 m block (:mod:`saber_sim.lanes`);
version 1 put them at the block's start boundary, so the front node came arbitrarily close to
the vehicle once per block and ``L_t`` then hid the lane's direction. Scenes are unchanged.

``maad-v2`` matches MAAD's scale: 80 normal train scenes (16 more for validation), two
interacting vehicles, 25-127 steps at 5 Hz; its test split has 5 episodes per anomaly class
and 25 normal ones (80 scenes, MAAD has 66), so that normal frames make up about as large a
share as in MAAD's test split (~85 %).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from envs.road import RoadGeometry
from policies.behaviour import MAAD_CODES
from policies.driver import DriverDistribution

MAAD_CLASSES: tuple[str, ...] = tuple(MAAD_CODES)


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
    def dt(self) -> float:
        """[s] recording step."""
        return 1.0 / self.policy_frequency

    def validate(self) -> Preset:
        counts = {
            k: getattr(self, k) for k in ("train_episodes", "val_episodes", "test_normal_episodes", "test_per_class")
        }
        bad = [k for k, v in counts.items() if not isinstance(v, int) or v < 0]
        if bad:
            raise ValueError(f"episode counts must be non-negative integers, got {bad} = {[counts[k] for k in bad]}")
        lo, hi = self.intensity
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(f"intensity range must satisfy 0 <= low <= high <= 1, got {self.intensity}")
        if not 0 < self.episode_duration[0] <= self.episode_duration[1]:
            raise ValueError(f"episode_duration must be a positive (low, high) range, got {self.episode_duration}")
        if self.duration_scale <= 0 or (
            self.behaviour_duration is not None and not 0 < self.behaviour_duration[0] <= self.behaviour_duration[1]
        ):
            raise ValueError(
                f"behaviour durations must be positive, got {self.behaviour_duration} x {self.duration_scale}"
            )
        if not 0 <= self.onset[0] <= self.onset[1] or self.onset[1] + self.tail[1] + 1.0 > self.episode_duration[1]:
            raise ValueError(
                f"onset range {self.onset} and tail {self.tail} must leave at least 1 s of anomaly "
                f"within the longest episode ({self.episode_duration[1]} s)"
            )
        if self.background_vehicles < 0:
            raise ValueError(f"background_vehicles must be >= 0, got {self.background_vehicles}")
        if self.simulation_frequency < self.policy_frequency or self.simulation_frequency % self.policy_frequency:
            raise ValueError(
                "simulation_frequency must be a multiple of policy_frequency "
                f"(got {self.simulation_frequency} and {self.policy_frequency})"
            )
        from policies.behaviour import get_behaviour

        for b in self.behaviours:
            get_behaviour(b)
        return self

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, Preset] = {
    p.id: p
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
        Preset("maad4x", 2, train_episodes=320, val_episodes=64, test_normal_episodes=100, test_per_class=20),
    )
}
#: unversioned names resolve to the latest version
LATEST = {p.name: p.id for p in sorted(PRESETS.values(), key=lambda p: p.version)}


def get_preset(name: str) -> Preset:
    """A preset by id (``maad-v2``) or name (``maad``, the latest version)."""
    key = LATEST.get(name, name)
    if key not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)} (or {sorted(LATEST)})")
    return PRESETS[key]


def customise(preset: Preset, **changes) -> Preset:
    """A preset with some fields changed, named ``+custom`` so it is never mistaken for the frozen one."""
    changes = {k: v for k, v in changes.items() if v is not None}
    if not changes:
        return preset
    name = preset.name if preset.name.endswith("+custom") else preset.name + "+custom"
    return replace(preset, name=name, **changes).validate()
