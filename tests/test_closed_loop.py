"""Closed loop: ego rules, placements that endanger the ego, the oracle, online = offline drives, the report, CLI."""

from __future__ import annotations

import copy
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import CLOSED_LOOP_SIZES
from highway_env.vehicle.kinematics import Vehicle

from envs.divided_highway import DividedHighwayEnv
from envs.road import EASTBOUND, WESTBOUND
from policies.behaviour import EgoPlacement
from policies.ego import ACCELERATION_RANGE, SETTLED, PassiveEgo, ReactiveEgo, in_lane, leader
from saber_sim.cli import main
from saber_sim.data.generator import generate
from saber_sim.data.presets import MAAD_CLASSES, customise, get_preset
from saber_sim.models.cvm import CVM
from saber_sim.online import AnomalyScoreWrapper
from saber_sim.online.alarms import AlarmRule
from saber_sim.online.closed_loop import closed_loop_compare, closed_loop_eval, summary
from saber_sim.online.closed_loop.cache import source_files
from saber_sim.online.closed_loop.drive import Setup, branched_drives, drive, recorder_of, run_drives
from saber_sim.online.closed_loop.episodes import plan
from saber_sim.online.closed_loop.measures import scores_by_step, warned_at_all
from saber_sim.online.closed_loop.report import OUTPUTS, closed_loop_markdown, comparison_markdown
from saber_sim.online.closed_loop.warnings import WARNINGS, Oracle, Unwarned, Watch, live_scorer, oracle_warning
from saber_sim.scoring import score_table

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _scene(
    ego_lane: int, others: list[tuple[tuple[str, str], int, float, float, int]], heading: float = 0.0
) -> DividedHighwayEnv:
    """An env holding only the agent ego at x = 100 m, 22 m/s, in eastbound lane ``ego_lane``, and ``others``.

    ``others``: ``(edge, lane id, x [m], speed [m/s], vid)``; vehicles drive along their lane, the first one
    turned by ``heading`` [rad] (positive: to its right).
    """
    env = DividedHighwayEnv(config={"ego": "agent", "action": dict(ReactiveEgo.action)})
    env.reset(seed=0)
    road = env.road
    lane = road.network.get_lane((*EASTBOUND, ego_lane))
    ego = env.action_type.vehicle_class(road, lane.position(100.0, 0.0), lane.heading_at(100.0), 22.0)
    road.vehicles = [ego]
    for i, (edge, lane_id, x, speed, vid) in enumerate(others):
        lane = road.network.get_lane((*edge, lane_id))
        s = lane.local_coordinates(np.array([x, 0.0]))[0]
        v = Vehicle(road, lane.position(s, 0.0), lane.heading_at(s) + (heading if i == 0 else 0.0), speed)
        v.vid = vid
        road.vehicles.append(v)
    env.controlled_vehicles = [ego]
    return env


def _acceleration(action: np.ndarray) -> float:
    """[m/s2] the acceleration a built-in ego's action asks for."""
    lo, hi = ACCELERATION_RANGE
    return lo + (float(action[0]) + 1.0) / 2.0 * (hi - lo)


def _target(env) -> int:
    """The lane id the ego steers for, checked to lie on its own (eastbound) carriageway."""
    assert env.vehicle.target_lane_index[:2] == EASTBOUND
    return env.vehicle.target_lane_index[2]


# -- ego rules --------------------------------------------------------------------------------
def test_the_leader_is_the_nearest_vehicle_ahead_in_the_lane_driving_its_way():
    env = _scene(1, [(EASTBOUND, 1, 150.0, 12.0, 7), (EASTBOUND, 0, 110.0, 0.0, 8), (EASTBOUND, 1, 180.0, 12.0, 9)])
    ahead, gap = leader(env.road, env.vehicle)
    assert ahead.vid == 7 and gap == pytest.approx(50.0 - Vehicle.LENGTH)
    wrong_way = _scene(1, [(WESTBOUND, 1, 150.0, 22.0, 7)])
    wrong_way.road.vehicles[1].position[1] = 7.0  # in the ego's lane, heading against it
    assert leader(wrong_way.road, wrong_way.vehicle) is None


def test_a_built_in_ego_drives_with_continuous_actions_its_env_accepts():
    env = DividedHighwayEnv(config={"ego": "agent", "action": dict(PassiveEgo.action)})
    env.reset(seed=0)
    action = PassiveEgo().act(env)
    assert env.action_space.contains(action) and action.dtype == np.float32
    assert PassiveEgo.action["acceleration_range"] == list(ACCELERATION_RANGE) == [-8.0, 4.0]


