"""What the report measures on recorded drives: score streams, detections, alarms raised, calibrated rules."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from envs.divided_highway import SUBJECT_VID
from policies.behaviour import NORMAL
from saber_sim.online.alarms import MIN_EVENTS, REFERENCE_QUANTILE, AlarmRule, calibrate, fingerprint
from saber_sim.online.closed_loop.drive import Drive, Setup
from saber_sim.util.errors import UserError


def streams(
    drives: Sequence[Drive], which: int = 0, acting_only: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(scores, labels, regimes)`` ``(streams, steps)`` of detector ``which``: one row per (drive, vehicle), in
    drive order and by vehicle id within a drive, NaN / -1 / 0 where absent."""
    width = max((d.steps for d in drives), default=0)
    rows, columns, values, count = [], [], [], 0
    for d in drives:
        df = d.scores[which]
        vid = df["vehicle_id"].to_numpy(np.int64)
        keep = vid == SUBJECT_VID if acting_only else np.ones(len(vid), bool)
        ids, row = np.unique(vid[keep], return_inverse=True)
        rows.append(row + count)
        columns.append(df["t"].to_numpy(np.int64)[keep])
        values.append(np.column_stack([df[c].to_numpy(float)[keep] for c in ("score", "label", "regime")]))
        count += len(ids)
    scores, labels = np.full((count, width), np.nan), np.full((count, width), -1)
    regimes = np.zeros((count, width), int)
    if count:
        r, t, v = np.concatenate(rows), np.concatenate(columns), np.concatenate(values)
        scores[r, t], labels[r, t], regimes[r, t] = v[:, 0], v[:, 1].astype(int), v[:, 2].astype(int)
    return scores, labels, regimes


def hours_of(drives: Sequence[Drive]) -> float:
    return float(sum(d.hours for d in drives))


def detections(
    drives: Sequence[Drive], in_alarm: Callable[[np.ndarray, np.ndarray], np.ndarray], dt: float, which: int = 0
) -> list[float | None]:
    """Per anomaly drive (in order): the detection delay [s]; None: missed, or the behaviour never started.

    ``in_alarm`` maps detector ``which``'s scores and regimes ``(1, steps)`` of the acting vehicle to
    whether it is in alarm at each step (:meth:`AlarmRule.in_alarm`, or any other alarm rule).
    """
    out = []
    for d in drives:
        scores, labels, regimes = streams([d], which, acting_only=True)
        if not d.started or not len(scores):
            out.append(None)
            continue
        hit = np.nonzero(in_alarm(scores, regimes)[0] & (labels[0] != NORMAL) & (labels[0] >= 0))[0]
        out.append(max(0.0, hit[0] * dt - d.onset) if len(hit) else None)
    return out


def warned_at_all(drv: Drive, which: int, rules: Sequence[tuple[AlarmRule, int]]) -> list[bool]:
    """Per ``(rule, delay [steps])``: whether its alarms on detector ``which`` reach an ego on the recorded drive
    ``drv`` at all (any vehicle in alarm, ``delay`` steps late, before the drive ends)."""
    scores, _, regimes = streams([drv], which)
    if not len(scores):
        return [False] * len(rules)
    out = []
    for rule, delay in rules:
        steps = np.nonzero(rule.in_alarm(scores, regimes).any(axis=0))[0]
        out.append(bool(len(steps)) and steps[0] + delay < drv.steps)
    return out


def scores_by_step(drv: Drive, which: int) -> dict[int, dict[int, float]]:
    """Detector ``which``'s per-vehicle scores of the recorded drive ``drv``, by step (every step of it)."""
    df = drv.scores[which]
    df = df[df["score"].notna()]
    out: dict[int, dict[int, float]] = {t: {} for t in range(drv.steps)}
    for t, vid, score in zip(df["t"].to_numpy(int), df["vehicle_id"].to_numpy(int), df["score"].to_numpy(float)):
        out[int(t)][int(vid)] = float(score)
    return out


def alarms_raised(drives: Sequence[Drive], rule: AlarmRule, which: int = 0) -> int:
    """Alarms ``rule`` raises on detector ``which``'s scores over every vehicle of ``drives``."""
    scores, _, regimes = streams(drives, which)
    return rule.count(scores, regimes)


def calibrate_rules(
    setup: Setup,
    which: int,
    calibration: Sequence[Drive],
    rates: Sequence[float],
    seed: int,
    behaviours: Sequence[str],
    per_regime: bool = False,
    reference_quantile: float = REFERENCE_QUANTILE,
    spike_share: float = 0.0,
) -> dict[float, AlarmRule | None]:
    """Detector ``which``'s rule per rate (None where the calibration hours are too few), sharing one reference,
    the ``reference_quantile`` of the normal scores (with ``per_regime``, one per regime), each with a spike limit
    spending ``spike_share`` of its budget (0: none; :mod:`saber_sim.online.alarms`)."""
    scores, _, regimes = streams(calibration, which)
    regimes = regimes if per_regime else None
    hours = hours_of(calibration)
    detector = setup.detectors[which]
    info = {
        "detector": detector.name,
        "fingerprint": fingerprint(detector),
        "preset": setup.preset.id,
        "seed": seed,
        "episodes": len(calibration),
        "behaviours": list(behaviours),
        "background_vehicles": setup.background_vehicles,
    }
    if hours * max(rates) < MIN_EVENTS:
        raise UserError(
            f"{hours:.3g} h of calibration driving estimate no rate of {sorted(rates)} per hour; "
            f"{MIN_EVENTS / max(rates):.3g} h are needed at least"
        )
    base = calibrate(scores, hours, max(rates), reference_quantile, calibration=info, regimes=regimes)
    info["reference_quantile"] = reference_quantile  # the shared reference's, kept in every rule
    return {
        r: calibrate(
            scores,
            hours,
            r,
            reference=base.reference,
            calibration=info,
            regimes=regimes,
            references=base.references,
            spike_share=spike_share,
        )
        if hours * r >= MIN_EVENTS
        else None
        for r in rates
    }
