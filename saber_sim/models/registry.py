"""The detector registry: every model by name, and ensembles of them (``"saber-vae+lane-residual+cvm"``)."""

from __future__ import annotations

import importlib
from typing import Any

from saber_sim.models.base import Detector
from saber_sim.models.conflict import LateralConflict
from saber_sim.models.cvm import CVM
from saber_sim.models.horizon import MultiHorizon
from saber_sim.models.lane import LaneResidual
from saber_sim.util.errors import UserError

#: name -> detector class for models without torch.
_EAGER: dict[str, type[Detector]] = {
    CVM.name: CVM,
    LaneResidual.name: LaneResidual,
    LateralConflict.name: LateralConflict,
    MultiHorizon.name: MultiHorizon,
}
#: name -> "module:Class" for torch models, imported on first use (generation never pays for torch).
_LAZY: dict[str, str] = {
    "saber-vae": "saber_sim.models.saber:SaberVAE",
    "saber-ae": "saber_sim.models.saber:SaberAE",
    "att-lstm-vae": "saber_sim.models.saber:AttLSTMVAE",
    "vv-rae": "saber_sim.models.saber:VVRAE",
    "rae-pred": "saber_sim.models.saber:RAEPred",
    "rae-recon": "saber_sim.models.rae_recon:RAERecon",
    "stgae": "saber_sim.models.stgae:STGAE",
    "stgae-kde": "saber_sim.models.stgae:STGAEKDE",
    "stgae-kde-per-step": "saber_sim.models.stgae:STGAEKDEPerStep",
}


def detector_class(name: str) -> type[Detector]:
    """The detector class registered under ``name`` (an ensemble's: ``Ensemble``; a clear error lists the choices)."""
    if is_ensemble(name):
        for member in name.split(ENSEMBLE):
            detector_class(member)
        return importlib.import_module("saber_sim.models.ensemble").Ensemble
    if name in _EAGER:
        return _EAGER[name]
    if name in _LAZY:
        module, cls = _LAZY[name].split(":")
        return getattr(importlib.import_module(module), cls)
    raise UserError(f"unknown model {name!r}; choose from {sorted(available())}")


def available() -> list[str]:
    """The registered models (ensembles of them are written ``a+b+...``)."""
    return sorted({**_EAGER, **_LAZY})


ENSEMBLE = "+"  #: joins member names into an ensemble's name (saber_sim.models.ensemble)


def is_ensemble(name: str) -> bool:
    return ENSEMBLE in name


def new_detector(name: str, train: dict[str, Any] | None = None) -> Detector:
    """A fresh detector ``name`` (a registered model, or members joined by ``+``), torch members with the
    training settings ``train`` (None: the model's defaults)."""
    cls = detector_class(name)
    if is_ensemble(name):
        return cls([new_detector(m, train) for m in name.split(ENSEMBLE)])
    return cls(train=train) if hasattr(cls, "default_train_config") else cls()


def needs_fitting(name: str) -> bool:
    """Whether a detector ``name`` must be fitted on normal data before it scores (every model but CVM)."""
    return any(detector_class(m).fitted for m in name.split(ENSEMBLE))
