"""Multi-horizon prediction: forecast each vehicle up to 2.6 s ahead, score the error at every horizon.

A one-step prediction error hardly grows on a slow drift; an error over seconds does. From the
state of a vehicle at an origin step ``k`` of the window, a ridge regression fitted on normal
driving forecasts its displacement ``c_{k+h} - c_k`` at each horizon ``h`` (:data:`HORIZONS`, in
steps), in the lane's frame at ``k`` (along the lane, to its left; ``saber_sim.models.lane``), so
that both carriageways share one model. The state (:func:`origin_features`): the last
:data:`HISTORY` displacements in that frame (the forward one as a speed: a driver moving against
the lane is forecast forwards) and the signed offset from the lane's centre,
whether a lane exists to either side, and the nearest vehicle ahead in the lane (inverse gap
and closing speed), so that lane keeping, lane changes and following a slower leader are
normal.

A step ``j`` of a window is scored by the forecasts made ``h`` steps before it, inside the window:
each horizon's error [m] along and across the lane, each over its :data:`QUANTILE` on normal
training forecasts, the largest of them (NaN where no horizon fits before ``j``); normal errors
across the lane are about half those along it, so a drift sideways counts in its own unit
(``per_axis=False``: the error's norm over one scale a horizon). The step that ends a window
(the online score) is forecast from every horizon, only from frames up to it.

Across the lane a unit counts :data:`ACROSS_WEIGHT` times one along it. Under a per-vehicle
CUSUM the two units do not weigh alike: normal errors along the lane persist for seconds (a
slowdown), across it they pass within about a second (a lane change's onset), so at one unit each
the along errors set the alarm threshold and a slow sideways drift stays under it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from saber_sim.features import NEIGHBOUR_RADIUS, WINDOW, FrameTensors, WindowBatch, gather, window_starts
from saber_sim.models.base import Detector
from saber_sim.models.lane import lane_axes
from saber_sim.util.errors import UserError

#: [steps] 0.2-2.6 s at 5 Hz (13 leaves HISTORY steps in a 15-step window), chosen on a development stream
HORIZONS = (1, 3, 6, 9, 13)
HISTORY = 2  #: displacements of the state a forecast starts from (speed and acceleration)
QUANTILE = 0.99  #: of normal forecast errors at a horizon: that horizon's unit
RIDGE = 1e-3  #: ridge penalty on the standardised features
SAME_LANE = 2.0  # [m] a vehicle within this lateral distance, ahead, is in the lane
MIN_GAP = 2.0  # [m] gaps below this count as this (the inverse gap stays bounded)
ALONGSIDE = 7.5  # [m] a vehicle in a side lane less than this ahead or behind (1.5 car lengths) is beside
#: across-lane errors over their unit count this many times along-lane ones (per-axis scales), chosen on a
#: development stream: with 1 the along-lane tail sets a CUSUM's threshold (see the module docstring)
ACROSS_WEIGHT = 1.5
FIT_STRIDE = 5  # [steps] between the training windows' starts: forecasts overlap less, fitting stays fast


Axes = tuple[np.ndarray, np.ndarray]  #: ``(along, left)`` of :func:`saber_sim.models.lane.lane_axes`


def origin_features(batch: WindowBatch, axes: Axes, history: int = HISTORY, beside: bool = False) -> np.ndarray:
    """The forecast state ``(B, T, N, F)`` of every vehicle step (see the module docstring), ``axes`` the batch's
    lane axes; steps before ``history - 1`` repeat the first displacement. ``beside``: also the nearest vehicle
    beside on either side (:func:`beside_features`)."""
    along, left = axes
    X = batch.X.astype(float)
    past = [
        np.concatenate([np.repeat(X[:, :1], lag, axis=1), X[:, : X.shape[1] - lag]], axis=1) for lag in range(history)
    ]
    # forward speed as a magnitude: normal drivers never move backwards along their lane, and a signed one would let
    # the linear forecast extrapolate a wrong-way driver as well as a normal one
    motion = [f for x in past for f in (np.abs(np.sum(x * along, axis=-1)), np.sum(x * left, axis=-1))]
    offset = -np.sum(batch.L[..., 0, :].astype(float) * left, axis=-1)
    rel = batch.R.astype(float)  # (B, T, N, N, 2): c^j - c^i
    ahead = np.einsum("btijk,btik->btij", rel, along)
    lateral = np.einsum("btijk,btik->btij", rel, left)
    others = batch.R_mask & ~np.eye(rel.shape[2], dtype=bool)
    in_lane = others & (ahead > 0) & (np.abs(lateral) < SAME_LANE)
    gap = np.where(in_lane, ahead, np.inf)
    leader = np.argmin(gap, axis=-1)  # (B, T, N)
    nearest = np.take_along_axis(gap, leader[..., None], axis=-1)[..., 0]
    has_leader = np.isfinite(nearest)
    inverse_gap = np.where(has_leader, 1.0 / np.maximum(nearest, MIN_GAP), 0.0)
    leader_step = np.take_along_axis(X, leader[..., None], axis=2)  # (B, T, N, 2)
    closing = np.where(has_leader, np.sum((X - leader_step) * along, axis=-1), 0.0)
    sides = [batch.L_mask[..., 1].astype(float), batch.L_mask[..., 2].astype(float)]
    extra = beside_features(X, left, ahead, lateral, others) if beside else []
    return np.stack([*motion, offset, *sides, inverse_gap, closing, closing * inverse_gap, *extra], axis=-1)


def beside_features(
    X: np.ndarray, left: np.ndarray, ahead: np.ndarray, lateral: np.ndarray, others: np.ndarray
) -> list[np.ndarray]:
    """Per side (left, right) of every vehicle step: the inverse lateral gap [1/m] to the nearest vehicle beside
    it in a side lane (0: none) and the speed [m/step] at which it closes in sideways on that vehicle, times it."""
    out = []
    for sign in (1.0, -1.0):
        gap = np.where(others & (np.abs(ahead) < ALONGSIDE) & (sign * lateral >= SAME_LANE), sign * lateral, np.inf)
        nearest = np.argmin(gap, axis=-1)
        distance = np.take_along_axis(gap, nearest[..., None], axis=-1)[..., 0]
        inverse = np.where(np.isfinite(distance), 1.0 / np.maximum(distance, MIN_GAP), 0.0)
        neighbour = np.take_along_axis(X, nearest[..., None], axis=2)
        closing = sign * np.sum((X - neighbour) * left, axis=-1)
        out += [inverse, np.where(np.isfinite(distance), closing, 0.0) * inverse]
    return out


def displacement_ahead(batch: WindowBatch, axes: Axes, h: int) -> np.ndarray:
    """``(B, T - h, N, 2)``: ``c_{k+h} - c_k`` of every origin ``k`` in the lane's frame at ``k`` (along, left)."""
    along, left = axes
    d = (batch.C[:, h:] - batch.C[:, :-h]).astype(float)
    return np.stack([np.sum(d * along[:, :-h], axis=-1), np.sum(d * left[:, :-h], axis=-1)], axis=-1)


