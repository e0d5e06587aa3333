"""Lateral conflict on real rollouts: a pusher's own motion towards the car level with it, not its partner's."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import severe_rollouts
from live_scores import assert_live_scores_equal_offline

from saber_sim.features import frame_tensors, gather, window_starts
from saber_sim.models import load_detector, new_detector
from saber_sim.models.conflict import lateral_rate
from saber_sim.util.errors import UserError


@pytest.fixture(scope="module")
def pushing():
    """A few normal episodes and severe pushing-aside ones."""
    return severe_rollouts("pushing_aside", val_episodes=6, test_normal_episodes=1, test_per_class=3)


def _rates(table, dt):
    """Every vehicle step's rate, its label and whether a car is level with it."""
    frames = frame_tensors(table, dt)
    starts = window_starts(frames, 15)
    batch = gather(frames, starts, 15, 45.0)
    rate, level = lateral_rate(batch)
    labels = frames.label[starts[:, None] + np.arange(15)]
    keep = batch.vehicle_mask[:, None, :] & (labels >= 0)
    return rate[keep], labels[keep], level[keep]


def test_a_pusher_closes_in_on_its_partner_where_normal_drivers_do_not(pushing):
    preset, tables = pushing
    rate, label, level = _rates(tables["train"], preset.dt)
    assert label.max() == 0 and level.any()  # normal training driving has cars level in the next lane
    assert np.quantile(rate[level], 0.5) < 0.01  # and beside them a normal driver keeps its lane
    normal_top = np.quantile(rate, 0.999)
    rate, label, _ = _rates(tables["test"], preset.dt)
    assert np.quantile(rate[label == 1], 0.9) > 3 * normal_top  # the squeeze: its own motion towards the partner


def test_only_a_vehicles_own_motion_towards_its_neighbour_counts(pushing):
    preset, tables = pushing
    frames = frame_tensors(tables["test"], preset.dt)
    starts = window_starts(frames, 15)
    batch = gather(frames, starts, 15, 45.0)
    away = batch.X.copy()
    away[..., 1] *= -1.0  # every car's sideways motion mirrored: the pushers now move away from their partners
    mirrored, _ = lateral_rate(replace(batch, X=away))
    rate, _ = lateral_rate(batch)
    labels = frames.label[starts[:, None] + np.arange(15)]
    pushers = batch.vehicle_mask[:, None, :] & (labels == 1)
    assert rate[pushers].max() > 10 * mirrored[pushers].max()


def test_lateral_conflict_fits_saves_and_scores_live_as_offline(pushing, tmp_path):
    preset, tables = pushing
    train, val, test = (frame_tensors(tables[k], preset.dt) for k in ("train", "val", "test"))
    det = new_detector("lateral-conflict").fit(train, val)
    assert det.scale > 0
    det.save(tmp_path / "lc.pt")
    again = load_detector(tmp_path / "lc.pt")
    assert again.scale == det.scale and again.threshold_ == det.threshold_
    np.testing.assert_array_equal(det.causal_vehicle_scores(test), again.causal_vehicle_scores(test))
    assert assert_live_scores_equal_offline(new_detector("lateral-conflict+cvm").fit(train, val), preset) > 0


def test_lateral_conflict_needs_cars_level_in_the_next_lane(pushing):
    preset, tables = pushing
    alone = tables["train"][tables["train"]["vehicle_id"] == tables["train"]["vehicle_id"].iloc[0]]
    with pytest.raises(UserError, match="no normal training step has a car level with it"):
        new_detector("lateral-conflict").fit(frame_tensors(alone, preset.dt))
    train = frame_tensors(tables["train"], preset.dt)
    with pytest.raises(UserError, match="lateral-conflict scores no normal validation step above 0"):
        new_detector("lateral-conflict+cvm").fit(train, frame_tensors(alone, preset.dt))


def test_an_ensemble_scales_lateral_conflict_on_the_steps_it_scores(pushing):
    preset, tables = pushing
    train, val = (frame_tensors(tables[k], preset.dt) for k in ("train", "val"))
    ensemble = new_detector("lateral-conflict+cvm").fit(train, val)
    scores = ensemble.members[0].causal_vehicle_scores(val)
    scores = scores[np.isfinite(scores)]
    assert (scores == 0).mean() > 0.5  # most steps have no car level with them
    assert ensemble.scales[0] == pytest.approx(np.quantile(scores[scores > 0], 0.99))
