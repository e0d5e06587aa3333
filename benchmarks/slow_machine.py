"""A command's wall time on an emulated slower machine: busy processes compete for the cores.

    python benchmarks/slow_machine.py [--factor 3] -- COMMAND [ARG ...]

On a machine of ``C`` cores a command that keeps ``C`` processes busy gets ``C / (C + N)`` of each
core while ``N`` more processes of the same priority spin beside it, so it runs ``(C + N) / C``
times slower per core: ``N`` is chosen from ``--factor`` (rounded to the nearest whole process).
The slowdown is measured first, not assumed: a fixed CPU-bound loop in ``C`` processes, alone and
beside the spinners. Printed: the factor asked, the factor measured, the command's wall time and
its exit status. What this leaves out: a slower machine's smaller caches and memory bandwidth, so
the figure is a lower bound for memory-bound work; a command that keeps fewer than ``C`` processes
busy is slowed more than the factor.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time
from collections.abc import Sequence

PROBE_ITERATIONS = 20_000_000  # a fixed pure-Python loop, about 1 s alone on a recent core


def spin() -> None:
    while True:
        pass


def probe(_: int) -> float:
    start = time.perf_counter()
    total = 0
    for i in range(PROBE_ITERATIONS):
        total += i
    return time.perf_counter() - start


def probe_time(cores: int) -> float:
    """The mean time of the probe loop, run once in each of ``cores`` processes at once."""
    with mp.Pool(cores) as pool:
        times = pool.map(probe, range(cores))
    return sum(times) / len(times)


def spinners_for(factor: float, cores: int) -> int:
    if not factor >= 1:
        raise SystemExit(f"--factor must be at least 1, got {factor}")
    return round((factor - 1) * cores)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--factor", type=float, default=3.0, help="how many times slower per core")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command to time after --")
    cores = os.cpu_count() or 1
    n = spinners_for(args.factor, cores)
    alone = probe_time(cores)
    spinners = [mp.Process(target=spin, daemon=True) for _ in range(n)]
    for process in spinners:
        process.start()
    try:
        measured = probe_time(cores) / alone
        start = time.perf_counter()
        try:
            status = subprocess.call(command)
        except FileNotFoundError:
            raise SystemExit(f"{command[0]}: no such command; give the command to time after --") from None
        wall = time.perf_counter() - start
    finally:
        for process in spinners:
            process.terminate()
            process.join()
    print(
        f"{cores} cores, {n} spinners: factor asked {args.factor:g}, measured {measured:.2f}; "
        f"command exited {status} after {wall:.1f} s ({wall / 60:.1f} min)"
    )
    return status


if __name__ == "__main__":
    sys.exit(main())
