"""Closed-loop benchmark: detectors side by side on the same episodes, validity checks, and the alarm rule's choice.

    python benchmarks/closed_loop.py --checkpoint RUN [RUN ...] [--episodes 20] [--calibration-hours 10]
                                     [--normal-hours 2] [--false-alarms-per-hour 1] [--delays 0 1 2]
                                     [--spike-share 0] [--workers 2] [--cache out/closed_loop_cache]
                                     [--out out/closed_loop_benchmark]
                                     [--rules-only] [--rules-calibration-hours 3] [--rules-episodes 10]
    python benchmarks/closed_loop.py --from OUT [OUT ...]

Part 1 (``--seed``, default 0): every trained run and CVM on the same closed-loop episodes
(:func:`saber_sim.online.closed_loop.closed_loop_compare`), the reactive ego's alarms given
``--delays`` seconds late: each model's operating and safety curves, the egos per class, and the
summary figure (mean avoided share over 0.3-10 false alarms per hour, 95 % bootstrap interval) by
which the models are ranked, with each pair's paired difference on the same episodes (95 % interval)
and how many times the episodes would tell the pair apart. Checks and
targets, reported, not asserted: the unwarned ego endangered (>= 25 % collisions or >= 50 % of
drives below 1 s TTC) in >= 8 classes, and in >= 6 of them the oracle's collisions at most a third
of the unwarned ones; the delayed alarms come out lower (0 s > 1 s > 2 s), each paired difference
beyond its 95 % interval; at 1
false alarm per hour >= 70 % of anomaly episodes detected with a mean delay <= 2 s, at 10 per hour
>= 85 % and <= 1.5 s with every class >= 50 %. Writes ``OUT/`` (closed_loop.json of every model,
.md, alarm rules, plots) and prints the run's wall time; the progress bars time each set of drives
(a second run with the same ``--cache`` drives none of the shared ones). ``--from OUT`` prints the
same tables from a saved ``OUT/closed_loop.json``; several folders of runs on the same episodes
(the same seed, episodes and cache, e.g. one alarm rule against another) are ranked together.

Part 2 (``--seed + 1``, a development stream apart from part 1's episodes): the alarm rule's
choice, measured. On the same unwarned drives, at each budget, the per-vehicle CUSUM with its
reference at three quantiles of normal scores against a per-frame flag (an alarm per run of
steps above a threshold), every rule calibrated on the same normal driving to the budget:
detected share, mean delay and false alarms per hour measured on further normal driving.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from policies.ego import ReactiveEgo
from saber_sim.cli import run_reporting_errors
from saber_sim.data.presets import MAAD_CLASSES
from saber_sim.online.alarms import calibrate, check_rate, check_spike_share
from saber_sim.online.closed_loop import RATES, closed_loop_compare, summary
from saber_sim.online.closed_loop.drive import Setup, run_drives
from saber_sim.online.closed_loop.episodes import plan
from saber_sim.online.closed_loop.measures import detections, hours_of, streams
from saber_sim.online.closed_loop.report import (
    avoidable,
    closed_loop_markdown,
    comparison_markdown,
    read_reports,
    write_outputs,
)
from saber_sim.runs import detectors_and_preset

QUANTILES = (0.9, 0.95, 0.99)  # CUSUM references compared in part 2
RULE_RATES = (1.0, 10.0)  # [1/h] budgets compared in part 2


def frame_alarms(scores: np.ndarray, tau: float) -> tuple[np.ndarray, int]:
    """The per-frame flag: ``(above, alarms)``, an alarm per run of steps with a score above ``tau``."""
    above = np.nan_to_num(scores, nan=-np.inf) > tau
    starts = above & ~np.pad(above, ((0, 0), (1, 0)))[:, :-1]
    return above, int(starts.sum())


def calibrate_frame_flag(scores: np.ndarray, hours: float, rate: float) -> float:
    """The lowest threshold (bisection over the scores' range) at which the flag raises <= rate * hours alarms."""
    allowed = math.floor(rate * hours)
    finite = scores[np.isfinite(scores)]
    lo, hi = float(finite.min()), float(finite.max())
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if frame_alarms(scores, mid)[1] > allowed else (lo, mid)
    return hi


def detected_and_delay(records: list, delays: list[float | None]) -> tuple[float, float]:
    started = [d for r, d in zip(records, delays) if r.started]
    hit = [d for d in started if d is not None]
    return len(hit) / max(len(started), 1), float(np.mean(hit)) if hit else float("nan")


def compare_rules(setup: Setup, args) -> None:
    behaviours, seed = list(MAAD_CLASSES), args.seed + 1
    sizes = {
        "calibration": (0, args.rules_calibration_hours),
        "normal": (0, args.normal_hours),
        "anomaly": (args.rules_episodes, 0.0),
    }
    cal, normal, anomaly = (
        run_drives(
            setup, ReactiveEgo(), "unwarned", plan(setup.preset, behaviours, n, h, seed, kind), workers=args.workers
        )
        for kind, (n, h) in sizes.items()
    )
    h_cal, h_norm, dt = hours_of(cal), hours_of(normal), setup.preset.dt
    print(
        f"\n## Alarm rules on the development stream (seed {seed}): calibrated on {h_cal:.2f} h, false alarms "
        f"measured on {h_norm:.2f} h, {len(anomaly)} anomaly episodes\n"
    )
    print("| model | budget [1/h] | rule | measured false alarms [1/h] | detected [%] | mean delay [s] |")
    print("|---|---|---|---|---|---|")
    for which, det in enumerate(setup.detectors):
        cal_s = streams(cal, which)[0]
        norm_s = streams(normal, which)[0]
        for rate in RULE_RATES:
            if h_cal * rate < 3:
                continue
            for q in QUANTILES:
                rule = calibrate(cal_s, h_cal, rate, reference_quantile=q)
                fa = rule.count(norm_s) / h_norm
                d, delay = detected_and_delay(anomaly, detections(anomaly, rule.in_alarm, dt, which))
                print(f"| {det.name} | {rate:g} | CUSUM, reference q{q:g} | {fa:.2f} | {100 * d:.1f} | {delay:.2f} |")
            tau = calibrate_frame_flag(cal_s, h_cal, rate)
            fa = frame_alarms(norm_s, tau)[1] / h_norm
            flagged = detections(anomaly, lambda s, r, tau=tau: frame_alarms(s, tau)[0], dt, which)
            d, delay = detected_and_delay(anomaly, flagged)
            print(f"| {det.name} | {rate:g} | per-frame flag | {fa:.2f} | {100 * d:.1f} | {delay:.2f} |")


def targets(rep: dict) -> list[tuple[str, str, bool]]:
    """(target, measured, met) rows of one model's report."""
    curve = {p["false_alarms_per_hour"]: p for p in rep["operating_curve"]}
    rows = []
    for rate, want, delay in ((1.0, 0.70, 2.0), (10.0, 0.85, 1.5)):
        p = curve.get(rate)
        name = f"at {rate:g}/h: >= {100 * want:.0f} % detected, delay <= {delay} s"
        if p is None or p["detected"] is None:
            rows.append((name, "not measured", False))
            continue
        met = p["detected"] >= want and (p["mean_delay_s"] or math.inf) <= delay
        rows.append((name, f"{100 * p['detected']:.1f} %, {p['mean_delay_s'] or float('nan'):.2f} s", met))
    p = curve.get(10.0)
    if p is not None and p.get("detected_by_class"):
        low = {b: d for b, d in p["detected_by_class"].items() if d is not None and d < 0.5}
        shown = ", ".join(f"{b} {100 * d:.0f} %" for b, d in low.items()) or "none"
        rows.append(("at 10/h: every class >= 50 %", f"below: {shown}", not low))
    ego = rep["egos"][0]
    endangered = rep["dangerous_classes"]
    avoidable_classes = [
        b
        for b in endangered
        if avoidable(
            rep["classes"][b][ego]["unwarned"]["collision_rate"], rep["classes"][b][ego]["oracle"]["collision_rate"]
        )
    ]
    rows.append(
        (
            "unwarned ego endangered in >= 8 classes",
            f"{len(endangered)}: " + ", ".join(endangered),
            len(endangered) >= 8,
        )
    )
    rows.append(
        (
            "oracle collisions <= 1/3 of unwarned in >= 6 of them",
            f"{len(avoidable_classes)}: " + ", ".join(avoidable_classes),
            len(avoidable_classes) >= 6,
        )
    )
    return rows


def delay_check(rep: dict) -> tuple[str, bool]:
    """Whether the summary falls with each delay beyond the 95 % interval of the paired difference, as text."""
    pairs = summary.delay_check(rep, rep["egos"][0])
    shown = ", ".join(
        f"{c['earlier_s']:g} s minus {c['later_s']:g} s: {_pct(c['difference'])} [{_interval(c['ci95'])}]"
        for c in pairs
    )
    ok = bool(pairs) and all(c["ci95"] is not None and c["ci95"][0] > 0 for c in pairs)
    return shown, ok


def print_reports(reports: list[dict]) -> None:
    """Every model's report, its targets and delay check, then the ranking with paired differences."""
    for rep in reports:
        print(closed_loop_markdown(rep))
        print(f"Targets ({rep['model']}):\n\n| target | measured | met |\n|---|---|---|")
        for name, value, met in targets(rep):
            print(f"| {name} | {value} | {'yes' if met else 'no'} |")
        shown, ok = delay_check(rep)
        print(f"| delayed alarms lower, paired difference beyond its interval | {shown} | {'yes' if ok else 'no'} |\n")
    if len(reports) > 1:
        print(comparison_markdown(reports))


def saved_reports(folders: list[str]) -> list[dict]:
    """The reports of saved output folders; from several, each model named with its folder."""
    if len(folders) == 1:
        return read_reports(folders[0])
    return [{**r, "model": f"{r['model']} ({Path(f).name})"} for f in folders for r in read_reports(f)]


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.0f} %"


