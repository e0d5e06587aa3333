"""The closed loop: egos in the anomaly's way, alarms calibrated per hour, and the collisions a detector avoids.

Episodes. Every closed-loop episode is a scene of the preset with ``background_vehicles``
normal drivers and the agent-controlled ego of :class:`~envs.divided_highway.DividedHighwayEnv`
placed by the behaviour's :class:`~policies.behaviour.EgoPlacement` (its partner slot, or beside,
behind or oncoming at onset: where the anomaly endangers it). Anomaly episodes start their
behaviour at a scheduled onset drawn from :data:`~saber_sim.online.closed_loop.episodes.ONSET`
(after the detector's warm-up), or later where the behaviour waits for its situation
(``Behaviour.ready``, checked live). Normal episodes mirror a class's layout and ego placement,
drawn uniformly from the evaluated classes, without the anomaly: the same vehicle counts and
placements. Episode ``i`` of kind ``k`` (anomaly, normal, calibration) draws everything from
the ``i``-th child of ``SeedSequence([CLOSED_LOOP_STREAM, seed, k])``: three streams apart from
each other and from every dataset's ``SeedSequence(seed)``. Normal episodes are drawn until
their scheduled durations add up to the hours asked for.

Egos. Every ego (:class:`policies.ego.Ego`: the built-in :class:`~policies.ego.ReactiveEgo`, a
plug-in, a learned policy) drives each anomaly episode from the same start three ways
(:mod:`~saber_sim.online.closed_loop.warnings`): **unwarned** (its passive drive), warned by a
detector's **alarms** (scored live, at every budget of the operating curve; late by
``alarm_delays`` seconds, at the budgets of the summary figure), and warned by the ground truth
from onset while the behaviour acts, the **oracle**: the best any detector could do for this ego. Normal and calibration
episodes are driven unwarned by the first ego. Unwarned and oracle drives do not depend on
any detector: they are driven once for every detector of a run, and with ``cache`` once for
every run with the same settings. An alarm-warned drive equals the unwarned one up to the
first step an alarm reaches the ego; the alarm-warned drives of an episode (every detector,
budget and delay) are simulated as one while their ego acts alike (warned alike: about the same
vehicles with the same scores, or about nothing; or, an ego whose ``trial_acts`` allows it, warned
otherwise but acting the same), each detector scoring each step once, with the recorded scores
while that simulation still is the unwarned drive and live after it; each is copied off at the
first step its ego acts otherwise, and a drive no alarm ever reaches is taken as the unwarned drive.

Alarms. The rule (:mod:`saber_sim.online.alarms`) is calibrated on the calibration episodes'
causal per-vehicle scores, per driving regime by default (each regime its own reference), to
each budget of :data:`RATES` that their hours can estimate; its false alarms are then measured
on the normal episodes.

Definitions (dt the policy step [s]):

* **detected**: the acting vehicle is in alarm at a step whose ground-truth label is not
  normal (the ignore band from 0.4 s before onset, or the abnormal stretch); **delay** [s]
  ``max(0, t * dt - onset)`` at the first such step. Over the anomaly episodes whose behaviour
  started, on the first ego's unwarned drives for the operating curve, on a warned ego's own
  drives for its row (where a delayed alarm counts when it reaches the ego).
* **false alarms per hour**: alarms raised (every vehicle's) on normal episodes over their
  driven hours.
* **collision rate**: share of drives in which the ego crashed (the drive ends there).
* **TTC** [s]: :func:`saber_sim.online.safety.time_to_collision`, with any vehicle, in 2-D; per
  drive its minimum over the steps (0 for a collision). ``min_ttc`` is the median of the
  per-drive minima, ``ttc_below_1`` / ``ttc_below_1_5`` the shares of drives whose minimum is
  below 1 s / 1.5 s.
* **avoided share**: ``(unwarned - warned) / (unwarned - oracle)`` of the collision rates: the
  share of the collisions the oracle shows to be avoidable that the detector's alarms avoid;
  None where the oracle avoids none.
* **summary**: the mean avoided share over the budgets from 0.3 to 10 per hour, with a 95 %
  bootstrap interval over the anomaly episodes (the same resample for the three drives of each).
* **delay check**: per ego, the summary with its alarms on time minus the summary with them late,
  for each consecutive pair of ``alarm_delays``, with the 95 % interval of that paired difference
  (:mod:`~saber_sim.online.closed_loop.summary`): a figure that credits timeliness falls with
  every delay, beyond the interval.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import replace
from pathlib import Path

from policies.behaviour import get_behaviour, qualified_name
from policies.ego import Ego, ReactiveEgo
from saber_sim.data.presets import Preset
from saber_sim.models.base import Detector
from saber_sim.online.alarms import MIN_EVENTS, REFERENCE_QUANTILE, AlarmRule, check_rate
from saber_sim.online.closed_loop.cache import (
    check_cache,
    read_records,
    score_cached,
    settings,
    table_files,
    write_records,
)
from saber_sim.online.closed_loop.drive import BACKGROUND_VEHICLES, AlarmDrives, Drive, Setup, run_drives
from saber_sim.online.closed_loop.episodes import ONSET, Episode, plan
from saber_sim.online.closed_loop.measures import calibrate_rules, scores_by_step, warned_at_all
from saber_sim.online.closed_loop.report import build_report
from saber_sim.online.closed_loop.summary import SUMMARY_BUDGETS
from saber_sim.util.atomic import atomic_dir, check_output_dir
from saber_sim.util.errors import UserError
from saber_sim.util.limits import check_plan

RATES = (0.3, 1.0, 3.0, 10.0, 30.0, 100.0)  # [1/h] false-alarm budgets of the operating curve
EPISODES_PER_CLASS = 5  # anomaly episodes per class
FALSE_ALARMS_PER_HOUR = 1.0  # [1/h] the budget of the per-class tables and of alarm.json
CALIBRATION_HOURS = 3.0  # [h] of normal driving the alarms are calibrated on
NORMAL_HOURS = 2.0  # [h] of further normal driving the false alarms are measured on
MAX_ALARM_DELAY = 60.0  # [s] a later warning is no warning
PER_REGIME = True  # alarm rules calibrated per driving regime (False: the baseline CUSUM, one reference)


def closed_loop_eval(
    detector: Detector, preset: Preset, behaviours: Sequence[str], *, alarm: AlarmRule | None = None, **options
) -> dict:
    """Calibrate the alarms, drive every episode with every ego three ways, and return the JSON-ready report.

    ``alarm`` (a rule calibrated before, e.g. loaded from ``alarm.json``) replaces the
    calibration at its own budget, which becomes the report's; the rest of the operating curve
    is calibrated here. ``options``: those of :func:`closed_loop_compare`.
    """
    if alarm is not None:
        alarm.check_for(detector, preset.id)
    return closed_loop_compare([detector], preset, behaviours, alarms=[alarm], **options)[0]


def check_drives(
    false_alarms_per_hour: float,
    calibration_hours: float,
    normal_hours: float,
    episodes_per_class: int,
    calibrating: bool = True,
) -> float:
    """The alarm budget [1/h] as a float, or a clear error for a budget or drive lengths that cannot work.

    ``calibrating``: an alarm rule is to be calibrated, which needs :data:`MIN_EVENTS` false
    alarms' worth of calibration driving. Cheap: run it before any long work.
    """
    rate = check_rate(false_alarms_per_hour)
    for name, value in (("calibration hours", calibration_hours), ("normal hours", normal_hours)):
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"{name} must be a number > 0, got {value}")
    if episodes_per_class < 1:
        raise UserError(f"episodes per class must be >= 1, got {episodes_per_class}")
    check_plan(episodes_per_class, "each anomaly class", "ask for fewer --episodes")
    for flag, hours in (("--calibration-hours", calibration_hours), ("--normal-hours", normal_hours)):
        check_plan(math.ceil(hours * 3600 / ONSET[0]), f"{flag} {hours:g}", f"ask for fewer {flag}")
    if calibrating and calibration_hours * rate < MIN_EVENTS:
        raise UserError(
            f"{rate:g} false alarms per hour needs at least {MIN_EVENTS / rate:.3g} h of calibration "
            f"driving, got {calibration_hours:g} h; raise --calibration-hours or the rate"
        )
    return rate


def delay_steps(delays: Sequence[float], dt: float) -> dict[float, int]:
    """``{delay [s]: steps}`` of the alarm delays, or a one-line error for a delay that is not a number of steps."""
    out = {}
    for d in delays:
        if not (isinstance(d, (int, float)) and math.isfinite(d) and 0 <= d <= MAX_ALARM_DELAY):
            raise UserError(f"--alarm-delay must be a number of seconds in [0, {MAX_ALARM_DELAY:g}], got {d!r}")
        steps = round(d / dt)
        if abs(steps * dt - d) > 1e-6:
            raise UserError(f"--alarm-delay {d:g} s is not a whole number of {dt:g} s policy steps; give one that is")
        out[float(d)] = steps
    if not out:
        raise UserError("give at least one alarm delay (0 for none)")
    return out


def check_egos(egos: Sequence[Ego]) -> list[Ego]:
    """The egos of a run, or a one-line error for one that is not an :class:`~policies.ego.Ego` or a repeated name."""
    out = list(egos)
    for ego in out:
        if not isinstance(ego, Ego):
            raise UserError(f"{ego!r} is not an ego; subclass policies.ego.Ego")
        if not isinstance(ego.name, str) or not ego.name:
            raise UserError(f"{type(ego).__name__} has no name; set name = 'my_ego' on the class")
    names = [ego.name for ego in out]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise UserError(f"egos {twice} are named twice; give each ego of a run its own name")
    if not out:
        raise UserError("give at least one ego")
    return out


def closed_loop_compare(
    detectors: Sequence[Detector],
    preset: Preset,
    behaviours: Sequence[str],
    episodes_per_class: int = EPISODES_PER_CLASS,
    false_alarms_per_hour: float = FALSE_ALARMS_PER_HOUR,
    calibration_hours: float = CALIBRATION_HOURS,
    normal_hours: float = NORMAL_HOURS,
    seed: int = 0,
    background_vehicles: int = BACKGROUND_VEHICLES,
    rates: Sequence[float] = RATES,
    alarms: Sequence[AlarmRule | None] | None = None,
    egos: Sequence[Ego] | None = None,
    alarm_delays: Sequence[float] = (0.0,),
    per_regime: bool = PER_REGIME,
    reference_quantile: float = REFERENCE_QUANTILE,
    spike_share: float = 0.0,
    workers: int = 1,
    progress: bool = False,
    cache: str | os.PathLike | None = None,
    timings: dict[str, float] | None = None,
) -> list[dict]:
    """:func:`closed_loop_eval` of several detectors on the same episodes: one report per detector.

    The unwarned, oracle, normal and calibration drives are shared; each detector gets its own
    calibration, operating curve and alarm-warned drives. ``egos``: default one
    :class:`~policies.ego.ReactiveEgo`. ``cache``: a folder that keeps the shared drives for later
    runs of the same settings (:mod:`saber_sim.online.closed_loop.cache`). ``per_regime``: alarm rules
    calibrated per driving regime (:mod:`saber_sim.online.alarms`; False: the baseline CUSUM), their CUSUM
    reference the ``reference_quantile`` of normal scores, a spike limit spending ``spike_share`` of each budget
    (0: none). ``timings``: gets the wall time [s] of each part of the run (:data:`PARTS`). Definitions in the
    module docstring; each report is built by :func:`saber_sim.online.closed_loop.report.build_report`.
    """
    alarms = list(alarms) if alarms is not None else [None] * len(detectors)
    given = {a.false_alarms_per_hour for a in alarms if a is not None}
    if len(given) > 1:
        raise UserError(f"the alarm rules given were calibrated to different budgets {sorted(given)}; give one budget")
    rate = check_drives(
        given.pop() if given else false_alarms_per_hour,
        calibration_hours,
        normal_hours,
        episodes_per_class,
        calibrating=None in alarms,
    )
    delays = delay_steps(alarm_delays, preset.dt)
    egos = check_egos(egos if egos is not None else [ReactiveEgo()])
    behaviours = [get_behaviour(b).name for b in behaviours]
    setup = Setup(preset, tuple(detectors), background_vehicles)
    rates = sorted({*map(check_rate, rates), rate})
    anomaly = plan(preset, behaviours, episodes_per_class, 0.0, seed, "anomaly")
    sizes = {
        "seed": seed,
        "episodes_per_class": episodes_per_class,
        "calibration_hours": calibration_hours,
        "normal_hours": normal_hours,
    }
    with _timed(timings, "shared"):
        folder = Path(cache) if cache else None
        shared = _shared_drives(setup, egos, behaviours, anomaly, sizes, workers, progress, folder)
    rules_of, wanted = [], []
    for which, alarm in enumerate(alarms):
        with _timed(timings, "calibration"):
            rules = calibrate_rules(
                setup,
                which,
                shared["calibration"],
                rates,
                seed,
                behaviours,
                per_regime,
                reference_quantile,
                spike_share,
            )
        if alarm is not None:
            rules[rate] = alarm
        rules_of.append(rules)
        wanted.append(
            {
                (d, r): (rule, steps)
                for d, steps in delays.items()
                for r, rule in rules.items()
                if rule is not None and (steps == 0 or SUMMARY_BUDGETS[0] <= r <= SUMMARY_BUDGETS[1])
            }
        )
    warned: list[dict] = [{} for _ in detectors]
    for ego in egos:
        with _timed(timings, "alarms"):
            drives = _alarm_drives(setup, ego, anomaly, shared["unwarned"][ego.name], wanted, workers, progress)
        for which, want in enumerate(wanted):
            warned[which][ego.name] = {d: {r: drives[which][d, r] for dd, r in want if dd == d} for d in delays}
    with _timed(timings, "reports"):
        return [
            build_report(
                setup,
                which,
                behaviours,
                {**shared, "alarms": warned[which]},
                rules,
                rate,
                seed,
                episodes_per_class,
            )
            for which, rules in enumerate(rules_of)
        ]


#: the parts of a :func:`closed_loop_compare` run that its ``timings`` time
PARTS = {
    "shared": "the shared drives (driven or read from the cache) and every detector's scores of them",
    "calibration": "every detector's alarm rules, calibrated",
    "alarms": "the alarm-warned drives",
    "reports": "the reports",
}


@contextlib.contextmanager
def _timed(timings: dict[str, float] | None, part: str) -> Iterator[None]:
    """Adds the block's wall time [s] to ``timings[part]`` (None: times nothing)."""
    start = time.perf_counter()
    try:
        yield
    finally:
        if timings is not None:
            timings[part] = timings.get(part, 0.0) + time.perf_counter() - start


