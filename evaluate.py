"""Evaluate runs: ``python evaluate.py --data DIR --runs runs/* --out OUT``, or stress-test one on a new
anomaly type: ``python evaluate.py stress --checkpoint runs/X --anomaly pkg.mod:Class`` (see ``--help``)."""

from __future__ import annotations

import sys

from saber_sim.cli import main

if __name__ == "__main__":
    argv = sys.argv[1:]
    sys.exit(main(argv if argv[:1] == ["stress"] else ["evaluate", *argv]))
