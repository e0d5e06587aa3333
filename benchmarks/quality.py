"""Quality targets of issue 3 on the frozen ``maad`` preset: train seeds 0-4, evaluate, check.

    python benchmarks/quality.py [--data data/maad] [--out out/quality] [--epochs 100]
                                 [--models saber-vae,saber-ae,stgae-kde,cvm] [--seeds 5]

Trains (or resumes / reuses) every run with ``evaluate.py --models ... --seeds K`` and then
prints each run's training length (epochs run, best validation epoch, whether early stopping
ended it) and each target with its measured value. Every run is reported; none is re-run or
dropped. ``--epochs`` caps every model's epochs; a run already complete in ``OUT/runs`` is
reused as it is (for instance STGAE-KDE trained for its published 250 epochs with ``train.py``).
Targets: SABeR-VAE and SABeR-AE wrong-way AUROC >= 0.97; SABeR-VAE overall AUROC and
AUPR-Abnormal mean - std above CVM's and STGAE-KDE's (mean); SABeR-VAE AUROC std <= 1.5 points.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pandas as pd

from saber_sim.cli import main as cli
from saber_sim.models import load_checkpoint


def check(report: dict) -> list[tuple[str, str, bool]]:
    """(target, measured, met) rows from an evaluation ``metrics.json``."""
    runs = pd.DataFrame(report["runs"])
    per_class = pd.DataFrame(report["per_class"])
    stats = runs.groupby("model")[["auroc", "aupr_abnormal"]].agg(["mean", "std"])
    rows = []
    for model in ("saber-vae", "saber-ae"):
        ww = per_class[(per_class["model"] == model) & (per_class["group"] == "wrong_way")]["auroc"]
        if len(ww):
            rows.append(
                (
                    f"{model} wrong-way AUROC >= 0.97 (min over runs)",
                    f"{ww.min():.3f} (mean {ww.mean():.3f})",
                    bool(ww.min() >= 0.97),
                )
            )
    if "saber-vae" in stats.index:
        vae = stats.loc["saber-vae"]
        for metric in ("auroc", "aupr_abnormal"):
            low = vae[(metric, "mean")] - vae[(metric, "std")]
            for other in ("cvm", "stgae-kde"):
                if other in stats.index:
                    ref = stats.loc[other, (metric, "mean")]
                    rows.append(
                        (f"saber-vae {metric} mean-std > {other} mean", f"{low:.3f} vs {ref:.3f}", bool(low > ref))
                    )
        std = 100 * vae[("auroc", "std")]
        rows.append(("saber-vae AUROC std <= 1.5 points", f"{std:.2f}", bool(std <= 1.5)))
    return rows


def training_lengths(runs: Path) -> list[tuple[str, int, int, str]]:
    """(run, epochs run, best validation epoch counted from 1, how it ended) per trained run in ``runs``."""
    rows = []
    for path in sorted(runs.glob("*/checkpoint.pt")):
        ckpt = load_checkpoint(path)
        history = ckpt.get("history")
        if not history:  # untrained baseline
            continue
        val = [math.inf if v is None else v for _, v in history]
        best = 1 + min(range(len(val)), key=val.__getitem__)
        if history[-1][0] is None:  # a non-finite train loss, saved as None
            ended = f"diverged in epoch {len(history)}"
        else:
            ended = "early stop" if len(history) < ckpt["config"]["train"]["epochs"] else "all epochs"
        rows.append((path.parent.name, len(history), best, ended))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/maad")
    ap.add_argument("--out", default="out/quality")
    ap.add_argument("--models", default="saber-vae,saber-ae,stgae-kde,cvm")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--epochs", type=int, default=100)
    args = ap.parse_args()
    code = cli(
        [
            "evaluate",
            "--data",
            args.data,
            "--models",
            *args.models.split(","),
            "--seeds",
            str(args.seeds),
            "--epochs",
            str(args.epochs),
            "--out",
            args.out,
            "--overwrite",  # an earlier report there is replaced; its runs/ are kept and reused
            "--no-progress",
        ]
    )
    if code:
        raise SystemExit(code)
    report = json.loads((Path(args.out) / "metrics.json").read_text())
    print("\n| run | epochs run | best val epoch | ended |\n|---|---|---|---|")
    for run, epochs, best, ended in training_lengths(Path(args.out) / "runs"):
        print(f"| {run} | {epochs} | {best} | {ended} |")
    print("\n| target | measured | met |\n|---|---|---|")
    for target, measured, met in check(report):
        print(f"| {target} | {measured} | {'yes' if met else 'NO'} |")


if __name__ == "__main__":
    main()
