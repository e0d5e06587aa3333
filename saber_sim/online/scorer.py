"""The live scorer: a road recorded step by step, the detector's causal score of each vehicle, the alarm rule.

The engine of :class:`~saber_sim.online.wrapper.AnomalyScoreWrapper` and of the closed loop's
alarm-warned drives. Each step, :class:`LiveScorer` records the road with the dataset
:class:`~saber_sim.data.recorder.Recorder` (the same rows, lane nodes and labels as a generated
dataset) and turns the step's rows into per-step features with
:func:`saber_sim.features.frame_tensors` (a :class:`RoadRecording`, which the scorers of several
detectors on one simulation share), keeps the last T' steps of each vehicle, and scores the
newest step through :func:`saber_sim.features.gather` and the detector: the same feature code as
offline, run on one step at a time (the causal score: see the wrapper's docstring).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from envs.road import RoadGeometry
from saber_sim.data.lanes import BLOCK
from saber_sim.data.recorder import Recorder, StableIds
from saber_sim.features import FrameTensors, frame_tensors, gather, regime
from saber_sim.models.base import Detector, StepScorer, window_scorer
from saber_sim.online.alarms import AlarmMonitor, AlarmRule

_TRACKED = ("X", "C", "L", "L_mask", "label")  # per-step FrameTensors fields kept per vehicle


@dataclass(frozen=True)
class StepView:
    """What the live scorer saw at one step."""

    scores: dict[int, float]  # {vehicle_id: causal score} of the vehicles with T' steps
    regimes: dict[int, int]  # {vehicle_id: driving regime index} of the step's vehicles (saber_sim.features.regime)
    alarmed: list[int]  # sorted ids in alarm after this step (empty without a rule)
    raised: list[int]  # sorted ids whose alarm was raised at this step
    label: int  # ground truth: the frame label, max over vehicles
    acting: int | None  # the id of the vehicle giving that label, None if normal
    behaviour: str  # "normal" or the acting vehicle's behaviour name


class Track:
    """The last T steps of one vehicle's per-step features (oldest first) and its step count."""

    def __init__(self, frame: FrameTensors, T: int) -> None:
        self.arrays = {f: np.zeros((T, *getattr(frame, f).shape[2:]), getattr(frame, f).dtype) for f in _TRACKED}
        self.steps = 0

    def push(self, frame: FrameTensors, slot: int) -> None:
        """Append slot ``slot`` of a one-step ``frame``, dropping the oldest step."""
        for f, a in self.arrays.items():
            a[:-1] = a[1:]
            a[-1] = getattr(frame, f)[0, slot]
        self.steps += 1


@dataclass(frozen=True)
class RecordedStep:
    """One recorded step of a live road: its per-step features, the vehicles' regimes and the frame label."""

    frame: FrameTensors | None  # None: no vehicle recorded
    regimes: dict[int, int]  # {vehicle_id: driving regime index} (saber_sim.features.regime)
    label: int  # the frame label, max over vehicles
    acting: int | None  # the id of the vehicle giving that label, None if normal
    behaviour: str  # "normal" or the acting vehicle's behaviour name


class RoadRecording:
    """A live road recorded step by step with the dataset :class:`~saber_sim.data.recorder.Recorder`, each step
    built once however many scorers read it (the closed loop's detectors of one simulation share one).

    Args:
        env: the env (unwrapped), just reset.
        block: [m] lane-node block length.
        select: the vehicles recorded at each step, of the road's (default: every one).
    """

    def __init__(self, env, block: float, select: Callable[[list], list] = list) -> None:
        self.env = env
        self.block = block
        self.dt = 1.0 / env.config["policy_frequency"]  # [s] policy step
        geometry = getattr(env, "geometry", None)
        self.recorder = Recorder(
            env.road,
            geometry if isinstance(geometry, RoadGeometry) else None,
            self.dt,
            0,
            block,
            select=select,
            ids=StableIds(),
        )
        self._last: tuple[int, RecordedStep] | None = None

    def step(self, t: int) -> RecordedStep:
        """Step ``t``, recorded at the first call for it."""
        if self._last is None or self._last[0] != t:
            self._last = (t, self._record(t))
        return self._last[1]

    def _record(self, t: int) -> RecordedStep:
        cols = self.recorder.rows(t)
        if cols is None:
            return RecordedStep(None, {}, 0, None, "normal")
        frame = frame_tensors(cols, self.dt)
        steps = regime(frame.X[0] / self.dt)
        regimes = {vid: int(steps[slot]) for slot, vid in enumerate(frame.vehicle_id[0].tolist())}
        labels = cols["label"]
        k = int(np.argmax(labels))
        if labels[k] == 0:
            return RecordedStep(frame, regimes, 0, None, "normal")
        return RecordedStep(frame, regimes, int(labels[k]), int(cols["vehicle_id"][k]), str(cols["behavior"][k]))


