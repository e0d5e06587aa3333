"""Scoring window by window against each step computed once for the windows that hold it.

    python benchmarks/shared_scoring.py --data data/maad --runs pretrained/saber-vae-seed0 [--split test]
        [--repeats 3] [--threads 1]

For each run, the offline score (``score_vehicles``) and the causal score (``causal_vehicle_scores``)
of a split, computed two ways in one process: window by window (every window through the detector's whole
``window_errors``, the causal score its last step) and as the detector computes them (SABeR's family: each
step's embedding and lane features computed once for the consecutive windows that hold the same vehicles,
and the causal score propagated and decoded at each window's last step only; the multi-horizon forecaster:
the causal score forecast from its origins alone, ``last_errors``). Reported: the best of ``--repeats``
wall-clock times of each, their ratio, and the largest difference between the two scores (0 where they
agree to the bit). Times depend on the machine: give it, and the commit, with them.
"""

from __future__ import annotations

import saber_sim.cli  # noqa: F401  (first: the entry point turns numpy's AVX-512 kernels off before numpy loads)

# isort: split
import argparse
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from saber_sim.cli import run_reporting_errors
from saber_sim.features import FrameTensors, gather, scatter_window_scores, window_starts
from saber_sim.models.base import Detector
from saber_sim.offline.training import load_splits
from saber_sim.runs import detector_and_preset

SCORES = ("score_vehicles", "causal_vehicle_scores")


def best_time(
    score: Callable[[FrameTensors], np.ndarray], frames: FrameTensors, repeats: int
) -> tuple[float, np.ndarray]:
    """The least wall-clock time [s] of ``repeats`` calls of ``score(frames)``, and its result."""
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = score(frames)
        best = min(best, time.perf_counter() - start)
    return best, out


def _errors(cls: type[Detector], detector: Detector, frames: FrameTensors) -> tuple[np.ndarray, np.ndarray]:
    """The window starts of ``frames`` and the errors of their windows by ``cls``'s ``starts_errors``."""
    starts = window_starts(frames, detector.window)
    return starts, cls.starts_errors(detector, frames, starts)


def causal_window_by_window(detector: Detector, frames: FrameTensors) -> np.ndarray:
    """The causal score ``(F, N)`` as the last step of each window's whole ``window_errors``."""
    starts, T = window_starts(frames, detector.window), detector.window
    out = np.full((len(frames), frames.n_slots), np.nan)
    for i in range(0, len(starts), detector.eval_batch_size):
        s = starts[i : i + detector.eval_batch_size]
        out[s + T - 1] = detector.window_errors(gather(frames, s, T, detector.radius))[:, -1]
    return out


def largest_difference(a: np.ndarray, b: np.ndarray) -> float:
    """The largest absolute difference where both are scored; inf where one is scored and the other not."""
    if not np.array_equal(np.isnan(a), np.isnan(b)):
        return float("inf")
    both = ~np.isnan(a)
    return float(np.abs(a[both] - b[both]).max()) if both.any() else 0.0


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a generated dataset folder")
    p.add_argument("--runs", nargs="+", required=True, help="finished training runs")
    p.add_argument("--split", default="test")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    frames = load_splits(args.data, (args.split,))[args.split]
    windows = len(window_starts(frames))
    print(f"{args.data} {args.split}: {len(frames)} frames, {windows} windows; torch threads {args.threads}\n")
    print("| run | score | window by window [s] | shared [s] | speed-up | largest difference |")
    print("|---|---|---:|---:|---:|---:|")
    for run in args.runs:
        detector, _ = detector_and_preset(run)
        window_by_window = {
            "score_vehicles": lambda f, d=detector: scatter_window_scores(f, *_errors(Detector, d, f)),
            "causal_vehicle_scores": lambda f, d=detector: causal_window_by_window(d, f),
        }
        for score in SCORES:
            alone, a = best_time(window_by_window[score], frames, args.repeats)
            shared, b = best_time(getattr(detector, score), frames, args.repeats)
            diff = largest_difference(a, b)
            print(f"| {run} | {score} | {alone:.2f} | {shared:.2f} | {alone / shared:.1f}x | {diff:.3g} |")
            sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(run_reporting_errors("shared_scoring.py", main))
