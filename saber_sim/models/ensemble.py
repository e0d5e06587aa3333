"""An ensemble of detectors: each member's errors over its own normal scale, the largest of them.

``"saber-vae+lane-residual+cvm"`` names the ensemble of those members (any registered models,
joined by ``+``). Fitting trains every member that needs it and is not fitted yet (members may
be trained runs: ``train --members``) on the same normal frames (torch members with the given
training settings), then sets each member's scale: the :data:`QUANTILE` of its causal
per-vehicle scores on the normal validation frames (the scores the closed loop's alarms see; of
its scores above 0 for a ``sparse`` member).
An ensemble step's error is the maximum over members of error / scale: one member's unusual
error is enough.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from saber_sim.features import FrameTensors, WindowBatch
from saber_sim.models.base import Detector, StepScorer, window_scorer
from saber_sim.models.registry import ENSEMBLE, detector_class
from saber_sim.util.errors import UserError

QUANTILE = 0.99  #: of a member's normal causal scores: its unit


class Ensemble(Detector):
    """The ensemble (see the module docstring) of ``members``, built and fitted in the order given."""

    fitted = True

    def __init__(self, members: Sequence[Detector]) -> None:
        if len(members) < 2:
            raise UserError(f"an ensemble needs at least two members, got {[m.name for m in members]}")
        windows = {(m.window, m.radius) for m in members}
        if len(windows) > 1:
            raise UserError(f"ensemble members differ in window or radius {sorted(windows)}; give them one")
        window, radius = windows.pop()
        super().__init__(window, radius, max(m.eval_batch_size for m in members))
        self.members = list(members)
        self.name = ENSEMBLE.join(m.name for m in members)
        self.scales: np.ndarray | None = None  # (members,) [each member's score units]

    # -- fitting ----------------------------------------------------------------------------
    def _fit(self, train: FrameTensors, val: FrameTensors | None, **options: Any) -> None:
        for member in self.members:
            if member.fitted and member.threshold_ is None:  # a member fitted before (a trained run) is kept
                member.fit(train, val)
        self.set_scales(val if val is not None else train)

    def set_scales(self, normal: FrameTensors) -> np.ndarray:
        """Each member's :data:`QUANTILE` of causal scores on the normal frames ``normal``."""
        scales = []
        for member in self.members:
            s = member.causal_vehicle_scores(normal)
            s = s[np.isfinite(s) & (s > 0)] if member.sparse else s[np.isfinite(s)]
            if not len(s) and member.sparse:
                raise UserError(
                    f"{self.name}: {member.name} scores no normal validation step above 0, nothing to scale it on; "
                    "give more validation episodes"
                )
            if not len(s):
                raise UserError(f"{self.name}: no scorable normal steps to scale {member.name}; give longer episodes")
            scales.append(max(float(np.quantile(s, QUANTILE)), 1e-9))
        self.scales = np.asarray(scales)
        return self.scales

    # -- scoring ----------------------------------------------------------------------------
    def window_errors(self, batch: WindowBatch) -> np.ndarray:
        return self._combine([m.window_errors(batch) for m in self.members])

    def last_errors(self, batch: WindowBatch) -> np.ndarray:
        return self._combine([m.last_errors(batch) for m in self.members])

    def starts_errors(self, frames: FrameTensors, starts: np.ndarray) -> np.ndarray:
        """Every member's own errors, combined, where a member has a way of its own (else one pass for all)."""
        if not self._own_way("starts_errors"):
            return super().starts_errors(frames, starts)
        return self._combine([m.starts_errors(frames, starts) for m in self.members])

    def causal_vehicle_scores(self, frames: FrameTensors) -> np.ndarray:
        """Every member's own causal scores (the members share the window), combined, where a member has a way
        of its own (else one pass for all)."""
        if not self._own_way("causal_vehicle_scores"):
            return super().causal_vehicle_scores(frames)
        return self._combine([m.causal_vehicle_scores(frames) for m in self.members])

    def _own_way(self, method: str) -> bool:
        """Whether a member computes ``method`` otherwise than window by window (each member then scores alone)."""
        return any(getattr(type(m), method) is not getattr(Detector, method) for m in self.members)

    def step_scorer(self) -> StepScorer:
        """Every member's own step scorer, combined as :meth:`window_errors` is."""
        scorers = [window_scorer(m) for m in self.members]

        def score(batch: WindowBatch, vehicle_ids: np.ndarray, t: int) -> np.ndarray:
            return self._combine([s(batch, vehicle_ids, t) for s in scorers])

        return score

    def _combine(self, errors: list[np.ndarray]) -> np.ndarray:
        """The maximum over members of their errors (any shape, NaN where none) over their scales."""
        if self.scales is None:
            raise RuntimeError(f"{self.name}: fit it (or set_scales) on normal frames first")
        stacked = np.stack([e / s for e, s in zip(errors, self.scales)])
        return np.where(np.isnan(stacked).all(axis=0), np.nan, np.nanmax(np.nan_to_num(stacked, nan=-np.inf), axis=0))

    # -- persistence ------------------------------------------------------------------------
    def config_dict(self) -> dict[str, Any]:
        return {"members": [{"model": m.name, "config": m.config_dict()} for m in self.members]}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Ensemble:
        return cls([detector_class(m["model"]).from_config(m["config"]) for m in config["members"]])

    def state(self) -> dict[str, Any]:
        return {
            "members": [{"state": m.state(), "threshold": m.threshold_} for m in self.members],
            "scales": None if self.scales is None else self.scales.tolist(),
        }

    def load_state(self, state: dict[str, Any]) -> None:
        for member, saved in zip(self.members, state["members"], strict=True):
            member.load_state(saved["state"])
            member.threshold_ = saved["threshold"]
        self.scales = None if state["scales"] is None else np.asarray(state["scales"], float)
