"""Stress testing under new anomaly types: the example plug-ins' physical signatures on real
rollouts, plug-in loading errors, the stress preset and seeds, and end-to-end stress runs.

Signature episodes run through the dataset generator (``run_episode``) with onset fixed at
3.5 s and 8 s of behaviour; the acting vehicle is ``vehicle_id`` 0. Normal reference
figures come from normal episodes of the same drivers after their first 2 s (the scenes'
start-up transient, when a follower placed at a normal gap brakes to its leader's speed).
Units: metres, seconds, radians.
"""

from __future__ import annotations

import functools
import json
import random
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import roc_auc_score

from envs.divided_highway import DividedHighwayEnv
from policies.behaviour import IGNORE_AFTER, IGNORE_BEFORE, MAAD_ELSE, REGISTRY
from policies.extra_anomalies import ErraticSpeeding, Reversing, SuddenBraking, mirrored
from saber_sim.cli import main
from saber_sim.data.generator import EpisodeTask, episode_tasks, generate_tables, run_episode
from saber_sim.data.presets import PRESETS, customise, get_preset, preset_from_config
from saber_sim.offline.stress import (
    default_normal_episodes,
    episode_entropy,
    load_behaviour,
    stress_preset,
    stress_test,
)
from saber_sim.offline.training import train_run

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = {
    cls.__name__: f"policies.extra_anomalies:{cls.__name__}" for cls in (SuddenBraking, Reversing, ErraticSpeeding)
}
DT = 0.2  # [s] recording step
ONSET = 3.5  # [s]
ACTIVE = 8.0  # [s]
K_ON = int(np.ceil(ONSET / DT))  # first recorded step after onset
SETTLED = 10  # first step of the normal reference (2 s)
INTENSITY = 0.6


def _preset(name: str, intensity: float, until_end: bool):
    total = ONSET + ACTIVE + (0.0 if until_end else 0.4)
    return customise(
        get_preset("tiny"),
        behaviours=(name,),
        intensity=(intensity, intensity),
        behaviour_duration=(ACTIVE, ACTIVE),
        episode_duration=(total, total),
        onset=(ONSET, ONSET),
        tail=(0.4, 0.4),
        duration_scale=1.0,
    )


def _run(cls_name: str, seed: int, intensity: float) -> pd.DataFrame:
    cls = load_behaviour(PLUGINS[cls_name])
    task = EpisodeTask(0, "test", cls.name, np.random.SeedSequence(seed))
    return run_episode(_preset(cls.name, intensity, cls.until_end), task)


@functools.cache
def episode(cls_name: str, seed: int, intensity: float = INTENSITY) -> pd.DataFrame:
    """One recorded episode of a plug-in (cached: do not modify the table)."""
    return _run(cls_name, seed, intensity)


def acting(df: pd.DataFrame) -> pd.DataFrame:
    """The acting vehicle's track from onset on."""
    a = df[df["vehicle_id"] == 0].set_index("t").sort_index()
    return a[a.index >= K_ON]


def acceleration(track: pd.DataFrame) -> np.ndarray:
    """[m/s2] speed differences over the recording step."""
    return np.diff(track["speed"].to_numpy()) / DT


def lane_direction(track: pd.DataFrame) -> int:
    """+1 for a vehicle in the eastbound carriageway, -1 westbound."""
    return 1 if track["lane_from"].iloc[0].startswith("e") else -1


def assert_keeps_its_lane(track: pd.DataFrame) -> None:
    assert track["lane_from"].nunique() == 1 and track["lane_id"].nunique() == 1
    geo = get_preset("tiny").road
    centre = geo.lane_centre_y(lane_direction(track), int(track["lane_id"].iloc[0]))
    assert np.abs(track["y"] - centre).max() < 1.0
    assert not track["crashed"].any() and track["on_road"].all()