class MultiHorizon(Detector):
    """The multi-horizon forecaster (see the module docstring); ridge regressions fitted on normal frames, no
    torch. ``horizons`` [steps] and ``history`` must leave room in the window: ``history - 1 + max(horizons) <
    window``. ``across_weight`` (per-axis scales only; default :data:`ACROSS_WEIGHT`, 1 with ``per_axis=False``)
    multiplies the across-lane error over its unit; ``beside`` adds the nearest vehicle beside on either side to
    the state (an ablation: no gain measured)."""

    name = "multi-horizon"
    fitted = True

    def __init__(
        self,
        window: int = WINDOW,
        radius: float = NEIGHBOUR_RADIUS,
        batch_size: int = 256,
        horizons: Sequence[int] = HORIZONS,
        history: int = HISTORY,
        per_axis: bool = True,
        across_weight: float | None = None,
        beside: bool = False,
    ) -> None:
        super().__init__(window, radius, batch_size)
        self.horizons = check_horizons(horizons, history, window)
        self.history = history
        self.per_axis = bool(per_axis)
        self.across_weight = check_across_weight(across_weight, self.per_axis)
        self.beside = bool(beside)
        self.mean: np.ndarray | None = None  # (F,) feature standardisation
        self.std: np.ndarray | None = None
        self.weights: np.ndarray | None = None  # (H, F + 1, 2) ridge weights per horizon, the last row the bias
        #: [m] the normal forecast errors' QUANTILE: (H, 2) along and across the lane, or (H,) of their norm
        self.scales: np.ndarray | None = None

    # -- fitting ----------------------------------------------------------------------------
    def _fit(self, train: FrameTensors, val: FrameTensors | None, **options: Any) -> None:
        starts = window_starts(train, self.window, stride=FIT_STRIDE)
        if len(starts) == 0:
            raise UserError(f"{self.name}: no training windows of {self.window} steps; generate longer train episodes")
        pairs: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in self.horizons]
        for i in range(0, len(starts), self.eval_batch_size):
            batch = gather(train, starts[i : i + self.eval_batch_size], self.window, self.radius)
            axes = lane_axes(batch)
            features = origin_features(batch, axes, self.history, self.beside)
            for h, out in zip(self.horizons, pairs):
                out.append(self._pairs(batch, axes, features, h))
        stacked = [(np.concatenate([f for f, _ in p]), np.concatenate([y for _, y in p])) for p in pairs]
        first = stacked[0][0]
        self.mean, self.std = first.mean(axis=0), np.maximum(first.std(axis=0), 1e-6)
        weights, scales = [], []
        for features, target in stacked:
            A = self._design(features)
            penalty = RIDGE * len(A) * np.diag(np.r_[np.ones(A.shape[1] - 1), 0.0])
            w = np.linalg.solve(A.T @ A + penalty, A.T @ target)
            weights.append(w)
            scales.append(np.maximum(np.quantile(self._distance(A @ w - target), QUANTILE, axis=0), 1e-6))
        self.weights, self.scales = np.stack(weights), np.asarray(scales)

    def _distance(self, residual: np.ndarray) -> np.ndarray:
        """What a residual ``(..., 2)`` [m] is scaled as: its size along and across the lane, or its norm."""
        return np.abs(residual) if self.per_axis else np.linalg.norm(residual, axis=-1)

    def _pairs(self, batch: WindowBatch, axes: Axes, features: np.ndarray, h: int) -> tuple[np.ndarray, np.ndarray]:
        """``(features, displacement h steps ahead)`` of every origin in the windows with a full state."""
        first = self.history - 1
        f = features[:, first : features.shape[1] - h]
        y = displacement_ahead(batch, axes, h)[:, first:]
        keep = np.broadcast_to(batch.vehicle_mask[:, None, :], f.shape[:3])
        return f[keep], y[keep]

    def _design(self, features: np.ndarray) -> np.ndarray:
        """Standardised features with a bias column."""
        f = (features - self.mean) / self.std
        return np.concatenate([f, np.ones(f.shape[:-1] + (1,))], axis=-1)

    # -- scoring ----------------------------------------------------------------------------
    def forecast_residuals(self, batch: WindowBatch) -> np.ndarray:
        """``(H, B, T, N, 2)`` [m]: at step ``j``, the displacement since ``j - h`` less the forecast made there, along
        and across the lane (NaN where the origin lies before the window's first full state)."""
        if self.weights is None:
            raise RuntimeError(f"{self.name}: fit it on normal frames first")
        axes = lane_axes(batch)
        f = self._design(origin_features(batch, axes, self.history, self.beside))
        B, T, N = f.shape[:3]
        out = np.full((len(self.horizons), B, T, N, 2), np.nan)
        for i, h in enumerate(self.horizons):
            guess = f[:, self.history - 1 : T - h] @ self.weights[i]
            out[i, :, self.history - 1 + h :] = displacement_ahead(batch, axes, h)[:, self.history - 1 :] - guess
        return np.where(batch.vehicle_mask[None, :, None, :, None], out, np.nan)

    def last_residuals(self, batch: WindowBatch) -> np.ndarray:
        """``(H, B, N, 2)`` [m]: :meth:`forecast_residuals` at each window's last step, the states built only at
        the origins it is forecast from (each with the ``history - 1`` steps before it, where its lags lie)."""
        if self.weights is None:
            raise RuntimeError(f"{self.name}: fit it on normal frames first")
        last = batch.X.shape[1] - 1
        origins = [last - h for h in self.horizons]
        steps = [k - lag for k in origins for lag in range(self.history - 1, -1, -1)]
        sub = WindowBatch(
            **{f: getattr(batch, f)[:, steps] for f in ("X", "L", "L_mask", "R", "R_mask", "C")},
            vehicle_mask=batch.vehicle_mask,
        )
        along, left = lane_axes(sub)
        rows = np.arange(1, len(origins) + 1) * self.history - 1  # each origin's step in ``sub``
        guess = self._design(origin_features(sub, (along, left), self.history, self.beside))[:, rows] @ self.weights
        d = (batch.C[:, last : last + 1] - batch.C[:, origins]).astype(float)  # (B, H, N, 2)
        shown = np.stack([np.sum(d * along[:, rows], axis=-1), np.sum(d * left[:, rows], axis=-1)], axis=-1)
        return np.where(batch.vehicle_mask[None, :, :, None], (shown - guess).transpose(1, 0, 2, 3), np.nan)

    def window_errors(self, batch: WindowBatch) -> np.ndarray:
        return self._errors(self.forecast_residuals(batch))

    def last_errors(self, batch: WindowBatch) -> np.ndarray:
        return self._errors(self.last_residuals(batch))

    def _errors(self, residuals: np.ndarray) -> np.ndarray:
        """Errors ``(...)`` of residuals ``(H, ..., 2)``: each horizon's over its scale, the largest of them."""
        scales = self.scales.reshape((len(self.horizons),) + (1,) * (residuals.ndim - 2) + self.scales.shape[1:])
        errors = self._distance(residuals) / scales
        if self.per_axis:
            errors[..., 1] *= self.across_weight
            errors = np.max(errors, axis=-1)  # NaN stays NaN: both axes are missing together
        return np.where(np.isnan(errors).all(axis=0), np.nan, np.nanmax(np.nan_to_num(errors, nan=-np.inf), axis=0))

    # -- persistence ------------------------------------------------------------------------
    def config_dict(self) -> dict[str, Any]:
        return {
            **super().config_dict(),
            "horizons": list(self.horizons),
            "history": self.history,
            "per_axis": self.per_axis,
            "across_weight": self.across_weight,
            "beside": self.beside,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> MultiHorizon:
        # a checkpoint written before the weight existed scored both axes at their unit
        return cls(**{"across_weight": 1.0, **config})

    def state(self) -> dict[str, Any]:
        names = ("mean", "std", "weights", "scales")
        return {k: None if getattr(self, k) is None else getattr(self, k).tolist() for k in names}

    def load_state(self, state: dict[str, Any]) -> None:
        for key in ("mean", "std", "weights", "scales"):
            setattr(self, key, None if state[key] is None else np.asarray(state[key], float))
        expected = (len(self.horizons), 2) if self.per_axis else (len(self.horizons),)
        if self.scales is not None and self.scales.shape != expected:
            raise ValueError(f"scales of shape {self.scales.shape} for a per_axis={self.per_axis} model ({expected})")


def check_across_weight(weight: float | None, per_axis: bool) -> float:
    """The across-lane weight ``weight`` resolves to (None: the default of its scaling), or a one-line UserError."""
    if weight is None:
        return ACROSS_WEIGHT if per_axis else 1.0
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not (0 < weight < np.inf):
        raise UserError(f"multi-horizon across_weight must be a finite number > 0, got {weight!r}")
    if not per_axis and weight != 1:
        raise UserError(f"multi-horizon across_weight {weight!r} needs per-axis scales; give per_axis=True or weight 1")
    return float(weight)


def check_horizons(horizons: Sequence[int], history: int, window: int) -> tuple[int, ...]:
    """``horizons`` [steps] as a sorted tuple, or a one-line UserError unless each fits in the window."""
    if not (isinstance(history, int) and not isinstance(history, bool) and 1 <= history < window):
        raise UserError(f"multi-horizon history must be an integer from 1 to {window - 1} steps, got {history!r}")
    ok = len(horizons) > 0 and all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in horizons)
    longest = window - history
    if not ok or len(set(horizons)) != len(horizons) or max(horizons) > longest:
        raise UserError(
            f"multi-horizon horizons must be distinct integers from 1 to {longest} steps (a {window}-step window "
            f"less the {history}-step history the forecast starts from), got {list(horizons)!r}; shorten them"
        )
    return tuple(sorted(int(h) for h in horizons))
