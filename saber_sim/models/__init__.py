"""Detectors: one per file, all on the :class:`saber_sim.models.base.Detector` interface."""
from __future__ import annotations

from saber_sim.models.base import Detector, load_checkpoint
from saber_sim.models.cvm import CVM

#: name -> detector class; torch models register lazily in :func:`detector_class`.
_EAGER: dict[str, type[Detector]] = {CVM.name: CVM}


def detector_class(name: str) -> type[Detector]:
    """The detector class registered under ``name`` (a clear error lists the choices)."""
    if name in _EAGER:
        return _EAGER[name]
    raise ValueError(f"unknown model {name!r}; choose from {sorted(available())}")


def available() -> list[str]:
    return sorted(_EAGER)


def load_detector(path) -> Detector:
    """Rebuild a detector from a checkpoint written by :meth:`Detector.save`."""
    ckpt = load_checkpoint(path)
    det = detector_class(ckpt["model"]).from_config(ckpt["config"])
    det.load_state(ckpt["state"])
    det.threshold_ = ckpt["threshold"]
    return det
