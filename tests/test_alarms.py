"""Alarm rule: CUSUM on synthetic score streams, calibration to a rate, the online monitor, persistence."""

from __future__ import annotations

import json

import numpy as np
import pytest

from saber_sim.models.cvm import CVM
from saber_sim.online.alarms import (
    MIN_EVENTS,
    AlarmMonitor,
    AlarmRule,
    alarm_state,
    calibrate,
    check_rate,
    count_alarms,
    cusum,
    excursion_peaks,
    fingerprint,
)


def test_cusum_accumulates_the_excess_and_resets_where_unscored():
    s = np.array([[0.5, 2.0, 3.0, 0.0, np.nan, 2.0]])
    assert cusum(s, 1.0).tolist() == [[0.0, 1.0, 3.0, 2.0, 0.0, 1.0]]


def test_a_stream_that_never_crosses_raises_no_alarm():
    s = np.full((3, 50), 0.9)
    S = cusum(s, 1.0)
    on, raised = alarm_state(S, 0.5)
    assert not on.any() and not raised.any() and count_alarms(S, 0.5) == 0


def test_one_event_raises_one_alarm_not_one_per_frame():
    s = np.zeros((1, 120))
    s[0, 20:35] = 3.0  # fifteen anomalous steps in a row: S peaks at 30 and is 0 again 30 steps later
    S = cusum(s, 1.0)
    on, raised = alarm_state(S, 4.0)
    assert raised.sum() == 1 and np.argmax(raised[0]) == 22  # S = 2, 4, 6: above 4 at the third step
    assert on[0, 22:35].all() and on.sum() > 1  # the alarm stays on while S is above the threshold
    assert count_alarms(S, 4.0) == 1
    # a second event before S has returned to 0 is the same alarm; one after it is a second alarm
    s[0, 50:55] = 3.0
    assert alarm_state(cusum(s, 1.0), 4.0)[1].sum() == 1
    s[0, 100:105] = 3.0
    assert alarm_state(cusum(s, 1.0), 4.0)[1].sum() == 2


def test_an_alarm_dipping_below_the_threshold_is_not_raised_again_until_s_returns_to_zero():
    S = np.array([[0.0, 5.0, 3.0, 5.0, 1.0, 0.0, 5.0]])
    on, raised = alarm_state(S, 4.0)
    assert on.tolist() == [[False, True, False, True, False, False, True]]
    assert raised.tolist() == [[False, True, False, False, False, False, True]]
    assert count_alarms(S, 4.0) == 2 and excursion_peaks(S).tolist() == [5.0, 5.0]


def test_calibration_reaches_the_asked_rate_on_streams_of_known_rate():
    """Poisson-timed bursts at 6 per hour over 40 hours of 5 Hz steps: a budget of 6 per hour flags the bursts."""
    rng = np.random.default_rng(0)
    steps_per_hour, hours = 3600 * 5, 40.0
    n = int(hours * steps_per_hour)
    s = rng.normal(0.0, 0.1, n)
    bursts = np.sort(rng.choice(np.arange(100, n - 100, 200), size=240, replace=False))  # 6 per hour
    for b in bursts:
        s[b : b + 10] += 2.0
    streams = s.reshape(200, -1)  # 200 streams of 0.2 h each
    rule = calibrate(streams, hours, 6.0, reference_quantile=0.99)
    S = cusum(streams, rule.reference)
    assert count_alarms(S, rule.threshold) <= 6.0 * hours
    assert count_alarms(S, rule.threshold) >= 0.9 * 6.0 * hours  # the budget is used, not wasted
    assert rule.calibration["measured_rate"] == pytest.approx(count_alarms(S, rule.threshold) / hours)
    tight = calibrate(streams, hours, 0.5, reference_quantile=0.99)
    assert tight.threshold > rule.threshold and count_alarms(cusum(streams, tight.reference), tight.threshold) <= 20


def test_calibration_refuses_too_few_hours_and_bad_rates():
    s = np.zeros((1, 100))
    with pytest.raises(ValueError, match=r"needs at least 3 h of normal driving.*got 0.5 h"):
        calibrate(s, 0.5, 1.0)
    assert MIN_EVENTS == 3
    for bad in (0.0, -1.0, float("nan"), float("inf"), 1e9):
        with pytest.raises(ValueError, match="false-alarms-per-hour must be a number in"):
            check_rate(bad)


def test_the_online_monitor_equals_the_offline_rule():
    rng = np.random.default_rng(1)
    scores = rng.gamma(1.0, 1.0, (4, 80))
    scores[1, 30:40] = np.nan  # vehicle 1 leaves and comes back
    rule = AlarmRule(reference=1.5, threshold=2.0, false_alarms_per_hour=1.0)
    on, raised = alarm_state(cusum(scores, rule.reference), rule.threshold)
    _assert_the_monitor_gives(rule, scores, on, raised)


def _assert_the_monitor_gives(rule: AlarmRule, scores: np.ndarray, on: np.ndarray, raised: np.ndarray) -> None:
    """The online monitor, fed ``scores`` step by step, is in alarm and raises alarms exactly where the masks say."""
    monitor = AlarmMonitor(rule)
    for t in range(scores.shape[1]):
        now = {v: scores[v, t] for v in range(len(scores)) if not np.isnan(scores[v, t])}
        alarmed, new = monitor.update(now)
        assert alarmed == [v for v in range(len(scores)) if on[v, t]]
        assert new == [v for v in range(len(scores)) if raised[v, t]]


