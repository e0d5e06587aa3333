"""The closed loop's summary figure and its paired comparisons.

The summary figure of a warned ego is its avoided share, (unwarned - warned) / (unwarned - oracle)
collisions over the anomaly episodes, averaged over the alarm budgets :data:`SUMMARY_BUDGETS`, with a
95 % bootstrap interval over the anomaly episodes. Two figures measured on the same episodes (one
detector with its alarms on time and late, or two detectors) are compared on the same resamples of
those episodes: the interval of their difference leaves out the spread that the choice of episodes
adds to both figures alike, which is most of either figure's own interval.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from saber_sim.util.errors import UserError

SUMMARY_BUDGETS = (0.3, 10.0)  #: [1/h] the budgets whose avoided shares the summary figure averages
BOOTSTRAP = 1000  #: resamples of the anomaly episodes for the 95 % intervals
ROUNDING = 1e-9  #: a difference of shares below this is summation rounding, not a difference


@dataclass(frozen=True)
class Crashes:
    """Collisions (0 or 1) of one ego per anomaly episode: unwarned, oracle-warned and alarm-warned per budget."""

    unwarned: np.ndarray  #: (episodes,)
    oracle: np.ndarray  #: (episodes,)
    warned: np.ndarray  #: (budgets, episodes)
    episodes: tuple  #: (behaviour, env_seed) per episode: which episodes these are


def crashes(report: Mapping, ego: str, delay: float) -> Crashes:
    """The collisions behind ``report``'s summary figure of ``ego`` with alarms ``delay`` s late, from its
    ``episodes`` rows (so a saved ``closed_loop.json`` gives the same figures as the run that wrote it)."""
    rows = [e for e in report["episodes"] if e["ego"] == ego]

    def crashed(warning: str, budget: float | None = None) -> np.ndarray:
        pick = [
            e
            for e in rows
            if e["warning"] == warning
            and (budget is None or (e["alarm_delay_s"] == delay and e["false_alarms_per_hour"] == budget))
        ]
        return np.array([e["crashed"] for e in pick], float)

    budgets = report["summary_budgets"]
    unwarned = crashed("unwarned")
    warned = np.array([crashed("alarms", r) for r in budgets], float).reshape(len(budgets), len(unwarned))
    episodes = tuple((e["behaviour"], e["env_seed"]) for e in rows if e["warning"] == "unwarned")
    return Crashes(unwarned, crashed("oracle"), warned, episodes)


def resampled(sets: Sequence[Crashes], seed: int) -> np.ndarray:
    """The summary figure of each set, shape ``(1 + BOOTSTRAP, len(sets))``: on the episodes as driven (row 0),
    then on :data:`BOOTSTRAP` resamples of them drawn once for every set; NaN where the oracle avoids nothing."""
    n = len(sets[0].unwarned)
    if any(s.episodes != sets[0].episodes for s in sets):
        raise UserError(
            "the figures compared come from different anomaly episodes: compare runs of one closed-loop comparison "
            "(the same preset, seed and episodes per class)"
        )
    if n == 0:
        return np.full((1 + BOOTSTRAP, len(sets)), np.nan)
    rng = np.random.default_rng([seed, BOOTSTRAP])
    picks = [np.arange(n)] + [rng.integers(n, size=n) for _ in range(BOOTSTRAP)]
    return np.array([[_mean_avoided(s, idx) for s in sets] for idx in picks], float)


def _mean_avoided(s: Crashes, idx: np.ndarray) -> float:
    p, o = s.unwarned[idx].mean(), s.oracle[idx].mean()
    if not len(s.warned) or p - o <= 0:
        return np.nan
    return float(np.mean((p - s.warned[:, idx].mean(axis=1)) / (p - o)))


def figure(samples: np.ndarray) -> dict:
    """``{"avoided_share", "ci95"}`` of one column of :func:`resampled`."""
    return {"avoided_share": _finite(samples[0]), "ci95": _interval(samples[1:])}


def difference(first: np.ndarray, second: np.ndarray) -> dict:
    """The paired difference of two columns of :func:`resampled`: ``{"difference", "ci95", "apart"}``, apart when
    the 95 % interval of the difference leaves out zero."""
    ci = _interval(first[1:] - second[1:])
    return {
        "difference": _finite(first[0] - second[0]),
        "ci95": ci,
        "apart": ci is not None and (ci[0] > 0 or ci[1] < 0),
    }


def episodes_to_separate(diff: Mapping) -> float | None:
    """How many times the episodes would tell two figures apart by their paired :func:`difference`: 1 where
    they are apart now, else the factor that shrinks its interval (as 1 / sqrt(episodes)) until its
    half-width fits in the difference; None where the difference is missing or zero (to rounding: two figures
    that differ in no episode)."""
    d, ci = diff["difference"], diff["ci95"]
    if d is None or ci is None or abs(d) < ROUNDING:
        return None
    if diff["apart"]:
        return 1.0
    return ((ci[1] - ci[0]) / 2 / abs(d)) ** 2


def by_delay(report: Mapping, ego: str) -> np.ndarray:
    """:func:`resampled` of ``ego``'s summary figure at each of ``report``'s alarm delays, in their order."""
    return resampled([crashes(report, ego, d) for d in report["alarm_delays_s"]], report["seed"])


def delay_check(report: Mapping, ego: str, samples: np.ndarray | None = None) -> list[dict]:
    """Each consecutive pair of alarm delays of ``ego`` in ``report``: the paired :func:`difference` of their
    summary figures (earlier minus later; a valid figure gives an interval above zero). ``samples``:
    :func:`by_delay`'s, where already drawn."""
    delays = report["alarm_delays_s"]
    samples = by_delay(report, ego) if samples is None else samples
    return [
        {"earlier_s": delays[i], "later_s": delays[i + 1], **difference(samples[:, i], samples[:, i + 1])}
        for i in range(len(delays) - 1)
    ]


def compare(reports: Sequence[Mapping], delay: float = 0.0) -> list[dict]:
    """Every pair of reports of one comparison (the same anomaly episodes), by the paired :func:`difference` of
    their first egos' summary figures with alarms ``delay`` s late, first minus second, in the given order."""
    samples = resampled([crashes(r, r["egos"][0], delay) for r in reports], reports[0]["seed"])
    return [
        {"first": reports[i]["model"], "second": reports[j]["model"], **difference(samples[:, i], samples[:, j])}
        for i in range(len(reports))
        for j in range(i + 1, len(reports))
    ]


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _interval(samples: np.ndarray) -> list[float] | None:
    finite = samples[np.isfinite(samples)]
    return [float(np.quantile(finite, 0.025)), float(np.quantile(finite, 0.975))] if len(finite) else None
