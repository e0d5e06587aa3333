"""Normal traffic as people drive (the v3 presets): the human lane change, lane changes through the episode,
normal splits free of anomalies, the v2 presets regenerated as published, and bad input."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from policies.driver import DriverDistribution, LaneChangePath, truncated_lognormal
from saber_sim.cli import main
from saber_sim.data.generator import base_config, episode_tasks, generate, generate_tables, make_env
from saber_sim.data.presets import HUMAN_DRIVERS, LATEST, PRESETS, customise, get_preset, preset_from_config
from saber_sim.data.schema import NORMAL
from saber_sim.util.errors import UserError

#: content hash of ``tiny-v2`` generated with seed 0, as published
TINY_V2_SEED0 = "5acf15bdb98ad0e6ba13aafed3dade6ac2bc06069bffd4f6c4b37fb6f8089698"
V3 = [p for p in PRESETS.values() if p.drivers == HUMAN_DRIVERS]
LANE_WIDTH = get_preset("maad-v3").road.lane_width


@pytest.fixture(scope="module")
def realism():
    spec = importlib.util.spec_from_file_location(
        "benchmark_realism", Path(__file__).parents[1] / "benchmarks/realism.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def test_every_family_has_a_v3_preset_of_human_drivers_and_v2_stays():
    assert {p.id for p in V3} == {"maad-v3", "tiny-v3", "traffic-v3", "maad4x-v4", "maad100x-v3"}
    assert {p.name for p in V3} == set(LATEST)
    assert {"maad-v2", "tiny-v2", "traffic-v2", "maad4x-v2", "maad4x-v3", "maad100x-v2"} <= set(PRESETS)
    v2 = [p for p in PRESETS.values() if p.drivers.behaviour_min_speed is None and p not in V3]
    assert all(p.drivers == DriverDistribution() and not p.class_duration_scale for p in v2)
    assert get_preset("maad4x-v4") == replace(get_preset("maad-v3"), name="maad4x", version=4, **_times(4))
    assert get_preset("maad100x-v3") == replace(get_preset("maad-v3"), name="maad100x", **_times(100))


def _times(factor: int) -> dict:
    maad = get_preset("maad-v3")
    counts = ("train_episodes", "val_episodes", "test_normal_episodes", "test_per_class")
    return {k: factor * getattr(maad, k) for k in counts}


def test_lane_change_durations_are_drawn_within_their_bounds_around_peoples_mean():
    d = HUMAN_DRIVERS
    low, high = d.lane_change_duration_range

    def draws(seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return np.array(
            [
                truncated_lognormal(d.lane_change_duration, d.lane_change_duration_log_std, low, high, rng)
                for _ in range(4000)
            ]
        )

    x = draws(0)
    np.testing.assert_array_equal(x, draws(0))  # from the seeded generator alone
    assert low <= x.min() < low + 0.2 and high - 1.0 < x.max() <= high
    assert 6.0 <= x.mean() <= 7.0 and 1.6 <= x.std() <= 2.4  # VTTI: 6.28 ± 2.0 s, drawn for the whole manoeuvre


def test_the_lane_change_path_is_smooth_from_its_start_to_rest_in_the_new_lane():
    path = LaneChangePath(start=2.0, duration=6.0, offset=-LANE_WIDTH, speed=0.2)
    t = np.linspace(2.0, 8.0, 6001)
    offset, speed = (np.array(v) for v in zip(*(path.at(x) for x in t)))
    assert (offset[0], speed[0]) == pytest.approx((-LANE_WIDTH, 0.2))
    assert (offset[-1], speed[-1]) == pytest.approx((0.0, 0.0), abs=1e-9) and path.at(9.0) == pytest.approx((0, 0))
    np.testing.assert_allclose(np.gradient(offset, t), speed, atol=1e-3)  # the speed is the offset's rate
    acceleration = np.gradient(speed, t)
    assert abs(acceleration[0]) < 1e-2 and abs(acceleration[-1]) < 1e-2  # no jolt at either end
    assert np.abs(np.diff(acceleration)).max() < 1e-3  # nor anywhere in between
    assert 0.8 * LANE_WIDTH / 6.0 * 1.875 <= speed.max() <= 1.875 * LANE_WIDTH / 6.0  # the minimum-jerk peak
    assert path.over(8.0) and not path.over(7.9)


def _overtake(drivers: DriverDistribution, seconds: float = 14.0) -> tuple[np.ndarray, list[LaneChangePath]]:
    """The overtaking driver's lateral position [m] at 5 Hz in an overtake scene, and its lane-change paths."""
    preset = customise(get_preset("maad-v3"), drivers=drivers)
    env = make_env(preset)
    scene = {"layout": "overtake", "behaviour": None, "intensity": 0.0, "onset": 0.0, "behaviour_duration": None}
    env.reset(seed=3, options={"config": {**base_config(preset), "duration": seconds, "scene": scene}})
    subject = env.road.vehicles[0]
    y, paths = [], []
    for _ in range(int(seconds * preset.policy_frequency)):
        env.advance()
        y.append(subject.position[1])
        if subject.lane_change_path is not None and subject.lane_change_path not in paths:
            paths.append(subject.lane_change_path)
    env.close()
    return np.array(y), paths


