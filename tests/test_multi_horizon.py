"""Multi-horizon prediction: causal forecasts, errors that grow on a drift, persistence, the live round trip."""

from __future__ import annotations

import numpy as np
import pytest
from live_scores import assert_live_scores_equal_offline

from saber_sim.features import frame_tensors, gather, window_starts
from saber_sim.models import load_detector, new_detector
from saber_sim.models.horizon import MultiHorizon
from saber_sim.util.errors import UserError


@pytest.fixture(scope="module")
def drifts(spreading_rollouts):
    """The spreading rollouts and a multi-horizon model fitted on their normal episodes."""
    preset, tables = spreading_rollouts
    train, val = (frame_tensors(tables[k], preset.dt) for k in ("train", "val"))
    return preset, tables, new_detector("multi-horizon").fit(train, val)


def test_a_score_at_t_uses_no_frame_after_t(drifts):
    preset, tables, det = drifts
    test = tables["test"]
    episode = test[test["episode_id"] == test["episode_id"].min()]
    cut = int(episode["t"].max()) // 2
    full = det.causal_vehicle_scores(frame_tensors(episode, preset.dt))
    head = det.causal_vehicle_scores(frame_tensors(episode[episode["t"] <= cut], preset.dt))
    assert np.isfinite(head).any()
    np.testing.assert_array_equal(full[: cut + 1], head)


def test_a_drift_stands_out_from_normal_driving_in_forecasts_seconds_ahead_not_one_step_ahead(drifts):
    preset, tables, det = drifts
    frames = frame_tensors(tables["test"], preset.dt)
    starts = window_starts(frames, det.window)
    batch = gather(frames, starts, det.window, det.radius)
    errors = np.linalg.norm(det.forecast_residuals(batch)[:, :, -1], axis=-1)  # (H, B, N): every window's online step
    label = frames.label[starts + det.window - 1]
    drifting, normal = label == 1, label == 0
    ratio = [np.median(e[drifting & np.isfinite(e)]) / np.median(e[normal & np.isfinite(e)]) for e in errors]
    assert ratio[0] < 2 and max(ratio[2:]) > 4  # a one-step forecast hardly sees the drift; one seconds ahead does


@pytest.mark.parametrize("per_axis", [True, False])
def test_it_saves_loads_and_scores_as_before(drifts, tmp_path, per_axis):
    preset, tables, fitted = drifts
    det = (
        fitted
        if per_axis
        else MultiHorizon(per_axis=False).fit(*(frame_tensors(tables[k], preset.dt) for k in ("train", "val")))
    )
    test = frame_tensors(tables["test"], preset.dt)
    det.save(tmp_path / "mh.pt")
    again = load_detector(tmp_path / "mh.pt")
    assert isinstance(again, MultiHorizon) and (again.horizons, again.per_axis) == (det.horizons, per_axis)
    assert again.threshold_ == det.threshold_ and again.scales.shape == ((5, 2) if per_axis else (5,))
    np.testing.assert_array_equal(det.causal_vehicle_scores(test), again.causal_vehicle_scores(test))


def test_the_across_lane_weight_multiplies_the_across_lane_error_alone(drifts):
    preset, tables, det = drifts
    frames = frame_tensors(tables["test"], preset.dt)
    batch = gather(frames, window_starts(frames, det.window)[:64], det.window, det.radius)
    unit = np.abs(det.forecast_residuals(batch)) / det.scales[:, None, None, None, :]  # (H, B, T, N, 2)
    for weight in (1.0, 3.0):
        weighted = MultiHorizon.from_config({**det.config_dict(), "across_weight": weight})
        weighted.load_state(det.state())
        expected = np.fmax.reduce(np.maximum(unit[..., 0], weight * unit[..., 1]), axis=0)  # NaN where all are
        np.testing.assert_allclose(weighted.window_errors(batch), expected)
    assert det.across_weight == 1.5  # the default


def test_a_checkpoint_from_before_the_across_lane_weight_scores_both_axes_at_their_unit(drifts):
    from saber_sim.models import detector_from_checkpoint

    ckpt = drifts[2].checkpoint()
    del ckpt["config"]["across_weight"]
    assert detector_from_checkpoint(ckpt).across_weight == 1.0


