"""MAAD's constant-velocity model (their ``test_linear_model.py``), untrained.

Per window, the first displacement ``c_1 - c_0`` is rolled forward from the first position;
the per-step error is the L2 distance of that straight-line guess to the observed position.
(The paper's text says "last velocity"; its Table 1 number follows MAAD's definition.)
"""

from __future__ import annotations

import numpy as np

from saber_sim.features import WindowBatch
from saber_sim.models.base import Detector


class CVM(Detector):
    """Constant-velocity baseline; deterministic, nothing to fit."""

    name = "cvm"

    def window_errors(self, batch: WindowBatch) -> np.ndarray:
        C = batch.C  # (B, T, N, 2)
        T = C.shape[1]
        v = C[:, 1] - C[:, 0]  # (B, N, 2)
        guess = C[:, :1] + np.arange(T)[None, :, None, None] * v[:, None]
        err = np.linalg.norm(guess - C, axis=-1)
        return np.where(batch.vehicle_mask[:, None, :], err, np.nan)