def test_a_rollouts_lane_change_is_human_and_highway_envs_is_not():
    soon = replace(HUMAN_DRIVERS, first_decision=1.0, slowdown_interval=None)  # pulls out at once
    y, paths = _overtake(soon)
    vy = np.diff(y) * 5.0
    assert len(paths) == 1 and np.ptp(y) > 0.8 * LANE_WIDTH  # one lane change, across the lane
    low, high = soon.lane_change_duration_range
    assert low <= paths[0].duration <= high
    peak = int(np.argmax(np.abs(vy)))
    towards = np.sign(vy[peak]) * vy > 0
    start = peak - np.argmin(towards[peak::-1]) + 1
    end = peak + np.argmin(towards[peak:]) - 1
    assert 0.75 * paths[0].duration <= (end - start + 1) / 5.0 <= paths[0].duration + 0.6  # the whole movement
    assert 0.6 <= np.abs(vy).max() <= 1.875 * LANE_WIDTH / paths[0].duration + 0.3
    assert np.abs(np.diff(vy)).max() < 0.35  # [m/s per 0.2 s step]: smooth
    y2, paths2 = _overtake(replace(DriverDistribution(), first_decision=1.0))  # highway-env's controller
    vy2 = np.diff(y2) * 5.0
    assert not paths2 and np.abs(vy2).max() > 3.0 and np.abs(np.diff(vy2)).max() > 1.0


def test_lane_changes_of_a_generated_tiny_dataset_begin_through_the_episode(realism):
    shares = {}
    for version, episodes in (("tiny-v2", 30), ("tiny-v3", 60)):  # v3 changes lanes less often: more episodes
        preset = customise(get_preset(version), train_episodes=episodes, val_episodes=0, test_normal_episodes=0)
        train = generate_tables(customise(preset, behaviours=()), seed=0, progress=False)["train"]
        changes = realism.lane_changes(train, preset.dt)
        assert len(changes) >= 15
        shares[version] = (changes["start"] < 2.0).mean()
        if version == "tiny-v3":
            assert changes["start"].max() > 8.0
    assert shares["tiny-v2"] >= 0.8 and shares["tiny-v3"] <= 0.3


def test_tiny_v2_regenerates_byte_for_byte_from_its_frozen_config(tmp_path):
    meta = generate(get_preset("tiny-v2"), seed=0, out=tmp_path / "v2", progress=False)
    assert meta["content_hash"] == TINY_V2_SEED0
    assert not {"class_duration_scale"} & set(meta["config"])
    assert not {"lane_change_duration", "first_decision", "slowdown_interval"} & set(meta["config"]["drivers"])
    again = generate(preset_from_config(meta["config"]), seed=0, out=tmp_path / "again", progress=False)
    assert again["content_hash"] == TINY_V2_SEED0
    assert (tmp_path / "v2" / "meta.json").read_bytes() == (tmp_path / "again" / "meta.json").read_bytes()


@pytest.mark.parametrize("preset", V3, ids=lambda p: p.id)
def test_the_normal_splits_of_the_v3_presets_hold_no_anomaly(preset):
    tasks = episode_tasks(preset, 0)
    assert all(t.behaviour == "normal" for t in tasks if t.split in ("train", "val"))
    assert {t.behaviour for t in tasks if t.split == "test"} == {"normal", *preset.behaviours}


