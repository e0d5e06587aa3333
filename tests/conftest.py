"""Shared fixtures: one torch thread, one tiny generated dataset per test session, an interrupted fit."""

from __future__ import annotations

import pytest

from saber_sim.data.generator import generate
from saber_sim.data.presets import get_preset


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """One torch thread for the whole run: CI and the test machines have two shared cores."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """The ``tiny`` preset (every anomaly class once) generated with seed 0."""
    out = tmp_path_factory.mktemp("data") / "tiny"
    generate(get_preset("tiny"), seed=0, out=out, progress=False)
    return out


@pytest.fixture
def interrupted_fit():
    """``run(det, train, val, path, after_epoch)``: fit ``det``, saving its training state to
    ``path`` after every epoch, and interrupt it (KeyboardInterrupt) after epoch ``after_epoch``
    (counted from 0), as a crash would."""

    def run(det, train, val, path, after_epoch: int) -> None:
        def save_then_crash(epoch, train_loss, val_loss):
            det.save(path, training=det.training_state())
            if epoch == after_epoch:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            det.fit(train, val, on_epoch_end=save_then_crash)

    return run
