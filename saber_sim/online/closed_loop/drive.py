"""Driving closed-loop episodes: one loop for every ego and warning, recorded and scored, on any number of processes."""

from __future__ import annotations

import copy
import math
import pickle
import sys
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm.auto import tqdm

from envs.divided_highway import DividedHighwayEnv
from policies.behaviour import qualified_name
from policies.ego import Ego
from saber_sim.data.generator import base_config
from saber_sim.data.presets import Preset
from saber_sim.data.recorder import Recorder, StableIds
from saber_sim.features import frame_tensors, regime
from saber_sim.models.base import Detector
from saber_sim.online.alarms import AlarmRule
from saber_sim.online.closed_loop.episodes import Episode
from saber_sim.online.closed_loop.warnings import NOTHING, Oracle, Unwarned, Warned, Watch, live_scorer
from saber_sim.online.safety import time_to_collision
from saber_sim.online.scorer import LiveScorer
from saber_sim.scoring import score_frames
from saber_sim.util.atomic import write_parquet
from saber_sim.util.backends import Backend, run_tasks
from saber_sim.util.errors import UserError

BACKGROUND_VEHICLES = 4  # normal drivers besides the scene's


@dataclass(frozen=True)
class Setup:
    """What every drive of a run shares (picklable: sent to worker processes).

    Unwarned drives are scored by every one of ``detectors`` (they do not depend on any), so
    detectors compared on the same episodes share them.
    """

    preset: Preset
    detectors: tuple[Detector, ...]
    background_vehicles: int = BACKGROUND_VEHICLES

    def env_config(self, ego: Ego) -> dict:
        return {
            **base_config(self.preset),
            "ego": "agent",
            "background_vehicles": int(self.background_vehicles),
            "action": dict(ego.action),
        }


@dataclass
class Drive:
    """One episode driven by one ego: what the report measures (definitions in :mod:`saber_sim.online.closed_loop`)."""

    episode: str  # the episode's key
    kind: str
    behaviour: str
    env_seed: int
    steps: int  # recorded steps, the last one included
    hours: float  # [h] driven
    onset: float | None  # [s] the behaviour's onset; None: it never started
    crashed: bool
    min_ttc: float  # [s] the least time-to-collision of the drive; 0 for a collision
    mean_speed: float  # [m/s] the ego's speed averaged over the drive's steps: its progress
    intensity: float
    ego_id: int | None = None  # the ego's recorded vehicle id (recorded drives)
    table: pd.DataFrame | None = None  # the recorded drive, until it is scored
    scores: tuple[pd.DataFrame, ...] = ()  # per detector: causal per-vehicle scores of a recorded drive
    detection_delay: float | None = None  # [s] alarm-warned drives: onset to the warning; None: missed

    @property
    def started(self) -> bool:
        return self.onset is not None

    def to_json(self) -> dict:
        """The drive's row of the report's ``episodes``."""
        return {
            "episode": self.episode,
            "kind": self.kind,
            "behaviour": self.behaviour,
            "env_seed": self.env_seed,
            "steps": self.steps,
            "hours": self.hours,
            "onset": self.onset,
            "started": self.started,
            "crashed": self.crashed,
            "min_ttc": self.min_ttc,
            "mean_speed": self.mean_speed,
            "intensity": self.intensity,
            "detection_delay": self.detection_delay,
        }


@dataclass
class _Progress:
    """How far a drive has come: its step, and what it has measured so far."""

    t: int = 0
    min_ttc: float = math.inf  # [s]
    speed: float = 0.0  # [m/s] the ego's speeds summed over the steps so far


def drive(
    env: DividedHighwayEnv,
    ego: Ego,
    episode: Episode,
    warning: Unwarned | Oracle,
    recorder: Callable[[DividedHighwayEnv], Recorder] | None = None,
) -> Drive:
    """Drive one episode: ``ego`` acts at every policy step on what ``warning`` tells it.

    Steps 0 .. duration * policy_frequency are recorded into ``recorder(env)`` (built on the
    reset road) as the wrapper would record them; the drive ends early when the ego crashes.
    """
    env.reset(seed=episode.env_seed, options={"config": episode.env_config()})
    ego.reset(env)
    warning.reset(env)
    rec = recorder(env) if recorder is not None else None
    return _drive_on(env, ego, episode, warning, _Progress(), rec)


