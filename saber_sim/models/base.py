"""The detector interface shared by every model, PyOD style.

A detector is a function of feature tensors (``saber_sim.features``): it never imports the
simulator. Scores are per vehicle per step; higher means more abnormal.

- :meth:`Detector.window_errors`: per-step errors of a batch of windows, ``(B, T, N)``, NaN
  where a window gives no score (absent vehicle, or a step without a prediction).
- :meth:`Detector.starts_errors`: those errors for the windows of a recording starting at given
  frames, ``(W, T, N)``; batch by batch here, cheaper where a model can share work between windows.
- :meth:`Detector.score_vehicles`: the paper's offline score, the mean of those errors over
  every window containing the step, ``(F, N)``.
- :meth:`Detector.decision_function`: the frame score ``AS_t``, max over vehicles, ``(F,)``.
- :meth:`Detector.last_errors`: the errors of each window's last step, ``(B, N)``; a model may
  compute them without the window's other steps.
- :meth:`Detector.causal_vehicle_scores`: the online score, the error of step t in the one
  window that ends at t (the only window containing t that is complete at t).
"""

from __future__ import annotations

import math
import os
import pickle
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from saber_sim.features import (
    NEIGHBOUR_RADIUS,
    WINDOW,
    FrameTensors,
    WindowBatch,
    frame_scores,
    gather,
    scatter_window_scores,
    window_starts,
)
from saber_sim.util.atomic import write_serialised
from saber_sim.util.errors import InputMissingError, UserError

CHECKPOINT_FORMAT = "saber-sim-checkpoint-v1"
RUN_CHECKPOINT = "checkpoint.pt"  #: a run folder's checkpoint file


