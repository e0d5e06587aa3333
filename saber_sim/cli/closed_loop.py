"""``saber-sim closed-loop``: egos in the anomaly's way, alarms calibrated per hour, collisions avoided."""

from __future__ import annotations

from pathlib import Path

from saber_sim.cli.common import list_item, positive_int, seed_of, shared_flags, worker_count
from saber_sim.util.errors import UserError

#: the flags of :func:`add_budget_flags`
BUDGET_FLAGS = (
    "--false-alarms-per-hour",
    "--calibration-hours",
    "--normal-hours",
    "--one-reference",
    "--reference-quantile",
    "--spike-share",
)

PLAIN_EGOS = ("reactive", "passive")  # the built-in egos, by name; any other --ego is a plug-in spec


def add_budget_flags(p, when: str = "") -> None:
    """--false-alarms-per-hour, --calibration-hours and --normal-hours, their defaults the library's.

    ``when``: the help's prefix where the flags act only with another one (``"with --closed-loop: "``).
    Each defaults to None (not given), so that a flag given where it cannot act is an error;
    :func:`budget_of` fills in the library's defaults.
    """
    from saber_sim.online.alarms import REFERENCE_QUANTILE
    from saber_sim.online.closed_loop import CALIBRATION_HOURS, FALSE_ALARMS_PER_HOUR, NORMAL_HOURS

    p.add_argument(
        "--false-alarms-per-hour",
        type=float,
        help=f"{when}the budget of the per-class tables and of alarm.json [1/h of normal driving] "
        f"(default: {FALSE_ALARMS_PER_HOUR:g})",
    )
    p.add_argument(
        "--calibration-hours",
        type=float,
        help=f"{when}[h] normal driving the alarms are calibrated on (default: {CALIBRATION_HOURS:g}; a rate R "
        "needs 3/R h)",
    )
    p.add_argument(
        "--normal-hours",
        type=float,
        help=f"{when}[h] further normal driving the false alarms are measured on (default: {NORMAL_HOURS:g})",
    )
    p.add_argument(
        "--one-reference",
        action="store_const",
        const=True,
        help=f"{when}the baseline alarm rule: one CUSUM reference for every step (default: one per driving regime, "
        "lane keeping, lateral motion and slow, under one threshold)",
    )
    p.add_argument(
        "--reference-quantile",
        type=float,
        help=f"{when}the quantile of normal scores each CUSUM step subtracts (default: {REFERENCE_QUANTILE:g})",
    )
    p.add_argument(
        "--spike-share",
        type=float,
        help=f"{when}the share of each budget a spike limit may spend: a vehicle is also in alarm from a step whose "
        "own excess is above it until its sum returns to 0 (default: 0, none)",
    )


def budget_of(args, alarm=None) -> dict[str, float | bool]:
    """The budget flags' values (keywords of ``closed_loop_eval``), the library's defaults where not given; the
    alarm budget of an ``alarm`` rule given instead of calibrated, which the egos are run at."""
    from saber_sim.online.alarms import REFERENCE_QUANTILE, check_reference_quantile, check_spike_share
    from saber_sim.online.closed_loop import CALIBRATION_HOURS, FALSE_ALARMS_PER_HOUR, NORMAL_HOURS, PER_REGIME

    rate = args.false_alarms_per_hour if alarm is None else alarm.false_alarms_per_hour
    given = (rate, args.calibration_hours, args.normal_hours)
    defaults = (FALSE_ALARMS_PER_HOUR, CALIBRATION_HOURS, NORMAL_HOURS)
    keys = ("false_alarms_per_hour", "calibration_hours", "normal_hours")
    out = {key: default if value is None else value for key, value, default in zip(keys, given, defaults)}
    q = REFERENCE_QUANTILE if args.reference_quantile is None else check_reference_quantile(args.reference_quantile)
    share = 0.0 if args.spike_share is None else check_spike_share(args.spike_share)
    rule = {"per_regime": False if args.one_reference else PER_REGIME, "reference_quantile": q, "spike_share": share}
    return {**out, **rule}


