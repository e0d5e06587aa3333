"""An ensemble with one member weighted, as run folders, for choosing that weight on a development stream.

    python benchmarks/member_weights.py --run RUN --member lane-residual --weights 0.8 0.6 0.5 --out out/weights
    python benchmarks/detection.py --cache DEV_CACHE --checkpoint out/weights/* --rates 1 3 10 --per-regime

``RUN`` is a finished ensemble run (``train.py --model a+b+c``). Each weight ``w`` is that ensemble
with ``--member``'s scale divided by ``w`` (below 1, the member has to err further beyond its normal
scale before it leads the maximum; the other members unchanged), written to
``OUT/<run>-<member><w>/`` with every other checkpoint field of ``RUN``, so that every command
taking a run takes it. An existing variant folder is refused, never replaced.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from saber_sim.cli import run_reporting_errors
from saber_sim.models import load_checkpoint
from saber_sim.models.base import checkpoint_path, save_checkpoint
from saber_sim.models.registry import ENSEMBLE
from saber_sim.util.errors import UserError


def weighted(ckpt: dict, member: str, weight: float) -> dict:
    """The ensemble checkpoint ``ckpt`` with ``member``'s scale divided by ``weight``."""
    members = ckpt["model"].split(ENSEMBLE)
    if len(members) < 2 or "scales" not in ckpt["state"]:
        raise UserError(f"{ckpt['model']} is not an ensemble run; give a run of train.py --model a+b+c")
    if member not in members:
        raise UserError(f"{member!r} is not a member of {ckpt['model']}; give one of {members}")
    if not (math.isfinite(weight) and weight > 0):
        raise UserError(f"a member weight must be a finite number > 0, got {weight}")
    scales = list(ckpt["state"]["scales"])
    scales[members.index(member)] /= weight
    return {**ckpt, "state": {**ckpt["state"], "scales": scales}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, type=Path, help="a finished ensemble run folder")
    ap.add_argument("--member", required=True, help="the member to weight (a model name of the ensemble)")
    ap.add_argument("--weights", required=True, type=float, nargs="+", help="one variant per weight")
    ap.add_argument("--out", required=True, type=Path, help="folder for the variants' run folders")
    args = ap.parse_args()
    ckpt = load_checkpoint(checkpoint_path(args.run))
    variants = {w: weighted(ckpt, args.member, w) for w in args.weights}  # every weight checked before any write
    for w, variant in variants.items():
        run = args.out / f"{args.run.name}-{args.member}{w:g}"
        if run.exists():
            raise UserError(f"{run} exists; give another --out")
        run.mkdir(parents=True)
        save_checkpoint(variant, run / "checkpoint.pt")
        print(run)


if __name__ == "__main__":
    sys.exit(run_reporting_errors("member_weights.py", main))