def branched_drives(
    env: DividedHighwayEnv,
    ego: Ego,
    episode: Episode,
    scorers: Mapping[int, LiveScorer],
    watches: Sequence[Watch],
    of: Sequence[int],
    known: Mapping[int, Mapping[int, dict[int, float]]],
) -> list[Drive]:
    """:func:`drive` of ``episode`` warned by each of ``watches``, in few simulations.

    ``watches[i]`` applies its rule to the scores of ``scorers[of[i]]`` (detectors' live scorers,
    by detector index), whose per-vehicle scores of the unwarned drive are ``known[of[i]]`` by step. Drives
    whose ego has acted alike at every step so far are in the same state: they are simulated as one and
    each detector scores the step once (with the known scores while the simulation still is the unwarned
    drive, live after it); a drive goes its own way from a copy of the simulation at the first step its
    ego acts otherwise. Egos act alike when warned alike (about the same vehicles with the same scores, or
    about nothing, where :class:`~policies.ego.Ego` acts as unwarned whatever the scores), and an ego whose
    ``trial_acts`` allows it is tried on each warning: warned otherwise, it acts alike when its action, its
    own state and its target lane come out the same (a warning it does not react to).
    """
    env.reset(seed=episode.env_seed, options={"config": episode.env_config()})
    ego.reset(env)
    recording = None  # one recording of the road for every detector's scorer
    for live in scorers.values():
        live.reset(env, recording)
        recording = live.recording
    for watch in watches:
        watch.reset()
    out: list[Drive | None] = [None] * len(watches)
    todo = [_Branch(env, ego, dict(scorers), list(range(len(watches))), _Progress())]
    steps = _Steps(episode, watches, of, known, todo, out)
    while todo:
        branch = todo.pop()
        while True:
            if branch.action is not None:
                branch.env.action_type.act(branch.action)
                branch.env.advance()
                branch.progress.t += 1
            if steps.see(branch):
                break
    return out


@dataclass
class _Branch:
    """One simulation of :func:`branched_drives`: the drives of ``members`` (indices of its watches) while alike."""

    env: DividedHighwayEnv
    ego: Ego
    live: dict[int, LiveScorer]  # the scorers its members watch, by detector index
    members: list[int]
    progress: _Progress
    unwarned: bool = True  # still the unwarned drive: its known scores hold
    action: Any = None  # the ego's action at the step seen last (None: no step seen yet)


@dataclass
class _Steps:
    """What every branch of one :func:`branched_drives` call shares: its arguments, its queue and its results."""

    episode: Episode
    watches: Sequence[Watch]
    of: Sequence[int]
    known: Mapping[int, Mapping[int, dict[int, float]]]
    todo: list[_Branch]
    out: list[Drive | None]

    def see(self, branch: _Branch) -> bool:
        """Score and measure ``branch``'s step, and split off its members warned otherwise (onto ``todo``).

        Returns whether the drive ends at this step (its members' drives then written to ``out``).
        """
        t = branch.progress.t
        views = {
            k: live.observe(t, self.known[k].get(t) if branch.unwarned else None) for k, live in branch.live.items()
        }
        seen = {i: self.watches[i].see(views[self.of[i]], t) for i in branch.members}
        if _measure(branch.env, self.episode, branch.progress):
            for i in branch.members:
                self.out[i] = _result(branch.env, self.episode, self.watches[i], branch.progress)
            return True
        alike: dict[object, list[int]] = {}
        for i in branch.members:
            warned, scores = seen[i]
            alike.setdefault((warned, tuple(sorted(scores.items()))) if warned else None, []).append(i)
        # tried where egos warned otherwise may act alike, or a warned ego may still act as the unwarned one
        if branch.ego.trial_acts and (len(alike) > 1 or (branch.unwarned and None not in alike)):
            groups = _tried(branch, [(members, seen[members[0]]) for members in alike.values()], None in alike)
        else:
            groups = [(members, branch.unwarned and key is None, seen[members[0]]) for key, members in alike.items()]
        (members, unwarned, how), *others = groups
        for group, alone, other in others:  # copied before ``branch`` takes its step
            live = self._live(branch, group)
            models = {id(s.detector): s.detector for s in live.values()}  # one model for every copy, not its weights
            ego = other.ego if isinstance(other, _Tried) else branch.ego
            env, ego, live = copy.deepcopy((branch.env, ego, live), models)
            copied = _Branch(env, ego, live, group, replace(branch.progress), alone)
            _take(copied, replace(other, ego=ego) if isinstance(other, _Tried) else other)
            self.todo.append(copied)
        branch.live, branch.members, branch.unwarned = self._live(branch, members), members, unwarned
        _take(branch, how)
        return False

    def _live(self, branch: _Branch, members: Sequence[int]) -> dict[int, LiveScorer]:
        """``branch``'s live scorers that ``members`` watch."""
        return {k: branch.live[k] for k in sorted({self.of[i] for i in members})}