def test_passive_ego_cruises_within_comfort_bounds_and_warnings_change_nothing():
    env = _scene(1, [(EASTBOUND, 1, 150.0, 22.0, 7)])
    calm = PassiveEgo().act(env)
    assert 0.0 < _acceleration(calm) <= 2.0 + 1e-6  # toward the 25 m/s cruise speed, at most comfortably
    assert np.array_equal(PassiveEgo().act(env, {7}), calm)
    assert np.array_equal(ReactiveEgo().act(env, {8}), calm)  # another vehicle's alarm: normal driving
    stopped = _scene(1, [(EASTBOUND, 1, 120.0, 0.0, 7)])  # a stopped car 15 m ahead
    assert _acceleration(PassiveEgo().act(stopped)) == pytest.approx(-3.5)  # no harder than an ACC brakes


def test_passive_ego_does_not_brake_for_oncoming_traffic():
    env = _scene(0, [(WESTBOUND, 0, 150.0, 22.0, 7)])
    env.road.vehicles[1].position[1] = 3.0  # a wrong-way car in the ego's lane, 50 m ahead
    assert in_lane(env.vehicle.lane, env.road.vehicles[1].position)
    assert _acceleration(PassiveEgo().act(env)) > 0.0


def test_reactive_ego_holds_back_behind_an_alarmed_vehicle_ahead_and_brakes_to_a_stop_for_a_stopped_one():
    env = _scene(1, [(EASTBOUND, 1, 150.0, 22.0, 7)])  # 45 m ahead, same speed: inside a 2.5 s headway
    held = ReactiveEgo().act(env, {7})
    assert -3.5 - 1e-6 <= _acceleration(held) < 0.0 and _target(env) == 1  # eases off, keeps its lane
    beside_lane = _scene(1, [(EASTBOUND, 0, 120.0, 18.0, 7)])  # in the lane beside, slower: not passed
    assert _acceleration(ReactiveEgo().act(beside_lane, {7})) < 0.0
    assert _acceleration(PassiveEgo().act(beside_lane, {7})) > 0.0
    stopped = _scene(1, [(EASTBOUND, 1, 125.0, 0.0, 7), (EASTBOUND, 0, 100.0, 22.0, 8)])  # no lane to move to
    assert _acceleration(ReactiveEgo().act(stopped, {7})) == pytest.approx(ACCELERATION_RANGE[0])


def test_a_built_in_ego_braking_to_a_stop_stays_at_a_standstill():
    env = _scene(1, [(EASTBOUND, 0, 100.0, 22.0, 7)])  # a warned car beside, no lane to move to: full braking
    ego, lane, speeds = ReactiveEgo(), env.road.network.get_lane((*EASTBOUND, 0)), []
    chaser = env.road.vehicles[1]
    for _ in range(40):  # 8 s; the car is held level with the ego and 1.2 m over towards it, as a pusher
        chaser.position, chaser.speed = (
            lane.position(lane.local_coordinates(env.vehicle.position)[0], 1.2),
            env.vehicle.speed,
        )
        env.action_type.act(ego.act(env, {7}))
        env.advance()
        speeds.append(float(env.vehicle.speed))
    assert speeds[-1] == pytest.approx(0.0, abs=1e-9) and min(speeds) > -1e-9  # highway-env's cars roll back


def test_reactive_ego_passes_behind_a_car_crossing_its_lane_ahead():
    env = _scene(1, [(EASTBOUND, 0, 115.0, 15.0, 7)], heading=0.3)  # slower, ahead, cutting across to the right
    env.road.vehicles[1].position[1] = 5.5  # over the line: the lane it leaves is free
    action = ReactiveEgo().act(env, {7})
    assert _target(env) == 0 and _acceleration(action) < 0.0


def test_reactive_ego_drops_behind_an_alarmed_vehicle_beside_it_or_moves_away_from_it():
    for x in (97.0, 104.0):  # level, the ego 3 m ahead or 4 m behind, no lane to flee to
        beside = _scene(1, [(EASTBOUND, 0, x, 22.0, 7)])
        assert _acceleration(ReactiveEgo().act(beside, {7})) == pytest.approx(ACCELERATION_RANGE[0])
        assert _target(beside) == 1
    room = _scene(0, [(EASTBOUND, 1, 102.0, 22.0, 7)])  # the ego by the divider: nowhere further from it
    ReactiveEgo().act(room, {7})
    assert _target(room) == 0


def test_reactive_ego_moves_away_from_an_oncoming_car_or_brakes_to_a_stop():
    env = _scene(0, [(WESTBOUND, 0, 160.0, 25.0, 7)])
    env.road.vehicles[1].position[1] = 3.0  # the wrong-way car in the ego's lane, by the divider
    ego = ReactiveEgo()
    assert ego.neighbour_lanes(env)[0] is None
    ego.act(env, {7})
    assert _target(env) == 1  # to the right, away from it
    blocked = _scene(0, [(WESTBOUND, 0, 160.0, 25.0, 7), (EASTBOUND, 1, 105.0, 22.0, 8)])
    blocked.road.vehicles[1].position[1] = 3.0
    assert _acceleration(ReactiveEgo().act(blocked, {7})) == pytest.approx(ACCELERATION_RANGE[0])
    assert _target(blocked) == 0