def _shared_drives(
    setup: Setup,
    egos: Sequence[Ego],
    behaviours: Sequence[str],
    anomaly: Sequence[Episode],
    sizes: dict,
    workers: int,
    progress: bool,
    cache: Path | None,
) -> dict:
    """The drives no detector changes: calibration and normal (first ego, unwarned), and every ego's unwarned and
    oracle drives of the anomaly episodes; recorded into ``cache``, or read from it when it holds them."""
    wanted = settings(
        preset=setup.preset.to_dict(),
        behaviours=list(behaviours),
        background_vehicles=setup.background_vehicles,
        egos=[{"name": e.name, "class": qualified_name(type(e)), "config": e.config()} for e in egos],
        **sizes,
    )
    if cache is not None and check_cache(cache, wanted):
        groups = read_records(cache)
        return _grouped(
            {
                name: score_cached(setup, drives, table_files(cache, name), workers, progress)
                if not name.startswith("oracle.")
                else drives
                for name, drives in groups.items()
            },
            egos,
        )
    if cache is None:
        return _grouped(_drive_groups(setup, egos, behaviours, anomaly, sizes, workers, progress, None), egos)
    with atomic_dir(check_output_dir(cache, False, lambda _: False, "drive cache", "--cache"), "--cache") as folder:
        groups = _drive_groups(setup, egos, behaviours, anomaly, sizes, workers, progress, folder)
        write_records(folder, wanted, groups)
    return _grouped(groups, egos)


