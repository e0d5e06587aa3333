"""Train one detector on a dataset's normal split into a run folder, resumably.

A run folder holds ``checkpoint.pt``: the detector's checkpoint (model and training
configs, weights, threshold) plus the dataset's full ``meta.json`` under ``"dataset"``, so
later steps can check the data they score and regenerate matching scenes. While training,
the same file is rewritten atomically after every epoch with the resumable training state
under ``"training"``; it is marked ``"complete": True`` once training has finished.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from saber_sim.data.io import read_dataset, read_meta
from saber_sim.features import FrameTensors, frame_tensors
from saber_sim.models import detector_class, detector_from_checkpoint, load_checkpoint
from saber_sim.models.base import RUN_CHECKPOINT, Detector

CHECKPOINT = RUN_CHECKPOINT
#: dataset meta fields a checkpoint must agree with to score a dataset
COMPATIBLE = ("preset_name", "preset_version", "dt")


def make_detector(
    name: str,
    *,
    epochs: int | None = None,
    seed: int = 0,
    device: str = "cpu",
    progress: bool = True,
    recipe: str | None = None,
    **train_overrides: Any,
) -> Detector:
    """A fresh detector by registry name, with training settings for torch models.

    ``recipe``: one of the model's training recipes (``fast``, ``paper``; default: the model's own).
    """
    cls = detector_class(name)
    if not hasattr(cls, "default_train_config"):  # untrained baseline (CVM)
        return cls()
    train = {"seed": seed, "device": device, "progress": progress, "recipe": recipe, **train_overrides}
    if epochs is not None:
        if epochs < 1:
            raise ValueError(f"--epochs must be >= 1, got {epochs}")
        train["epochs"] = epochs
    return cls(train=train)


def load_splits(data: str | Path, splits=("train", "val")) -> dict[str, FrameTensors]:
    """Feature tensors of a dataset's splits."""
    dt = float(read_meta(data)["dt"])
    return {k: frame_tensors(v, dt) for k, v in read_dataset(data, splits).items()}


def train_run(
    name: str,
    data: str | Path,
    out: str | Path,
    *,
    seed: int = 0,
    epochs: int | None = None,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    recipe: str | None = None,
    **train_overrides: Any,
) -> Path:
    """Train ``name`` on ``data``'s train split (val for early stopping and the threshold); returns the checkpoint."""
    path = Path(out) / CHECKPOINT
    meta = read_meta(data)
    if path.exists() and not resume:
        raise FileExistsError(f"{path} exists; pass --resume to continue it or choose another --out")
    previous = None
    if resume:
        if not path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {path}")
        previous = load_checkpoint(path)
        check_compatible(previous, meta, path)
        if previous.get("complete"):
            return path
        if previous["model"] != name:
            raise ValueError(f"--resume: {path} is a {previous['model']!r} run, not {name!r}")
        trained = previous["config"].get("train", {}).get("recipe", "paper")
        if recipe is not None and recipe != trained:
            raise ValueError(f"--resume: {path} trains with recipe {trained!r}, not {recipe!r}; drop --recipe")
        det = detector_from_checkpoint(previous)
    else:
        det = make_detector(
            name, epochs=epochs, seed=seed, device=device, progress=progress, recipe=recipe, **train_overrides
        )
    splits = load_splits(data)
    extra = {"dataset": meta, "seed": seed}
    if not hasattr(det, "training_state"):
        det.fit(splits["train"], splits["val"])
    else:

        def save_progress(epoch: int, train_loss: float, val_loss: float | None) -> None:
            det.save(path, **extra, complete=False, training=det.training_state())

        det.fit(
            splits["train"],
            splits["val"],
            on_epoch_end=save_progress,
            resume=previous["training"] if previous else None,
        )
        extra["history"] = [list(map(_plain, h)) for h in det.history]
    det.save(path, **extra, complete=True)
    return path


def checkpoint_path(run: str | Path) -> Path:
    """The checkpoint of a run folder, or the given file itself."""
    run = Path(run)
    return run / CHECKPOINT if run.is_dir() else run


def load_finished_run(run: str | Path) -> tuple[Path, dict]:
    """``(path, checkpoint)`` of a finished run; a clear error for an unfinished one."""
    path = checkpoint_path(run)
    ckpt = load_checkpoint(path)
    if not ckpt.get("complete", True):
        raise ValueError(f"{path} is an unfinished training run; finish it with train.py --resume")
    return path, ckpt


def check_compatible(ckpt: dict, meta: dict, where: str | Path) -> None:
    """A clear error when a checkpoint was trained on data of another preset version or step."""
    trained = ckpt.get("dataset") or {}
    bad = [k for k in COMPATIBLE if trained.get(k) != meta.get(k)]
    if bad:
        pairs = ", ".join(f"{k}: trained {trained.get(k)!r} vs data {meta.get(k)!r}" for k in bad)
        raise ValueError(f"{where} does not match the dataset ({pairs}); score data of the preset it was trained on")


def _plain(x):
    return None if x is None else float(x) if np.isfinite(x) else None