def test_reactive_ego_lets_a_closing_car_behind_pass_once_and_never_brakes_for_it():
    env = _scene(1, [(EASTBOUND, 1, 80.0, 30.0, 7)])  # closing in from behind in the ego's lane
    ego = ReactiveEgo()
    assert _acceleration(ego.act(env, {7})) > 0.0 and _target(env) == 0  # out of its way, no braking
    followed = _scene(0, [(EASTBOUND, 0, 80.0, 30.0, 7)])  # it followed the ego into the left lane
    ego.act(followed, {7})
    assert _target(followed) == 0  # the ego does not run from it again
    ego.reset(followed)
    ego.act(followed, {7})
    assert _target(followed) == 1  # a new episode: it would
    blocked = _scene(1, [(EASTBOUND, 1, 80.0, 30.0, 7), (EASTBOUND, 0, 95.0, 22.0, 8)])  # left lane taken
    assert np.array_equal(ReactiveEgo().act(blocked, {7}), PassiveEgo().act(blocked))


def test_a_warned_vehicle_that_threatens_nothing_leaves_normal_driving_but_for_overtaking():
    far = _scene(1, [(WESTBOUND, 1, 150.0, 22.0, 7)])  # on the other carriageway, two lanes and the divider away
    assert np.array_equal(ReactiveEgo().act(far, {7}), PassiveEgo().act(far))
    slow = _scene(1, [(EASTBOUND, 1, 142.0, 15.0, 8), (WESTBOUND, 1, 150.0, 22.0, 7)])
    PassiveEgo().act(slow)
    assert _target(slow) == 0  # the passive ego overtakes the slow leader
    slow = _scene(1, [(EASTBOUND, 1, 142.0, 15.0, 8), (WESTBOUND, 1, 150.0, 22.0, 7)])
    ReactiveEgo().act(slow, {7})
    assert _target(slow) == 1  # warned of anything near, it does not


def test_passive_ego_overtakes_a_slow_leader_and_holds_its_lane_otherwise():
    slow = _scene(1, [(EASTBOUND, 1, 142.0, 15.0, 7)])  # 37 m ahead: within 40 m
    action = PassiveEgo().act(slow)
    assert _target(slow) == 0 and action[1] < 0.0  # steering left, toward the divider
    left = _scene(0, [])
    assert _acceleration(PassiveEgo().act(left)) > 0.0 and _target(left) == 0  # no keep-right move


def test_a_lane_change_is_under_way_until_the_ego_settles_in_its_target_lane():
    env = _scene(1, [(EASTBOUND, 1, 142.0, 15.0, 7)])
    ego = PassiveEgo()
    for _ in range(30):
        env.step(ego.act(env))
        assert _target(env) in (0, 1)
    assert env.vehicle.lane_index[2] == 0 and not ego.changing_lane(env)
    assert abs(env.vehicle.lane.local_coordinates(env.vehicle.position)[1]) < SETTLED


def test_reactive_ego_never_targets_the_other_carriageway():
    ego = ReactiveEgo()
    env = _scene(1, [(EASTBOUND, 0, 160.0, 20.0, 7), (WESTBOUND, 0, 180.0, 25.0, 8), (EASTBOUND, 1, 200.0, 18.0, 9)])
    for _ in range(30):
        env.step(ego.act(env, {7, 8, 9}))
        _target(env)
        assert env.vehicle.lane_index[:2] == EASTBOUND


# -- placements -------------------------------------------------------------------------------
def _closest_approach(setup: Setup, episode, severe: bool = True) -> float:
    """[m] closest centre distance between the acting vehicle and a passive ego from onset on."""
    env = DividedHighwayEnv(config=setup.env_config(PassiveEgo()))
    config = copy.deepcopy(episode.env_config())
    if severe:
        config["scene"]["intensity"] = 1.0
    env.reset(seed=episode.env_seed, options={"config": config})
    ego, closest = PassiveEgo(), np.inf
    for _ in range(int(config["duration"] * 5)):
        if env.scene["onset"] is not None and env.time >= env.scene["onset"]:
            acting = env.road.vehicles[0]
            closest = min(closest, float(np.linalg.norm(acting.position - env.vehicle.position)))
        if env.vehicle.crashed:
            break
        env.action_type.act(ego.act(env))
        env.advance()
    return closest


@pytest.mark.parametrize("behaviour", MAAD_CLASSES)
def test_every_class_puts_its_acting_vehicle_in_the_way_of_a_passive_ego(behaviour):
    """Severe episodes: the acting vehicle comes within two and a half car lengths of the ego after onset (four
    episodes: an aggressive overtaker whose driver decides late to pass may not reach its situation in time)."""
    setup = Setup(get_preset("maad"), (CVM(),), background_vehicles=0)
    episodes = plan(setup.preset, [behaviour], 4, 0.0, 1, "anomaly")
    assert min(_closest_approach(setup, ep) for ep in episodes) < 2.5 * Vehicle.LENGTH


