"""Avoidable danger in the closed loop: per class, the unwarned ego against the oracle (a detector's headroom).

    python benchmarks/danger.py [--episodes 20] [--behaviours CLASS ...] [--anomaly module:Class ...]
                                [--preset maad] [--seed 0] [--background-vehicles 4] [--workers 2]

Per class, ``--episodes`` closed-loop anomaly episodes (the closed loop's own plan: each
behaviour's ego placement, ``--background-vehicles`` normal drivers) driven by the reactive ego
from the same start twice (:func:`saber_sim.online.closed_loop.drive.run_drives`): unwarned, and
warned by the oracle (the acting vehicle from onset while it acts). No detector takes part.
Printed per class, unwarned / oracle: collisions [%], the share of drives whose least
time-to-collision is below 1 s and below 1.5 s [%]; and the oracle's collision rate as a share
of the unwarned one. ``--anomaly`` adds plug-in behaviours after the classes (the classes'
episodes stay the same).

Targets (reported, not asserted): the unwarned ego endangered (>= 25 % collisions or >= 50 % of
drives below 1 s TTC) in >= 8 of the 11 MAAD classes; in >= 6 of them the oracle's collision
rate at most a third of the unwarned one.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from policies.behaviour import get_behaviour
from policies.ego import ReactiveEgo
from saber_sim.cli import run_reporting_errors
from saber_sim.data.presets import MAAD_CLASSES, get_preset
from saber_sim.offline.stress import load_behaviour
from saber_sim.online.closed_loop.drive import BACKGROUND_VEHICLES, Drive, Setup, run_drives
from saber_sim.online.closed_loop.episodes import plan
from saber_sim.online.closed_loop.report import avoidable, endangered
from saber_sim.util.errors import UserError

TARGET_ENDANGERED, TARGET_AVOIDABLE = 8, 6  # MAAD classes


@dataclass(frozen=True)
class ClassRow:
    """One class's figures: shares of its drives, unwarned and oracle."""

    behaviour: str
    episodes: int
    started: int  # episodes whose behaviour started
    collisions: tuple[float, float]
    ttc_below_1: tuple[float, float]
    ttc_below_1_5: tuple[float, float]

    @property
    def oracle_share(self) -> float | None:
        """The oracle's collision rate over the unwarned one; None where the unwarned ego never collides."""
        unwarned, oracle = self.collisions
        return oracle / unwarned if unwarned > 0 else None

    @property
    def endangered(self) -> bool:
        return endangered(self.collisions[0], self.ttc_below_1[0])

    @property
    def avoidable(self) -> bool:
        return avoidable(*self.collisions)


def class_row(behaviour: str, unwarned: Sequence[Drive], oracle: Sequence[Drive]) -> ClassRow:
    def shares(test) -> tuple[float, float]:
        return tuple(float(np.mean([test(d) for d in drives])) for drives in (unwarned, oracle))

    return ClassRow(
        behaviour,
        len(unwarned),
        sum(d.started for d in unwarned),
        shares(lambda d: d.crashed),
        shares(lambda d: d.min_ttc < 1.0),
        shares(lambda d: d.min_ttc < 1.5),
    )


def measure(preset_name: str, behaviours: Sequence[str], episodes: int, seed: int, background: int, workers: int):
    """Every class's :class:`ClassRow`, from its unwarned and oracle drives."""
    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}")
    setup = Setup(get_preset(preset_name), (), background)
    planned = plan(setup.preset, behaviours, episodes, 0.0, seed, "anomaly")
    ego = ReactiveEgo()
    unwarned = run_drives(setup, ego, "unwarned", planned, workers=workers, progress=True)
    oracle = run_drives(setup, ego, "oracle", planned, workers=workers, progress=True)
    return [
        class_row(
            b,
            [d for d in unwarned if d.behaviour == b],
            [d for d in oracle if d.behaviour == b],
        )
        for b in behaviours
    ]


def markdown(rows: Sequence[ClassRow]) -> str:
    """The per-class table, then the targets on the MAAD classes."""
    pct = lambda pair: f"{100 * pair[0]:.0f} / {100 * pair[1]:.0f}"  # noqa: E731
    lines = [
        "| class | started | collisions [%] | TTC < 1 s [%] | TTC < 1.5 s [%] | oracle / unwarned collisions "
        "| endangered | avoidable |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        share = "n/a" if r.oracle_share is None else f"{r.oracle_share:.2f}"
        lines.append(
            f"| {r.behaviour} | {r.started}/{r.episodes} | {pct(r.collisions)} | {pct(r.ttc_below_1)} | "
            f"{pct(r.ttc_below_1_5)} | {share} | {'yes' if r.endangered else 'no'} | {'yes' if r.avoidable else 'no'} |"
        )
    maad = [r for r in rows if r.behaviour in MAAD_CLASSES]
    endangered = [r.behaviour for r in maad if r.endangered]
    avoidable = [r.behaviour for r in maad if r.endangered and r.avoidable]
    return "\n".join(
        [
            *lines,
            "",
            "(each cell: unwarned / oracle)",
            "",
            _target("unwarned ego endangered", endangered, TARGET_ENDANGERED, "of the MAAD classes"),
            _target("oracle's collisions <= 1/3 of the unwarned ones", avoidable, TARGET_AVOIDABLE, "of them"),
        ]
    )


def _target(what: str, classes: list[str], needed: int, among: str) -> str:
    """``target: <what> in >= <needed> <among>: <count> (<classes>) -> met|missed``."""
    verdict = "met" if len(classes) >= needed else "missed"
    return f"target: {what} in >= {needed} {among}: {len(classes)} ({', '.join(classes) or 'none'}) -> {verdict}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20, help="anomaly episodes per class")
    ap.add_argument("--behaviours", nargs="+", default=list(MAAD_CLASSES), help="classes (default: MAAD's 11)")
    ap.add_argument("--anomaly", nargs="+", default=[], help="plug-in behaviours, module:Class, after the classes")
    ap.add_argument("--preset", default="maad")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--background-vehicles", type=int, default=BACKGROUND_VEHICLES)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    behaviours = [get_behaviour(b).name for b in args.behaviours] + [load_behaviour(s).name for s in args.anomaly]
    rows = measure(args.preset, behaviours, args.episodes, args.seed, args.background_vehicles, args.workers)
    print(markdown(rows))


if __name__ == "__main__":
    sys.exit(run_reporting_errors("danger.py", main))