@dataclass(frozen=True)
class _Tried:
    """An ego's step tried on a warning: the ego after it, its action and the target lane it left on the vehicle."""

    ego: Ego
    action: Any
    lane: object  # the vehicle's target_lane_index, or _NO_LANE

    def key(self) -> object:
        """Equal for steps that leave the drive in the same state (an ego that cannot be pickled: never equal)."""
        try:
            return pickle.dumps((self.action, self.ego, self.lane))
        except (pickle.PicklingError, TypeError, AttributeError):
            return object()


_NO_LANE = "no target lane"  # a vehicle without a target_lane_index attribute


def _tried(
    branch: _Branch, warnings: Sequence[tuple[list[int], Warned]], unwarned_among: bool
) -> list[tuple[list[int], bool, _Tried]]:
    """The step of ``branch``'s ego tried on each ``(members, warning)``, members whose egos act alike merged: per
    merged group its members, whether it is still the unwarned drive, and the step. ``unwarned_among``: one of the
    warnings is nothing (else the unwarned step is tried too, where the branch still is the unwarned drive)."""
    steps = [(members, _try(branch.env, branch.ego, warning)) for members, warning in warnings]
    unwarned = None
    if branch.unwarned:
        unwarned = (
            next(step for (_, w), (_, step) in zip(warnings, steps) if not w[0])
            if unwarned_among
            else _try(branch.env, branch.ego, NOTHING)
        ).key()
    merged: dict[object, tuple[list[int], _Tried]] = {}
    for members, step in steps:
        merged.setdefault(step.key(), ([], step))[0].extend(members)
    return [(members, key == unwarned, step) for key, (members, step) in merged.items()]


def _try(env: DividedHighwayEnv, ego: Ego, warning: Warned) -> _Tried:
    """A copy of ``ego`` acting on ``warning``, the env left as it was."""
    vehicle = env.vehicle
    before = getattr(vehicle, "target_lane_index", _NO_LANE)
    trial = copy.deepcopy(ego)
    action = _act(trial, env, *warning)
    step = _Tried(trial, action, getattr(vehicle, "target_lane_index", _NO_LANE))
    _set_lane(vehicle, before)
    return step


def _set_lane(vehicle, lane: object) -> None:
    if lane is not _NO_LANE:
        vehicle.target_lane_index = lane
    elif hasattr(vehicle, "target_lane_index"):
        del vehicle.target_lane_index


def _take(branch: _Branch, how: _Tried | Warned) -> None:
    """Set the action ``branch``'s ego takes at this step: a step tried (its ego and target lane taken over), or the
    ego acting on a warning."""
    if isinstance(how, _Tried):
        branch.ego, branch.action = how.ego, how.action
        _set_lane(branch.env.vehicle, how.lane)
    else:
        branch.action = _act(branch.ego, branch.env, *how)


def _drive_on(
    env: DividedHighwayEnv,
    ego: Ego,
    episode: Episode,
    warning: Unwarned | Oracle,
    progress: _Progress,
    rec: Recorder | None = None,
) -> Drive:
    """The rest of a drive from the step ``progress.t`` on (``warning`` has seen the steps before it)."""
    while True:
        if rec is not None:
            rec.record(progress.t)
        warned, scores = warning.update(env, progress.t)
        if _measure(env, episode, progress):
            break
        env.action_type.act(_act(ego, env, warned, scores))
        env.advance()
        progress.t += 1
    out = _result(env, episode, warning, progress)
    if rec is not None:
        out.table = rec.table() if rec.steps else None
        out.ego_id = rec.ids([env.vehicle])[0]
    return out


