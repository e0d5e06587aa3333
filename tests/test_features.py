"""Feature tensors, windows and score aggregation on small hand-made tables."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from saber_sim.features import (
    frame_scores,
    frame_tensors,
    gather,
    scatter_window_scores,
    vehicle_score_table,
    window_starts,
)

DT = 0.2


def _table(n_steps=20, missing=()):
    """Two vehicles at 25 m/s on y = 3 and y = 7 (10 m apart in x); ``missing`` = (vehicle, t) rows to drop."""
    rows = []
    for t in range(n_steps):
        for v, (x0, y) in enumerate([(0.0, 3.0), (10.0, 7.0)]):
            if (v, t) in missing:
                continue
            x = x0 + 5.0 * t
            rows.append(
                dict(
                    episode_id=0,
                    t=t,
                    vehicle_id=v,
                    x=x,
                    y=y,
                    vx=25.0,
                    vy=0.0,
                    front_x=x + 5,
                    front_y=y,
                    front_ok=True,
                    left_x=x + 5,
                    left_y=3.0,
                    left_ok=v == 1,
                    right_x=x + 5,
                    right_y=7.0,
                    right_ok=v == 0,
                    label=0,
                )
            )
    return pd.DataFrame(rows)


def test_displacement_lane_and_neighbour_offsets():
    f = frame_tensors(_table(), DT)
    b = gather(f, window_starts(f)[:1])
    np.testing.assert_allclose(b.X[0, 3, 0], [5.0, 0.0])  # X = c_t - c_{t-1}
    np.testing.assert_allclose(b.L[0, 0, 0, 0], [5.0, 0.0])  # front node minus position
    np.testing.assert_allclose(b.L[0, 0, 0, 2], [5.0, 4.0])  # right node of vehicle 0
    assert b.L_mask[0, 0, 0].tolist() == [True, False, True]
    np.testing.assert_allclose(b.L[0, 0, 0, 1], [0.0, 0.0])  # masked node is zero
    np.testing.assert_allclose(b.R[0, 0, 0, 1], [10.0, 4.0])  # R^(0,1) = c^1 - c^0
    np.testing.assert_allclose(b.R[0, 0, 1, 0], [-10.0, -4.0])
    assert b.R_mask[0, 0].all()


def test_neighbours_beyond_radius_are_masked_but_self_is_not():
    f = frame_tensors(_table(), DT)
    b = gather(f, window_starts(f)[:1], d=5.0)
    assert not b.R_mask[0, :, 0, 1].any() and b.R_mask[0, :, 0, 0].all()
    np.testing.assert_allclose(b.R[0, :, 0, 1], 0.0)


def test_vehicle_missing_from_a_step_is_dropped_from_windows_containing_it():
    f = frame_tensors(_table(missing={(1, 7)}), DT)
    starts = window_starts(f)
    b = gather(f, starts)
    contains = (starts <= 7) & (7 < starts + 15)
    assert not b.vehicle_mask[contains, 1].any() and b.vehicle_mask[~contains, 1].all()
    assert not b.R_mask[contains][:, :, 0, 1].any()
    assert np.all(b.X[contains][:, :, 1] == 0)


def test_windows_stay_inside_episodes_and_stride():
    df = pd.concat([_table(20), _table(16).assign(episode_id=5)])
    f = frame_tensors(df, DT)
    assert window_starts(f).tolist() == [0, 1, 2, 3, 4, 5, 20, 21]
    assert window_starts(f, stride=3).tolist() == [0, 3, 20]
    with pytest.raises(ValueError):
        window_starts(f, T=1)


def test_scores_average_over_windows_and_max_over_vehicles():
    f = frame_tensors(_table(17), DT)
    starts = window_starts(f)  # windows at 0, 1, 2
    err = np.zeros((3, 15, 2))
    err[:, :, 1] = np.arange(3)[:, None]  # window w scores vehicle 1 with w
    err[:, 0, :] = np.nan  # no prediction at a window's first step
    s = scatter_window_scores(f, starts, err)
    assert np.isnan(s[0]).all()  # step 0 only in window 0, unscored there
    assert s[1, 1] == pytest.approx(0.0)  # windows 0 (w=0) and 1 (first step, NaN) -> 0
    assert s[2, 1] == pytest.approx(0.5)  # windows 0, 1 scored; window 2 unscored at its first step
    assert s[8, 1] == pytest.approx(1.0)  # windows 0, 1, 2 -> mean 1
    fs = frame_scores(s)
    assert np.isnan(fs[0]) and fs[8] == pytest.approx(1.0)
    table = vehicle_score_table(f, s)
    assert len(table) == 34 and set(table.columns) >= {"episode_id", "t", "vehicle_id", "score"}


def test_lone_vehicle_padded_to_more_slots():
    f = frame_tensors(_table(missing={(1, t) for t in range(20)}), DT, n_slots=3)
    b = gather(f, window_starts(f))
    assert b.X.shape[2] == 3 and b.vehicle_mask[:, 0].all() and not b.vehicle_mask[:, 1:].any()
    with pytest.raises(ValueError, match="n_slots"):
        frame_tensors(_table(), DT, n_slots=1)


def test_an_episodes_tensors_are_the_same_alone_and_beside_another_episode():
    first = _table(6, missing={(0, 0)}).assign(vehicle_id=lambda d: d["vehicle_id"].map({0: 9, 1: 4}))
    second = _table(4).assign(episode_id=1, vehicle_id=lambda d: d["vehicle_id"] + 20)
    alone, both = frame_tensors(first, DT), frame_tensors(pd.concat([second, first]), DT)
    assert alone.vehicle_id[0].tolist() == [4, -1] and alone.vehicle_id[1].tolist() == [4, 9]  # slots by id rank
    for field in ("X", "C", "L", "L_mask", "present", "label", "vehicle_id", "t"):
        np.testing.assert_array_equal(getattr(alone, field), getattr(both, field)[: len(alone)])
