"""Shared fixtures: one tiny generated dataset per test session."""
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
