"""Train a detector: ``python train.py --model saber-vae --data DIR --seed 0 --epochs N --out runs/NAME``."""

from __future__ import annotations

import sys

from saber_sim.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
