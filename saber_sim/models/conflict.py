"""Lateral conflict: a vehicle moving sideways towards a car that is level with it in the next lane.

A surrogate safety measure of the kind traffic engineers use for sideswipes (a lateral
time-to-contact), from the window's tensors alone. Per vehicle ``i`` and step, over the
neighbours ``j`` level with it (centres less than :data:`LEVEL` apart along ``i``'s lane, from
the lane nodes as in :mod:`saber_sim.models.lane`) whose body is less than :data:`SIDE_RANGE`
away sideways:

    rate = max_j  max(0, toward_ij) / max(side_gap_ij, GAP_FLOOR)

``toward_ij`` [m per step] is ``i``'s own sideways displacement towards ``j`` and ``side_gap_ij``
[m] the gap between the bodies across the lane: the inverse of the time [steps] ``i``'s own
motion takes to close it. Only ``i``'s motion counts, so a car that gives way scores nothing and
the one that squeezes it does. A normal driver changes lanes into a free gap and keeps its lane
beside a car, so its rate stays near 0 while one pushes aside, cuts in close or weaves into a
neighbour.

:class:`LateralConflict` scores a step by the rate over its :data:`QUANTILE` on normal training
steps that have a neighbour level with them, averaged over the steps of the window up to it. It
is 0 on most steps (no car level, or none closed in on), so an ensemble takes its unit from the
steps it scores above 0 (:attr:`~saber_sim.models.base.Detector.sparse`).
"""

from __future__ import annotations

import numpy as np

from saber_sim.features import NEIGHBOUR_RADIUS, WINDOW, FrameTensors, WindowBatch, gather, window_starts
from saber_sim.models.base import Detector
from saber_sim.models.lane import lane_axes
from saber_sim.util.errors import UserError

CAR_LENGTH = 5.0  # [m] highway-env's vehicle length: centres closer than this overlap lengthwise
CAR_WIDTH = 2.0  # [m] and width: the sideways gap between two bodies is the centres' distance less this
LEVEL = 1.5 * CAR_LENGTH  # [m] a neighbour whose centre is closer than this along the lane is level
SIDE_RANGE = 4.0  # [m] sideways body gap within which a level neighbour counts (one lane's width)
GAP_FLOOR = 0.25  # [m] a smaller gap counts as this one: the rate stays finite at contact
QUANTILE = 0.99  # of the normal rates of steps with a level neighbour: the score's unit


def lateral_rate(batch: WindowBatch) -> tuple[np.ndarray, np.ndarray]:
    """``(rate [1/step], level)`` ``(B, T, N)``: each vehicle step's rate (module docstring) and whether a
    neighbour is level with it within :data:`SIDE_RANGE`."""
    along, left = lane_axes(batch)
    R = batch.R.astype(float)
    ahead = np.einsum("btijk,btik->btij", R, along)
    across = np.einsum("btijk,btik->btij", R, left)
    own = np.sum(batch.X.astype(float) * left, axis=-1)  # [m] each vehicle's sideways displacement, to the left
    toward = own[..., None] * np.sign(across)
    gap = np.abs(across) - CAR_WIDTH
    others = ~np.eye(R.shape[2], dtype=bool)
    near = batch.R_mask & others & (np.abs(ahead) < LEVEL) & (gap < SIDE_RANGE)
    rate = np.where(near, np.maximum(toward, 0.0) / np.maximum(gap, GAP_FLOOR), 0.0)
    return rate.max(axis=-1), near.any(axis=-1)


class LateralConflict(Detector):
    """The lateral-conflict detector (see the module docstring); fitted on normal frames, no torch."""

    name = "lateral-conflict"
    fitted = True
    sparse = True  # 0 wherever no car is level with the vehicle: most steps

    def __init__(self, window: int = WINDOW, radius: float = NEIGHBOUR_RADIUS, batch_size: int = 256) -> None:
        super().__init__(window, radius, batch_size)
        self.scale: float | None = None  # [1/step] the normal rates' QUANTILE

    def _fit(self, train: FrameTensors, val: FrameTensors | None, **options) -> None:
        starts = window_starts(train, self.window)
        if len(starts) == 0:
            raise UserError(f"{self.name}: no training windows of {self.window} steps; generate longer train episodes")
        rates = []
        for i in range(0, len(starts), self.eval_batch_size):
            batch = gather(train, starts[i : i + self.eval_batch_size], self.window, self.radius)
            rate, level = lateral_rate(batch)
            rates.append(rate[level & batch.vehicle_mask[:, None, :]])
        rate = np.concatenate(rates)
        if len(rate) == 0:
            raise UserError(
                f"{self.name}: no normal training step has a car level with it in the next lane; "
                "generate more train episodes or denser traffic"
            )
        self.scale = max(float(np.quantile(rate, QUANTILE)), 1e-4)

    def window_errors(self, batch: WindowBatch) -> np.ndarray:
        if self.scale is None:
            raise RuntimeError(f"{self.name}: fit it on normal frames first")
        rate, _ = lateral_rate(batch)
        running = np.cumsum(rate / self.scale, axis=1) / np.arange(1, rate.shape[1] + 1)[None, :, None]
        return np.where(batch.vehicle_mask[:, None, :], running, np.nan)

    def state(self) -> dict:
        return {"scale": self.scale}

    def load_state(self, state: dict) -> None:
        self.scale = None if state.get("scale") is None else float(state["scale"])
