"""Scores that see a drift: lane-frame residuals on real rollouts, ensembles of detectors, regime scales."""

from __future__ import annotations

import json

import numpy as np
import pytest
from live_scores import assert_live_scores_equal_offline

from saber_sim.features import frame_tensors, gather, window_starts
from saber_sim.models import detector_from_checkpoint, load_detector, new_detector
from saber_sim.models.ensemble import Ensemble
from saber_sim.models.lane import LaneResidual, lane_frame
from saber_sim.online.alarms import AlarmRule, alarm_state, calibrate, cusum


@pytest.fixture(scope="module")
def rollouts(spreading_rollouts):
    return spreading_rollouts


def _residuals(table, dt):
    frames = frame_tensors(table, dt)
    starts = window_starts(frames, 15)
    batch = gather(frames, starts, 15, 45.0)
    offset, heading = lane_frame(batch)
    labels = frames.label[starts[:, None] + np.arange(15)]  # (B, T, N)
    keep = batch.vehicle_mask[:, None, :] & (labels >= 0)
    return offset, heading, labels, keep


def test_lane_frame_residuals_are_small_while_keeping_a_lane_and_grow_on_a_drift(rollouts):
    preset, tables = rollouts
    offset, heading, labels, keep = _residuals(tables["train"], preset.dt)
    vy = np.abs(frame_tensors(tables["train"], preset.dt).X[..., 1]) / preset.dt
    assert np.median(offset[keep]) < 0.3 and np.median(heading[keep]) < 0.01  # lane keeping: near the centre line
    offset, heading, labels, keep = _residuals(tables["test"], preset.dt)
    drifting = keep & (labels == 1)
    normal = keep & (labels == 0)
    assert np.quantile(offset[drifting], 0.75) > 3 * np.quantile(offset[normal], 0.75)
    assert vy.max() > 0  # the normal drivers do move sideways (lane changes) and still score low on average


def test_lane_residual_and_an_ensemble_save_load_and_score_as_before(rollouts, tmp_path):
    preset, tables = rollouts
    train, val, test = (frame_tensors(tables[k], preset.dt) for k in ("train", "val", "test"))
    for name in ("lane-residual", "lane-residual+cvm"):
        det = new_detector(name).fit(train, val)
        det.save(tmp_path / f"{name}.pt")
        again = load_detector(tmp_path / f"{name}.pt")
        assert again.name == name and again.threshold_ == det.threshold_
        np.testing.assert_array_equal(det.causal_vehicle_scores(test), again.causal_vehicle_scores(test))
    ensemble = again
    assert isinstance(ensemble, Ensemble) and [m.name for m in ensemble.members] == ["lane-residual", "cvm"]
    manual = np.fmax(
        ensemble.members[0].causal_vehicle_scores(test) / ensemble.scales[0],
        ensemble.members[1].causal_vehicle_scores(test) / ensemble.scales[1],
    )
    np.testing.assert_allclose(ensemble.causal_vehicle_scores(test), manual)


def test_an_ensembles_live_scores_equal_its_causal_offline_scores(rollouts):
    preset, tables = rollouts
    train, val = (frame_tensors(tables[k], preset.dt) for k in ("train", "val"))
    assert assert_live_scores_equal_offline(new_detector("lane-residual+cvm").fit(train, val), preset) > 0


def _streams(rng, n: int, steps: int, lateral_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic normal scores of ``n`` vehicles: stretches of lane keeping and of lateral motion (scores that many
    times larger), each stretch 10-40 steps."""
    scores, regimes = np.empty((n, steps)), np.zeros((n, steps), int)
    for row in range(n):
        t = 0
        while t < steps:
            length, lateral = int(rng.integers(10, 40)), rng.uniform() < 0.3
            regimes[row, t : t + length] = 1 if lateral else 0
            t += length
        slow = rng.uniform(size=steps) < 0.1
        regimes[row, slow] = 2
    scale = np.choose(regimes, [1.0, lateral_scale, 2.0])
    scores[:] = np.abs(rng.normal(size=(n, steps))) * scale
    return scores, regimes


def test_the_regime_rule_reaches_its_rate_on_streams_of_known_rates_per_regime():
    """Lateral steps score three times higher than lane keeping: the rule per regime meets its budget on fresh
    streams of the same process, its alarms spread over the regimes; the baseline rule's fall in the lateral one."""
    rng = np.random.default_rng(0)
    steps, dt = 300, 0.2
    cal, cal_reg = _streams(rng, 4000, steps, 3.0)
    hours = 4000 * steps * dt / 3600.0
    fresh, fresh_reg = _streams(rng, 4000, steps, 3.0)
    for per_regime in (True, False):
        rule = calibrate(cal, hours, 20.0, regimes=cal_reg if per_regime else None)
        assert (rule.references is not None) == per_regime
        measured = rule.count(fresh, fresh_reg) / hours
        assert 20.0 / 1.6 < measured < 20.0 * 1.6
        raised = alarm_state(cusum(rule.excess(fresh, fresh_reg), 0.0), rule.threshold)[1]
        lateral_share = (fresh_reg[raised] == 1).mean()
        assert (lateral_share < 0.6) if per_regime else (lateral_share > 0.9)
    again = AlarmRule.from_dict(json.loads(json.dumps(rule.to_dict())))
    assert again == rule
    per = calibrate(cal, hours, 20.0, regimes=cal_reg)
    assert AlarmRule.from_dict(json.loads(json.dumps(per.to_dict()))) == per


def test_a_regime_with_too_little_calibration_driving_names_the_hours_it_needs():
    rng = np.random.default_rng(1)
    cal, reg = _streams(rng, 40, 100, 3.0)
    with pytest.raises(ValueError, match=r"the 'lateral' regime has \d+ scored steps in .* calibrate on at least .* h"):
        calibrate(cal, 40 * 100 * 0.2 / 3600, 100.0, regimes=reg)


def test_an_ensemble_checkpoint_of_an_unknown_member_is_a_clear_error(rollouts, tmp_path):
    preset, tables = rollouts
    det = new_detector("lane-residual+cvm").fit(*(frame_tensors(tables[k], preset.dt) for k in ("train", "val")))
    ckpt = det.checkpoint()
    ckpt["config"]["members"][1]["model"] = "nope"
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        detector_from_checkpoint(ckpt)
    with pytest.raises(ValueError, match="at least two members"):
        Ensemble([LaneResidual()])


def test_an_ensemble_takes_trained_runs_as_its_members(tiny_dataset, tmp_path, capsys):
    from saber_sim.cli import main

    def train(model: str, out: str, *extra: str) -> int:
        return main(["train", "--model", model, "--data", str(tiny_dataset), "--out", str(tmp_path / out), *extra])

    assert train("lane-residual", "lane", "--no-progress") == 0
    lane = load_detector(tmp_path / "lane")
    assert train("lane-residual+cvm", "ens", "--no-progress", "--members", str(tmp_path / "lane")) == 0
    member = load_detector(tmp_path / "ens").members[0]
    assert member.scales == lane.scales and member.threshold_ == lane.threshold_
    assert train("cvm", "c", "--members", str(tmp_path / "lane")) == 2
    assert "--members goes with an ensemble" in capsys.readouterr().err
    assert train("saber-vae+cvm", "d", "--members", str(tmp_path / "lane")) == 2
    assert "not members of saber-vae+cvm" in capsys.readouterr().err