def _measure(env: DividedHighwayEnv, episode: Episode, progress: _Progress) -> bool:
    """Add this step's TTC and speed to ``progress``; whether the drive ends at this step."""
    progress.min_ttc = min(progress.min_ttc, time_to_collision(env.vehicle, env.road.vehicles))
    progress.speed += float(env.vehicle.speed)
    return bool(env.vehicle.crashed) or _over(env, episode)


def _result(env: DividedHighwayEnv, episode: Episode, warning: Unwarned | Oracle | Watch, progress: _Progress) -> Drive:
    """The drive that ends at step ``progress.t``."""
    steps = progress.t + 1
    out = _drive_of(env, episode, steps, progress.min_ttc, progress.speed / steps)
    if warning.detection_step is not None and out.onset is not None:
        out.detection_delay = max(0.0, warning.detection_step / env.config["policy_frequency"] - out.onset)
    return out


def _act(ego: Ego, env: DividedHighwayEnv, warned: frozenset[int], scores: dict[int, float]):
    """``ego.act(...)``, checked: an ego of a plug-in that raises or returns no action of the env is a UserError."""
    built_in = type(ego).__module__ == Ego.__module__
    try:
        action = ego.act(env, warned, scores)
    except Exception as err:
        if built_in:
            raise
        frame = traceback.extract_tb(err.__traceback__)[-1]
        raise UserError(
            f"ego {ego.name!r} ({qualified_name(type(ego))}): act() raised {type(err).__name__}: {err} at "
            f"{Path(frame.filename).name}:{frame.lineno}; fix the plug-in"
        ) from err
    if not env.action_space.contains(action):
        raise UserError(
            f"ego {ego.name!r} ({qualified_name(type(ego))}): act() returned {action!r}, not an action of "
            f"{env.action_space} (its action config {ego.action}); return one"
        )
    return action


def _over(env: DividedHighwayEnv, episode: Episode) -> bool:
    """Whether the drive ends at this step: the episode's length after the onset, or its longest duration."""
    onset = env.scene["onset"]
    end = (
        episode.config["duration"]
        if onset is None
        else min(episode.config["duration"], onset + episode.config["length"])
    )
    return env.time >= end - 1e-9


def _drive_of(env: DividedHighwayEnv, episode: Episode, steps: int, min_ttc: float, mean_speed: float) -> Drive:
    return Drive(
        episode=episode.key,
        kind=episode.kind,
        behaviour=episode.behaviour,
        env_seed=episode.env_seed,
        steps=steps,
        hours=steps / env.config["policy_frequency"] / 3600.0,
        onset=env.scene["onset"],
        crashed=bool(env.vehicle.crashed),
        min_ttc=0.0 if env.vehicle.crashed else float(min_ttc),
        mean_speed=mean_speed,
        intensity=float(env.scene["intensity"]),
    )


def recorder_of(setup: Setup) -> Callable[[DividedHighwayEnv], Recorder]:
    """A recorder of every vehicle with the live scorer's ids: the ego too, as the others' neighbour (never scored)."""
    return lambda env: Recorder(
        env.road, setup.preset.road, setup.preset.dt, 0, setup.preset.block, select=list, ids=StableIds()
    )


def scored(setup: Setup, drv: Drive) -> Drive:
    """``drv`` with its recorded table replaced by every detector's causal per-vehicle scores (``t, vehicle_id,
    score, label, regime`` of its vehicles but the ego: NaN before a vehicle's window is full, and each step's regime,
    :func:`saber_sim.features.regime`); the table's features and regimes are built once for all detectors."""
    if drv.table is None:
        empty = {"t": [], "vehicle_id": [], "score": [], "label": [], "regime": []}
        return replace(drv, scores=tuple(pd.DataFrame(empty) for _ in setup.detectors))
    frames = frame_tensors(drv.table, setup.preset.dt)
    steps = drv.table[["t", "vehicle_id", "label"]].assign(regime=regime(drv.table[["vx", "vy"]].to_numpy(float)))
    scores = []
    for detector in setup.detectors:
        _, vehicles = score_frames(detector, frames, causal=True)
        vehicles = vehicles[vehicles["vehicle_id"] != drv.ego_id]
        scores.append(vehicles[["t", "vehicle_id", "score"]].merge(steps, on=["t", "vehicle_id"], how="left"))
    return replace(drv, table=None, scores=tuple(scores))


