"""Shared fixtures: one tiny generated dataset per test session."""
from __future__ import annotations

import pytest

from saber_sim.data.generator import generate
from saber_sim.data.presets import get_preset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """The ``tiny`` preset (every anomaly class once) generated with seed 0."""
    out = tmp_path_factory.mktemp("data") / "tiny"
    generate(get_preset("tiny"), seed=0, out=out, progress=False)
    return out