def _interval(ci) -> str:
    return "n/a" if ci is None else f"{100 * ci[0]:.0f}-{100 * ci[1]:.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", nargs="+", default=[], help="trained runs (CVM is always added)")
    ap.add_argument("--episodes", type=int, default=20, help="anomaly episodes per class")
    ap.add_argument("--calibration-hours", type=float, default=10.0)
    ap.add_argument("--normal-hours", type=float, default=2.0)
    ap.add_argument("--false-alarms-per-hour", type=float, default=1.0)
    ap.add_argument("--delays", type=float, nargs="+", default=[0.0, 1.0, 2.0], help="[s] alarm delays compared")
    ap.add_argument("--spike-share", type=float, default=0.0, help="the share of each budget a spike limit may spend")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", help="drive cache folder (reused by later runs of the same settings)")
    ap.add_argument("--out", default="out/closed_loop_benchmark")
    ap.add_argument(
        "--from",
        dest="saved",
        nargs="+",
        help="report saved part 1 output folders (OUT) again, driving nothing; several: compared on their episodes",
    )
    ap.add_argument("--rules-only", action="store_true", help="part 2 only")
    ap.add_argument("--no-rules", action="store_true", help="part 1 only")
    ap.add_argument("--rules-calibration-hours", type=float, default=3.0, help="part 2: [h] of calibration")
    ap.add_argument("--rules-episodes", type=int, default=10, help="part 2: anomaly episodes per class")
    args = ap.parse_args()
    if args.saved:
        print_reports(saved_reports(args.saved))
        return
    check_rate(args.false_alarms_per_hour)
    check_spike_share(args.spike_share)
    detectors, preset = detectors_and_preset(args.checkpoint, ["cvm"])
    if not args.rules_only:
        start = time.perf_counter()
        reports = closed_loop_compare(
            detectors,
            preset,
            MAAD_CLASSES,
            episodes_per_class=args.episodes,
            false_alarms_per_hour=args.false_alarms_per_hour,
            calibration_hours=args.calibration_hours,
            normal_hours=args.normal_hours,
            seed=args.seed,
            rates=RATES,
            spike_share=args.spike_share,
            alarm_delays=args.delays,
            workers=args.workers,
            progress=True,
            cache=args.cache,
        )
        print(f"wall time: {(time.perf_counter() - start) / 60:.1f} min for {len(detectors)} models\n")
        out = write_outputs(reports, args.out, overwrite=True)
        print_reports(reports)
        print(f"\noutputs in {out}")
    if not args.no_rules:
        compare_rules(Setup(preset, tuple(detectors)), args)


if __name__ == "__main__":
    sys.exit(run_reporting_errors("closed_loop.py", main))
