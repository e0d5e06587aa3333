"""``saber-sim stress``: a trained detector on new episodes of a plug-in anomaly type."""

from __future__ import annotations

from pathlib import Path

from saber_sim.cli.closed_loop import BUDGET_FLAGS, add_budget_flags, budget_of
from saber_sim.cli.common import PLUGIN_WARNING, check_needs, seed_of, shared_flags


def add_parser(sub) -> None:
    p = sub.add_parser(
        "stress",
        parents=[shared_flags("seed", "no-progress")],
        help="score a trained run on new episodes of a plug-in anomaly type",
        description="Score a trained run on new episodes of a plug-in anomaly type. " + PLUGIN_WARNING,
    )
    p.add_argument(
        "--checkpoint", required=True, help="run folder or checkpoint.pt (its stored dataset config sets the scenes)"
    )
    p.add_argument(
        "--anomaly",
        required=True,
        metavar="MODULE:CLASS",
        help="behaviour class, e.g. policies.extra_anomalies:SuddenBraking; a module not installed is looked up "
        "in the current folder. " + PLUGIN_WARNING,
    )
    p.add_argument("--episodes", type=int, default=50, help="anomaly episodes (default: 50)")
    p.add_argument(
        "--normal-episodes",
        type=int,
        help="normal episodes (default: the training preset's test-split share, maad-v2: 25 per 55)",
    )
    p.add_argument(
        "--intensity",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="intensity range in [0, 1] (default: the training preset's)",
    )
    p.add_argument("--out", help="folder for metrics.json, metrics.md and scores.parquet")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier stress report in --out")
    p.add_argument(
        "--closed-loop",
        action="store_true",
        help="also run the type closed loop (passive, reactive, oracle egos; --episodes per class) and report it",
    )
    add_budget_flags(p, "with --closed-loop: ")
    p.set_defaults(func=run)


def run(args) -> int:
    from saber_sim.offline.stress import stress_markdown, stress_test

    check_needs(args, "--closed-loop", BUDGET_FLAGS)
    seed = seed_of(args)
    sections, extra_files, extra_entries = {}, None, None
    if args.closed_loop:
        from functools import partial

        from saber_sim.online.closed_loop import check_drives
        from saber_sim.online.closed_loop.report import CLOSED_LOOP_OUTPUT, closed_loop_files, closed_loop_markdown

        budget = budget_of(args)
        rule_keys = ("per_regime", "reference_quantile", "spike_share")
        check_drives(**{k: v for k, v in budget.items() if k not in rule_keys}, episodes_per_class=args.episodes)
        extra_files, extra_entries = closed_loop_files, CLOSED_LOOP_OUTPUT.entries
        sections["closed_loop"] = partial(_closed_loop_section, **budget, progress=not args.no_progress)
    report = stress_test(
        args.checkpoint,
        args.anomaly,
        episodes=args.episodes,
        normal_episodes=args.normal_episodes,
        seed=seed,
        out=args.out,
        intensity=args.intensity,
        progress=not args.no_progress,
        sections=sections,
        overwrite=args.overwrite,
        plugin_folder=Path.cwd(),
        extra_files=extra_files,
        extra_entries=extra_entries,
    )
    print(stress_markdown(report))
    if "closed_loop" in report:
        print(closed_loop_markdown(report["closed_loop"]))
    if args.out:
        print(f"outputs in {args.out}")
    return 0


def _closed_loop_section(run, **options) -> dict:
    """The ``closed_loop`` section of ``stress --closed-loop``: the closed loop of a stress run's plug-in type.

    ``run`` is a :class:`saber_sim.offline.stress.StressRun`: its trained detector, its plug-in as
    the only class (placed by the plug-in's ``ego``), ``test_per_class`` episodes, and its episode
    entropy as the seed; ``options`` go to :func:`saber_sim.online.closed_loop.closed_loop_eval`.
    """
    from saber_sim.online.closed_loop import closed_loop_eval

    return closed_loop_eval(
        run.detector,
        run.preset,
        (run.behaviour.name,),
        episodes_per_class=run.preset.test_per_class,
        seed=run.entropy,
        **options,
    )
