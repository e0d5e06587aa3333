"""Anomaly behaviours whose braking ends at a standstill (the v4 presets): a pusher no longer reverses, a
behaviour that reverses on purpose still does, and nothing else the v3 presets generate changes."""

from __future__ import annotations

from dataclasses import replace

import pytest

from policies.driver import DriverDistribution
from saber_sim.data.generator import generate_tables
from saber_sim.data.presets import (
    HUMAN_DRIVERS,
    LATEST,
    PRESETS,
    STOPPING_DRIVERS,
    customise,
    get_preset,
    preset_from_config,
)
from saber_sim.offline.stress import load_behaviour

#: each version-4 preset and the version-3 preset it amends
AMENDS = {
    "maad-v4": "maad-v3",
    "tiny-v4": "tiny-v3",
    "traffic-v4": "traffic-v3",
    "maad4x-v5": "maad4x-v4",
    "maad100x-v4": "maad100x-v3",
}


def test_every_family_resolves_to_its_v3_preset_with_stopping_behaviours():
    v4 = {p.id for p in PRESETS.values() if p.drivers == STOPPING_DRIVERS}
    assert v4 == set(AMENDS) and set(LATEST.values()) == v4
    for new, old in AMENDS.items():
        amended = replace(get_preset(old), version=get_preset(new).version, drivers=STOPPING_DRIVERS)
        assert get_preset(new) == amended


def test_the_v3_configs_leave_the_new_part_out_and_the_v4_configs_round_trip():
    assert "behaviour_min_speed" not in get_preset("maad-v3").to_dict()["drivers"]
    v4 = get_preset("maad-v4")
    assert v4.to_dict()["drivers"]["behaviour_min_speed"] == 0.0
    assert preset_from_config(v4.to_dict()) == v4


def test_a_negative_behaviour_min_speed_is_refused_by_name():
    with pytest.raises(ValueError, match="behaviour_min_speed must be a finite number >= 0"):
        DriverDistribution(behaviour_min_speed=-1.0)


def _tables(preset: str, behaviours: tuple[str, ...], **fields) -> dict:
    """Seed 0 of ``preset`` cut to one test episode of each of ``behaviours`` (``fields`` change the rest)."""
    counts = {"train_episodes": 0, "val_episodes": 0, "test_normal_episodes": 0, "test_per_class": 1}
    small = customise(get_preset(preset), behaviours=behaviours, **{**counts, **fields})
    return generate_tables(small, 0, workers=1, progress=False)


@pytest.fixture(scope="module")
def v3_and_v4_tables():
    """A normal training and validation episode and two pushing-aside and two tailgating test episodes, generated
    under v3 and v4."""
    behaviours = ("pushing_aside", "tailgating")
    return [
        _tables("maad-v3", behaviours, train_episodes=1, val_episodes=1, test_per_class=2, drivers=drivers)
        for drivers in (HUMAN_DRIVERS, STOPPING_DRIVERS)
    ]


def test_the_pusher_stops_at_a_standstill_where_v3_reversed_it(v3_and_v4_tables):
    v3, v4 = (tables["test"] for tables in v3_and_v4_tables)
    pushers = [t[t["behavior"] == "pushing_aside"] for t in (v3, v4)]
    assert pushers[0]["speed"].min() < -1.0  # v3: rolled backwards at more than 1 m/s
    assert pushers[1]["speed"].min() == pytest.approx(0.0, abs=1e-9)  # v4: braked to a standstill, no further


def test_nothing_but_the_pushing_aside_episode_changes(v3_and_v4_tables):
    (v3, v4) = v3_and_v4_tables
    assert not v3["val"].empty and v3["train"].equals(v4["train"]) and v3["val"].equals(v4["val"])
    tailgating = [t["test"][t["test"]["episode_id"].isin(_episodes(t["test"], "tailgating"))] for t in (v3, v4)]
    assert len(tailgating[0]) and tailgating[0].reset_index(drop=True).equals(tailgating[1].reset_index(drop=True))


def test_a_behaviour_that_reverses_on_purpose_still_reverses():
    cls = load_behaviour("policies.extra_anomalies:Reversing")
    test = _tables(
        "tiny-v4",
        (cls.name,),
        intensity=(1.0, 1.0),
        behaviour_duration=(10.0, 10.0),
        duration_scale=1.0,
        episode_duration=(14.0, 14.0),
        onset=(2.0, 2.0),
    )["test"]
    assert test.loc[test["behavior"] == cls.name, "speed"].min() < -1.0


def _episodes(test, behaviour: str) -> set[int]:
    return set(test.loc[test["behavior"] == behaviour, "episode_id"])