@pytest.mark.parametrize("options", [{}, {"per_axis": False}, {"history": 1}, {"history": 3, "horizons": (2, 12)}])
def test_the_last_steps_errors_alone_equal_the_windows_last_step_to_the_digit(drifts, options):
    preset, tables, fitted = drifts
    train, val, test = (frame_tensors(tables[k], preset.dt) for k in ("train", "val", "test"))
    det = MultiHorizon(**options).fit(train, val) if options else fitted
    batch = gather(test, window_starts(test, det.window), det.window, det.radius)
    last = det.last_errors(batch)
    assert np.isfinite(last).sum() > 100
    np.testing.assert_array_equal(last, det.window_errors(batch)[:, -1])


def test_the_wrappers_live_scores_equal_the_causal_offline_scores(drifts):
    preset, _, det = drifts
    assert assert_live_scores_equal_offline(det, preset) > 0


@pytest.mark.parametrize(
    "options, message",
    [
        ({"horizons": (5, 20)}, "from 1 to 13 steps"),
        ({"horizons": (0,)}, "from 1 to 13 steps"),
        ({"horizons": ()}, "horizons must be distinct integers"),
        ({"horizons": (5, 5)}, "distinct"),
        ({"history": 0}, "history must be an integer from 1 to 14"),
        ({"history": 15}, "history must be an integer from 1 to 14"),
        ({"across_weight": 0.0}, "across_weight must be a finite number > 0"),
        ({"across_weight": float("nan")}, "across_weight must be a finite number > 0"),
        ({"across_weight": "2"}, "across_weight must be a finite number > 0"),
        ({"across_weight": 2.0, "per_axis": False}, "needs per-axis scales"),
    ],
)
def test_a_horizon_beyond_the_window_is_a_one_line_error(options, message):
    with pytest.raises(UserError, match=message):
        MultiHorizon(**options)


def test_episodes_shorter_than_the_window_are_a_clear_error(drifts):
    preset, tables, _ = drifts
    short = tables["train"][tables["train"]["t"] < 10]
    with pytest.raises(UserError, match="no training windows of 15 steps"):
        MultiHorizon().fit(frame_tensors(short, preset.dt))


def test_a_checkpoint_whose_scales_do_not_fit_its_scoring_is_refused(drifts):
    from saber_sim.models import detector_from_checkpoint

    ckpt = drifts[2].checkpoint()
    ckpt["config"].update(per_axis=False, across_weight=1.0)  # its scales are two a horizon, along and across
    with pytest.raises(UserError, match=r"does not rebuild it .*scales of shape \(5, 2\)"):
        detector_from_checkpoint(ckpt)


def test_the_state_with_the_vehicles_beside_finds_them_and_only_them(drifts):
    from saber_sim.models.horizon import ALONGSIDE, SAME_LANE, origin_features
    from saber_sim.models.lane import lane_axes

    preset, tables, det = drifts
    frames = frame_tensors(tables["test"], preset.dt)
    batch = gather(frames, window_starts(frames, det.window), det.window, det.radius)
    axes = lane_axes(batch)
    plain, extra = origin_features(batch, axes), origin_features(batch, axes, beside=True)
    np.testing.assert_array_equal(extra[..., : plain.shape[-1]], plain)
    inverse_left = extra[..., plain.shape[-1]]
    rel = batch.R.astype(float)
    ahead = np.einsum("btijk,btik->btij", rel, axes[0])
    lateral = np.einsum("btijk,btik->btij", rel, axes[1])
    others = batch.R_mask & ~np.eye(rel.shape[2], dtype=bool)
    beside_left = (others & (np.abs(ahead) < ALONGSIDE) & (lateral >= SAME_LANE)).any(axis=-1)
    assert beside_left.any() and (inverse_left > 0).any()
    np.testing.assert_array_equal(inverse_left > 0, beside_left)
    assert inverse_left.max() <= 1 / SAME_LANE
