"""Soak test of :class:`saber_sim.online.AnomalyScoreWrapper`: a long rollout across resets.

    python benchmarks/soak.py [--steps 10000] [--detector saber-vae] [--sensor-range 60]

Steps saber-sim's divided highway with background traffic, reseeding at every episode end,
and prints every ``--every`` steps: the step count, episodes, resident memory (VmRSS of
/proc/self/status, after a garbage collection), what the wrapper holds (tracks, buffered steps, remembered positions and
ids) and the mean time per step. With a sensor range, vehicles keep entering and leaving it,
so tracks are created and dropped all the time. At the end: whether any exception happened
and the RSS growth from the first report after warm-up to the last (exit status 1 if it
exceeds ``--max-growth-mb``, or on an exception).
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
import traceback

import gymnasium as gym
import torch

import envs
from saber_sim.cli import run_reporting_errors
from saber_sim.models import detector_class
from saber_sim.online import AnomalyScoreWrapper


def rss_mb() -> float:
    """Resident set size of this process [MiB], from /proc/self/status."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status (not Linux?)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10_000, help="total env steps, across resets")
    ap.add_argument("--every", type=int, default=1000, help="report interval [steps]")
    ap.add_argument("--detector", default="saber-vae", help="a registered detector name (untrained)")
    ap.add_argument("--vehicles", type=int, default=10, help="vehicles per scene (2 scene drivers + background)")
    ap.add_argument("--sensor-range", type=float, default=60.0, help="[m]; 0 scores every vehicle")
    ap.add_argument("--max-growth-mb", type=float, default=5.0, help="RSS growth allowed after warm-up [MiB]")
    args = ap.parse_args()
    torch.set_num_threads(1)

    env = AnomalyScoreWrapper(
        gym.make(envs.ENV_ID, config={"background_vehicles": args.vehicles - 2}),
        detector_class(args.detector)(),
        threshold=float("inf"),
        sensor_range=args.sensor_range or None,
    )
    print(
        f"soak: {args.steps} steps, {args.detector}, {args.vehicles} vehicles, sensor range "
        f"{args.sensor_range or 'all'} m, torch threads 1"
    )
    print(
        f"{'step':>7} {'episodes':>8} {'RSS MiB':>8} {'tracks':>6} {'buffered':>8} {'positions':>9} "
        f"{'ids':>4} {'ms/step':>7}"
    )
    episodes, done, error = 0, True, None
    baseline, last_report = None, 0
    start = time.perf_counter()
    try:
        for step in range(1, args.steps + 1):
            if done:
                env.reset(seed=episodes)
                episodes += 1
            *_, terminated, truncated, _ = env.step(1)
            done = terminated or truncated
            if step % args.every == 0 or step == args.steps:
                gc.collect()  # count live memory, not garbage cycles awaiting collection
                rss, sizes = rss_mb(), env.buffer_sizes()
                ms = 1e3 * (time.perf_counter() - start) / (step - last_report)  # resets included
                print(
                    f"{step:7d} {episodes:8d} {rss:8.1f} {sizes['tracks']:6d} {sizes['buffered_steps']:8d} "
                    f"{sizes['last_positions']:9d} {sizes['ids']:4d} {ms:7.2f}",
                    flush=True,
                )
                baseline = rss if baseline is None else baseline
                start, last_report = time.perf_counter(), step
    except Exception:  # noqa: BLE001  (reported, then the exit status says it failed)
        error = traceback.format_exc()
    growth = rss_mb() - baseline if baseline is not None else float("nan")
    print(f"exception: {'none' if error is None else error}")
    print(
        f"RSS growth after the first report: {growth:+.1f} MiB "
        f"({'flat' if growth <= args.max_growth_mb else 'GROWING'}, limit {args.max_growth_mb} MiB)"
    )
    return int(error is not None or not growth <= args.max_growth_mb)


if __name__ == "__main__":
    sys.exit(run_reporting_errors("soak.py", main))