@pytest.fixture(scope="module")
def normal_reference() -> dict[str, float]:
    """Normal drivers' extreme figures after their first 2 s, over 16 normal 12 s episodes."""
    preset = customise(
        get_preset("tiny"),
        train_episodes=0,
        val_episodes=0,
        test_normal_episodes=16,
        test_per_class=0,
        episode_duration=(12.0, 12.0),
    )
    df = generate_tables(preset, seed=7, progress=False)["test"]
    tracks = [g.sort_values("t").iloc[SETTLED:] for _, g in df.groupby(["episode_id", "vehicle_id"])]
    acc = np.concatenate([acceleration(t) for t in tracks])
    return {
        "min_acc": float(acc.min()),
        "max_acc": float(acc.max()),
        "min_speed": float(df["speed"].min()),
        "max_speed": float(max(t["speed"].max() for t in tracks)),
        "max_std": float(max(t["speed"].std() for t in tracks)),
    }


# -- physical signatures -----------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(3))
def test_sudden_braking_decelerates_far_harder_than_any_normal_driver_and_keeps_its_lane(seed, normal_reference):
    a = acting(episode("SuddenBraking", seed))
    acc = acceleration(a)
    deceleration = 5.0 + 4.0 * INTENSITY  # [m/s2]
    assert acc.min() <= -0.95 * deceleration
    assert acc.min() < normal_reference["min_acc"] - 3.0  # normal drivers: about -1.6 m/s2 at most
    onset_speed = a["speed"].iloc[0]
    assert a["speed"].min() <= (0.5 - 0.5 * INTENSITY) * onset_speed + 0.5  # down to 20 % of its onset speed
    assert_keeps_its_lane(a)


def test_sudden_braking_brakes_harder_with_intensity():
    mild, severe = (acceleration(acting(episode("SuddenBraking", 0, i))).min() for i in (0.0, 1.0))
    assert mild == pytest.approx(-5.0, abs=0.1) and severe == pytest.approx(-9.0, abs=0.1)


@pytest.mark.parametrize("seed", range(3))
def test_reversing_moves_against_the_lane_while_facing_along_it(seed, normal_reference):
    a = acting(episode("Reversing", seed))
    d = lane_direction(a)
    reverse_speed = 3.0 + 5.0 * INTENSITY  # [m/s]
    assert normal_reference["min_speed"] > 0 and a["speed"].min() <= -0.9 * reverse_speed
    stop = int(np.argmax(a["speed"].to_numpy() <= 0.0))  # first step at or below standstill
    backwards = a.iloc[stop + 5 :]  # 1 s after the stop
    assert len(backwards) >= 10
    assert d * (a["x"].iloc[-1] - a["x"].iloc[stop]) < -5.0  # displaced against the lane direction
    assert (d * backwards["vx"] < 0).all() and (backwards["speed"] < 0).all()
    lane_heading = 0.0 if d > 0 else np.pi
    assert (np.cos(backwards["heading"] - lane_heading) > np.cos(0.1)).all()  # facing along the lane
    assert_keeps_its_lane(a)


def test_a_reversing_car_brakes_for_the_vehicle_behind_it():
    load_behaviour(PLUGINS["Reversing"])
    env = DividedHighwayEnv(
        config={
            "scene": {
                "layout": "following",
                "behaviour": "reversing",
                "intensity": 0.5,
                "onset": 0.0,
                "behaviour_duration": 5.0,
            }
        }
    )
    env.reset(seed=0)
    driver, other = env.road.vehicles[:2]  # the acting vehicle and its leader
    behaviour = driver.behaviour
    behaviour.ensure_started(driver)
    lane = behaviour.lane
    s, _ = lane.local_coordinates(driver.position)
    driver.speed = -5.0  # [m/s] reversing, 0.5 m/s below its reverse speed
    other.speed = 0.0
    other.position = lane.position(s + 100.0, 0.0)  # far ahead: nothing behind
    assert behaviour.leader(mirrored(driver), behaviour.lane_index) is None
    assert behaviour.control(driver)["acceleration"] < 0.0  # speeding up backwards
    other.position = lane.position(s - 15.0, 0.0)  # stopped 15 m behind
    gap, closing = behaviour.leader(mirrored(driver), behaviour.lane_index)
    assert gap == pytest.approx(15.0) and closing == pytest.approx(5.0)
    assert behaviour.control(driver)["acceleration"] > 2.0  # braking the backward motion