def test_partner_placement_makes_the_ego_the_victim():
    setup = Setup(get_preset("maad"), (CVM(),), background_vehicles=0)
    ep = plan(setup.preset, ["pushing_aside"], 1, 0.0, 0, "anomaly")[0]
    env = DividedHighwayEnv(config=setup.env_config(PassiveEgo()))
    env.reset(seed=ep.env_seed, options={"config": ep.env_config()})
    acting = env.road.vehicles[0]
    assert acting.behaviour.partner is env.vehicle and env.scene["partner_vid"] == -1
    assert len(env.road.vehicles) == 2  # the ego took the partner's slot


def test_a_placement_that_cannot_be_honoured_is_a_clear_error():
    setup = Setup(get_preset("maad"), (CVM(),), background_vehicles=0)
    ep = plan(setup.preset, ["skidding"], 1, 0.0, 0, "anomaly")[0]
    config = copy.deepcopy(ep.env_config())
    config["scene"]["ego_placement"] = EgoPlacement(ahead=(5000.0, 6000.0)).to_dict()
    env = DividedHighwayEnv(config=setup.env_config(PassiveEgo()))
    with pytest.raises(ValueError, match="skidding: its ego placement .* finds no clear spot"):
        env.reset(seed=ep.env_seed, options={"config": config})


def test_oracle_is_warned_about_the_acting_vehicle_from_onset_on():
    setup = Setup(get_preset("maad"), (CVM(),), background_vehicles=1)
    ep = plan(setup.preset, ["wrong_way"], 1, 0.0, 0, "anomaly")[0]
    seen = []

    class Spy(Oracle):
        def update(self, env, t):
            seen.append((env.time, oracle_warning(env)))
            return super().update(env, t)

    drive(DividedHighwayEnv(config=setup.env_config(ReactiveEgo())), ReactiveEgo(), ep, Spy())
    onset = ep.config["scene"]["onset"]
    first = next(t for t, w in seen if w)
    assert first == pytest.approx(np.ceil(onset * 5 - 1e-9) / 5)  # the first policy step at or after onset
    assert all(w == {0} for t, w in seen if t >= first) and not any(w for t, w in seen if t < first)


def alarm_drive(env, ego, episode, detector, rule, block, delay=0):
    """One episode warned by ``detector``'s alarms under ``rule``, ``delay`` steps late, scored live at every step;
    and the watch that warned it."""
    watch = Watch(rule, delay)
    (drv,) = branched_drives(env, ego, episode, {0: live_scorer(detector, block)}, [watch], [0], {0: {}})
    return drv, watch


def test_the_recorded_drive_scored_offline_equals_the_live_scores_of_the_same_drive():
    """Same episode, an ego that ignores warnings: the recorded drive's causal scores equal the live scorer's."""
    setup = Setup(get_preset("maad"), (CVM(),), background_vehicles=2)
    ep = plan(setup.preset, ["staggering"], 1, 0.0, 2, "anomaly")[0]
    env = DividedHighwayEnv(config=setup.env_config(PassiveEgo()))
    offline = drive(env, PassiveEgo(), ep, Unwarned(), recorder_of(setup))
    _, vehicles = score_table(setup.detectors[0], offline.table, setup.preset.dt, causal=True)
    never = AlarmRule(0.0, 1e12, 1.0, {})
    again, live = alarm_drive(env, PassiveEgo(), ep, setup.detectors[0], never, setup.preset.block)
    assert offline.ego_id in set(offline.table["vehicle_id"])  # the ego is recorded: the others see it
    vehicles = vehicles[vehicles["vehicle_id"] != offline.ego_id]  # but it is not scored
    assert len(live.history) == offline.steps
    for t, (_, scores) in enumerate(live.history):
        expected = vehicles[(vehicles["t"] == t) & vehicles["score"].notna()]
        assert scores == pytest.approx(dict(zip(expected["vehicle_id"], expected["score"])))
    assert (again.steps, again.crashed, again.min_ttc) == (offline.steps, offline.crashed, offline.min_ttc)


def test_the_wrapper_scores_a_drive_as_the_live_scorer_does():
    setup = Setup(get_preset("maad"), (CVM(),), background_vehicles=2)
    ep = plan(setup.preset, ["tailgating"], 1, 0.0, 4, "anomaly")[0]
    never = AlarmRule(0.0, 1e12, 1.0, {})
    env = DividedHighwayEnv(config=setup.env_config(PassiveEgo()))
    drv, live = alarm_drive(env, PassiveEgo(), ep, setup.detectors[0], never, setup.preset.block)
    wrapper = AnomalyScoreWrapper(
        DividedHighwayEnv(config=setup.env_config(PassiveEgo())), setup.detectors[0], threshold=1.0, score_ego=False
    )
    _, info = wrapper.reset(seed=ep.env_seed, options={"config": ep.env_config()})
    for t in range(drv.steps - 1):
        assert info["vehicle_scores"] == pytest.approx(live.history[t][1])
        info = wrapper.step(PassiveEgo().act(wrapper))[4]