@dataclass(frozen=True)
class AlarmDrives:
    """An episode's alarm-warned drives: per drive its detector, rule and delay; per detector the scores known."""

    drives: tuple[tuple[int, AlarmRule, int], ...]  # per drive: the detector's index in the setup, rule, delay [steps]
    known: Mapping[int, Mapping[int, dict[int, float]]]  # detector index -> step -> scores of the unwarned drive


def _drives(
    setup: Setup,
    ego: Ego,
    mode: str,
    episodes: Sequence[Episode],
    alarms: Sequence[AlarmDrives],
    store: Path | None,
    first: int,
) -> list:
    """One task: the drives of ``episodes`` by ``ego`` in ``mode`` (``unwarned``: recorded and scored, their rows
    also written to the parquet file ``store`` with their index from ``first``; ``oracle``; ``alarms``: per
    episode its :class:`AlarmDrives`, driven by :func:`branched_drives`)."""
    if "torch" in sys.modules:
        import torch

        torch.set_num_threads(1)  # a task of its own process: one process per core
    env = DividedHighwayEnv(config=setup.env_config(ego))
    out = []
    for i, ep in enumerate(episodes):
        if mode == "unwarned":
            out.append(drive(env, ego, ep, Unwarned(), recorder_of(setup)))
        elif mode == "oracle":
            out.append(drive(env, ego, ep, Oracle()))
        else:
            job = alarms[i]
            scorers = {w: live_scorer(setup.detectors[w], setup.preset.block) for w in job.known}
            watches = [Watch(rule, delay) for _, rule, delay in job.drives]
            out.append(branched_drives(env, ego, ep, scorers, watches, [w for w, _, _ in job.drives], job.known))
    env.close()
    if mode != "unwarned":
        return out
    if store is not None:
        tables = [d.table.assign(drive=first + i) for i, d in enumerate(out) if d.table is not None]
        write_parquet(pd.concat(tables, ignore_index=True) if tables else pd.DataFrame({"drive": []}), store)
    return [scored(setup, d) for d in out]


def run_drives(
    setup: Setup,
    ego: Ego,
    mode: str,
    episodes: Sequence[Episode],
    alarms: Sequence[AlarmDrives] = (),
    workers: int = 1,
    progress: bool = False,
    store: tuple[Path, str] | None = None,
) -> list:
    """Drive ``episodes`` with ``ego`` in ``mode`` (see :func:`_drives`) in ``workers`` processes, in episode order:
    a :class:`Drive` per episode, or in mode ``alarms`` a list of them (one per rule of its :class:`AlarmDrives`).

    The result does not depend on ``workers``: every episode carries its own seed. ``store``
    ``(folder, group)``: write the recorded rows of unwarned drives to ``folder/<group>.<first>.parquet``.
    """
    if workers < 1:
        raise UserError(f"--workers must be >= 1, got {workers}")
    size = max(1, math.ceil(len(episodes) / (4 * workers)))
    cuts = range(0, len(episodes), size)
    tasks = [
        (
            setup,
            ego,
            mode,
            episodes[i : i + size],
            alarms[i : i + size] if alarms else (),
            store[0] / f"{store[1]}.{i:06d}.parquet" if store is not None else None,
            i,
        )
        for i in cuts
    ]
    backend = Backend(workers=min(workers, max(1, len(tasks))))
    out: list[Drive] = []
    with tqdm(total=len(episodes), desc=f"closed loop: {ego.name} {mode}", unit="ep", disable=not progress) as bar:
        for drives in run_tasks(_drives, tasks, backend):
            out.extend(drives)
            bar.update(len(drives))
    return out
