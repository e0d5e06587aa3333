"""The closed loop's cost of an added detector, timed side by side in one run.

    python benchmarks/closed_loop_cost.py --checkpoint RUN [RUN ...] [--model cvm ...] [--episodes 20]
                                          [--calibration-hours 10] [--normal-hours 2] [--delays 0 1 2]
                                          [--false-alarms-per-hour 1] [--rates 0.3 1 3 10 30 100]
                                          [--one-reference] [--seed 0] [--workers 2] [--preset maad]

The first detector given (runs first, then untrained ``--model`` s) is run alone, then all of them
together (:func:`saber_sim.online.closed_loop.closed_loop_compare`, every MAAD class, one false alarm
per hour by default), each recording a new drive cache in a temporary folder as a first run does; then each
again on the cache it recorded, which drives none of the shared drives. Prints the four wall times
and what each added detector costs against the first one's run, fresh and cached, and each run's time
split into its parts (``saber_sim.online.closed_loop.PARTS``): what an added detector spends where. The target, an
added detector at most a quarter of the first one's run time, is reported, not asserted. Run it
alone on the machine: the four runs are one after the other in this process.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from saber_sim.cli import run_reporting_errors
from saber_sim.data.presets import MAAD_CLASSES
from saber_sim.online.closed_loop import PARTS, RATES, closed_loop_compare
from saber_sim.runs import detectors_and_preset
from saber_sim.util.errors import UserError

TARGET = 0.25  # an added detector's share of the first one's run time


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="closed_loop_cost.py", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", nargs="+", default=[], metavar="RUN", help="finished training runs")
    p.add_argument("--model", nargs="+", default=[], help="untrained detectors, after the runs (e.g. cvm)")
    p.add_argument("--preset", default=None, help="the preset of --model alone")
    p.add_argument("--behaviours", nargs="+", default=list(MAAD_CLASSES), help="anomaly classes driven")
    p.add_argument("--episodes", type=int, default=20, help="anomaly episodes per class")
    p.add_argument("--false-alarms-per-hour", type=float, default=1.0, help="[1/h] the budget of the tables")
    p.add_argument("--rates", type=float, nargs="+", default=list(RATES), help="[1/h] the operating curve's budgets")
    p.add_argument("--calibration-hours", type=float, default=10.0)
    p.add_argument("--normal-hours", type=float, default=2.0)
    p.add_argument("--delays", type=float, nargs="+", default=[0.0, 1.0, 2.0], help="[s] alarm delays")
    p.add_argument("--one-reference", action="store_true", help="the baseline CUSUM (default: per driving regime)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    return p.parse_args(argv)


def timed_runs(detectors: list, preset, args: argparse.Namespace, folder: Path) -> dict[str, dict[str, float]]:
    """Wall times [s] of the first detector alone and of all, fresh (recording a cache) and on that cache: per
    run its ``total`` and each of its parts (:data:`~saber_sim.online.closed_loop.PARTS`)."""
    options = dict(
        episodes_per_class=args.episodes,
        false_alarms_per_hour=args.false_alarms_per_hour,
        rates=args.rates,
        calibration_hours=args.calibration_hours,
        normal_hours=args.normal_hours,
        seed=args.seed,
        alarm_delays=args.delays,
        per_regime=not args.one_reference,
        workers=args.workers,
    )
    out = {}
    for run in ("fresh", "cached"):
        for name, chosen in (("alone", detectors[:1]), ("all", detectors)):
            times: dict[str, float] = {}
            start = time.perf_counter()
            closed_loop_compare(chosen, preset, args.behaviours, cache=folder / name, timings=times, **options)
            out[f"{name} {run}"] = {"total": time.perf_counter() - start, **times}
    return out


def cost_markdown(times: dict[str, dict[str, float]], names: list[str]) -> str:
    """The four times, each added detector's share of the first one's run, fresh and cached, and where it goes."""
    added = len(names) - 1
    first = times["alone fresh"]["total"]
    lines = [
        f"Detectors: {', '.join(names)} (the first alone, then all {len(names)})",
        "",
        "| run | first alone [s] | all [s] | each added detector [s] | its share of the first one's fresh run |",
        "|---|---|---|---|---|",
    ]
    for run in ("fresh", "cached"):
        alone, both = times[f"alone {run}"]["total"], times[f"all {run}"]["total"]
        each = (both - alone) / added
        lines.append(f"| {run} | {alone:.1f} | {both:.1f} | {each:.1f} | {each / first:.0%} |")
    lines += [
        "",
        "| part [s] | " + " | ".join(times) + " | each added detector, fresh |",
        "|---" * (len(times) + 2) + "|",
    ]
    for part, label in PARTS.items():
        each = (times["all fresh"].get(part, 0.0) - times["alone fresh"].get(part, 0.0)) / added
        lines.append(
            f"| {label} | " + " | ".join(f"{t.get(part, 0.0):.1f}" for t in times.values()) + f" | {each:.1f} |"
        )
    share = (times["all fresh"]["total"] - first) / added / first
    met = "met" if share <= TARGET else "missed"
    lines += ["", f"Target: an added detector at most {TARGET:.0%} of the first one's run time: {share:.0%}, {met}"]
    return "\n".join(lines)


def main(argv=None) -> None:
    args = parse_args(argv)
    detectors, preset = detectors_and_preset(args.checkpoint, args.model, args.preset)
    if len(detectors) < 2:
        raise UserError("give at least two detectors (--checkpoint and --model): the first, and one to add")
    with tempfile.TemporaryDirectory(prefix="closed_loop_cost_") as folder:
        times = timed_runs(detectors, preset, args, Path(folder))
    print(cost_markdown(times, [d.name for d in detectors]))


if __name__ == "__main__":
    sys.exit(run_reporting_errors("closed_loop_cost.py", main))
