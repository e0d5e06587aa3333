"""Avoidable danger: ego placements (meet, speed offset) and real rollouts where the oracle avoids what the unwarned
ego runs into."""

from __future__ import annotations

import numpy as np
import pytest

from envs.divided_highway import DividedHighwayEnv
from envs.layouts import Slot
from envs.placement import subject_spot
from envs.road import EASTBOUND, RoadGeometry, build_network
from policies.behaviour import DEFAULT_AHEAD, EgoPlacement, get_behaviour
from policies.driver import DriverDistribution
from policies.ego import ReactiveEgo, clearing_time, in_lane, least_gap, overlaps_lane
from saber_sim.data.presets import MAAD_CLASSES, get_preset
from saber_sim.online.closed_loop.drive import Drive, Setup, drive
from saber_sim.online.closed_loop.episodes import plan
from saber_sim.online.closed_loop.warnings import Oracle, Unwarned

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


# -- placements -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"ahead": (-10.0, -5.0), "meet": (2.0, 4.0), "speed_offset": (3.0, 6.0)}, "ahead .* or meet .*, not both"),
        ({"meet": (2.0, 4.0)}, "meet needs a closing speed"),
        ({"meet": (2.0, 4.0), "speed_offset": (-1.0, 2.0)}, "meet needs a closing speed"),
        ({"meet": (-1.0, 2.0), "speed_offset": (3.0, 6.0)}, r"meet must be >= 0 s"),
        ({"speed_offset": (3.0, float("nan"))}, r"speed_offset must be a finite \(low, high\) range \[m/s\]"),
        ({"meet": (4.0, 2.0), "speed_offset": (3.0, 6.0)}, r"meet must be a finite \(low, high\) range \[s\]"),
        ({"speed_offset": (0.0, 20.0)}, "speed_offset must lie within"),
        ({"slot": "partner", "speed_offset": (1.0, 2.0)}, "partner-slot ego drives the partner's slot"),
    ],
)
def test_a_placement_that_makes_no_sense_is_a_one_line_error(kwargs, message):
    with pytest.raises(ValueError, match=message) as err:
        EgoPlacement(**kwargs)
    assert "\n" not in str(err.value)


def test_placements_round_trip_and_older_dicts_still_load():
    new = EgoPlacement(lanes=(1,), speed_offset=(3.0, 6.0), meet=(2.5, 4.5), layouts=("opposite",))
    assert EgoPlacement.from_dict(new.to_dict()) == new
    old = {"slot": "subject", "lanes": [0], "ahead": [-40.0, -25.0], "oncoming": False, "layouts": None}
    assert EgoPlacement.from_dict(old) == EgoPlacement(ahead=(-40.0, -25.0))
    assert EgoPlacement().ahead is None and DEFAULT_AHEAD == (-40.0, -25.0)  # the default: following it


def _spots(placement: EgoPlacement, onset: float, n: int = 20):
    """``n`` spots for a subject 300 m along eastbound lane 0 at 22 m/s."""
    geo = RoadGeometry()
    params = DriverDistribution().sample(np.random.default_rng(0))
    subject = Slot(+1, 0, 300.0, params, start_speed=22.0)
    rng = np.random.default_rng(1)
    network = build_network(geo)
    return subject, [subject_spot(placement, subject, network, geo, onset, rng, [], "test") for _ in range(n)]


def test_meet_places_the_ego_level_with_the_acting_vehicle_that_long_after_onset_at_constant_speeds():
    placement = EgoPlacement(lanes=(1,), speed_offset=(3.0, 6.0), meet=(2.5, 4.5))
    subject, spots = _spots(placement, onset=5.0)
    for spot in spots:
        assert spot.lane_index == (*EASTBOUND, 1) and spot.cruise_speed == spot.speed
        closing = spot.speed - subject.speed
        assert 3.0 <= closing <= 6.0
        level = (subject.s - spot.s) / closing  # [s] from the start until the centres are level
        assert 2.5 - 1e-9 <= level - 5.0 <= 4.5 + 1e-9
    oncoming = EgoPlacement(lanes=(0,), oncoming=True, meet=(3.0, 4.0))
    subject, spots = _spots(oncoming, onset=5.0)
    length = RoadGeometry().length
    for spot in spots:  # westbound, s along its own lane: from x = length
        meet = (length - spot.s - subject.s) / (subject.speed + spot.speed)
        assert 3.0 - 1e-9 <= meet - 5.0 <= 4.0 + 1e-9


def test_every_dangerous_class_places_the_ego_by_a_time_to_conflict_or_a_distance():
    for name in ("right_spreading", "left_spreading", "skidding", "staggering"):
        placement = get_behaviour(name).ego
        assert placement.meet is not None and placement.speed_offset[0] > 0  # catching up, level after onset
    assert get_behaviour("wrong_way").ego.oncoming