def test_a_rule_round_trips_and_refuses_another_detector(tmp_path):
    det = CVM()
    rule = AlarmRule(1.0, 2.0, 1.0, {"fingerprint": fingerprint(det), "detector": "cvm", "preset": "maad-v2"})
    path = rule.save(tmp_path / "alarm.json")
    assert AlarmRule.load(path) == rule
    rule.check_for(det, "maad-v2")
    with pytest.raises(ValueError, match="calibrated on 'maad-v2' scenes, not 'tiny-v2'"):
        rule.check_for(det, "tiny-v2")
    other = CVM(window=10)
    with pytest.raises(ValueError, match="calibrate one for this detector"):
        rule.check_for(other)
    for bad in ({"format": "nope"}, [], "rule", {**rule.to_dict(), "calibration": [1]}):
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="is not a saber-sim alarm rule"):
            AlarmRule.load(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError, match="no alarm rule at"):
        AlarmRule.load(tmp_path / "missing.json")


def _spiky_and_drifting(seed: int = 0) -> tuple[np.ndarray, float]:
    """40 h of streams with slow drifts (6 per hour: the CUSUM's tail) and brief spikes (2 per hour)."""
    rng = np.random.default_rng(seed)
    steps_per_hour, hours = 3600 * 5, 40.0
    n = int(hours * steps_per_hour)
    s = rng.normal(0.0, 0.1, n)
    starts = np.sort(rng.choice(np.arange(100, n - 100, 300), size=320, replace=False))
    for i, b in enumerate(starts):
        if i % 4:  # three in four: a drift of 80 steps at +0.5
            s[b : b + 80] += 0.5
        else:  # one in four: a single step at +3
            s[b] += 3.0
    return s.reshape(200, -1), hours


def test_a_spike_limit_catches_a_brief_event_the_cusum_misses_within_the_same_budget():
    streams, hours = _spiky_and_drifting()
    plain = calibrate(streams, hours, 6.0, reference=0.3)
    rule = calibrate(streams, hours, 6.0, reference=0.3, spike_share=0.25)
    assert plain.spike is None and "spike_share" not in plain.calibration and "spike" not in plain.to_dict()
    assert rule.spike is not None and rule.calibration["spike_share"] == 0.25
    allowed = int(6.0 * hours)
    assert rule.count(streams) <= allowed and rule.count(streams) >= 0.9 * allowed  # the budget holds, and is used
    x = streams - rule.reference
    spikes = excursion_peaks(cusum(x, 0.0), x) > rule.spike
    assert spikes.sum() <= 0.25 * allowed  # single steps of normal driving spend at most their share
    assert rule.calibration["measured_rate"] == pytest.approx(rule.count(streams) / hours)
    event = np.zeros((1, 30))
    event[0, 10] = rule.reference + rule.spike + 0.01  # one step above the limit, below either CUSUM threshold
    assert rule.spike + 0.01 < min(plain.threshold, rule.threshold)
    assert rule.in_alarm(event)[0, 10] and not plain.in_alarm(event).any()
    assert rule.count(event) == 1 and alarm_state(cusum(event - rule.reference, 0.0), rule.threshold)[0].sum() == 0
    # the spike holds the alarm until the vehicle's sum returns to 0, so a warned ego is warned for longer
    S = cusum(event - rule.reference, 0.0)[0]
    assert rule.in_alarm(event)[0].tolist() == [t >= 10 and S[t] > 0 for t in range(30)] and S[11] > 0


def test_the_online_monitor_equals_the_offline_rule_with_a_spike_limit():
    rng = np.random.default_rng(2)
    scores = rng.gamma(1.0, 1.0, (4, 80))
    scores[2, 40:45] = np.nan
    scores[3, 50] = 5.0  # a spike: held while S stays above 0
    rule = AlarmRule(reference=1.5, threshold=4.0, false_alarms_per_hour=1.0, spike=2.5)
    on, raised = alarm_state(cusum(scores - 1.5, 0.0), 4.0, scores - 1.5, 2.5)
    assert (on & ~alarm_state(cusum(scores, 1.5), 4.0)[0]).any()  # the limit adds steps in alarm
    _assert_the_monitor_gives(rule, scores, on, raised)
    assert rule.in_alarm(scores).tolist() == on.tolist()


def test_a_spike_limit_round_trips_and_bad_ones_are_refused(tmp_path):
    rule = AlarmRule(1.0, 2.0, 1.0, {"spike_share": 0.25}, spike=3.0)
    assert AlarmRule.load(rule.save(tmp_path / "alarm.json")) == rule
    for bad in (float("nan"), "high", float("inf")):
        with pytest.raises(ValueError, match="spike limit must be a finite number or null"):
            AlarmRule(1.0, 2.0, 1.0, spike=bad)
    for share in (-0.1, 1.0, float("nan"), "a"):
        with pytest.raises(ValueError, match=r"spike_share must lie in \[0, 1\)"):
            calibrate(np.zeros((1, 100_000)), 10.0, 1.0, spike_share=share)
    (tmp_path / "bad.json").write_text(json.dumps({**rule.to_dict(), "calibration": {"spike_share": 2}}))
    with pytest.raises(ValueError, match="calibration field 'spike_share' must be a number in"):
        AlarmRule.load(tmp_path / "bad.json")
