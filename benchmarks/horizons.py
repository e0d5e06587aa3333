"""Multi-horizon variants as run folders, for choosing the forecast horizons on a development stream.

    python benchmarks/horizons.py --data data/maad --out out/horizons --variants 5,10,13 1,3,6,9,13 5,8,11:4
                                  [--norm | --across-weight W [W ...]] [--beside]
    python benchmarks/detection.py --cache DEV_CACHE --checkpoint out/horizons/* --rates 1 3 10 --per-regime

Each variant ``H1,H2,...[:HISTORY]`` (horizons and history in steps) is the ``multi-horizon``
detector with those settings (``--norm``: each horizon's error as its norm over one scale, not
along and across the lane apart; ``--across-weight``: one variant per weight of the across-lane
error; ``--beside``: the vehicles beside in the forecast state), fitted on ``--data`` as
``train.py`` fits it, written to
``OUT/multi-horizon-<variant>/`` with the checkpoint fields of a ``train.py`` run (dataset meta,
completion), so that every command taking a run takes it.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

from saber_sim.cli import run_reporting_errors
from saber_sim.models import load_checkpoint
from saber_sim.models.base import save_checkpoint
from saber_sim.models.horizon import HISTORY, MultiHorizon
from saber_sim.offline.training import load_splits, train_run
from saber_sim.util.errors import UserError


def variant(text: str) -> tuple[tuple[int, ...], int]:
    """``"1,3,6:4"`` -> ``((1, 3, 6), 4)``; the history defaults to the detector's."""
    horizons, _, history = text.partition(":")
    try:
        return tuple(int(h) for h in horizons.split(",")), int(history) if history else HISTORY
    except ValueError:
        raise UserError(f"a variant is horizons in steps joined by commas, then :HISTORY; got {text!r}") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path, help="dataset folder (its train and val splits)")
    ap.add_argument("--out", required=True, type=Path, help="folder for the variants' run folders")
    ap.add_argument("--variants", nargs="+", required=True, type=variant, help="H1,H2,...[:HISTORY] each")
    scaling = ap.add_mutually_exclusive_group()
    scaling.add_argument("--norm", action="store_true", help="score each horizon's error norm, not its two axes apart")
    scaling.add_argument(
        "--across-weight", type=float, nargs="+", help="weights of the across-lane error, each a variant"
    )
    ap.add_argument("--beside", action="store_true", help="the forecast state with the vehicles beside")
    args = ap.parse_args()
    splits = None
    for (horizons, history), weight in itertools.product(args.variants, args.across_weight or [None]):
        name = f"multi-horizon-{'-'.join(map(str, horizons))}-history{history}" + ("-norm" if args.norm else "")
        name += ("" if weight is None else f"-across{weight:g}") + ("-beside" if args.beside else "")
        # refuses a bad variant before fitting it
        det = MultiHorizon(
            horizons=horizons, history=history, per_axis=not args.norm, across_weight=weight, beside=args.beside
        )
        run = args.out / name
        reference = load_checkpoint(train_run("multi-horizon", args.data, run, progress=False))
        splits = splits or load_splits(args.data)
        det.fit(splits["train"], splits["val"])
        save_checkpoint({**reference, **det.checkpoint()}, run / "checkpoint.pt")
        print(run)


if __name__ == "__main__":
    sys.exit(run_reporting_errors("horizons.py", main))
