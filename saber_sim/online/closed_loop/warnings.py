"""What an ego is warned about at each step of a drive: nothing, the ground truth, or a detector's alarms."""

from __future__ import annotations

from envs.divided_highway import SUBJECT_VID, DividedHighwayEnv
from policies.behaviour import NORMAL
from saber_sim.models.base import Detector
from saber_sim.online.alarms import AlarmMonitor, AlarmRule
from saber_sim.online.scorer import LiveScorer, StepView

#: the three ways every ego is driven: warned about nothing, by a detector's alarms, by the ground truth
WARNINGS = ("unwarned", "alarms", "oracle")
Warned = tuple[frozenset[int], dict[int, float]]  # the ids an ego is warned about, the step's per-vehicle scores
NOTHING: Warned = (frozenset(), {})


class Unwarned:
    """No warning, ever: the ego's own, passive drive."""

    detection_step: int | None = None

    def reset(self, env: DividedHighwayEnv) -> None:
        pass

    def update(self, env: DividedHighwayEnv, t: int) -> Warned:
        return NOTHING


class Oracle:
    """The acting vehicle from onset on, while its behaviour's label is not normal: ground truth."""

    detection_step: int | None = None

    def reset(self, env: DividedHighwayEnv) -> None:
        pass

    def update(self, env: DividedHighwayEnv, t: int) -> Warned:
        return oracle_warning(env), {}


def oracle_warning(env: DividedHighwayEnv) -> frozenset[int]:
    """The acting vehicle's id from onset on while its behaviour's label is not normal; else nothing."""
    onset = env.scene["onset"]
    if onset is None:
        return frozenset()
    now = env.time
    acting = next(v for v in env.road.vehicles if getattr(v, "vid", None) == env.scene["acting_vid"])
    return frozenset({acting.vid}) if now >= onset - 1e-9 and acting.behaviour.label(now) != NORMAL else frozenset()


class Watch:
    """One alarm rule applied to a live scorer's steps, its warnings ``delay`` steps late.

    The ego at step t is warned about the vehicles in alarm at step ``t - delay`` (and gets that
    step's scores). :attr:`detection_step` is the first step at which the acting vehicle's alarm
    reaches the ego, counting only alarms raised while its label is not normal (None: none).
    """

    def __init__(self, rule: AlarmRule, delay: int = 0) -> None:
        self.monitor = AlarmMonitor(rule)
        self.delay = delay
        self.history: list[Warned] = []
        self.labels: list[bool] = []  # per step: the acting vehicle's alarm came while it acted abnormally
        self.detection_step: int | None = None

    def reset(self) -> None:
        self.monitor.reset()
        self.history, self.labels, self.detection_step = [], [], None

    def see(self, view: StepView, t: int) -> Warned:
        """What the ego is warned about at step ``t``, the live scorer having seen it as ``view``."""
        alarmed, _ = self.monitor.update(view.scores, view.regimes)
        self.history.append((frozenset(alarmed), view.scores))
        self.labels.append(view.acting == SUBJECT_VID and view.label != NORMAL and SUBJECT_VID in alarmed)
        if t < self.delay:
            return NOTHING
        warned = self.history[t - self.delay]
        if self.detection_step is None and self.labels[t - self.delay]:
            self.detection_step = t
        return warned


def live_scorer(detector: Detector, block: float) -> LiveScorer:
    """The live scorer of an alarm-warned drive: every vehicle recorded, all but the ego scored, no rule of its own."""
    return LiveScorer(detector, block=block, score_ego=False)