def _drive_groups(setup, egos, behaviours, anomaly, sizes, workers, progress, folder) -> dict[str, list[Drive]]:
    preset, seed = setup.preset, sizes["seed"]

    def run(ego, mode: str, name: str, episodes) -> list[Drive]:
        store = (folder, name) if folder is not None and mode == "unwarned" else None
        return run_drives(setup, ego, mode, episodes, workers=workers, progress=progress, store=store)

    groups = {
        kind: run(egos[0], "unwarned", kind, plan(preset, behaviours, 0, sizes[f"{kind}_hours"], seed, kind))
        for kind in ("calibration", "normal")
    }
    for e in egos:
        groups[f"unwarned.{e.name}"] = run(e, "unwarned", f"unwarned.{e.name}", anomaly)
        groups[f"oracle.{e.name}"] = run(e, "oracle", f"oracle.{e.name}", anomaly)
    return groups


def _grouped(groups: dict[str, list[Drive]], egos: Sequence[Ego]) -> dict:
    """The drive groups as the report takes them."""
    return {
        "calibration": groups["calibration"],
        "normal": groups["normal"],
        "unwarned": {e.name: groups[f"unwarned.{e.name}"] for e in egos},
        "oracle": {e.name: groups[f"oracle.{e.name}"] for e in egos},
    }


