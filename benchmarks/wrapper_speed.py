"""Per-step cost of :class:`saber_sim.online.AnomalyScoreWrapper` against the same env unwrapped.

    python benchmarks/wrapper_speed.py [--steps 300] [--vehicles 2 10 30]

For each vehicle count (saber-sim's divided highway, 1600 m long, two scene drivers plus
``background_vehicles``, the env's default Kinematics observation), three envs with the same
config and seeds step in lockstep: plain, wrapped with CVM, wrapped with SABeR-VAE (untrained:
its cost does not depend on the weights). Each ``env.step`` is timed on its own, interleaved,
so machine load hits all three alike; resets are not timed. Also timed: the detector's own
scoring per step (the wrapper's step scorer: SABeR-VAE's incremental one) and, for reference,
SABeR-VAE's ``window_errors`` on the same windows (the whole window recomputed), and the
per-step features alone (``frame_tensors`` of one step's recorded rows, the part of the
wrapper's own work that goes through pandas). Medians over steps; targets at 10 vehicles:
wrapper <= +25 %, SABeR-VAE scoring <= 2 ms.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from dataclasses import asdict

import gymnasium as gym
import numpy as np
import pandas as pd
import torch

import envs
from envs.road import RoadGeometry
from saber_sim.cli import run_reporting_errors
from saber_sim.data.recorder import Recorder, StableIds
from saber_sim.features import frame_tensors
from saber_sim.models.cvm import CVM
from saber_sim.models.saber import SaberVAE
from saber_sim.online import AnomalyScoreWrapper

#: a longer road than the default, so that 30 vehicles fit at spawn (the "traffic" preset's length)
ROAD = {"road": asdict(RoadGeometry(length=1600.0)), "background_range": 800.0}
ACTION = 1  # IDLE; with the default "ego": "driver" the controlled vehicle drives itself


class TimedScorer:
    """Wraps a step scorer, keeping its wall time per call [s] and the last window it scored."""

    def __init__(self, scorer, times: list[float]) -> None:
        self.scorer, self.times, self.batch = scorer, times, None

    def __call__(self, batch, vehicle_ids, t):
        start = time.perf_counter()
        out = self.scorer(batch, vehicle_ids, t)
        self.times.append(time.perf_counter() - start)
        self.batch = batch
        return out


def run(n_vehicles: int, steps: int) -> dict[str, float]:
    """Median times [ms] of one vehicle count (keys as printed by :func:`main`)."""
    config = {"background_vehicles": n_vehicles - 2, **ROAD}
    plain = gym.make(envs.ENV_ID, config=config)
    wrapped = {
        "cvm": AnomalyScoreWrapper(gym.make(envs.ENV_ID, config=config), CVM(), threshold=np.inf),
        "saber-vae": AnomalyScoreWrapper(gym.make(envs.ENV_ID, config=config), SaberVAE(), threshold=np.inf),
    }
    stepped = {"plain": plain, **wrapped}
    reference = SaberVAE()  # the whole-window cost, timed outside the env steps
    times: dict[str, list[float]] = defaultdict(list)
    scored: list[int] = []
    done, seed = True, 0
    for _ in range(steps):
        if done:
            for env in stepped.values():
                env.reset(seed=seed)
            for name, env in wrapped.items():
                env.scorer = TimedScorer(env.scorer, times[f"{name} scoring"])
            seed, t = seed + 1, 0
            # the plain env's road recorded as the wrapper does, to time the per-step features apart
            base = plain.unwrapped
            recorder = Recorder(base.road, base.geometry, wrapped["cvm"].dt, 0, select=list, ids=StableIds())
            recorder.rows(t)
        for name, env in stepped.items():
            start = time.perf_counter()
            _, _, terminated, truncated, info = env.step(ACTION)
            times[name].append(time.perf_counter() - start)
            done = terminated or truncated
        scored.append(len(info["vehicle_scores"]))
        t += 1
        rows = recorder.rows(t)
        start = time.perf_counter()
        frame_tensors(pd.DataFrame(rows), recorder.dt)
        times["features"].append(time.perf_counter() - start)
        scorer = wrapped["saber-vae"].scorer
        if scorer.batch is not None:
            start = time.perf_counter()
            reference.window_errors(scorer.batch)
            times["saber-vae window_errors"].append(time.perf_counter() - start)
            scorer.batch = None
    return {"scored": float(np.mean(scored)), **{k: 1e3 * float(np.median(v)) for k, v in times.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=300, help="timed steps per vehicle count (across resets)")
    ap.add_argument("--vehicles", type=int, nargs="+", default=[2, 10, 30])
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    print(f"median per-step wall time [ms] over {args.steps} steps; torch threads {args.threads}")
    print(
        "| vehicles | scored/step | plain env.step | + CVM wrapper (ratio) | + SABeR-VAE wrapper (ratio) "
        "| CVM scoring | SABeR-VAE scoring | SABeR-VAE window_errors | step features |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for n in args.vehicles:
        r = run(n, args.steps)

        def ratio(name: str, r: dict = r) -> str:
            return f"{r[name]:.2f} ({r[name] / r['plain']:.2f}x)"

        print(
            f"| {n} | {r['scored']:.1f} | {r['plain']:.2f} | {ratio('cvm')} | {ratio('saber-vae')} "
            f"| {r['cvm scoring']:.3f} | {r['saber-vae scoring']:.3f} | {r['saber-vae window_errors']:.3f} "
            f"| {r['features']:.3f} |"
        )


if __name__ == "__main__":
    sys.exit(run_reporting_errors("wrapper_speed.py", main))