def add_parser(sub) -> None:
    from saber_sim.online.closed_loop import BACKGROUND_VEHICLES, EPISODES_PER_CLASS, RATES

    p = sub.add_parser(
        "closed-loop",
        parents=[shared_flags("seed", "no-progress")],
        help="egos in the anomaly's way, unwarned, warned by alarms calibrated per hour, and by an oracle",
    )
    p.add_argument(
        "--checkpoint",
        nargs="+",
        default=[],
        help="run folders or checkpoint.pt files, compared on the same episodes (their stored dataset config sets "
        "the scenes; one preset for all)",
    )
    p.add_argument("--model", nargs="+", choices=("cvm",), default=[], help="untrained baselines, beside the runs")
    p.add_argument(
        "--preset", help="with --model alone: preset id or name (default: maad); a checkpoint brings its own"
    )
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=EPISODES_PER_CLASS,
        help=f"anomaly episodes per class (default: {EPISODES_PER_CLASS})",
    )
    add_budget_flags(p)
    p.add_argument(
        "--rates",
        type=float,
        nargs="+",
        default=list(RATES),
        metavar="R",
        help=f"operating-curve budgets [1/h] (default: {' '.join(f'{r:g}' for r in RATES)})",
    )
    p.add_argument(
        "--alarm-delay",
        type=float,
        nargs="+",
        default=[0.0],
        metavar="S",
        help="[s] the warned egos get the alarms this late; several values: one set of warned drives each (default: 0)",
    )
    p.add_argument(
        "--ego",
        nargs="+",
        type=list_item,
        default=["reactive"],
        metavar="EGO",
        help=f"egos to drive: {' or '.join(PLAIN_EGOS)}, or a plug-in module:Class (a policies.ego.Ego subclass; "
        "a module not installed is looked up in the current folder) (default: reactive)",
    )
    p.add_argument("--alarm", help="an alarm.json calibrated before for this detector and preset (one detector only)")
    p.add_argument("--behaviours", nargs="+", type=list_item, help="anomaly classes (default: the preset's)")
    p.add_argument(
        "--background-vehicles",
        type=int,
        default=BACKGROUND_VEHICLES,
        help=f"normal drivers besides the scene's (default: {BACKGROUND_VEHICLES})",
    )
    p.add_argument(
        "--cache",
        help="folder that keeps the drives no detector changes (unwarned, oracle, normal, calibration): recorded "
        "there on the first run, scored from there by later runs of the same settings",
    )
    p.add_argument("--workers", type=worker_count, default=1, help="parallel processes (results identical to 1)")
    p.add_argument("--out", help="folder for closed_loop.json, closed_loop.md, alarm rules and plots")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it is a closed-loop output")
    p.set_defaults(func=run)


def load_egos(specs: list[str]) -> list:
    """The egos named on the command line: built-in names or plug-in specs."""
    from policies.ego import Ego, PassiveEgo, ReactiveEgo
    from saber_sim.util.errors import user_errors
    from saber_sim.util.plugins import load_class

    built_in = {"reactive": ReactiveEgo, "passive": PassiveEgo}
    egos = []
    for spec in specs:
        cls = built_in.get(spec) or load_class(spec, Ego, Path.cwd())
        with user_errors(f"{spec}: "):
            egos.append(cls())
    return egos


def run(args) -> int:
    from saber_sim.online.alarms import AlarmRule
    from saber_sim.online.closed_loop import closed_loop_compare
    from saber_sim.online.closed_loop.report import check_out, closed_loop_markdown, write_outputs
    from saber_sim.runs import detectors_and_preset

    seed = seed_of(args)
    alarm = AlarmRule.load(args.alarm) if args.alarm else None
    if alarm is not None and args.false_alarms_per_hour not in (None, alarm.false_alarms_per_hour):
        raise UserError(
            f"--false-alarms-per-hour {args.false_alarms_per_hour:g} contradicts --alarm {args.alarm}, calibrated to "
            f"{alarm.false_alarms_per_hour:g} per hour, which the egos are run at; drop --false-alarms-per-hour "
            "(the operating curve's budgets are --rates)"
        )
    detectors, preset = detectors_and_preset(args.checkpoint, args.model, args.preset)
    if alarm is not None and len(detectors) > 1:
        raise UserError("--alarm is one detector's rule; compare several detectors without it")
    egos = load_egos(args.ego)
    own_alarm = args.out and args.alarm and Path(args.alarm).resolve() == (Path(args.out) / "alarm.json").resolve()
    inputs = [*args.checkpoint, *([args.alarm] if args.alarm and not own_alarm else [])]  # own: rewritten as is
    if args.out:
        check_out(args.out, args.overwrite, inputs)  # before the long run
    if alarm is not None:
        alarm.check_for(detectors[0], preset.id)
    reports = closed_loop_compare(
        detectors,
        preset,
        args.behaviours or preset.behaviours,
        episodes_per_class=args.episodes,
        **budget_of(args, alarm),
        seed=seed,
        background_vehicles=args.background_vehicles,
        rates=args.rates,
        alarms=[alarm] if alarm is not None else None,
        egos=egos,
        alarm_delays=args.alarm_delay,
        workers=args.workers,
        progress=not args.no_progress,
        cache=args.cache,
    )
    if args.out:  # written before anything is printed: a closed stdout loses nothing
        write_outputs(reports, args.out, overwrite=args.overwrite, inputs=inputs)
    print("\n".join(closed_loop_markdown(r) for r in reports))
    if args.out:
        print(f"outputs in {args.out}")
    return 0