@pytest.mark.parametrize("name, episodes", [("maad-v3", 12), ("traffic-v3", 1)])
def test_normal_v3_driving_shows_none_of_the_anomalies_signs(realism, name, episodes):
    preset = customise(get_preset(name), train_episodes=episodes, val_episodes=0, test_normal_episodes=0)
    train = realism.with_steps(generate_tables(customise(preset, behaviours=()), 0, progress=False)["train"], 0.2)
    assert (train["label"] == NORMAL).all() and (train["behavior"] == "normal").all()
    assert not train["crashed"].any() and train["on_road"].all()  # no skid into anyone, no leaving the road
    eastbound = np.where(train["lane_from"] == "e0", 1.0, -1.0)
    assert (np.cos(train["heading"]) * eastbound > 0.9).all()  # nobody against the traffic
    assert realism.time_headways(train).min() > 0.6  # the gentlest tailgater's gap
    if name == "maad-v3":  # (dense traffic brakes harder where its drivers are spawned 25 m apart, as in v2)
        acceleration = realism.decelerations(train, preset.dt)
        assert acceleration.min() > -3.4 and acceleration.max() < 3.4  # comfortable (AASHTO: 3.4 m/s2)
        assert realism.slowest_speeds(train).min() < 10.0  # slowdowns reach slow traffic


def test_braking_ends_at_a_standstill_where_highway_envs_cars_roll_backwards():
    speeds = {}
    for floor in (None, 0.0):  # a long squeeze brings the car pushed aside to a halt
        drivers = replace(HUMAN_DRIVERS, min_speed=floor)
        preset = customise(get_preset("maad-v3"), train_episodes=0, val_episodes=0, test_normal_episodes=0)
        preset = customise(preset, behaviours=("pushing_aside",), test_per_class=6, drivers=drivers)
        test = generate_tables(preset, 0, progress=False)["test"]
        speeds[floor] = test.loc[test["behavior"] == "normal", "speed"]  # the cars pushed aside (the pusher's
    assert speeds[None].min() < -1.0 and speeds[0.0].min() == 0.0  # own commands may reverse it)


@pytest.mark.parametrize(
    "changes, named",
    [
        ({"lane_change_duration": 0.0}, "lane_change_duration"),
        ({"lane_change_duration": -6.0}, "lane_change_duration"),
        ({"lane_change_duration": float("nan")}, "lane_change_duration"),
        ({"lane_change_duration": float("inf")}, "lane_change_duration"),
        ({"lane_change_duration_range": (12.0, 3.0)}, "lane_change_duration_range"),
        ({"lane_change_duration_range": (0.0, 12.0)}, "lane_change_duration_range"),
        ({"lane_change_duration_range": (float("nan"), 12.0)}, "lane_change_duration_range"),
        ({"lane_change_duration_log_std": -0.1}, "lane_change_duration_log_std"),
        ({"first_decision": -1.0}, "first_decision"),
        ({"min_speed": -0.5}, "min_speed"),
        ({"slowdown_interval": 0.0}, "slowdown_interval"),
        ({"slowdown_speed": (16.0, 2.0)}, "slowdown_speed"),
    ],
)
def test_out_of_range_normal_traffic_parameters_are_one_line_naming_them(changes, named):
    with pytest.raises(ValueError, match=named) as raised:
        replace(HUMAN_DRIVERS, **changes)
    assert "\n" not in str(raised.value)
    config = get_preset("tiny-v3").to_dict()
    config["drivers"] = {**config["drivers"], **changes}
    with pytest.raises(UserError, match=named) as raised:
        preset_from_config(json.loads(json.dumps(config)))  # a custom preset, as JSON writes it
    assert "\n" not in str(raised.value)


@pytest.mark.parametrize(
    "values, named",
    [
        (["0", "3", "12"], "lane_change_duration \\(--lane-change-duration\\) must be a finite number > 0"),
        (["nan", "3", "12"], "lane_change_duration "),
        (["6", "12", "3"], "lane_change_duration_range \\(--lane-change-duration\\) must be a \\(low, high\\) pair"),
    ],
)
def test_cli_lane_change_duration_out_of_range_is_one_line(tmp_path, capsys, values, named):
    out = tmp_path / "ds"
    argv = ["generate", "--preset", "tiny", "--out", str(out), "--no-progress", "--lane-change-duration", *values]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(named, err[0]), err
    assert not out.exists()
