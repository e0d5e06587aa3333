"""Detection at low false-alarm budgets, on recorded closed-loop drives: detectors and their ablations side by side.

    python benchmarks/detection.py --cache DIR --checkpoint RUN [RUN ...] [--model cvm] [--rates 1 10 100]
                                   [--per-regime] [--reference-quantile 0.95] [--spike-share 0]
                                   [--alarms OUT [--alarm-rate 1]]
                                   [--peaks] [--workers 2]

``DIR`` is a drive cache of ``saber-sim closed-loop --cache DIR`` (its calibration, normal and
unwarned anomaly drives, for the first ego). Every detector scores the same recorded drives; its
per-vehicle CUSUM is calibrated on the calibration drives to each budget and its false alarms
measured on the normal ones (``--per-regime``: also the rules calibrated per driving regime);
printed per detector and budget: measured false alarms per hour,
detected share of the anomaly episodes and mean delay, then the detected share of every class
(``--peaks``: then a row of each class's median CUSUM peak within the acting vehicle's labelled
stretch over the threshold, and the share of its episodes whose statistic still rises at the
stretch's last step: a class near 1 and rising is cut short by its label, not hidden in normal
driving).
No ego is driven: the figures are those of the closed loop's operating curve, at a fraction of
its cost, for choosing scores and rules on a development stream (give the cache of another
``--seed`` than the one the figures are reported on). ``--alarms OUT`` writes every detector's rule
at ``--alarm-rate`` (per regime with ``--per-regime``) as ``OUT/alarm-<i>-<model>.json``: the rule
a closed-loop run of the same cache writes, for the wrapper or ``closed-loop --alarm``.
A cache recorded by other simulation code is scored as recorded, with a warning.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from policies.behaviour import NORMAL
from saber_sim.cli import run_reporting_errors
from saber_sim.data.presets import preset_from_config
from saber_sim.models.base import Detector, checkpoint_path
from saber_sim.online.alarms import REFERENCE_QUANTILE, AlarmRule, check_reference_quantile, check_spike_share, cusum
from saber_sim.online.closed_loop import FALSE_ALARMS_PER_HOUR
from saber_sim.online.closed_loop.cache import code_fingerprint, read_records, score_cached, table_files
from saber_sim.online.closed_loop.drive import Setup
from saber_sim.online.closed_loop.measures import alarms_raised, calibrate_rules, detections, hours_of, streams
from saber_sim.runs import detectors_and_preset
from saber_sim.util.errors import UserError


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--checkpoint", nargs="+", default=[])
    ap.add_argument("--model", nargs="+", default=[], choices=("cvm",))
    ap.add_argument("--rates", type=float, nargs="+", default=[1.0, 10.0, 100.0])
    ap.add_argument("--per-regime", action="store_true", help="also the rules calibrated per driving regime")
    ap.add_argument(
        "--reference-quantile",
        type=float,
        default=REFERENCE_QUANTILE,
        help="the quantile of normal scores each CUSUM step subtracts",
    )
    ap.add_argument("--spike-share", type=float, default=0.0, help="the share of each budget a spike limit may spend")
    ap.add_argument("--alarms", type=Path, help="write each detector's rule at --alarm-rate to this folder")
    ap.add_argument("--alarm-rate", type=float, default=FALSE_ALARMS_PER_HOUR, help="[1/h] the budget of --alarms")
    ap.add_argument(
        "--peaks", action="store_true", help="also each class's CUSUM peak in its labelled stretch over the threshold"
    )
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    check_reference_quantile(args.reference_quantile)
    check_spike_share(args.spike_share)
    rates = sorted({*args.rates, args.alarm_rate} if args.alarms else set(args.rates))
    cache = Path(args.cache)
    meta = json.loads((cache / "meta.json").read_text())
    if meta.get("code") != code_fingerprint():
        print(
            f"detection.py: warning: {cache} was recorded by other simulation code; its drives are scored as "
            "recorded (`saber-sim closed-loop --cache` into a new folder records them with this code)",
            file=sys.stderr,
        )
    # untrained models alone are compared on the cache's preset
    cached = None if args.checkpoint else preset_from_config(meta["preset"]).id
    detectors, preset = detectors_and_preset(args.checkpoint, args.model, cached)
    if meta.get("preset") != json.loads(json.dumps(preset.to_dict())):
        raise UserError(f"{cache} holds drives of another preset than the runs' ({preset.id}); give a cache of theirs")
    setup = Setup(preset, tuple(detectors), meta["background_vehicles"])
    for path in (rule_path(args.alarms, i, d) for i, d in enumerate(detectors)) if args.alarms else ():
        if path.exists():
            raise UserError(f"{path} exists; give another --alarms folder (nothing is overwritten)")
    groups = read_records(cache)
    first = meta["egos"][0]["name"]
    drives = {
        kind: score_cached(setup, groups[name], table_files(cache, name), args.workers)
        for kind, name in (("calibration", "calibration"), ("normal", "normal"), ("anomaly", f"unwarned.{first}"))
    }
    behaviours = meta["behaviours"]
    print(
        f"{preset.id}, seed {meta['seed']}: calibration {hours_of(drives['calibration']):.2f} h, normal "
        f"{hours_of(drives['normal']):.2f} h, {len(drives['anomaly'])} anomaly episodes\n"
    )
    print("| model | budget [1/h] | measured [1/h] | detected [%] | mean delay [s] | " + " | ".join(behaviours) + " |")
    print("|---|---|---|---|---|" + "---|" * len(behaviours))
    # a run by its folder's name (several runs of one model stay apart), an untrained model by its own
    labels = [checkpoint_path(c).parent.name for c in args.checkpoint] + [
        d.name for d in detectors[len(args.checkpoint) :]
    ]
    variants = [(which, False) for which in range(len(detectors))]
    variants += [(which, True) for which in range(len(detectors))] if args.per_regime else []
    for which, per_regime in variants:
        det = detectors[which]
        rules = calibrate_rules(
            setup,
            which,
            drives["calibration"],
            rates,
            meta["seed"],
            behaviours,
            per_regime,
            args.reference_quantile,
            args.spike_share,
        )
        if args.alarms and per_regime == args.per_regime:
            save_rule(rules[args.alarm_rate], rule_path(args.alarms, which, det), args.alarm_rate)
        name = labels[which] + (", per regime" if per_regime else "")
        for rate, rule in sorted(rules.items()):
            if rule is None:
                continue
            delays = detections(drives["anomaly"], rule.in_alarm, preset.dt, which)
            started = [(d, delay) for d, delay in zip(drives["anomaly"], delays) if d.started]
            hits = [delay for _, delay in started if delay is not None]
            by_class = []
            for b in behaviours:
                mine = [delay for d, delay in started if d.behaviour == b]
                by_class.append(f"{100 * np.mean([x is not None for x in mine]):.0f}" if mine else "n/a")
            fa = alarms_raised(drives["normal"], rule, which) / hours_of(drives["normal"])
            print(
                f"| {name} | {rate:g} | {fa:.1f} | {100 * len(hits) / max(len(started), 1):.1f} | "
                f"{np.mean(hits) if hits else float('nan'):.2f} | " + " | ".join(by_class) + " |"
            )
            if args.peaks:
                peaks = [label_peak(d, rule, which) for d, _ in started]
                cells = [_peak_cell([p for (d, _), p in zip(started, peaks) if d.behaviour == b]) for b in behaviours]
                head = f"| {name}: peak / threshold, rising at the end [%] | {rate:g} | | | | "
                print(head + " | ".join(cells) + " |")


def label_peak(drive, rule: AlarmRule, which: int) -> tuple[float, bool]:
    """The acting vehicle's CUSUM peak within its labelled stretch over ``rule``'s threshold, and whether the
    statistic peaks at the stretch's last step (still rising when the label ends)."""
    scores, labels, regimes = streams([drive], which, acting_only=True)
    steps = np.flatnonzero((labels[0] != NORMAL) & (labels[0] >= 0)) if len(scores) else []
    if not len(steps):
        return float("nan"), False
    S = cusum(rule.excess(scores, regimes), 0.0)[0][steps[0] : steps[-1] + 1]
    ratio = S.max() / rule.threshold if rule.threshold > 0 else np.inf  # a zero threshold: every excess alarms
    return float(ratio), bool(S.argmax() == len(S) - 1)


def _peak_cell(peaks: list[tuple[float, bool]]) -> str:
    if not peaks:
        return "n/a"
    return f"{np.nanmedian([p for p, _ in peaks]):.2f}, {100 * np.mean([end for _, end in peaks]):.0f}"


def rule_path(folder: Path, which: int, detector: Detector) -> Path:
    """Where ``--alarms`` writes detector ``which``'s rule: the closed loop's name for it."""
    return folder / f"alarm-{which}-{detector.name}.json"


def save_rule(rule: AlarmRule | None, path: Path, rate: float) -> None:
    """Write ``rule`` (None: the calibration hours were too few for ``rate``) to ``path``."""
    if rule is None:
        raise UserError(f"the calibration drives are too few hours for {rate:g} alarms per hour; give a larger rate")
    path.parent.mkdir(parents=True, exist_ok=True)
    rule.save(path)


if __name__ == "__main__":
    sys.exit(run_reporting_errors("detection.py", main))