# -- real rollouts ----------------------------------------------------------------------------
def _severe_drives(behaviour: str, episodes: int = 3, preset: str = "maad") -> list[tuple[Drive, Drive | None]]:
    """The first severe episodes of a class without background traffic: ``(unwarned, oracle)`` drives, the oracle
    driven where the unwarned ego was endangered (a collision or a TTC below 1 s)."""
    setup = Setup(get_preset(preset), (), background_vehicles=0)
    ego = ReactiveEgo()
    env = DividedHighwayEnv(config=setup.env_config(ego))
    out = []
    for ep in plan(setup.preset, [behaviour], episodes, 0.0, 0, "anomaly"):
        ep.config["scene"]["intensity"] = 1.0
        unwarned = drive(env, ego, ep, Unwarned())
        endangered = unwarned.crashed or unwarned.min_ttc < 1.0
        out.append((unwarned, drive(env, ego, ep, Oracle()) if endangered else None))
    return out


@pytest.mark.parametrize(
    "behaviour", ["pushing_aside", "right_spreading", "left_spreading", "skidding", "wrong_way", "staggering"]
)
def test_a_dangerous_placement_endangers_the_unwarned_ego_and_the_oracle_avoids_the_collision(behaviour):
    drives = _severe_drives(behaviour)
    endangered = [(u, o) for u, o in drives if o is not None]
    assert endangered, f"{behaviour}: no severe episode endangers the unwarned ego"
    assert any(u.crashed for u, _ in endangered)
    for unwarned, oracle in endangered:
        assert not oracle.crashed and oracle.min_ttc > unwarned.min_ttc


def test_leaving_the_road_still_endangers_the_unwarned_ego():
    """Leaving the road crosses the ego's lane within a second of onset: the oracle is not asserted to avoid it
    (measured by benchmarks/danger.py)."""
    assert all(o is not None for _, o in _severe_drives("off_road", episodes=2))


def test_on_maad_v3_the_reversing_pusher_hits_the_oracle_warned_ego():
    """The frozen v3 keeps the gap controller that brakes past a standstill: the ego that brakes to let the pusher
    in is hit by the pusher rolling backwards."""
    drives = _severe_drives("pushing_aside", preset="maad-v3")
    assert all(o is not None and o.crashed for _, o in drives)


# -- warnings that must not hurt ----------------------------------------------------------------
class _LateOracle(Oracle):
    """The oracle's warning ``delay`` [s] after onset: an alarm that comes that late."""

    def __init__(self, delay: float) -> None:
        self.delay = delay

    def update(self, env, t: int):
        warned, scores = super().update(env, t)
        return (warned if env.time >= env.scene["onset"] + self.delay - 1e-9 else frozenset()), scores


def _closed_loop_episode(seed: int, key: str, per_class: int = 20):
    """One episode of the closed loop's plan (every MAAD class, ``per_class`` episodes each) and an env to drive it."""
    preset = get_preset("maad")
    episode = next(e for e in plan(preset, list(MAAD_CLASSES), per_class, 0.0, seed, "anomaly") if e.key == key)
    return DividedHighwayEnv(config=Setup(preset, ()).env_config(ReactiveEgo())), episode


@pytest.mark.parametrize(
    ("key", "delay"),
    [("anomaly-42", 0.0), ("anomaly-49", 0.2), ("anomaly-60", 1.0)],
    ids=["right-at-onset", "right-0.2s-late", "left-1s-late"],
)
def test_an_ego_warned_while_passing_a_spreading_car_drives_on_past_it(key, delay):
    """In these episodes of seed 8 the ego, faster by 6-8 m/s, is level with the spreading car when warned; braking
    would hold it beside the car as the car drifts into its lane (the unwarned ego, passing on, escapes)."""
    env, episode = _closed_loop_episode(8, key)
    assert episode.behaviour in ("right_spreading", "left_spreading")
    unwarned = drive(env, ReactiveEgo(), episode, Unwarned())
    warned = drive(env, ReactiveEgo(), episode, _LateOracle(delay))
    assert not unwarned.crashed and unwarned.min_ttc < 1.0
    assert not warned.crashed and warned.mean_speed > unwarned.mean_speed


def test_an_ego_warned_about_a_braking_reever_never_moves_in_front_of_faster_traffic():
    """Seed 8, aggressive reeving warned 2.5 s after onset: holding back slows the ego to about 10 m/s, and the lane
    beside holds a car 16 m behind closing at 12 m/s, outside the 20 m window of a free lane but not clear."""
    env, episode = _closed_loop_episode(8, "anomaly-208")
    assert episode.behaviour == "aggressive_reeving"
    assert not drive(env, ReactiveEgo(), episode, _LateOracle(2.5)).crashed