# -- the evaluation ---------------------------------------------------------------------------
TINY = dict(
    behaviours=("wrong_way", "tailgating"),
    episodes_per_class=1,
    false_alarms_per_hour=600.0,
    calibration_hours=0.01,
    per_regime=False,  # a minute of driving is too little to calibrate per regime
    normal_hours=0.005,
    seed=3,
    background_vehicles=1,
    rates=(300.0, 600.0, 1.0),
)


@pytest.fixture(scope="module")
def tiny_reports():
    preset = get_preset("tiny")
    return closed_loop_eval(CVM(), preset, **TINY), closed_loop_eval(CVM(), preset, **TINY, workers=2)


def test_closed_loop_eval_is_deterministic_with_any_worker_count(tiny_reports):
    serial, parallel = tiny_reports
    assert json.dumps(serial, sort_keys=True, allow_nan=False) == json.dumps(parallel, sort_keys=True)


def test_the_report_holds_every_figure(tiny_reports):
    report = tiny_reports[0]
    curve = {p["false_alarms_per_hour"]: p for p in report["operating_curve"]}
    assert set(curve) == {1.0, 300.0, 600.0}
    assert curve[1.0]["detected"] is None and curve[1.0]["needs_calibration_hours"] == pytest.approx(3.0)
    for r in (300.0, 600.0):
        assert {"false_alarms_per_hour", "detected", "mean_delay_s"} <= set(curve[r])
        assert 0.0 <= curve[r]["detected"] <= 1.0 and curve[r]["measured_false_alarms_per_hour"] >= 0.0
    assert curve[300.0]["threshold"] >= curve[600.0]["threshold"]  # a tighter budget, a higher threshold
    started = {b: c["started"] for b, c in report["classes"].items()}
    for r in (300.0, 600.0):  # the per-class shares add up to the overall one
        by_class = curve[r]["detected_by_class"]
        assert set(by_class) == set(report["classes"])
        hits = sum(by_class[b] * n for b, n in started.items() if n)
        assert hits / sum(started.values()) == pytest.approx(curve[r]["detected"])
    assert report["egos"] == ["reactive"]
    for c in (*report["classes"].values(), report["overall"]):
        for warning in WARNINGS:
            safety = c["reactive"][warning]
            assert {"collision_rate", "min_ttc", "ttc_below_1", "ttc_below_1_5"} <= set(safety)
            assert 0.0 <= safety["collision_rate"] <= 1.0
    assert "avoided_share" in report and report["alarm"]["calibration"]["preset"] == "tiny-v4"
    starts = {}
    for e in report["episodes"]:
        starts.setdefault(e["episode"], set()).add(e["env_seed"])
    assert all(len(seeds) == 1 for seeds in starts.values())  # every ego drives the same episode
    table = closed_loop_markdown(report)
    assert "| wrong_way" in table and "| overall |" in table and "needs 3 h of calibration" in table
    assert "| class | 300/h | 600/h |" in table


def test_bad_closed_loop_inputs_are_clear_errors():
    preset = get_preset("tiny")
    kw = {**TINY, "behaviours": ("wrong_way",)}
    for bad in (0.0, -2.0, float("nan"), 1e7):
        with pytest.raises(ValueError, match="false-alarms-per-hour must be a number"):
            closed_loop_eval(CVM(), preset, **{**kw, "false_alarms_per_hour": bad})
    with pytest.raises(ValueError, match="needs at least 3 h of calibration driving"):
        closed_loop_eval(CVM(), preset, **{**kw, "false_alarms_per_hour": 1.0})
    foreign = AlarmRule(0.1, 1.0, 1.0, {"fingerprint": "0" * 64, "detector": "saber-vae", "preset": "tiny-v4"})
    with pytest.raises(ValueError, match="calibrate one for this detector"):
        closed_loop_eval(CVM(), preset, **kw, alarm=foreign)


