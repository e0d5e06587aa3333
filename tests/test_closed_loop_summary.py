"""The closed loop's summary figure and its paired comparisons: on crafted episodes, and read back from a run."""

from __future__ import annotations

import numpy as np
import pytest

from saber_sim.online.closed_loop import summary
from saber_sim.util.errors import UserError


def _report(unwarned, oracle, warned_by_delay, model="m", seeds=None, budgets=(1.0, 3.0)) -> dict:
    """A report's rows for one ego: per episode its unwarned, oracle and, per delay and budget, warned collision."""
    rows = []
    for i, env_seed in enumerate(seeds if seeds is not None else range(len(unwarned))):
        base = {"ego": "reactive", "behaviour": "wrong_way", "env_seed": env_seed}
        rows += [{**base, "warning": "unwarned", "crashed": bool(unwarned[i])}]
        rows += [{**base, "warning": "oracle", "crashed": bool(oracle[i])}]
        rows += [
            {**base, "warning": "alarms", "alarm_delay_s": d, "false_alarms_per_hour": r, "crashed": bool(w[i])}
            for d, w in warned_by_delay.items()
            for r in budgets
        ]
    return {
        "model": model,
        "seed": 0,
        "egos": ["reactive"],
        "alarm_delays_s": list(warned_by_delay),
        "summary_budgets": list(budgets),
        "episodes": rows,
    }


N = 40
ALL = np.ones(N, bool)
NONE = np.zeros(N, bool)
ON_TIME = np.arange(N) < 16  # collides in 16 of 40: avoids 60 %
LATE = np.arange(N) < 22  # in the same 16 and 6 more: avoids 45 %


def test_the_paired_difference_tells_apart_what_the_figures_own_intervals_cannot():
    report = _report(ALL, NONE, {0.0: ON_TIME, 1.0: LATE})
    samples = summary.resampled([summary.crashes(report, "reactive", d) for d in (0.0, 1.0)], seed=0)
    on_time, late = summary.figure(samples[:, 0]), summary.figure(samples[:, 1])
    assert on_time["avoided_share"] == pytest.approx(0.60) and late["avoided_share"] == pytest.approx(0.45)
    assert on_time["ci95"][0] < late["ci95"][1]  # the figures' own intervals overlap
    (check,) = summary.delay_check(report, "reactive")
    assert (check["earlier_s"], check["later_s"]) == (0.0, 1.0)
    assert check["difference"] == pytest.approx(0.15)
    assert check["apart"] and 0 < check["ci95"][0] < 0.15 < check["ci95"][1]
    assert summary.episodes_to_separate(check) == 1.0


def test_equal_figures_are_not_apart_and_no_episodes_would_tell_them_apart():
    (check,) = summary.delay_check(_report(ALL, NONE, {0.0: ON_TIME, 2.0: ON_TIME}), "reactive")
    assert check["difference"] == 0 and check["ci95"] == [0.0, 0.0] and not check["apart"]
    assert summary.episodes_to_separate(check) is None


def test_the_episodes_needed_shrink_the_paired_interval_into_the_difference():
    # half-width 0.2 over a difference of 0.1: the interval must shrink 2x, which takes 4x the episodes
    assert summary.episodes_to_separate({"difference": 0.1, "ci95": [-0.1, 0.3], "apart": False}) == 4.0
    assert summary.episodes_to_separate({"difference": -0.1, "ci95": [-0.3, 0.1], "apart": False}) == 4.0
    assert summary.episodes_to_separate({"difference": None, "ci95": None, "apart": False}) is None
    assert summary.episodes_to_separate({"difference": 2e-17, "ci95": [-0.1, 0.1], "apart": False}) is None


def test_no_avoidable_collision_gives_no_figure():
    (check,) = summary.delay_check(_report(NONE, NONE, {0.0: NONE, 1.0: NONE}), "reactive")
    assert check["difference"] is None and check["ci95"] is None and not check["apart"]


def test_detectors_are_compared_on_the_same_episodes_only():
    a = _report(ALL, NONE, {0.0: ON_TIME}, model="a")
    b = _report(ALL, NONE, {0.0: LATE}, model="b")
    (pair,) = summary.compare([a, b])
    assert (pair["first"], pair["second"]) == ("a", "b") and pair["difference"] == pytest.approx(0.15)
    other = _report(ALL, NONE, {0.0: LATE}, model="c", seeds=range(100, 100 + N))
    with pytest.raises(UserError, match="different anomaly episodes: compare runs of one closed-loop comparison"):
        summary.compare([a, other])