class LiveScorer:
    """Records a live road step by step and scores its vehicles causally (see the module docstring).

    Args:
        detector: a fitted detector.
        sensor_range: [m] score only vehicles within this distance of the ego's centre
            (``env.unwrapped.vehicle``); None scores every vehicle on the road.
        block: [m] lane-node block length; the one of the detector's training data.
        score_ego: also score the controlled vehicle itself (False: it is still recorded, so the
            others' features see it as their neighbour).
        alarm: an alarm rule calibrated for ``detector``; None raises no alarms.
    """

    def __init__(
        self,
        detector: Detector,
        sensor_range: float | None = None,
        block: float = BLOCK,
        score_ego: bool = True,
        alarm: AlarmRule | None = None,
    ) -> None:
        self.detector = detector
        self.sensor_range = sensor_range
        self.block = block
        self.score_ego = score_ego
        self.monitor = AlarmMonitor(alarm) if alarm is not None else None
        self.env = None
        self.tracks: dict[int, Track] = {}
        self.recording: RoadRecording | None = None  #: this episode's recording, new at each reset
        self.scorer: StepScorer | None = None  #: this episode's scorer, new at each reset

    @property
    def recorder(self) -> Recorder | None:
        """This episode's recorder."""
        return self.recording.recorder if self.recording is not None else None

    @property
    def dt(self) -> float | None:
        """[s] the policy step, read from the env at each reset."""
        return self.recording.dt if self.recording is not None else None

    def reset(self, env, recording: RoadRecording | None = None) -> None:
        """Start a new episode on ``env`` (unwrapped), just reset. ``recording``: another scorer's of this
        episode, read instead of recording the road again (what that one senses: this scorer has the same
        block and no sensor range of its own)."""
        self.env = env
        if recording is None:
            recording = RoadRecording(env, self.block, self._sensed)
        elif recording.env is not env or recording.block != self.block or self.sensor_range is not None:
            raise ValueError("a shared recording is of the scorer's env and block, and the scorer has no sensor range")
        self.recording = recording
        self.tracks = {}
        self.scorer = window_scorer(self.detector)
        if self.monitor is not None:
            self.monitor.reset()

    def observe(self, t: int, known: Mapping[int, float] | None = None) -> StepView:
        """Record step ``t``, update the tracks and score the vehicles that have T' steps.

        ``known``: this step's scores where they are known already (a drive identical so far to
        a recorded one): they are taken as they are and the detector is not run.
        """
        step = self.recording.step(t)
        frame = step.frame
        if frame is None:
            self.tracks = {}
            return self._view({}, step)
        T = self.detector.window
        tracks = {}
        for slot, vid in enumerate(frame.vehicle_id[0].tolist()):
            track = self.tracks.get(vid)
            if track is None:
                track = Track(frame, T)
            track.push(frame, slot)
            tracks[vid] = track
        self.tracks = tracks  # departed vehicles dropped
        return self._view(dict(known) if known is not None else self._score(t), step)

    def _score(self, t: int) -> dict[int, float]:
        T = self.detector.window
        full = [vid for vid, track in self.tracks.items() if track.steps >= T]
        if not full:
            return {}
        ids = np.asarray(full, np.int64)
        batch = gather(self._window(ids, t), np.zeros(1, np.int64), T, self.detector.radius)
        errors = self.scorer(batch, ids, t)
        unscored = None if self.score_ego else self.recorder.ids([self.env.vehicle])[0]
        return {vid: float(e) for vid, e in zip(full, errors) if vid != unscored}

    def _sensed(self, vehicles: list) -> list:
        if self.sensor_range is None or not vehicles:
            return list(vehicles)
        ego = self.env.vehicle.position
        pos = np.array([v.position for v in vehicles], dtype=float)
        near = ((pos - ego) ** 2).sum(axis=1) <= self.sensor_range**2
        return [v for v, ok in zip(vehicles, near) if ok]

    def _window(self, ids: np.ndarray, t: int) -> FrameTensors:
        """The window of T' steps ending at ``t`` over the vehicles ``ids``, as FrameTensors."""
        T, tracks = self.detector.window, [self.tracks[v] for v in ids.tolist()]
        stacked = {f: np.stack([tr.arrays[f] for tr in tracks], axis=1) for f in _TRACKED}
        return FrameTensors(
            **stacked,
            present=np.ones((T, len(ids)), bool),
            episode_id=np.zeros(T, np.int64),
            t=np.arange(t - T + 1, t + 1, dtype=np.int64),
            vehicle_id=np.broadcast_to(ids, (T, len(ids))),
        )

    def _view(self, scores: dict[int, float], step: RecordedStep) -> StepView:
        alarmed, raised = self.monitor.update(scores, step.regimes) if self.monitor is not None else ([], [])
        return StepView(scores, step.regimes, alarmed, raised, step.label, step.acting, step.behaviour)

    def buffer_sizes(self) -> dict[str, int]:
        """What the scorer holds now, for memory monitoring: tracks, buffered steps, remembered vehicles."""
        return {
            "tracks": len(self.tracks),
            "buffered_steps": sum(min(tr.steps, self.detector.window) for tr in self.tracks.values()),
            "last_positions": len(self.recorder.last) if self.recorder is not None else 0,
            "ids": len(self.recorder.ids) if self.recorder is not None else 0,
        }
