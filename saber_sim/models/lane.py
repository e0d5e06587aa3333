"""Residuals in the lane's frame: how far a vehicle sits from its lane's centre and how far it heads off the lane.

From the lane nodes alone (the paper's ``L_t``, no simulator): the front node is the centre of
the next block of the occupied lane and a side node its projection onto the adjacent lane, so
their difference is the lane's normal ``n``, and the lane's direction ``u`` is perpendicular to
it, pointing to the front node. Per vehicle and step:

- ``offset`` [m]: ``|L_front . n|``, the distance from the occupied lane's centre line;
- ``heading`` [rad]: the angle between the step's displacement ``X_t`` and ``u`` (0 while the
  vehicle moves less than :data:`STILL` per step; pi for a wrong-way driver).

:class:`LaneResidual` scores a step by the larger of the two, each over its 99th percentile on
normal training data, averaged over the steps of the window up to it: a drift that persists
for seconds scores as high as its residual, a lane change, whose offset is large for only part
of the window, lower.
"""

from __future__ import annotations

import numpy as np

from saber_sim.features import NEIGHBOUR_RADIUS, WINDOW, FrameTensors, WindowBatch, gather, window_starts
from saber_sim.models.base import Detector
from saber_sim.util.errors import UserError

STILL = 0.05  # [m] per step: slower than this, a vehicle's heading is not read from its displacement
QUANTILE = 0.99  # of normal residuals: the unit of each residual


def lane_axes(batch: WindowBatch) -> tuple[np.ndarray, np.ndarray]:
    """``(along, left)`` ``(B, T, N, 2)``: the occupied lane's unit direction (towards its front node) and its
    unit normal to the driver's left, from the lane nodes alone (see the module docstring)."""
    front = batch.L[..., 0, :].astype(float)
    side = np.where(batch.L_mask[..., 1:2], batch.L[..., 1, :], batch.L[..., 2, :]).astype(float)
    has_side = batch.L_mask[..., 1] | batch.L_mask[..., 2]
    normal = side - front
    length = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where((length > 1e-6) & has_side[..., None], normal / np.maximum(length, 1e-6), [0.0, 1.0])
    along = np.stack([normal[..., 1], -normal[..., 0]], axis=-1)
    along *= np.sign(np.sum(along * front, axis=-1, keepdims=True) + 1e-12)
    return along, np.stack([-along[..., 1], along[..., 0]], axis=-1)


def lane_frame(batch: WindowBatch) -> tuple[np.ndarray, np.ndarray]:
    """``(offset [m], heading [rad])`` ``(B, T, N)`` of every vehicle step (see the module docstring)."""
    along, left = lane_axes(batch)
    offset = np.abs(np.sum(batch.L[..., 0, :].astype(float) * left, axis=-1))
    X = batch.X.astype(float)
    cos = np.sum(X * along, axis=-1)
    sin = along[..., 0] * X[..., 1] - along[..., 1] * X[..., 0]
    heading = np.where(np.linalg.norm(X, axis=-1) > STILL, np.abs(np.arctan2(sin, cos)), 0.0)
    return offset, heading


class LaneResidual(Detector):
    """The lane-frame residual detector (see the module docstring); fitted on normal frames, no torch."""

    name = "lane-residual"
    fitted = True

    def __init__(self, window: int = WINDOW, radius: float = NEIGHBOUR_RADIUS, batch_size: int = 256) -> None:
        super().__init__(window, radius, batch_size)
        self.scales: tuple[float, float] | None = None  # [m], [rad]: the normal residuals' QUANTILE

    def _fit(self, train: FrameTensors, val: FrameTensors | None, **options) -> None:
        starts = window_starts(train, self.window)
        if len(starts) == 0:
            raise UserError(f"{self.name}: no training windows of {self.window} steps; generate longer train episodes")
        offsets, headings = [], []
        for i in range(0, len(starts), self.eval_batch_size):
            batch = gather(train, starts[i : i + self.eval_batch_size], self.window, self.radius)
            offset, heading = lane_frame(batch)
            keep = np.broadcast_to(batch.vehicle_mask[:, None, :], offset.shape)
            offsets.append(offset[keep])
            headings.append(heading[keep])
        off, head = np.concatenate(offsets), np.concatenate(headings)
        self.scales = (max(float(np.quantile(off, QUANTILE)), 1e-3), max(float(np.quantile(head, QUANTILE)), 1e-4))

    def window_errors(self, batch: WindowBatch) -> np.ndarray:
        if self.scales is None:
            raise RuntimeError(f"{self.name}: fit it on normal frames first")
        offset, heading = lane_frame(batch)
        residual = np.maximum(offset / self.scales[0], heading / self.scales[1])
        running = np.cumsum(residual, axis=1) / np.arange(1, residual.shape[1] + 1)[None, :, None]
        return np.where(batch.vehicle_mask[:, None, :], running, np.nan)

    def state(self) -> dict:
        return {"scales": list(self.scales) if self.scales is not None else None}

    def load_state(self, state: dict) -> None:
        scales = state.get("scales")
        self.scales = None if scales is None else (float(scales[0]), float(scales[1]))
