"""Read a generated dataset folder: ``{train,val,test}.parquet`` and ``meta.json``."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from envs.road import RoadGeometry
from saber_sim.data.schema import conform

SPLITS = ("train", "val", "test")
DATASET_FORMAT = "saber-sim-dataset-v1"


def read_meta(folder: str | Path) -> dict:
    """The dataset's ``meta.json``; a clear error if the folder is not a saber-sim dataset."""
    path = Path(folder) / "meta.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{folder} is not a saber-sim dataset (no meta.json); create one with `saber-sim generate`"
        )
    meta = json.loads(path.read_text())
    if meta.get("format") != DATASET_FORMAT:
        raise ValueError(f"{path}: unsupported dataset format {meta.get('format')!r}, expected {DATASET_FORMAT!r}")
    return meta


def read_dataset(folder: str | Path, splits: tuple[str, ...] = SPLITS) -> dict[str, pd.DataFrame]:
    """The requested splits as tables in the dataset schema."""
    read_meta(folder)
    out = {}
    for split in splits:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
        path = Path(folder) / f"{split}.parquet"
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing; regenerate the dataset")
        out[split] = conform(pd.read_parquet(path))
    return out


def dataset_geometry(folder: str | Path) -> RoadGeometry:
    """The road geometry the dataset was generated on."""
    return RoadGeometry(**read_meta(folder)["config"]["road"])


def dataset_dt(folder: str | Path) -> float:
    """[s] recording step of the dataset."""
    return float(read_meta(folder)["dt"])