def test_reversing_reverses_faster_with_intensity():
    mild, severe = (acting(episode("Reversing", 1, i))["speed"].min() for i in (0.3, 1.0))
    assert severe < mild - 2.0 and severe == pytest.approx(-8.0, abs=0.3)


@pytest.mark.parametrize("seed", range(3))
def test_erratic_speeding_surges_and_brakes_well_above_normal_speeds(seed, normal_reference):
    a = acting(episode("ErraticSpeeding", seed))
    acc = acceleration(a)
    assert a["speed"].max() > normal_reference["max_speed"] + 4.0
    assert a["speed"].std() > 1.5 * normal_reference["max_std"]
    assert acc.max() > normal_reference["max_acc"] + 2.0
    hard = np.sign(acc[np.abs(acc) > 2.0])
    assert (np.diff(hard) != 0).sum() >= 2  # surge, brake, surge: at least two reversals
    assert_keeps_its_lane(a)


def test_erratic_speeding_is_faster_and_wilder_with_intensity():
    mild, severe = (acting(episode("ErraticSpeeding", 2, i))["speed"] for i in (0.0, 1.0))
    assert severe.max() > mild.max() + 3.0 and severe.std() > mild.std() + 0.8


@pytest.mark.parametrize("cls_name", list(PLUGINS))
def test_plug_in_labels_mark_only_the_acting_vehicle(cls_name):
    df = episode(cls_name, 0)
    cls = load_behaviour(PLUGINS[cls_name])
    a, others = df[df["vehicle_id"] == 0], df[df["vehicle_id"] != 0]
    assert len(others) and (others["label"] == 0).all() and (others["behavior"] == "normal").all()
    assert (a["behavior"] == cls.name).all() and np.allclose(a["intensity"], INTENSITY)
    t = a["time_s"].to_numpy()
    end = np.inf if cls.until_end else ONSET + ACTIVE
    expected = np.select([t < ONSET - IGNORE_BEFORE, t < ONSET + IGNORE_AFTER, t < end], [0, 2, 1], 0)
    np.testing.assert_array_equal(a["label"].to_numpy(), expected)
    assert cls(0.5, 1.0, 1.0, np.random.default_rng(0)).maad_code == MAAD_ELSE


def test_plug_ins_are_deterministic_and_leave_the_global_random_state_alone():
    np.random.seed(1)
    random.seed(1)
    first = _run("ErraticSpeeding", 3, 0.7)
    state, py_state = np.random.get_state(), random.getstate()
    np.random.seed(2)
    random.seed(2)
    pd.testing.assert_frame_equal(first, _run("ErraticSpeeding", 3, 0.7))
    assert not first.equals(_run("ErraticSpeeding", 4, 0.7))
    np.random.seed(1)
    random.seed(1)
    _run("ErraticSpeeding", 3, 0.7)
    assert np.array_equal(np.random.get_state()[1], state[1]) and random.getstate() == py_state


