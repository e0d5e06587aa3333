"""The ``saber-sim`` command line: argument parsing only, calling the library."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path


def _add_generate(sub) -> None:
    p = sub.add_parser("generate", help="generate a labelled dataset (parquet + meta.json)")
    p.add_argument("--preset", default="maad", help="preset id or name (default: maad, the latest maad-vN)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder (refused if it exists, unless --overwrite)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (output identical to 1)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--train-episodes", type=int)
    p.add_argument("--val-episodes", type=int)
    p.add_argument("--test-normal-episodes", type=int)
    p.add_argument("--test-per-class", type=int)
    p.add_argument("--behaviours", help="comma-separated anomaly classes for the test split")
    p.add_argument("--intensity", type=float, nargs=2, metavar=("LOW", "HIGH"), help="intensity range in [0, 1]")
    p.add_argument("--background-vehicles", type=int)
    p.add_argument("--lane-width", type=float, help="[m]")
    p.add_argument("--road-length", type=float, help="[m]")
    p.add_argument("--maad-export", action="store_true", help="also write MAAD's text format under OUT/maad/")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_generate)


def cmd_generate(args) -> int:
    from saber_sim.data.generator import generate
    from saber_sim.data.presets import customise, get_preset

    preset = get_preset(args.preset)
    road = preset.road
    if args.lane_width is not None or args.road_length is not None:
        from envs.road import RoadGeometry

        changes = {"lane_width": args.lane_width, "length": args.road_length}
        road = RoadGeometry(**{**asdict(road), **{k: v for k, v in changes.items() if v is not None}})
    preset = customise(
        preset,
        train_episodes=args.train_episodes,
        val_episodes=args.val_episodes,
        test_normal_episodes=args.test_normal_episodes,
        test_per_class=args.test_per_class,
        behaviours=tuple(b.strip() for b in args.behaviours.split(",")) if args.behaviours else None,
        intensity=tuple(args.intensity) if args.intensity else None,
        background_vehicles=args.background_vehicles,
        road=road if road is not preset.road else None,
    ).validate()
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    meta = generate(
        preset, args.seed, args.out, workers=args.workers, overwrite=args.overwrite, progress=not args.no_progress
    )
    if args.maad_export:
        from saber_sim.data.io import read_dataset
        from saber_sim.data.maad import export_maad

        export_maad(read_dataset(args.out), Path(args.out) / "maad", overwrite=True)
    print(json.dumps({"out": str(args.out), "preset": meta["preset"], "counts": meta["counts"]}, indent=2))
    return 0


def _add_render(sub) -> None:
    p = sub.add_parser("render", help="draw one episode (PNG or GIF), vehicles coloured by label")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--episode", type=int, help="episode id (default: the split's first anomaly episode)")
    p.add_argument("--out", required=True, help="output .png or .gif")
    p.set_defaults(func=cmd_render)


def cmd_render(args) -> int:
    from saber_sim.data.io import dataset_geometry, read_dataset
    from saber_sim.render import render_episode

    tables = read_dataset(args.data, splits=(args.split,))
    df = tables[args.split]
    episode = args.episode
    if episode is None:
        acting = df[df["behavior"] != "normal"]
        episode = int((acting if len(acting) else df)["episode_id"].iloc[0])
    path = render_episode(df, episode, dataset_geometry(args.data), args.out)
    print(path)
    return 0


def _add_training_options(p) -> None:
    p.add_argument(
        "--recipe",
        choices=("fast", "paper"),
        help="training recipe: fast, or paper (Appendix A's, to reproduce it); default: the model's, fast if any",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: the small models gain little from more, and lose much when "
        "other processes share the cores)",
    )


def _set_threads(threads: int) -> None:
    import torch

    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train a detector on a dataset's normal split")
    p.add_argument("--model", required=True, help="detector name (see --help of evaluate for the list)")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="run folder (gets checkpoint.pt)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, help="maximum epochs (default: the model's; early stopping on val)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    _add_training_options(p)
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train)


def cmd_train(args) -> int:
    from saber_sim.training import train_run

    _set_threads(args.threads)

    path = train_run(
        args.model,
        args.data,
        args.out,
        seed=args.seed,
        epochs=args.epochs,
        device=args.device,
        resume=args.resume,
        progress=not args.no_progress,
        recipe=args.recipe,
    )
    print(path)
    return 0


def _add_evaluate(sub) -> None:
    from saber_sim.models import available

    p = sub.add_parser("evaluate", help="score runs on the test split; write the paper's tables, scores and plots")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--runs", nargs="*", default=[], help="run folders or checkpoints to evaluate")
    p.add_argument(
        "--scores", nargs="*", default=[], help="outside frame scores (parquet/csv: episode_id, t, model, seed, score)"
    )
    p.add_argument("--models", help=f"train these first (comma-separated; from {', '.join(available())})")
    p.add_argument("--seeds", type=int, default=1, help="with --models: train seeds 0..K-1 of each model")
    p.add_argument("--epochs", type=int, help="with --models: maximum epochs")
    _add_training_options(p)
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--episodes", type=int, nargs="*", help="test episodes to plot (default: normal, off-road, wrong-way)"
    )
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_evaluate)


def cmd_evaluate(args) -> int:
    from saber_sim.evaluation import evaluate
    from saber_sim.metrics import to_markdown
    from saber_sim.paper import headline, table1_with_paper, table3_with_paper
    from saber_sim.training import train_run

    _set_threads(args.threads)
    runs = list(args.runs)
    if args.models:
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1, got {args.seeds}")
        for model in [m.strip() for m in args.models.split(",") if m.strip()]:
            for seed in range(args.seeds):
                run = Path(args.out) / "runs" / f"{model}-seed{seed}"
                train_run(
                    model,
                    args.data,
                    run,
                    seed=seed,
                    epochs=args.epochs,
                    device=args.device,
                    resume=(run / "checkpoint.pt").exists(),
                    progress=not args.no_progress,
                    recipe=args.recipe,
                )
                runs.append(run)
    result = evaluate(
        args.data, runs, args.out, extra_scores=args.scores, episodes=args.episodes, plots=not args.no_plots
    )
    print(
        f"dataset {result['report']['dataset']['preset']} (content {result['report']['dataset']['content_hash'][:12]})"
    )
    print(
        "\nTable 1 (percent, mean ± std over seeds; the paper's figures on MAAD below each model)\n"
        + to_markdown(table1_with_paper(result["table1"]))
    )
    print("Table 3: AUROC per anomaly class (paper: on MAAD)\n" + to_markdown(table3_with_paper(result["table3"])))
    summary = headline(result["table1"], result["table3"])
    if summary:
        print(summary + "\n")
    print(f"outputs in {args.out}")
    return 0


def _add_stress(sub) -> None:
    p = sub.add_parser("stress", help="score a trained run on new episodes of a plug-in anomaly type")
    p.add_argument(
        "--checkpoint", required=True, help="run folder or checkpoint.pt (its stored dataset config sets the scenes)"
    )
    p.add_argument(
        "--anomaly",
        required=True,
        metavar="MODULE:CLASS",
        help="behaviour class, e.g. policies.extra_anomalies:SuddenBraking (the current folder is searched)",
    )
    p.add_argument("--episodes", type=int, default=50, help="anomaly episodes (default: 50)")
    p.add_argument(
        "--normal-episodes",
        type=int,
        help="normal episodes (default: the training preset's test-split share, maad-v2: 25 per 55)",
    )
    p.add_argument("--seed", type=int, default=0, help="episode seed (streams apart from any dataset's)")
    p.add_argument(
        "--intensity",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="intensity range in [0, 1] (default: the training preset's)",
    )
    p.add_argument("--out", help="folder for metrics.json, metrics.md and scores.parquet")
    p.add_argument(
        "--closed-loop",
        action="store_true",
        help="also run every stress episode closed loop (reactive vs passive ego) and report it",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_stress)


def cmd_stress(args) -> int:
    from saber_sim.stress import stress_markdown, stress_test

    if str(Path.cwd()) not in sys.path:  # plug-in modules in the current folder, as with `python -m`
        sys.path.insert(0, str(Path.cwd()))
    if args.closed_loop:
        from saber_sim.closed_loop import register_stress_section

        register_stress_section()
    report = stress_test(
        args.checkpoint,
        args.anomaly,
        episodes=args.episodes,
        normal_episodes=args.normal_episodes,
        seed=args.seed,
        out=args.out,
        intensity=args.intensity,
        progress=not args.no_progress,
    )
    print(stress_markdown(report))
    if "closed_loop" in report:
        from saber_sim.atomic import write_text
        from saber_sim.closed_loop import closed_loop_markdown

        table = closed_loop_markdown(report["closed_loop"])
        print(table)
        if args.out:
            write_text(Path(args.out) / "closed_loop.md", table)
    if args.out:
        print(f"outputs in {args.out}")
    return 0


def _add_closed_loop(sub) -> None:
    p = sub.add_parser("closed-loop", help="reactive vs passive ego on seeded episodes, with the online anomaly flag")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="run folder or checkpoint.pt (its stored dataset config sets the scenes)")
    src.add_argument(
        "--model",
        choices=("cvm",),
        help="untrained baseline; its threshold is set on the preset's normal validation episodes",
    )
    p.add_argument("--preset", help="with --model: preset id or name (default: maad); a checkpoint brings its own")
    p.add_argument("--episodes", type=int, default=5, help="episodes per anomaly class (default: 5)")
    p.add_argument("--normal-episodes", type=int, default=5, help="normal episodes (default: 5)")
    p.add_argument("--behaviours", help="comma-separated anomaly classes (default: the preset's)")
    p.add_argument("--background-vehicles", type=int, default=4, help="normal drivers besides the scene's (default: 4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="folder for closed_loop.json and closed_loop.md")
    p.set_defaults(func=cmd_closed_loop)


def cmd_closed_loop(args) -> int:
    from policies.behaviour import get_behaviour
    from saber_sim.atomic import write_text
    from saber_sim.closed_loop import causal_threshold, closed_loop_eval, closed_loop_markdown

    if args.checkpoint is not None:
        if args.preset is not None:
            raise ValueError("--preset goes with --model; a checkpoint's scenes follow its stored dataset config")
        from saber_sim.models import detector_from_checkpoint
        from saber_sim.stress import trained_preset
        from saber_sim.training import load_finished_run

        path, ckpt = load_finished_run(args.checkpoint)
        preset, detector = trained_preset(ckpt, path), detector_from_checkpoint(ckpt)
    else:
        from saber_sim.data.presets import get_preset
        from saber_sim.models import detector_class

        preset, detector = get_preset(args.preset or "maad"), detector_class(args.model)()
    behaviours = [b.strip() for b in args.behaviours.split(",") if b.strip()] if args.behaviours else preset.behaviours
    for b in behaviours:
        get_behaviour(b)  # unknown names fail before any episode runs
    causal_threshold(detector, preset, args.seed)  # the online score needs its own threshold
    report = closed_loop_eval(
        detector,
        preset,
        behaviours,
        args.episodes,
        args.normal_episodes,
        seed=args.seed,
        background_vehicles=args.background_vehicles,
    )
    table = closed_loop_markdown(report)
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_text(out / "closed_loop.json", json.dumps(report, indent=2, allow_nan=False) + "\n")
        write_text(out / "closed_loop.md", table)
        print(f"outputs in {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="saber-sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_generate(sub)
    _add_render(sub)
    _add_train(sub)
    _add_evaluate(sub)
    _add_stress(sub)
    _add_closed_loop(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileExistsError, FileNotFoundError, PermissionError) as err:  # bad input, not a bug
        print(f"saber-sim {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
