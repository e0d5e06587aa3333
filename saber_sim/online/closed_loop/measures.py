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
    """``(scores, labels, regimes)`` ``(streams, steps)`` of detector ``which``: one row per (drive, vehicle), NaN
    / -1 / 0 where absent."""
    rows_s, rows_l, rows_r = [], [], []
    width = max((d.steps for d in drives), default=0)
    for d in drives:
        df = d.scores[which]
        if acting_only:
            df = df[df["vehicle_id"] == SUBJECT_VID]
        for _, g in df.groupby("vehicle_id", sort=True):
            s, lab, reg = np.full(width, np.nan), np.full(width, -1), np.zeros(width, int)
            t = g["t"].to_numpy(int)
            s[t], lab[t], reg[t] = g["score"].to_numpy(float), g["label"].to_numpy(int), g["regime"].to_numpy(int)
            rows_s.append(s)
            rows_l.append(lab)
            rows_r.append(reg)
    if not rows_s:
        return np.zeros((0, width)), np.zeros((0, width), int), np.zeros((0, width), int)
    return np.vstack(rows_s), np.vstack(rows_l), np.vstack(rows_r)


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


def first_warned_step(drv: Drive, which: int, rule: AlarmRule, delay: int) -> int | None:
    """The first step at which ``rule``'s alarms on detector ``which`` warn an ego ``delay`` steps late, on the
    recorded drive ``drv`` (any vehicle in alarm); None: never."""
    scores, _, regimes = streams([drv], which)
    if not len(scores):
        return None
    steps = np.nonzero(rule.in_alarm(scores, regimes).any(axis=0))[0]
    return int(steps[0]) + delay if len(steps) and steps[0] + delay < drv.steps else None


def scores_until(drv: Drive, which: int, last: int) -> dict[int, dict[int, float]]:
    """Detector ``which``'s per-vehicle scores of the recorded drive ``drv`` at steps 0..``last``, by step."""
    df = drv.scores[which]
    df = df[(df["t"] <= last) & df["score"].notna()]
    out: dict[int, dict[int, float]] = {t: {} for t in range(last + 1)}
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
