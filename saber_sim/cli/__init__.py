"""The ``saber-sim`` command line: argument parsing only, calling the library.

Conventions shared by every subcommand:

- A flag that takes several values takes them space-separated (``--models saber-vae cvm``,
  ``--runs runs/*``), so shell globs work; ``--seed``, ``--device`` and ``--no-progress``
  mean the same everywhere.
- A command that writes an output folder refuses an existing one unless ``--overwrite``, and
  replaces only one that saber-sim wrote (a dataset, an evaluation, a stress report) and that
  holds nothing the command does not write, wholly; outputs appear complete or not at all
  (:mod:`saber_sim.util.atomic`).
- Everything that can be checked is checked before the work; an option that acts only with
  another is an error without it.
- A mistake in the input (a flag, a file, a plug-in) prints one line,
  ``saber-sim <command>: error: <what and how to fix it>``, and exits with status 2; an
  interruption exits with 130; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from saber_sim.util.portable import pin_numpy_kernels, pin_torch_kernels

pin_numpy_kernels()  # the entry point, before anything loads numpy: one dataset per seed on every CPU
pin_torch_kernels()  # and before torch runs a kernel: one model per seed and config on every CPU

import argparse  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable  # noqa: E402

from saber_sim import __version__  # noqa: E402
from saber_sim.cli import closed_loop, evaluate, generate, render, stress, train  # noqa: E402
from saber_sim.cli.common import Parser  # noqa: E402
from saber_sim.util.atomic import ENVIRONMENT_ERRNOS, machine_error_fix  # noqa: E402
from saber_sim.util.errors import UserError  # noqa: E402

COMMANDS = (generate, render, train, evaluate, stress, closed_loop)  # one module a subcommand, in --help order


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="saber-sim", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"saber-sim {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_reporting_errors(f"saber-sim {args.command}", lambda: args.func(args))


def run_reporting_errors(prog: str, func: Callable[[], int | None]) -> int:
    """``func()``'s exit status (None: 0); a user's mistake or the machine's error is one line and 2, Ctrl-C 130.

    ``prog`` starts the line: ``<prog>: error: <message>``. Any other exception is a bug and keeps
    its traceback. Benchmarks run their ``main`` through it too.
    """
    from envs.config import ConfigError
    from policies.behaviour import BehaviourError, UnknownBehaviourError

    try:
        return func() or 0
    except (UserError, ConfigError, UnknownBehaviourError, BehaviourError) as err:  # input, config, plug-in
        return _fail(prog, str(err))
    except BrokenPipeError:  # the reader of stdout (`| head`) left; later writes and the exit's flush fail too
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return _fail(
            prog,
            "standard output was closed before the command finished (a pipe to head?); redirect it to a file instead",
        )
    except OSError as err:  # the machine's (disk full, read-only, permissions), not the code's
        if err.errno not in ENVIRONMENT_ERRNOS:
            raise
        where = f"{err.strerror}: {err.filename}" if err.filename else str(err)
        return _fail(prog, f"{where}; {machine_error_fix(err)}")
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def _fail(prog: str, message: str) -> int:
    print(f"{prog}: error: {' '.join(message.split())}", file=sys.stderr)
    return 2