def _alarm_drives(
    setup: Setup,
    ego: Ego,
    anomaly: Sequence[Episode],
    unwarned: Sequence[Drive],
    wanted: Sequence[Mapping[tuple[float, float], tuple[AlarmRule, int]]],
    workers: int,
    progress: bool,
) -> list[dict[tuple[float, float], list[Drive]]]:
    """Per detector, ``ego``'s drives warned by its alarms, per ``(delay [s], budget)`` of ``wanted[which]`` (its
    rule and the delay in steps): simulated where an alarm reaches the ego (the drives of an episode, of every
    detector, as one while their ego acts alike), the unwarned drive elsewhere (see the module docstring)."""
    jobs: list[list[tuple[int, tuple[float, float]]]] = [[] for _ in unwarned]  # per episode: (detector, key)
    for which, want in enumerate(wanted):
        keys, rules = list(want), list(want.values())
        for i, drv in enumerate(unwarned):
            jobs[i] += [(which, k) for k, hit in zip(keys, warned_at_all(drv, which, rules)) if hit]
    todo = [i for i, job in enumerate(jobs) if job]
    tasks = [
        AlarmDrives(
            tuple((w, *wanted[w][k]) for w, k in jobs[i]),
            {w: scores_by_step(unwarned[i], w) for w in sorted({w for w, _ in jobs[i]})},
        )
        for i in todo
    ]
    simulated = run_drives(setup, ego, "alarms", [anomaly[i] for i in todo], tasks, workers, progress)
    out = [{key: [_unscored(d) for d in unwarned] for key in want} for want in wanted]
    for i, drives in zip(todo, simulated):
        for (which, key), drv in zip(jobs[i], drives):
            out[which][key][i] = drv
    return out


def _unscored(drv: Drive) -> Drive:
    return replace(drv, scores=(), table=None, ego_id=None)