def test_importing_the_built_ins_does_not_register_the_plug_ins():
    code = (
        "import policies.anomalies, policies.extra_anomalies; from policies.behaviour import REGISTRY, MAAD_CODES; "
        "print(sorted(REGISTRY) == sorted(MAAD_CODES))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0 and res.stdout.strip() == "True", res.stderr


# -- plug-in loading -------------------------------------------------------------------------------
ZOO = """
from policies.behaviour import Behaviour
from policies.extra_anomalies import SuddenBraking


class BadLayouts(SuddenBraking):
    name = "bad_layouts"
    layouts = ("following", "motorway")


class StringLayouts(SuddenBraking):
    name = "string_layouts"
    layouts = "following"


class NoControl(Behaviour):
    name = "no_control"


class CamelName(SuddenBraking):
    name = "CamelName"


class BadDuration(SuddenBraking):
    name = "bad_duration"
    duration_range = (4.0, 1.0)


class Clash(SuddenBraking):
    name = "tailgating"


class BadLabels(SuddenBraking):
    name = "bad_labels"

    def label(self, t):
        return 7 if t >= self.onset else 0


class MyBraking(SuddenBraking):
    name = "my_braking"


NOT_A_CLASS = 3
"""


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory):
    """A folder on ``sys.path`` with the plug-in module ``stress_zoo`` and two modules that fail on import."""
    folder = tmp_path_factory.mktemp("plugins")
    (folder / "stress_zoo.py").write_text(textwrap.dedent(ZOO))
    (folder / "stress_broken.py").write_text("raise RuntimeError('boom')\n")
    (folder / "stress_needs_dep.py").write_text("import stress_no_such_dependency\n")
    sys.path.insert(0, str(folder))
    yield folder
    sys.path.remove(str(folder))
    for name in ("stress_zoo", "stress_broken", "stress_needs_dep"):
        sys.modules.pop(name, None)
    for name in ("my_braking",):
        REGISTRY.pop(name, None)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("policies.extra_anomalies", "malformed.*'package.module:ClassName'"),
        ("policies.extra_anomalies:A:B", "malformed"),
        ("stress_no_such_module:X", "cannot import module 'stress_no_such_module'.*PYTHONPATH"),
        ("stress_broken:X", "importing 'stress_broken' raised RuntimeError: boom; fix the module"),
        ("stress_needs_dep:X", "importing 'stress_needs_dep' failed.*stress_no_such_dependency.*install"),
        ("policies.extra_anomalies:Nope", "no attribute 'Nope'.*ErraticSpeeding.*Reversing.*SuddenBraking"),
        ("stress_zoo:NOT_A_CLASS", "3 is not a Behaviour subclass; subclass policies.behaviour.Behaviour"),
        ("policies.behaviour:register", "not a Behaviour subclass"),
        ("policies.behaviour:Behaviour", "not a Behaviour subclass"),
        ("stress_zoo:BadLayouts", r"unknown layout 'motorway'; choose from.*'following'"),
        ("stress_zoo:StringLayouts", "non-empty tuple of layout names"),
        ("stress_zoo:NoControl", "does not implement control"),
        ("stress_zoo:CamelName", "snake_case.*'camel_name'"),
        ("stress_zoo:BadDuration", r"duration_range.*0 < low <= high.*\(4.0, 1.0\)"),
        ("stress_zoo:Clash", "'tailgating' is taken by policies.anomalies.longitudinal.Tailgating"),
    ],
)
def test_malformed_plug_ins_are_one_line_errors_naming_spec_and_fix(plugin_dir, spec, message):
    with pytest.raises(ValueError, match=message) as err:
        load_behaviour(spec)
    text = str(err.value)
    assert "\n" not in text and (text.startswith(spec) or repr(spec) in text)
    assert REGISTRY.get("tailgating").__module__ == "policies.anomalies.longitudinal"


def test_loading_validates_then_registers_once(plugin_dir):
    REGISTRY.pop("my_braking", None)
    cls = load_behaviour("stress_zoo:MyBraking")
    assert REGISTRY["my_braking"] is cls and load_behaviour("stress_zoo:MyBraking") is cls
    assert load_behaviour(PLUGINS["SuddenBraking"]) is SuddenBraking and REGISTRY["sudden_braking"] is SuddenBraking


# -- generation config and seeds ---------------------------------------------------------------------
@pytest.mark.parametrize("preset_id", sorted(PRESETS))
def test_presets_rebuild_from_a_json_meta_config(preset_id):
    preset = PRESETS[preset_id]
    assert preset_from_config(json.loads(json.dumps(preset.to_dict()))) == preset
    with pytest.raises(ValueError, match="unknown fields.*'colour'"):
        preset_from_config({**preset.to_dict(), "colour": 1})