def test_an_ego_warned_about_a_tailgater_still_overtakes_the_slowing_car_ahead():
    """Seed 102: traffic ahead slows to 4 m/s; the unwarned ego overtakes it, and the warned one must too rather than
    brake in front of a car sitting on its bumper."""
    env, episode = _closed_loop_episode(102, "anomaly-99")
    assert episode.behaviour == "tailgating"
    assert not drive(env, ReactiveEgo(), episode, Unwarned()).crashed
    assert not drive(env, ReactiveEgo(), episode, Oracle()).crashed


def test_an_ego_making_way_for_a_tailgater_never_moves_in_behind_a_slowing_car_it_cannot_stop_for():
    """Seed 9 at 40 episodes per class, tailgating warned 4.5 s after onset: the lane by the divider holds a car
    about 30 m ahead, closing at 10.5 m/s and slowing from 15 to 10 m/s; at a constant speed braking at 3.5 m/s2
    would stop the closing in time, with the car slowing, and the ego braking only once in the lane, it does not."""
    env, episode = _closed_loop_episode(9, "anomaly-186", per_class=40)
    assert episode.behaviour == "tailgating"
    assert not drive(env, ReactiveEgo(), episode, Unwarned()).crashed
    assert not drive(env, ReactiveEgo(), episode, _LateOracle(4.5)).crashed


def test_an_ego_makes_way_for_a_tailgater_only_into_a_lane_where_it_need_not_brake():
    """Seed 9 at 40 episodes per class, tailgating warned 3 s after onset: the lane by the divider holds a car at 11
    m/s some 45 m ahead; moving there, the ego brakes for it and the tailgater, following it, runs into it."""
    env, episode = _closed_loop_episode(9, "anomaly-193", per_class=40)
    assert episode.behaviour == "tailgating"
    assert not drive(env, ReactiveEgo(), episode, Unwarned()).crashed
    assert not drive(env, ReactiveEgo(), episode, _LateOracle(3.0)).crashed


def test_an_ego_keeps_holding_back_from_a_spreading_car_left_astride_the_line_when_its_warning_ends():
    """Seed 8, left spreading: the ego moves into the lane the car leaves, the car stops on the line, and after its
    label (the oracle's warning) ends it drifts back in front of the ego. Cruise control follows cars by their
    centre and does not see it: with no hold the warned ego runs into it, as the unwarned one does not."""
    env, episode = _closed_loop_episode(8, "anomaly-70")
    assert episode.behaviour == "left_spreading"
    assert not drive(env, ReactiveEgo(), episode, Unwarned()).crashed
    assert drive(env, ReactiveEgo(hold=0.0), episode, Oracle()).crashed
    assert not drive(env, ReactiveEgo(), episode, Oracle()).crashed


def test_a_held_threat_is_let_go_after_the_hold():
    env, episode = _closed_loop_episode(8, "anomaly-70")
    env.reset(seed=episode.env_seed, options={"config": episode.env_config()})
    me = env.unwrapped.vehicle
    threat = min(
        (v for v in env.unwrapped.road.vehicles if v is not me), key=lambda v: np.linalg.norm(v.position - me.position)
    )
    lane = me.lane
    s = lane.local_coordinates(me.position)[0]
    threat.position, threat.heading, threat.speed = lane.position(s + 15.0, 0.0), lane.heading_at(s + 15.0), 5.0
    ego, unwarned = ReactiveEgo(hold=1.0), ReactiveEgo()
    ego.reset(env)
    unwarned.reset(env)
    calm = unwarned.act(env)[0]  # the acceleration (a lane it moved away to stays its target)
    assert ego.act(env, {threat.vid})[0] < calm  # a slow car 15 m ahead: it brakes harder than cruise control
    env.unwrapped.time += 0.8
    assert ego.act(env)[0] < calm  # still held
    env.unwrapped.time += 0.4
    assert ego.act(env)[0] == calm  # 1.2 s after its warning: let go


def _three_car_road():
    """A road of seed 8's episode 208 cut down to the ego, one other car and a threat far ahead in the right lane:
    ``(env, ego, other, threat, left lane, right lane, the ego's s [m] along the left lane)``."""
    env, episode = _closed_loop_episode(8, "anomaly-208")
    env.reset(seed=episode.env_seed, options={"config": episode.env_config()})
    road, me = env.unwrapped.road, env.unwrapped.vehicle
    other, threat = [v for v in road.vehicles if v is not me][:2]
    road.vehicles = [me, other, threat]
    left, right = (road.network.get_lane((*me.lane_index[:2], k)) for k in (0, 1))
    s = left.local_coordinates(me.position)[0]
    threat.position, threat.heading = right.position(s + 150.0, 0.0), right.heading_at(s + 150.0)
    return env, me, other, threat, left, right, s