def test_cli_closed_loop_writes_its_outputs_and_guards_them(tmp_path, capsys, closed_loop_sizes):
    out = tmp_path / "cl"
    args = [
        "closed-loop",
        "--model",
        "cvm",
        "--preset",
        "tiny",
        "--episodes",
        "1",
        "--behaviours",
        "wrong_way",
        "--background-vehicles",
        "1",
        *closed_loop_sizes,
        "--rates",
        "600",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    assert "| wrong_way" in capsys.readouterr().out
    files = {p.name for p in out.iterdir()}
    assert files == set(OUTPUTS)
    rule = AlarmRule.load(out / "alarm.json")
    assert rule.false_alarms_per_hour == 600.0
    assert main(args) == 2 and "exists; pass --overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--alarm", str(out / "alarm.json")]) == 0  # the output's own rule, rewritten
    assert AlarmRule.load(out / "alarm.json") == rule
    kept = shutil.copy(out / "alarm.json", out / "my_rule.json")
    assert main([*args, "--overwrite", "--alarm", str(kept)]) == 2 and "holds the input" in capsys.readouterr().err
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("precious")
    assert main([*args[:-1], str(foreign), "--overwrite"]) == 2
    assert (foreign / "notes.txt").read_text() == "precious"
    assert main(["closed-loop", "--model", "cvm", "--behaviours", "nope"]) == 2
    assert main(["closed-loop", "--model", "cvm", "--false-alarms-per-hour", "0"]) == 2
    assert main(["closed-loop", "--checkpoint", str(tmp_path), "--preset", "tiny"]) == 2


def test_stress_cli_reports_closed_loop_figures_when_asked(tiny_dataset, tmp_path, closed_loop_sizes, monkeypatch):
    import saber_sim.online.closed_loop.report
    from saber_sim.offline.training import train_run

    run = train_run("cvm", tiny_dataset, tmp_path / "cvm", progress=False)
    out = tmp_path / "stress"
    argv = [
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
        *closed_loop_sizes,
        "--out",
        str(out),
        "--no-progress",
    ]

    def interrupted(*_):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:  # the last closed-loop file fails: nothing is published
        patch.setattr(saber_sim.online.closed_loop.report, "plot_safety_curve", interrupted)
        assert main(argv) == 130 and not out.exists()
    assert main(argv) == 0
    report = json.loads((out / "metrics.json").read_text())
    closed = report["closed_loop"]
    assert set(closed["classes"]) == {"sudden_braking"} and set(WARNINGS) <= set(closed["overall"]["reactive"])
    assert "| sudden_braking" in (out / "closed_loop.md").read_text() and (out / "alarm.json").is_file()


# -- egos, delays, several detectors, the cache ------------------------------------------------------
EGO_PLUGIN = """
from policies.ego import PassiveEgo


class Dawdler(PassiveEgo):
    name = "dawdler"

    def wanted_speed(self, env):
        return 20.0


class Raises(PassiveEgo):
    name = "raises"

    def act(self, env, warned=(), scores=None):
        raise RuntimeError("boom")


class Nothing(PassiveEgo):
    name = "nothing"

    def act(self, env, warned=(), scores=None):
        return None
"""


@pytest.fixture
def ego_plugins(tmp_path, monkeypatch):
    (tmp_path / "my_egos.py").write_text(EGO_PLUGIN)
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    import sys

    sys.modules.pop("my_egos", None)


def _cli(*extra: str) -> list[str]:
    return [
        "closed-loop",
        "--model",
        "cvm",
        "--preset",
        "tiny",
        "--episodes",
        "1",
        "--behaviours",
        "wrong_way",
        "--background-vehicles",
        "1",
        *CLOSED_LOOP_SIZES,
        "--rates",
        "600",
        "--no-progress",
        *extra,
    ]