def test_stress_preset_keeps_the_training_scenes_and_its_seeds_differ_from_any_dataset():
    base = get_preset("maad")
    load_behaviour(PLUGINS["Reversing"])
    stress = stress_preset(base, "reversing", 50, 23, (0.5, 0.9))
    counts = (stress.train_episodes, stress.val_episodes, stress.test_normal_episodes, stress.test_per_class)
    assert counts == (0, 0, 23, 50)
    assert stress.behaviours == ("reversing",) and stress.intensity == (0.5, 0.9) and stress.name == "maad+custom"
    same = replace(
        stress,
        name=base.name,
        train_episodes=base.train_episodes,
        val_episodes=base.val_episodes,
        test_normal_episodes=base.test_normal_episodes,
        test_per_class=base.test_per_class,
        behaviours=base.behaviours,
        intensity=base.intensity,
    )
    assert same == base
    assert stress_preset(base, "reversing", 5, 2).intensity == base.intensity
    stress_seeds = {tuple(t.seed.generate_state(4)) for t in episode_tasks(stress, episode_entropy(0))}
    for seed in range(3):
        dataset_seeds = {tuple(t.seed.generate_state(4)) for t in episode_tasks(base, seed)}
        assert not stress_seeds & dataset_seeds
    assert episode_entropy(0) != episode_entropy(1)
    with pytest.raises(ValueError, match="episodes >= 1"):
        stress_preset(base, "reversing", 0, 5)
    with pytest.raises(ValueError, match="seed"):
        episode_entropy(-1)


def test_default_normal_episodes_keep_the_training_presets_test_share():
    assert default_normal_episodes(get_preset("maad-v2"), 50) == 23  # 25 normal per 55 anomaly episodes
    assert default_normal_episodes(get_preset("maad-v3"), 50) == 73  # 80 per 55
    assert default_normal_episodes(get_preset("tiny"), 50) == 9  # 2 per 11
    assert default_normal_episodes(get_preset("tiny"), 1) == 1
    assert default_normal_episodes(customise(get_preset("tiny"), test_per_class=0), 7) == 7


# -- end to end ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cvm_run(tiny_dataset, tmp_path_factory) -> Path:
    return train_run("cvm", tiny_dataset, tmp_path_factory.mktemp("runs") / "cvm", progress=False).parent


@pytest.fixture(scope="module")
def vae_run(tiny_dataset, tmp_path_factory) -> Path:
    return train_run(
        "saber-vae",
        tiny_dataset,
        tmp_path_factory.mktemp("runs") / "saber-vae",
        epochs=1,
        progress=False,
        num_threads=1,
    ).parent


def _recomputed_auroc(scores: pd.DataFrame) -> float:
    kept = scores[(scores["label"] != 2) & np.isfinite(scores["score"])]
    return float(roc_auc_score(kept["label"], kept["score"]))


