"""Closed loop: reactive / passive ego rules, the divider, and closed_loop_eval's figures and determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from envs.divided_highway import DividedHighwayEnv
from envs.road import EASTBOUND, WESTBOUND
from policies.behaviour import get_behaviour
from policies.ego import ACTIONS, PassiveEgo, ReactiveEgo, ttc_ahead
from saber_sim.cli import main
from saber_sim.closed_loop import MODES, TARGET_SPEEDS, closed_loop_eval, closed_loop_markdown
from saber_sim.data.presets import get_preset
from saber_sim.models.cvm import CVM

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
SUMMARY_KEYS = {
    "episodes",
    "detected",
    "detection_delay",
    "false_alarms_per_hour",
    "collision_rate",
    "min_ttc",
    "mean_min_ttc",
}


def _scene(ego_lane: int, others: list[tuple[tuple[str, str], int, float, float, int]]) -> DividedHighwayEnv:
    """An env holding only the agent ego at x = 100 m, 22 m/s, in eastbound lane ``ego_lane``, and ``others``.

    ``others``: ``(edge, lane id, x [m], speed [m/s], vid)``; vehicles drive along their lane.
    """
    env = DividedHighwayEnv(
        config={"ego": "agent", "action": {"type": "DiscreteMetaAction", "target_speeds": list(TARGET_SPEEDS)}}
    )
    env.reset(seed=0)
    road = env.road
    lane = road.network.get_lane((*EASTBOUND, ego_lane))
    ego = env.action_type.vehicle_class(road, lane.position(100.0, 0.0), lane.heading_at(100.0), 22.0)
    road.vehicles = [ego]
    for edge, lane_id, x, speed, vid in others:
        lane = road.network.get_lane((*edge, lane_id))
        s = lane.local_coordinates(np.array([x, 0.0]))[0]
        v = Vehicle(road, lane.position(s, 0.0), lane.heading_at(s), speed)
        v.vid = vid
        road.vehicles.append(v)
    env.controlled_vehicles = [ego]
    return env


def test_ttc_ahead_is_gap_over_closing_speed():
    env = _scene(1, [(EASTBOUND, 1, 150.0, 12.0, 7), (EASTBOUND, 0, 110.0, 0.0, 8)])
    gap = 50.0 - Vehicle.LENGTH
    assert ttc_ahead(env.road, env.vehicle) == pytest.approx(gap / (22.0 - 12.0))
    opening = _scene(1, [(EASTBOUND, 1, 150.0, 30.0, 7)])
    assert ttc_ahead(opening.road, opening.vehicle) == np.inf


def test_reactive_ego_moves_away_from_a_flagged_vehicle_ahead_passive_ignores_it():
    env = _scene(1, [(EASTBOUND, 1, 150.0, 22.0, 7)])
    scores, threshold = {7: 5.0}, 1.0
    calm = PassiveEgo().act(env, {}, threshold)
    assert calm == ACTIONS["FASTER"]  # toward the 25 m/s cruise speed
    assert PassiveEgo().act(env, scores, threshold) == calm
    assert ReactiveEgo().act(env, {7: 0.5}, threshold) == calm  # below the threshold
    assert ReactiveEgo().act(env, scores, threshold) == ACTIONS["LANE_LEFT"]
    # the other lane is taken: it slows instead (and keeps slowing toward its reaction speed)
    blocked = _scene(1, [(EASTBOUND, 1, 150.0, 22.0, 7), (EASTBOUND, 0, 105.0, 22.0, 8)])
    assert ReactiveEgo().act(blocked, scores, threshold) == ACTIONS["SLOWER"]
    assert PassiveEgo().act(blocked, scores, threshold) == ACTIONS["FASTER"]


def test_reactive_ego_never_targets_the_other_carriageway():
    ego = ReactiveEgo()
    # ego next to the divider, flagged vehicle in the lane to its right: no lane change, it slows
    env = _scene(0, [(EASTBOUND, 1, 140.0, 22.0, 7)])
    assert ego.act(env, {7: 5.0}, 1.0) == ACTIONS["SLOWER"]
    # wrong-side vehicle in the westbound fast lane: it moves right, away from the divider
    env = _scene(0, [(WESTBOUND, 0, 140.0, 22.0, 7)])
    assert ego.neighbour_lanes(env)[0] is None
    assert ego.act(env, {7: 5.0}, 1.0) == ACTIONS["LANE_RIGHT"]
    # driven for a while with everything flagged, the ego stays on its own edge
    env = _scene(1, [(EASTBOUND, 0, 160.0, 20.0, 7), (WESTBOUND, 0, 180.0, 25.0, 8), (EASTBOUND, 1, 200.0, 18.0, 9)])
    for _ in range(30):
        lane_id = env.vehicle.lane_index[2]
        action = ego.act(env, {7: 5.0, 8: 5.0, 9: 5.0}, 1.0)
        assert not (action == ACTIONS["LANE_LEFT"] and lane_id == 0)
        env.step(action)
        assert env.vehicle.target_lane_index[:2] == EASTBOUND and env.vehicle.lane_index[:2] == EASTBOUND


@pytest.fixture(scope="module")
def tiny_report():
    kw = dict(
        preset=get_preset("tiny"),
        behaviours=("wrong_way",),
        episodes_per_class=1,
        normal_episodes=1,
        seed=3,
        background_vehicles=2,
        threshold=0.5,
    )
    return closed_loop_eval(CVM(), **kw), closed_loop_eval(CVM(), **kw)


def test_closed_loop_eval_reports_every_figure_deterministically(tiny_report):
    report, again = tiny_report
    assert json.dumps(report, sort_keys=True) == json.dumps(again, sort_keys=True)
    json.dumps(report, allow_nan=False)
    assert report["threshold"] == 0.5 and report["model"] == "cvm"
    for part in (report["classes"]["wrong_way"], report["normal"], report["overall"]):
        assert set(part) == set(MODES)
        for mode in MODES:
            assert set(part[mode]) == SUMMARY_KEYS and part[mode]["episodes"] == 1
            assert 0.0 <= part[mode]["collision_rate"] <= 1.0
    assert report["normal"]["passive"]["false_alarms_per_hour"] >= 0.0
    assert report["classes"]["wrong_way"]["passive"]["false_alarms_per_hour"] is None
    assert report["overall"]["passive"]["false_alarms_per_hour"] == report["normal"]["passive"]["false_alarms_per_hour"]
    assert 0.0 <= report["classes"]["wrong_way"]["passive"]["detected"] <= 1.0
    table = closed_loop_markdown(report)
    assert "| wrong_way | 1 |" in table and "| normal | 1 |" in table and "| overall | 1 |" in table


def test_reactive_and_passive_runs_share_their_scenes(tiny_report):
    episodes = tiny_report[0]["episodes"]
    assert len(episodes) == 4
    for i in (0, 1):
        pair = [e for e in episodes if e["episode"] == i]
        assert {e["mode"] for e in pair} == set(MODES)
        assert pair[0]["start"] == pair[1]["start"] and pair[0]["env_seed"] == pair[1]["env_seed"]
    assert episodes[0]["start"] != episodes[2]["start"]


def test_cli_closed_loop_cvm(tmp_path, capsys):
    code = main(
        [
            "closed-loop",
            "--model",
            "cvm",
            "--preset",
            "tiny",
            "--episodes",
            "1",
            "--normal-episodes",
            "0",
            "--behaviours",
            "tailgating",
            "--background-vehicles",
            "1",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    assert "| tailgating | 1 |" in capsys.readouterr().out
    report = json.loads((tmp_path / "closed_loop.json").read_text())
    assert report["threshold"] > 0 and report["normal"]["passive"]["episodes"] == 0
    assert main(["closed-loop", "--model", "cvm", "--behaviours", "nope"]) == 2
    assert main(["closed-loop", "--checkpoint", str(tmp_path), "--preset", "tiny"]) == 2


def test_stress_section_runs_the_plug_in_closed_loop(monkeypatch):
    from saber_sim import stress
    from saber_sim.closed_loop import closed_loop_section, register_stress_section

    monkeypatch.setattr(stress, "REPORT_SECTIONS", {})
    register_stress_section()
    assert stress.REPORT_SECTIONS == {"closed_loop": closed_loop_section}
    preset = stress.stress_preset(get_preset("tiny"), "tailgating", episodes=1, normal_episodes=0)
    detector = CVM()
    detector.threshold_ = 0.5
    run = stress.StressRun(
        checkpoint=None,
        detector=detector,
        behaviour=get_behaviour("tailgating"),
        preset=preset,
        entropy=stress.episode_entropy(0),
        episodes=None,
        scores=None,
    )
    section = closed_loop_section(run)
    assert list(section["classes"]) == ["tailgating"] and section["classes"]["tailgating"]["passive"]["episodes"] == 1


def test_stress_cli_reports_closed_loop_figures_when_asked(tiny_dataset, tmp_path, monkeypatch):
    import json

    import saber_sim.stress as stress
    from saber_sim.cli import main
    from saber_sim.training import train_run

    monkeypatch.setattr(stress, "REPORT_SECTIONS", {})  # keep the opt-in section out of other tests
    run = train_run("cvm", tiny_dataset, tmp_path / "cvm", progress=False)
    out = tmp_path / "stress"
    assert (
        main(
            [
                "stress",
                "--checkpoint",
                str(run),
                "--anomaly",
                "policies.extra_anomalies:SuddenBraking",
                "--episodes",
                "1",
                "--normal-episodes",
                "1",
                "--closed-loop",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    report = json.loads((out / "metrics.json").read_text())
    closed = report["closed_loop"]
    assert set(closed["classes"]) == {"sudden_braking"} and {"reactive", "passive"} <= set(closed["overall"])
    assert "| sudden_braking |" in (out / "closed_loop.md").read_text()