def test_a_car_straddling_a_line_is_in_both_lanes_and_fast_traffic_behind_leaves_a_lane_unclear():
    env, me, other, threat, left, right, s = _three_car_road()
    other.position = (left.position(s + 60.0, 0.0) + right.position(s + 60.0, 0.0)) / 2  # on the line between them
    assert overlaps_lane(left, other) and overlaps_lane(right, other)
    assert not (in_lane(left, other.position) and in_lane(right, other.position))
    ego, lane = ReactiveEgo(), (*me.lane_index[:2], 0)
    other.position = left.position(s - 30.0, 0.0)  # in the lane, a 25 m bumper gap behind the ego
    other.speed = me.speed + 20.0
    assert ego.lane_free(env.unwrapped, lane)  # normal driving's 20 m window sees nothing
    assert not ego.lane_clear(env.unwrapped, lane, threat, 1.5)  # closing at 20 m/s needs 57 m of braking at 3.5 m/s2
    other.speed = me.speed
    assert ego.lane_clear(env.unwrapped, lane, threat, 1.5)
    threat.position = (left.position(s + 8.0, 0.0) + right.position(s + 8.0, 0.0)) / 2  # just ahead, on the line
    assert not ego.lane_clear(env.unwrapped, lane, threat, 1.5)


def _least_gap_stepped(gap, speed, brake, leader_speed, leader_brake, latency, dt=1e-4):
    """``least_gap`` by stepping both cars until the follower stops (the leader stopping too if it slows)."""
    least, v, u, t = gap, speed, leader_speed, 0.0
    while v > 0:
        t += dt
        v_next = max(v - brake * dt, 0.0) if t > latency else v
        u_next = max(u - leader_brake * dt, 0.0) if leader_brake > 0 else u
        gap += (u + u_next) / 2 * dt - (v + v_next) / 2 * dt
        least, v, u = min(least, gap), v_next, u_next
    return least


@pytest.mark.parametrize("latency", [0.0, 0.4])
@pytest.mark.parametrize(
    ("gap", "speed", "leader_speed", "leader_brake"),
    [
        (24.0, 23.5, 13.0, 0.0),  # a constant speed: the closing stopped at the follower's braking
        (24.0, 23.5, 13.0, 1.7),  # slowing: the speeds are equal later and closer
        (30.0, 20.0, 20.0, 6.0),  # braking harder than the follower: the least gap at the follower's stop
        (10.0, 12.0, 18.0, 0.0),  # pulling away
        (15.0, 20.0, 4.0, 4.0),  # the leader stops first
        (20.0, 15.0, 1.0, 5.0),  # the leader stops within the latency
    ],
)
def test_least_gap_is_the_closest_the_braking_follower_comes(gap, speed, leader_speed, leader_brake, latency):
    expected = _least_gap_stepped(gap, speed, 3.5, leader_speed, leader_brake, latency)
    assert least_gap(gap, speed, 3.5, leader_speed, leader_brake, latency) == pytest.approx(expected, abs=1e-2)


def test_a_lane_whose_car_ahead_slows_is_not_clear_where_at_a_constant_speed_it_would_be():
    env, me, ahead, threat, left, _, s = _three_car_road()
    ahead.position, ahead.heading = left.position(s + 30.0, 0.0), left.heading_at(s + 30.0)  # a 25 m bumper gap
    ahead.speed = me.speed - 8.0
    ego, lane = ReactiveEgo(), (*me.lane_index[:2], 0)
    ahead.action = {"steering": 0.0, "acceleration": 0.0}
    assert ego.lane_clear(env.unwrapped, lane, threat, 1.5)  # 25 - 8 x 0.4 > 8^2 / (2 x 3.5)
    ahead.action = {"steering": 0.0, "acceleration": -2.0}
    assert not ego.lane_clear(env.unwrapped, lane, threat, 1.5)


def test_clearing_time_is_the_time_to_cover_a_distance_from_a_speed_at_a_constant_acceleration():
    assert clearing_time(0.0, 5.0, 4.0) == 0.0
    assert clearing_time(8.0, 0.0, 4.0) == pytest.approx(2.0)  # 8 = 4 t^2 / 2
    for distance, speed, acceleration in ((6.0, 4.0, 2.0), (5.0, -3.0, 8.0)):  # passing on, and reversing the speed
        t = clearing_time(distance, speed, acceleration)
        assert t > 0 and speed * t + acceleration * t**2 / 2 == pytest.approx(distance)