def test_stress_cli_through_evaluate_py_with_a_plug_in_in_the_current_folder(cvm_run, tmp_path):
    (tmp_path / "my_plugins.py").write_text(textwrap.dedent(ZOO))
    out = tmp_path / "out"
    res = subprocess.run(
        [
            sys.executable,
            str(ROOT / "evaluate.py"),
            "stress",
            "--checkpoint",
            str(cvm_run),
            "--anomaly",
            "my_plugins:MyBraking",
            "--episodes",
            "3",
            "--normal-episodes",
            "2",
            "--seed",
            "1",
            "--out",
            str(out),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert "## Stress test: my_braking (my_plugins:MyBraking)" in res.stdout and "| cvm |" in res.stdout
    report = json.loads((out / "metrics.json").read_text())
    assert report["model"] == "cvm" and report["behaviour"]["name"] == "my_braking"
    assert report["generation"]["anomaly_episodes"] == 3 and report["generation"]["normal_episodes"] == 2
    scores = pd.read_parquet(out / "scores.parquet")
    assert scores["episode_id"].nunique() == 5 and set(scores["behavior"]) == {"normal", "my_braking"}
    assert report["metrics"]["auroc"] == pytest.approx(_recomputed_auroc(scores))
    assert report["frames"]["abnormal"] == int((scores["label"] == 1).sum())
    assert (out / "metrics.md").read_text() in res.stdout


def test_stress_cli_on_a_saber_vae_reports_the_papers_metrics(vae_run, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(
        [
            "stress",
            "--checkpoint",
            str(vae_run / "checkpoint.pt"),
            "--anomaly",
            PLUGINS["ErraticSpeeding"],
            "--episodes",
            "3",
            "--normal-episodes",
            "1",
            "--intensity",
            "0.9",
            "1.0",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    printed = capsys.readouterr().out
    assert rc == 0
    for title in ("AUROC", "AUPR-Abnormal", "AUPR-Normal", "FPR@95%TPR", "| saber-vae |", "| severe |"):
        assert title in printed
    report = json.loads((out / "metrics.json").read_text())
    assert [g["group"] for g in report["per_intensity"]] == ["severe"]  # intensities drawn from [0.9, 1]
    assert report["trained_on"]["preset"] == "tiny-v4" and report["generation"]["config"]["name"] == "tiny+custom"
    scores = pd.read_parquet(out / "scores.parquet")
    assert report["metrics"]["auroc"] == pytest.approx(_recomputed_auroc(scores))
    assert scores.loc[scores["label"] == 1, "intensity"].between(0.9, 1.0).all()


def test_stress_runs_are_seeded_and_take_extra_report_sections(cvm_run):
    seen = {}

    def section(run) -> dict:
        seen["run"] = run
        return {"episodes": int(run.episodes["episode_id"].nunique())}

    first = stress_test(
        cvm_run, PLUGINS["Reversing"], episodes=2, normal_episodes=1, seed=3, sections={"probe": section}
    )
    assert first["probe"] == {"episodes": 3} and seen["run"].behaviour is Reversing
    assert seen["run"].preset.behaviours == ("reversing",) and seen["run"].entropy == episode_entropy(3)
    again = stress_test(
        cvm_run, PLUGINS["Reversing"], episodes=2, normal_episodes=1, seed=3, sections={"probe": section}
    )
    other = stress_test(cvm_run, PLUGINS["Reversing"], episodes=2, normal_episodes=1, seed=4)
    assert again == first and other["metrics"] != first["metrics"]
    assert first["generation"]["normal_episodes_default"] is False
    default = stress_test(cvm_run, PLUGINS["Reversing"], episodes=2)
    assert default["generation"]["normal_episodes"] == 1 and default["generation"]["normal_episodes_default"]


def test_bad_labels_and_bad_checkpoints_are_clear_one_line_cli_errors(cvm_run, plugin_dir, tmp_path, capsys):
    with pytest.raises(ValueError, match=r"stress_zoo:BadLabels: generating its episodes failed.*label\(\) returned 7"):
        stress_test(cvm_run, "stress_zoo:BadLabels", episodes=1, normal_episodes=0)
    cases = [
        (["--checkpoint", str(cvm_run), "--anomaly", "stress_zoo:BadLabels"], "returned 7; expected 0 normal"),
        (["--checkpoint", str(cvm_run), "--anomaly", "stress_zoo:NoControl"], "does not implement control"),
        (["--checkpoint", str(tmp_path), "--anomaly", PLUGINS["Reversing"]], "no checkpoint at"),
        (
            ["--checkpoint", str(cvm_run), "--anomaly", PLUGINS["Reversing"], "--intensity", "0.5", "1.5"],
            "intensity range",
        ),
    ]
    for args, message in cases:
        rc = main(["stress", *args, "--episodes", "1", "--normal-episodes", "0", "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err
