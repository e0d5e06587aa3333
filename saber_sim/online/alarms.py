"""Alarms a driver would keep on: per-vehicle CUSUM over causal scores, calibrated in alarms per hour.

Rule. Each vehicle's causal scores ``s_t`` (the online wrapper's ``vehicle_scores``) feed a
one-sided CUSUM ``S_t = max(0, S_{t-1} + s_t - reference)``, ``S = 0`` before a vehicle's first
score and again whenever it goes unscored (it left, or its track restarted: the wrapper drops
its buffer then). The vehicle is *in alarm* while ``S_t > threshold``. An *alarm* is raised
when a vehicle enters that state for the first time since its ``S`` was last 0, so one
anomalous stretch raises one alarm however long it lasts, and an alarm ends when ``S`` falls
back below the threshold. Against a per-frame flag (``s_t`` above a quantile), accumulation
lets a sustained moderate excess alarm while isolated spikes of normal driving do not:
``benchmarks/closed_loop.py`` measures both rules on the same streams.

Calibration. ``reference`` is the ``reference_quantile`` of all per-vehicle scores of normal
driving, and ``threshold`` the smallest value for which that driving raises at most
``false_alarms_per_hour * hours`` alarms (counting alarms of every vehicle). A rate needs
enough hours to be estimated: at least ``MIN_EVENTS / rate`` (a count of 3 still has a
relative error of about 60 %); fewer is an error that says how many are needed.

Regimes. Normal scores differ by what a vehicle is doing: a car slowed in traffic or changing
lanes scores higher than one keeping its lane. A rule calibrated per regime
(``calibrate(..., regimes=...)``, :data:`saber_sim.features.REGIMES` of each step) takes each
regime's own ``reference_quantile`` as its reference ``k_r`` and accumulates
``(s_t - k_r) * k / k_r``: every regime's excess in the units of the overall reference ``k``, so
that one threshold, calibrated as above, holds across regimes. A regime with fewer than
:data:`MIN_REGIME_STEPS` scored steps of calibration driving cannot be estimated: that is an
error naming the hours it needs.

Spike limit. A CUSUM that must stay below hours of normal driving needs seconds to cross its
threshold, and an anomaly whose abnormal stretch is brief is over before it does. A rule with a
``spike`` limit (combined Shewhart-CUSUM, Lucas 1982) also puts a vehicle in alarm from a step whose
own excess exceeds ``spike``, whatever its sum, until its ``S`` returns to 0 (so that a warned ego
is warned for more than one step); one excursion of ``S`` still raises one alarm.
Calibrated with ``spike_share``: the limit is set so that at most that share of the budget's
alarms are raised by single steps of normal driving, and the threshold then so that the two
together raise at most the budget (0: no limit, the plain CUSUM).

An :class:`AlarmRule` is a small JSON-serialisable object: the wrapper and the closed loop take
it as an input, and it records what it was calibrated on (detector, its fingerprint, preset,
hours) so that it is never applied to another detector or preset by mistake.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from saber_sim.features import REGIMES
from saber_sim.util.atomic import write_text
from saber_sim.util.errors import InputMissingError, UserError

FORMAT = "saber-sim-alarm-v1"
MIN_EVENTS = 3  #: a budget needs hours * rate >= this many alarms' worth of normal driving
REFERENCE_QUANTILE = 0.95  #: default quantile of normal scores subtracted before accumulating
MAX_RATE = 3600.0  #: [1/h] one alarm per second is no alarm system; larger budgets are refused
MIN_REGIME_STEPS = 2000  #: scored vehicle steps of calibration driving a regime needs for a reference of its own


@dataclass(frozen=True)
class AlarmRule:
    """Per-vehicle CUSUM alarm rule (see the module docstring); scores in the detector's units."""

    reference: float  #: subtracted from every score before accumulating
    threshold: float  #: accumulated excess above which a vehicle is in alarm
    false_alarms_per_hour: float  #: the budget it was calibrated to
    calibration: dict[str, Any] = field(default_factory=dict)  #: detector, fingerprint, preset, hours...
    #: per regime (:data:`saber_sim.features.REGIMES`) its own reference; None: one reference for every step
    references: dict[str, float] | None = None
    #: one step's excess above which a vehicle is in alarm whatever its sum; None: no spike limit
    spike: float | None = None

    def __post_init__(self) -> None:
        for key in ("reference", "threshold", "false_alarms_per_hour"):
            if not _real(getattr(self, key)):
                raise UserError(f"the alarm rule's {key} must be a number, got {getattr(self, key)!r}")
        if not (math.isfinite(self.reference) and math.isfinite(self.threshold) and self.threshold >= 0):
            raise UserError(
                f"alarm rule needs a finite reference and threshold >= 0, got {self.reference}, {self.threshold}"
            )
        check_rate(self.false_alarms_per_hour, "the alarm rule's false_alarms_per_hour")
        if self.references is not None:
            if not isinstance(self.references, Mapping) or sorted(self.references) != sorted(REGIMES):
                raise UserError(
                    f"the alarm rule's references must name the regimes {list(REGIMES)}, got {self.references!r}"
                )
            if not all(_positive(v) for v in self.references.values()):
                raise UserError(f"the alarm rule's references must be numbers > 0, got {self.references!r}")
        if self.spike is not None and not (_real(self.spike) and math.isfinite(self.spike)):
            raise UserError(f"the alarm rule's spike limit must be a finite number or null, got {self.spike!r}")

    def to_dict(self) -> dict[str, Any]:
        """The rule as a JSON object (``spike`` only where the rule has a spike limit)."""
        out = {"format": FORMAT, **asdict(self)}
        if self.spike is None:
            del out["spike"]
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AlarmRule:
        """The rule of :meth:`to_dict`'s JSON object, every field checked (a one-line UserError naming it)."""
        if not isinstance(d, Mapping) or not isinstance(d.get("calibration", {}), Mapping):
            raise UserError(f"not a saber-sim alarm rule (a JSON object with a calibration object; got {d!r:.60})")
        if d.get("format") != FORMAT:
            raise UserError(f"not a saber-sim alarm rule (format {d.get('format')!r}, expected {FORMAT!r})")
        known = {"format", "reference", "threshold", "false_alarms_per_hour", "calibration", "references", "spike"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise UserError(f"unknown fields {unknown}")
        calibration = dict(d.get("calibration", {}))
        for key, (ok, expected) in CALIBRATION_FIELDS.items():
            if key in calibration and not ok(calibration[key]):
                raise UserError(f"calibration field {key!r} must be {expected}, got {calibration[key]!r}")
        return cls(
            d["reference"], d["threshold"], d["false_alarms_per_hour"], calibration, d.get("references"), d.get("spike")
        )

    def save(self, path: str | Path) -> Path:
        """Write the rule as JSON, atomically."""
        return write_text(path, json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> AlarmRule:
        path = Path(path)
        if not path.is_file():
            raise InputMissingError(f"no alarm rule at {path}; write one with `saber-sim closed-loop --out DIR`")
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except KeyError as err:
            raise UserError(f"{path} is not a saber-sim alarm rule (no field {err}); calibrate a new one") from None
        except (ValueError, TypeError) as err:
            raise UserError(f"{path} is not a saber-sim alarm rule ({err}); calibrate a new one") from None

    def excess(self, scores: np.ndarray, regimes: np.ndarray | None = None) -> np.ndarray:
        """What each score adds to its vehicle's sum: ``s - k``, or per regime ``(s - k_r) * k / k_r`` (see the
        module docstring); ``regimes`` (indices into :data:`REGIMES`, the shape of ``scores``) needed then."""
        if self.references is None:
            return np.asarray(scores, float) - self.reference
        if regimes is None:
            raise UserError("a rule calibrated per regime needs each step's regime; score with a regime-aware caller")
        k_r = np.array([self.references[name] for name in REGIMES])[np.asarray(regimes, int)]
        return (np.asarray(scores, float) - k_r) * (self.reference / k_r)

    def in_alarm(self, scores: np.ndarray, regimes: np.ndarray | None = None) -> np.ndarray:
        """``(streams, steps)`` whether each vehicle is in alarm, for scores ``(streams, steps)`` (NaN: unscored)."""
        x = self.excess(scores, regimes)
        return alarm_state(cusum(x, 0.0), self.threshold, x, self.spike)[0]

    def count(self, scores: np.ndarray, regimes: np.ndarray | None = None) -> int:
        """Alarms raised over the streams ``scores`` ``(streams, steps)``."""
        x = self.excess(scores, regimes)
        return count_alarms(cusum(x, 0.0), self.threshold, x, self.spike)

    def check_for(self, detector, preset_id: str | None = None) -> None:
        """ValueError unless the rule was calibrated for this detector (and preset, when given)."""
        cal = self.calibration
        if cal.get("fingerprint") != fingerprint(detector):
            raise UserError(
                f"the alarm rule was calibrated for {cal.get('detector')!r} "
                f"(fingerprint {str(cal.get('fingerprint'))[:12]}), not this {detector.name} "
                f"(fingerprint {fingerprint(detector)[:12]}); calibrate one for this detector"
            )
        if preset_id is not None and cal.get("preset") != preset_id:
            raise UserError(
                f"the alarm rule was calibrated on {cal.get('preset')!r} scenes, not {preset_id!r}; "
                "calibrate one on this preset"
            )


def fingerprint(detector) -> str:
    """sha256 of a detector's name, config and fitted state: equal for the same trained model."""
    import pickle

    state = detector.state()
    blob = pickle.dumps(
        (detector.name, json.dumps(detector.config_dict(), sort_keys=True, default=str), _state_bytes(state))
    )
    return hashlib.sha256(blob).hexdigest()


def _state_bytes(obj: Any) -> Any:
    if hasattr(obj, "detach"):  # a tensor, without importing torch here
        return obj.detach().cpu().numpy().tobytes()
    if isinstance(obj, np.ndarray):
        return obj.tobytes()
    if isinstance(obj, Mapping):
        return tuple((k, _state_bytes(obj[k])) for k in sorted(obj))
    if isinstance(obj, (list, tuple)):
        return tuple(_state_bytes(v) for v in obj)
    return repr(obj)


# -- offline: streams of scores -------------------------------------------------------------
def cusum(scores: np.ndarray, reference: float) -> np.ndarray:
    """``S`` of every stream, ``scores`` ``(streams, steps)`` with NaN where unscored (S = 0 there)."""
    out = np.zeros(scores.shape, float)
    s = np.zeros(scores.shape[0], float)
    missing, filled = np.isnan(scores), np.nan_to_num(scores)
    for t in range(scores.shape[1]):
        s = np.where(missing[:, t], 0.0, np.maximum(0.0, s + filled[:, t] - reference))
        out[:, t] = s
    return out


def alarm_state(
    S: np.ndarray, threshold: float, excess: np.ndarray | None = None, spike: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(in_alarm, raised)`` masks ``(streams, steps)``: above the threshold (or from a step whose ``excess`` is
    above ``spike`` until ``S`` returns to 0), and the steps an alarm is raised.

    An alarm is raised on entering the state when ``S`` has been 0 since the previous alarm.
    """
    on = S > threshold
    spiked = np.zeros(S.shape, bool) if spike is None else np.nan_to_num(excess, nan=-np.inf) > spike
    raised = np.zeros_like(on)
    armed = np.ones(S.shape[0], bool)
    latched = np.zeros(S.shape[0], bool)
    for t in range(S.shape[1]):
        latched = spiked[:, t] | (latched & (S[:, t] > 0.0))  # a spike holds the alarm until S returns to 0
        on[:, t] |= latched
        raised[:, t] = on[:, t] & armed
        armed = np.where(raised[:, t], False, armed | (S[:, t] == 0.0))
    return on, raised


def count_alarms(S: np.ndarray, threshold: float, excess: np.ndarray | None = None, spike: float | None = None) -> int:
    """Alarms the streams raise: excursions of ``S`` above 0 whose peak exceeds ``threshold`` (or that hold a step
    whose ``excess`` exceeds ``spike``)."""
    over = excursion_peaks(S) > threshold
    if spike is not None:
        over |= excursion_peaks(S, excess) > spike
    return int(np.sum(over))


def excursion_peaks(S: np.ndarray, values: np.ndarray | None = None) -> np.ndarray:
    """The peak of ``values`` (default ``S``) over every excursion (maximal run of ``S > 0``) of every stream."""
    pos = S > 0
    padded = np.pad(pos, ((0, 0), (1, 1)))
    d = np.diff(padded.astype(np.int8), axis=1)
    starts, ends = np.nonzero(d == 1), np.nonzero(d == -1)
    flat = (S if values is None else values).ravel()
    width = S.shape[1]
    peaks = [flat[r * width + a : r * width + b].max() for r, a, b in zip(starts[0], starts[1], ends[1])]
    return np.asarray(peaks, float)


def needed_hours(rate: float) -> float:
    """[h] of normal driving needed to calibrate ``rate`` alarms per hour."""
    return MIN_EVENTS / rate


def check_rate(rate: float, name: str = "--false-alarms-per-hour") -> float:
    """``rate`` [1/h] as a float, or a UserError naming ``name`` and the valid range."""
    if not (_real(rate) and math.isfinite(rate) and 0.0 < rate <= MAX_RATE):
        raise UserError(f"{name} must be a number in (0, {MAX_RATE:g}], got {rate}")
    return float(rate)


def check_spike_share(share: float, name: str = "--spike-share") -> float:
    """``share`` as a float, or a UserError naming ``name`` unless it lies in [0, 1)."""
    if not (_real(share) and 0.0 <= share < 1.0):
        raise UserError(f"{name} must lie in [0, 1) (0: no spike limit), got {share}; give e.g. 0.25")
    return float(share)


def check_reference_quantile(q: float, name: str = "--reference-quantile") -> float:
    """``q`` as a float, or a UserError naming ``name`` unless it lies in (0, 1)."""
    if not (_real(q) and 0.0 < q < 1.0):
        raise UserError(f"{name} must lie between 0 and 1, got {q}; give e.g. {REFERENCE_QUANTILE:g}")
    return float(q)


def _real(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _count(x: Any) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool) and x >= 0


def _positive(x: Any) -> bool:
    return _real(x) and math.isfinite(x) and x > 0


def _name(x: Any) -> bool:
    return isinstance(x, str) and x != ""


#: calibration field -> (check, what it must be); checked when a rule is read (:meth:`AlarmRule.from_dict`)
CALIBRATION_FIELDS: dict[str, tuple[Any, str]] = {
    "detector": (_name, "a model name"),
    "fingerprint": (lambda x: isinstance(x, str) and re.fullmatch(r"[0-9a-f]{64}", x) is not None, "a sha256 in hex"),
    "preset": (_name, "a preset id"),
    "seed": (_count, "an integer >= 0"),
    "episodes": (_count, "an integer >= 0"),
    "behaviours": (lambda x: isinstance(x, list) and all(map(_name, x)), "a list of behaviour names"),
    "background_vehicles": (_count, "an integer >= 0"),
    "hours": (_positive, "a number of hours > 0"),
    "alarms": (_count, "an integer >= 0"),
    "measured_rate": (lambda x: _real(x) and math.isfinite(x) and x >= 0, "a number >= 0"),
    "reference_quantile": (lambda x: x is None or (_real(x) and 0 < x < 1), "None or a number in (0, 1)"),
    "spike_share": (lambda x: _real(x) and 0 <= x < 1, "a number in [0, 1)"),
}


def calibrate(
    scores: np.ndarray,
    hours: float,
    rate: float,
    reference_quantile: float = REFERENCE_QUANTILE,
    reference: float | None = None,
    calibration: Mapping[str, Any] | None = None,
    regimes: np.ndarray | None = None,
    references: Mapping[str, float] | None = None,
    spike_share: float = 0.0,
) -> AlarmRule:
    """The rule that raises at most ``rate`` alarms per hour on normal ``scores`` ``(streams, steps)``.

    ``hours`` [h] is how much driving the streams cover; ``reference`` overrides the quantile.
    ``calibration`` (what the streams came from) is stored in the rule with the hours and counts.
    ``regimes`` (each step's regime index): calibrate per regime, with the regimes' own
    references (``references`` overrides them, as ``reference`` the overall one). ``spike_share``: the share
    of the budget a spike limit may spend (0: none; the module docstring).
    """
    rate = check_rate(rate)
    spike_share = check_spike_share(spike_share, "spike_share")
    if hours * rate < MIN_EVENTS:
        raise UserError(
            f"{rate:g} false alarms per hour needs at least {needed_hours(rate):.3g} h of normal "
            f"driving to calibrate, got {hours:.3g} h; raise the calibration hours or the rate"
        )
    finite = scores[np.isfinite(scores)]
    if not len(finite):
        raise UserError("no scored steps in the normal driving: episodes shorter than the detector's window?")
    # a reference given: the quantile it came from, if the caller's calibration record names one
    quantile = reference_quantile if reference is None else (calibration or {}).get("reference_quantile")
    if reference is None:
        reference = float(np.quantile(finite, check_reference_quantile(reference_quantile, "reference_quantile")))
    if regimes is not None and references is None:
        references = regime_references(scores, regimes, hours, reference_quantile)
    rule = AlarmRule(float(reference), 0.0, rate, {}, None if references is None else dict(references))
    excess = rule.excess(scores, regimes)
    S = cusum(excess, 0.0)
    peaks, spikes = excursion_peaks(S), excursion_peaks(S, excess)
    allowed = int(math.floor(rate * hours))
    spike = None
    if spike_share > 0:
        spike = _limit(spikes, math.floor(spike_share * allowed))
    by_spike = spikes > spike if spike is not None else np.zeros(len(peaks), bool)
    threshold = _limit(peaks[~by_spike], allowed - int(by_spike.sum()))
    raised = int(np.sum(by_spike | (peaks > threshold)))
    info = {
        **(calibration or {}),
        "hours": float(hours),
        "alarms": raised,
        "measured_rate": raised / hours,
        "reference_quantile": quantile,
        **({"spike_share": float(spike_share)} if spike is not None else {}),
    }
    return AlarmRule(float(reference), threshold, rate, info, rule.references, spike)


def _limit(peaks: np.ndarray, allowed: int) -> float:
    """The lowest limit that at most ``allowed`` of ``peaks`` exceed (0 where there are no more peaks than that)."""
    ranked = np.sort(peaks)[::-1]
    return float(ranked[allowed]) if allowed < len(ranked) else 0.0


def regime_references(scores: np.ndarray, regimes: np.ndarray, hours: float, quantile: float) -> dict[str, float]:
    """Each regime's ``quantile`` of the scores of its steps, or a UserError naming the hours a thin regime needs."""
    out = {}
    for i, name in enumerate(REGIMES):
        mine = scores[(np.asarray(regimes) == i) & np.isfinite(scores)]
        if len(mine) < MIN_REGIME_STEPS:
            needed = hours * MIN_REGIME_STEPS / max(len(mine), 1)
            raise UserError(
                f"the {name!r} regime has {len(mine)} scored steps in {hours:.3g} h of calibration driving, too few "
                f"for its reference ({MIN_REGIME_STEPS} needed): calibrate on at least {needed:.3g} h"
            )
        out[name] = max(float(np.quantile(mine, quantile)), 1e-9)
    return out


# -- online ---------------------------------------------------------------------------------
class AlarmMonitor:
    """The rule applied step by step to ``{vehicle_id: score}`` (the wrapper's ``vehicle_scores``)."""

    def __init__(self, rule: AlarmRule) -> None:
        self.rule = rule
        self.S: dict[int, float] = {}
        self.armed: dict[int, bool] = {}
        self.latched: dict[int, bool] = {}

    def reset(self) -> None:
        self.S, self.armed, self.latched = {}, {}, {}

    def update(
        self, scores: Mapping[int, float], regimes: Mapping[int, int] | None = None
    ) -> tuple[list[int], list[int]]:
        """``(in_alarm, raised)``: sorted ids in alarm after this step, and those whose alarm starts now.

        ``regimes``: each scored vehicle's regime index (a rule calibrated per regime needs them).
        A vehicle without a score this step is forgotten (S = 0 when it is next scored).
        """
        h = self.rule.threshold
        ids = list(scores)
        regs = None if regimes is None else np.array([regimes[v] for v in ids])
        excess = self.rule.excess(np.array([scores[v] for v in ids], float), regs) if ids else []
        spike = self.rule.spike
        S, armed, latched, on, raised = {}, {}, {}, [], []
        for vid, x in zip(ids, excess):
            s = max(0.0, self.S.get(vid, 0.0) + float(x))
            was_armed = self.armed.get(vid, True)
            S[vid] = s
            latched[vid] = (spike is not None and float(x) > spike) or (self.latched.get(vid, False) and s > 0.0)
            if s > h or latched[vid]:
                on.append(vid)
                if was_armed:
                    raised.append(vid)
                armed[vid] = False
            else:
                armed[vid] = was_armed or s == 0.0
        self.S, self.armed, self.latched = S, armed, latched
        return sorted(on), sorted(raised)
