"""Shared fixtures: one torch thread, a small preset, spreading rollouts, a tiny generated dataset per session, an
interrupted fit."""

from __future__ import annotations

from saber_sim.util.portable import pin_numpy_kernels, pin_torch_kernels

pin_numpy_kernels()  # the suite is an entry point: numpy's AVX-512 kernels off before numpy loads
pin_torch_kernels()  # and torch's before its first kernel

import pytest  # noqa: E402

from saber_sim.data.generator import generate, generate_tables  # noqa: E402
from saber_sim.data.presets import customise, get_preset  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """One torch thread for the whole run: CI and the test machines have two shared cores."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def small_preset():
    """``tiny`` cut to a few episodes and three anomaly classes: seconds to generate."""
    return customise(
        get_preset("tiny"),
        train_episodes=3,
        val_episodes=1,
        test_normal_episodes=1,
        behaviours=("wrong_way", "tailgating", "skidding"),
    )


def severe_rollouts(behaviour: str, **counts: int):
    """``(preset, tables)``: six normal training episodes of ``tiny`` and severe episodes of ``behaviour``,
    generated; ``counts`` sets the other splits' episode counts."""
    preset = customise(get_preset("tiny"), train_episodes=6, behaviours=(behaviour,), intensity=(0.9, 1.0), **counts)
    return preset, generate_tables(preset, 0)


@pytest.fixture(scope="session")
def spreading_rollouts():
    """A few normal episodes and severe right-spreading ones."""
    return severe_rollouts("right_spreading", val_episodes=2, test_normal_episodes=2, test_per_class=2)


#: CLI flags that size a closed-loop run to seconds: a loose budget calibrated on a minute of driving
CLOSED_LOOP_SIZES = (
    "--false-alarms-per-hour",
    "600",
    "--calibration-hours",
    "0.01",
    "--normal-hours",
    "0.005",
    "--one-reference",
)


@pytest.fixture(scope="session")
def closed_loop_sizes() -> list[str]:
    """:data:`CLOSED_LOOP_SIZES` as a list."""
    return list(CLOSED_LOOP_SIZES)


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
