"""Helper of the detector suites: a detector's live scores in the wrapper against its causal offline scores."""

from __future__ import annotations

import pytest

from saber_sim.online import AnomalyScoreWrapper
from saber_sim.scoring import score_table


def assert_live_scores_equal_offline(detector, preset) -> int:
    """Drive one right-spreading closed-loop episode, score its table offline (causal) and live in the wrapper,
    and assert both give every vehicle the same score at every step; returns how many scores were compared."""
    from envs.divided_highway import DividedHighwayEnv
    from policies.ego import PassiveEgo
    from saber_sim.online.closed_loop.drive import Setup, drive, recorder_of
    from saber_sim.online.closed_loop.episodes import plan
    from saber_sim.online.closed_loop.warnings import Unwarned

    setup = Setup(preset, (detector,), background_vehicles=1)
    ep = plan(preset, ["right_spreading"], 1, 0.0, 0, "anomaly")[0]
    drv = drive(
        DividedHighwayEnv(config=setup.env_config(PassiveEgo())), PassiveEgo(), ep, Unwarned(), recorder_of(setup)
    )
    _, offline = score_table(detector, drv.table, preset.dt, causal=True)
    wrapper = AnomalyScoreWrapper(
        DividedHighwayEnv(config=setup.env_config(PassiveEgo())), detector, block=preset.block, score_ego=False
    )
    _, info = wrapper.reset(seed=ep.env_seed, options={"config": ep.env_config()})
    compared = 0
    for t in range(drv.steps - 1):
        expected = offline[(offline["t"] == t) & offline["score"].notna() & (offline["vehicle_id"] != drv.ego_id)]
        assert info["vehicle_scores"] == pytest.approx(dict(zip(expected["vehicle_id"], expected["score"])))
        compared += len(expected)
        info = wrapper.step(PassiveEgo().act(wrapper))[4]
    return compared
