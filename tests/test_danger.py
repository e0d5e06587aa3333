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
from policies.ego import ReactiveEgo
from saber_sim.data.presets import get_preset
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
