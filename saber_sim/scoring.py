"""Score a dataset table with a detector: per-vehicle and frame score tables (offline or causal)."""

from __future__ import annotations

import pandas as pd

from saber_sim.features import FrameTensors, frame_scores, frame_tensors, vehicle_score_table
from saber_sim.models.base import Detector


def score_table(
    detector: Detector, table: pd.DataFrame, dt: float, causal: bool = False, n_slots: int | None = None
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``(frames, vehicles)``: ``episode_id, t, score`` per frame (AS_t) and ``episode_id, t, vehicle_id, score``.

    ``causal`` scores step t from the window ending at t (the online score); otherwise the
    paper's offline mean over all windows containing t. Unscored steps have NaN scores.
    """
    return score_frames(detector, frame_tensors(table, dt, n_slots), causal)


def score_frames(detector: Detector, frames: FrameTensors, causal: bool = False) -> tuple[pd.DataFrame, pd.DataFrame]:
    """:func:`score_table` of tensors already built (score many detectors on one split)."""
    per_vehicle = detector.causal_vehicle_scores(frames) if causal else detector.score_vehicles(frames)
    frame = pd.DataFrame({"episode_id": frames.episode_id, "t": frames.t, "score": frame_scores(per_vehicle)})
    vehicles = vehicle_score_table(frames, per_vehicle).drop(columns="label")
    return frame, vehicles