class Detector(ABC):
    """Base class: subclasses implement :meth:`window_errors` and, when trained, :meth:`_fit`."""

    name: ClassVar[str]
    #: whether it must be fitted on normal data before it scores (False: usable as built, like CVM)
    fitted: ClassVar[bool] = False
    #: its score is 0 wherever it does not apply (a conflict score with nobody near): an ensemble scales it on the
    #: steps it scores above 0, whose tail a few normal validation episodes sample, not on all its steps
    sparse: ClassVar[bool] = False
    #: false-alarm rate on normal validation frames that sets ``threshold_``
    false_alarm_rate: float = 0.05
    #: [Hz] the env config its training data was simulated at, ``{"simulation_frequency", "policy_frequency"}``,
    #: set from the checkpoint's dataset meta when loaded; None where unknown (a detector built in code)
    training_frequencies: dict[str, int] | None = None

    def __init__(self, window: int = WINDOW, radius: float = NEIGHBOUR_RADIUS, batch_size: int = 256) -> None:
        self.window = window
        self.radius = radius
        self.eval_batch_size = batch_size
        self.threshold_: float | None = None

    # -- training -----------------------------------------------------------------------
    def fit(self, train: FrameTensors, val: FrameTensors | None = None, **options: Any) -> Detector:
        """Fit on normal frames, then set ``threshold_`` from the validation frames (or train).

        ``options`` go to :meth:`_fit` (torch models: ``on_epoch_end``, ``resume``).
        """
        self._fit(train, val, **options)
        self.set_threshold(val if val is not None else train)
        return self

    def _fit(self, train: FrameTensors, val: FrameTensors | None, **options: Any) -> None:
        """Train the model; untrained detectors (CVM) keep this no-op."""

    def set_threshold(self, normal: FrameTensors, false_alarm_rate: float | None = None) -> float:
        """Set ``threshold_`` to the (1 - rate) quantile of frame scores on normal frames."""
        rate = self.false_alarm_rate if false_alarm_rate is None else false_alarm_rate
        if not 0.0 < rate < 1.0:
            raise UserError(f"false_alarm_rate must be in (0, 1), got {rate}")
        s = self.decision_function(normal)
        s = s[np.isfinite(s)]
        if len(s) == 0:
            raise UserError(
                f"{self.name}: no scorable frames to set a threshold (the normal frames given have no episode of "
                f"{self.window} steps); give a validation split with longer or more episodes"
            )
        self.threshold_ = float(np.quantile(s, 1.0 - rate))
        return self.threshold_

    # -- scoring ------------------------------------------------------------------------
    @abstractmethod
    def window_errors(self, batch: WindowBatch) -> np.ndarray:
        """Per-step errors ``(B, T, N)``; NaN where undefined."""

    def _batches(self, frames: FrameTensors, starts: np.ndarray):
        for i in range(0, len(starts), self.eval_batch_size):
            s = starts[i : i + self.eval_batch_size]
            yield s, gather(frames, s, self.window, self.radius)

    def last_errors(self, batch: WindowBatch) -> np.ndarray:
        """The errors ``(B, N)`` of each window's last step: :meth:`window_errors`' last step, which a model that
        needs no other step's errors for it computes alone (equal to the digit)."""
        return self.window_errors(batch)[:, -1]

    def starts_errors(self, frames: FrameTensors, starts: np.ndarray) -> np.ndarray:
        """Per-step errors ``(W, T, N)`` of the windows of ``frames`` starting at ``starts`` (ascending):
        :meth:`window_errors` batch by batch."""
        errors = np.full((len(starts), self.window, frames.n_slots), np.nan)
        for i, (s, batch) in enumerate(self._batches(frames, starts)):
            j = i * self.eval_batch_size
            errors[j : j + len(s)] = self.window_errors(batch)
        return errors

    def score_vehicles(self, frames: FrameTensors) -> np.ndarray:
        """Offline per-vehicle score ``(F, N)``: mean error over all windows containing the step."""
        starts = window_starts(frames, self.window)
        return scatter_window_scores(frames, starts, self.starts_errors(frames, starts))

    def decision_function(self, frames: FrameTensors) -> np.ndarray:
        """Frame score ``AS_t`` ``(F,)``: max over vehicles of :meth:`score_vehicles`."""
        return frame_scores(self.score_vehicles(frames))

    def causal_vehicle_scores(self, frames: FrameTensors) -> np.ndarray:
        """Online per-vehicle score ``(F, N)``: step t scored by the window ending at t only."""
        starts = window_starts(frames, self.window)
        out = np.full((len(frames), frames.n_slots), np.nan)
        for s, batch in self._batches(frames, starts):
            out[s + self.window - 1] = self.last_errors(batch)
        return out

    def predict(self, frames: FrameTensors) -> np.ndarray:
        """Frame flags ``(F,)``: ``AS_t > threshold_`` (False where no score)."""
        if self.threshold_ is None:
            raise RuntimeError(f"{self.name}: threshold_ is not set; call fit() or set_threshold() first")
        s = self.decision_function(frames)
        return np.nan_to_num(s, nan=-np.inf) > self.threshold_

    # -- persistence --------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """Tensors and plain values that rebuild the fitted detector (see :meth:`from_state`)."""
        return {}

    def config_dict(self) -> dict[str, Any]:
        return {"window": self.window, "radius": self.radius}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Detector:
        return cls(**config)

    def load_state(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state` returned."""

    def checkpoint(self, **extra: Any) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "model": self.name,
            "config": self.config_dict(),
            "state": self.state(),
            "threshold": self.threshold_,
            **extra,
        }

    def save(self, path: str | os.PathLike, **extra: Any) -> None:
        """Write a checkpoint atomically (temp file, then rename)."""
        save_checkpoint(self.checkpoint(**extra), path)


def save_checkpoint(ckpt: dict[str, Any], path: str | os.PathLike) -> None:
    """Atomic ``torch.save``: a crash or a full disk leaves the old file or none, never a partial one.

    Serialised in memory first, so that a write the machine refuses is an ``OSError`` naming the
    file (``torch.save`` to a file reports a full disk as a ``RuntimeError``).
    """
    import torch

    write_serialised(path, lambda buffer: torch.save(ckpt, buffer))


def checkpoint_path(run: str | os.PathLike) -> Path:
    """The checkpoint of a run folder (its :data:`RUN_CHECKPOINT`), or the given file itself."""
    run = Path(run)
    return run / RUN_CHECKPOINT if run.is_dir() else run


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint file, or a run folder's :data:`RUN_CHECKPOINT`, safely (``weights_only=True``);
    a one-line :class:`UserError` for any other file (:func:`saber_sim.models.load_checkpoint` also checks
    that its model is one this saber-sim has).

    The file must unpickle under ``weights_only`` and hold this format's fields: ``model`` (a
    name), ``config`` and ``state`` (dicts), ``threshold`` (a finite number or None).
    """
    import torch

    path = checkpoint_path(path)
    if not path.is_file():
        raise InputMissingError(f"no checkpoint at {path}")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of files it then refuses
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise UserError(
            f"{path} is not a saber-sim checkpoint (not a torch file of tensors and plain data only)"
        ) from None
    except Exception as err:  # torch.load raises many types for files that are not checkpoints
        first = str(err).strip().splitlines()[0][:120] if str(err).strip() else "empty or truncated"
        raise UserError(f"{path} is not a saber-sim checkpoint ({type(err).__name__}: {first})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path} is not a saber-sim checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    threshold = ckpt.get("threshold")
    fields_ok = (
        isinstance(ckpt.get("model"), str)
        and isinstance(ckpt.get("config"), dict)
        and isinstance(ckpt.get("state"), dict)
        and (threshold is None or (isinstance(threshold, (int, float)) and math.isfinite(threshold)))
    )
    if not fields_ok:
        raise UserError(
            f"{path} is an incomplete or damaged saber-sim checkpoint (needs model, config, state and a finite "
            "threshold); train it again"
        )
    return ckpt


#: ``scorer(batch, vehicle_ids, t)``: errors ``(N,)`` of the last step of one window ending at step t
StepScorer = Callable[[WindowBatch, np.ndarray, int], np.ndarray]


def window_scorer(detector: Detector) -> StepScorer:
    """The detector's own incremental scorer (``detector.step_scorer()``) or, without one, its last-step errors."""
    make = getattr(detector, "step_scorer", None)
    if make is not None:
        return make()
    return lambda batch, vehicle_ids, t: detector.last_errors(batch)[0]
