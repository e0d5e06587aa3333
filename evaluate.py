"""Evaluate runs: ``python evaluate.py --data DIR --runs runs/* --out OUT`` (see ``--help``)."""
from __future__ import annotations

import sys

from saber_sim.cli import main

if __name__ == "__main__":
    sys.exit(main(["evaluate", *sys.argv[1:]]))