def test_an_ego_plug_in_drives_beside_the_reactive_ego(ego_plugins, capsys):
    out = ego_plugins / "cl"
    assert main(_cli("--ego", "reactive", "my_egos:Dawdler", "--out", str(out))) == 0
    report = json.loads((out / "closed_loop.json").read_text())
    assert report["egos"] == ["reactive", "dawdler"]
    rows = [e for e in report["episodes"] if e["ego"] == "dawdler"]
    assert {e["warning"] for e in rows} == set(WARNINGS) and all(e["steps"] > 1 for e in rows)
    assert "| dawdler |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ("--ego", "my_egos:Raises"),
            r"ego 'raises' \(my_egos.Raises\): act\(\) raised RuntimeError: boom at my_egos.py",
        ),
        (("--ego", "my_egos:Nothing"), r"ego 'nothing' \(my_egos.Nothing\): act\(\) returned None, not an action"),
        (("--ego", "my_egos:Nope"), "no attribute 'Nope'.*Dawdler"),
        (("--ego", "reactive", "reactive"), r"egos \['reactive'\] are named twice"),
        (("--alarm-delay", "-1"), r"--alarm-delay must be a number of seconds in \[0, 60\]"),
        (("--alarm-delay", "nan"), "--alarm-delay must be a number of seconds"),
        (("--alarm-delay", "0.1"), "not a whole number of 0.2 s policy steps"),
        (("--reference-quantile", "1"), "--reference-quantile must lie between 0 and 1, got 1.0"),
        (("--reference-quantile", "nan"), "--reference-quantile must lie between 0 and 1, got nan"),
        (("--spike-share", "1"), r"--spike-share must lie in \[0, 1\) \(0: no spike limit\), got 1.0"),
        (("--spike-share", "-0.5"), r"--spike-share must lie in \[0, 1\)"),
    ],
)
def test_bad_egos_and_delays_are_one_line_errors(ego_plugins, capsys, args, message):
    assert main(_cli(*args)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(message, err[0]), err


def test_a_delayed_alarm_raises_the_warned_egos_delay_by_exactly_the_delay():
    setup = Setup(get_preset("maad"), (CVM(),), background_vehicles=1)
    ep = plan(setup.preset, ["wrong_way"], 1, 0.0, 0, "anomaly")[0]
    rule = AlarmRule(0.5, 5.0, 1.0, {})
    env = DividedHighwayEnv(config=setup.env_config(ReactiveEgo()))
    steps = {}
    for delay in (0, 5, 10):  # 0, 1 and 2 s
        drv, warning = alarm_drive(env, ReactiveEgo(), ep, setup.detectors[0], rule, setup.preset.block, delay)
        steps[delay] = warning.detection_step
        assert drv.detection_delay == pytest.approx(max(0.0, steps[delay] * setup.preset.dt - drv.onset))
    assert steps[0] is not None and steps[5] == steps[0] + 5 and steps[10] == steps[0] + 10
    report = closed_loop_eval(CVM(), get_preset("tiny"), **{**TINY, "behaviours": ("wrong_way",)}, alarm_delays=(0, 1))
    assert set(report["summary"]["reactive"]) == {"0.0", "1.0"}
    (check,) = report["delay_check"]["reactive"]
    assert (check["earlier_s"], check["later_s"]) == (0.0, 1.0)
    saved = json.loads(json.dumps(report))  # a saved report gives the figures of the run that wrote it
    assert summary.delay_check(saved, "reactive") == report["delay_check"]["reactive"]


DELAYS = (5, 5, 0, 10)  # [steps] the four rules' alarms 1, 1, 0 and 2 s late


RULES = [AlarmRule(0.5, threshold, 1.0, {}) for threshold in (1.0, 5.0, 20.0, 1e12)]  # CVM's: 3 warn, 1 never


@pytest.fixture
def advanced(monkeypatch):
    """A count of the simulated policy steps (``DividedHighwayEnv.advance`` calls)."""
    count = [0]
    advance = DividedHighwayEnv.advance

    def counted(self):
        count[0] += 1
        advance(self)

    monkeypatch.setattr(DividedHighwayEnv, "advance", counted)
    return count


def test_drives_simulated_as_one_while_warned_alike_equal_drives_from_the_start(advanced):
    setup = Setup(get_preset("tiny"), (CVM(),), background_vehicles=1)
    ego = ReactiveEgo()
    episodes = plan(setup.preset, ["wrong_way", "right_spreading"], 1, 0.0, 0, "anomaly")
    env = DividedHighwayEnv(config=setup.env_config(ego))
    rules = RULES

    def branched(watched):
        """The drives of ``(rule, delay, detector)`` s (two CVM objects), and the simulated steps they took."""
        advanced[0] = 0
        watches = [Watch(rule, delay) for rule, delay, _ in watched]
        scorers = {k: live_scorer(CVM(), setup.preset.block) for k in (0, 1)}
        of = [k for _, _, k in watched]
        drives = branched_drives(env, ego, ep, scorers, watches, of, {0: known, 1: known})
        return drives, advanced[0]

    block = setup.preset.block
    for ep in episodes:
        (unwarned,) = run_drives(setup, ego, "unwarned", [ep])
        assert warned_at_all(unwarned, 0, list(zip(rules, DELAYS))) == [True, True, True, False]
        known = scores_by_step(unwarned, 0)
        together, steps = branched([(rule, delay, 0) for rule, delay in zip(rules, DELAYS)])
        alone = [alarm_drive(env, ego, ep, CVM(), rule, block, delay)[0] for rule, delay in zip(rules, DELAYS)]
        assert [d.to_json() for d in together] == [d.to_json() for d in alone]
        assert together[3].to_json() == unwarned.to_json()  # never warned: the unwarned drive
        assert together[0].detection_delay is not None and together[0].to_json() != together[3].to_json()
        assert steps < unwarned.steps - 1 + sum(d.steps - 1 for d in alone[:3])  # the common stretch shared
        # the first rule again on the other detector (the same scores): warned alike, simulated once
        twice, again = branched([*((rule, delay, 0) for rule, delay in zip(rules, DELAYS)), (rules[0], DELAYS[0], 1)])
        assert [d.to_json() for d in twice] == [d.to_json() for d in (*together, together[0])]
        assert again == steps
        other = AlarmRule(0.5, 2.0, 1.0, {})  # a rule of the other detector only
        (mixed, _), (own, _) = (branched([(rules[1], 0, 0), (other, 0, 1)]), branched([(other, 0, 0)]))
        assert mixed[1].to_json() == own[0].to_json() == alarm_drive(env, ego, ep, CVM(), other, block)[0].to_json()


class _UntriedEgo(ReactiveEgo):
    """The reactive ego whose steps the closed loop may not try: its drives split at every warning that differs."""

    name = "untried"
    trial_acts = False


class _UnpicklableEgo(ReactiveEgo):
    """The reactive ego holding what pickle cannot compare: tried, never found to act alike."""

    name = "unpicklable"

    def reset(self, env) -> None:
        super().reset(env)
        self.hook = lambda: None


def test_drives_whose_ego_acts_alike_on_other_warnings_stay_one_simulation(advanced):
    setup = Setup(get_preset("tiny"), (CVM(),), background_vehicles=1)
    episodes = plan(setup.preset, ["wrong_way", "right_spreading", "tailgating"], 1, 0.0, 0, "anomaly")
    steps, drives = {}, {}
    for ego in (ReactiveEgo(), _UntriedEgo(), _UnpicklableEgo()):
        env = DividedHighwayEnv(config=setup.env_config(ego))
        steps[ego.name], drives[ego.name] = 0, []
        for ep in episodes:
            (unwarned,) = run_drives(setup, ego, "unwarned", [ep])
            watches = [Watch(rule, delay) for rule, delay in zip(RULES, DELAYS)]
            scorers = {0: live_scorer(CVM(), setup.preset.block)}
            known = {0: scores_by_step(unwarned, 0)}
            advanced[0] = 0
            drives[ego.name] += branched_drives(env, ego, ep, scorers, watches, [0] * len(watches), known)
            steps[ego.name] += advanced[0]
    assert [d.to_json() for d in drives["reactive"]] == [d.to_json() for d in drives["untried"]]
    assert [d.to_json() for d in drives["unpicklable"]] == [d.to_json() for d in drives["untried"]]
    assert steps["reactive"] < steps["untried"] == steps["unpicklable"]


def test_several_detectors_in_one_run_give_each_detectors_results_alone(tiny_reports):
    preset = get_preset("tiny")
    slow = CVM()
    slow.threshold_ = 5.0  # another detector's flag: the same drives, another rule
    both = closed_loop_compare([CVM(), slow], preset, **TINY)
    alone = [tiny_reports[0], closed_loop_compare([slow], preset, **TINY)[0]]  # CVM alone: the fixture's run
    assert json.dumps(both, sort_keys=True) == json.dumps(alone, sort_keys=True)
    ranking = comparison_markdown(both)
    assert ranking.count("| cvm | ") == 2 and "| cvm minus cvm | " in ranking


def test_cached_drives_give_the_fresh_results_and_a_stale_or_foreign_cache_is_refused(tmp_path):
    preset = get_preset("tiny")
    kw = {**TINY, "behaviours": ("wrong_way",)}
    fresh = closed_loop_eval(CVM(), preset, **kw)
    first = closed_loop_eval(CVM(), preset, **kw, cache=tmp_path / "cache")
    again = closed_loop_eval(CVM(), preset, **kw, cache=tmp_path / "cache")
    assert json.dumps(fresh, sort_keys=True) == json.dumps(first, sort_keys=True) == json.dumps(again, sort_keys=True)
    before = sorted(p.name for p in (tmp_path / "cache").iterdir())
    with pytest.raises(ValueError, match="caches drives of other settings.*seed differ.*another folder"):
        closed_loop_eval(CVM(), preset, **{**kw, "seed": 4}, cache=tmp_path / "cache")
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == before  # nothing lost
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("precious")
    with pytest.raises(ValueError, match="is not a saber-sim drive cache"):
        closed_loop_eval(CVM(), preset, **kw, cache=mine)
    assert (mine / "notes.txt").read_text() == "precious"


def test_the_cache_fingerprint_covers_the_simulation_and_not_the_reports():
    names = {str(p.relative_to(Path(__file__).parents[1])) for p in source_files()}
    simulation = {"envs/divided_highway.py", "policies/ego.py", "saber_sim/data/recorder.py"}
    assert simulation | {"saber_sim/online/safety.py", "saber_sim/online/closed_loop/drive.py"} <= names
    assert not names & {"saber_sim/online/closed_loop/report.py", "saber_sim/online/closed_loop/summary.py"}


def test_runs_of_different_presets_are_not_compared(tiny_dataset, tmp_path, capsys):
    from saber_sim.offline.training import train_run

    other = tmp_path / "other"
    few = dict(train_episodes=1, val_episodes=1, test_normal_episodes=1, behaviours=("wrong_way",))
    generate(customise(get_preset("tiny"), background_vehicles=2, **few), seed=0, out=other, progress=False)
    a = train_run("cvm", tiny_dataset, tmp_path / "a", progress=False)
    b = train_run("cvm", other, tmp_path / "b", progress=False)
    assert main(["closed-loop", "--checkpoint", str(a), str(b), "--no-progress"]) == 2
    assert "trained on different presets or settings" in capsys.readouterr().err
