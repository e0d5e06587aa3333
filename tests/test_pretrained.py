"""The shipped runs in ``pretrained/``: they load, match the frozen preset, reproduce their recorded test AUROC
from a regenerated dataset, and the stress and closed-loop commands take their folders as they are."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pandas as pd
import pytest

from saber_sim.cli import main
from saber_sim.data.generator import generate
from saber_sim.data.io import read_dataset, read_meta
from saber_sim.data.presets import get_preset
from saber_sim.features import WINDOW, frame_tensors
from saber_sim.models import detector_from_checkpoint, load_detector
from saber_sim.offline.metrics import frame_table, run_metrics
from saber_sim.runs import check_compatible, load_finished_run
from saber_sim.scoring import score_frames

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "pretrained"
RUNS = sorted(p.parent for p in PRETRAINED.glob("*/checkpoint.pt"))
REPORT = json.loads((PRETRAINED / "metrics.json").read_text())


ENSEMBLE = "saber-vae+lane-residual+cvm"
FORECASTER = "multi-horizon+cvm"
CONFLICT = "multi-horizon+lateral-conflict+cvm"  #: the detector that detects most at 1 false alarm per hour
MODELS = ("saber-vae", "saber-ae", ENSEMBLE, FORECASTER, CONFLICT)
STATISTICAL = (FORECASTER, CONFLICT)  # fitted statistics, no network: their fitting draws nothing at random
TRAINED = [run for run in RUNS if run.name.startswith(("saber-vae-", "saber-ae-"))]  # the runs that train a network


def test_every_model_and_seed_is_shipped_with_its_recorded_metrics():
    names = {run.name for run in RUNS}
    assert names == {f"{m}-seed{s}" for m in MODELS for s in range(5)}
    recorded = {(r["model"], r["seed"]) for r in REPORT["runs"]}
    assert {(m, s) for m in MODELS for s in range(5)} <= recorded


@pytest.mark.parametrize("run", RUNS, ids=lambda p: p.name)
def test_shipped_run_loads_as_a_finished_fast_recipe_run_of_the_frozen_preset(run):
    path, ckpt = load_finished_run(run)
    configs = [m["config"] for m in ckpt["config"]["members"]] if "members" in ckpt["config"] else [ckpt["config"]]
    assert ckpt["complete"] and all(c["train"]["recipe"] == "fast" for c in configs if "train" in c)
    assert ckpt["dataset"]["preset"] == "maad-v4" and ckpt["dataset"]["seed"] == 0
    assert ckpt["dataset"]["content_hash"] == REPORT["dataset"]["content_hash"]
    assert path.stat().st_size < 1_000_000
    detector_from_checkpoint(ckpt)


@pytest.mark.parametrize("seed", range(5))
def test_the_shipped_ensembles_network_is_the_shipped_saber_vae_of_its_seed(seed):
    import torch

    ensemble = load_detector(PRETRAINED / f"{ENSEMBLE}-seed{seed}")
    vae = load_detector(PRETRAINED / f"saber-vae-seed{seed}")
    member = ensemble.members[0]
    assert member.name == "saber-vae" and member.threshold_ == vae.threshold_
    mine, shipped = member.module.state_dict(), vae.module.state_dict()
    assert mine.keys() == shipped.keys() and all(torch.equal(mine[k], shipped[k]) for k in mine)


@pytest.mark.parametrize("model", STATISTICAL)
def test_a_statistical_ensembles_seeds_are_one_model_as_its_fitting_draws_nothing_at_random(model):
    from saber_sim.online.alarms import fingerprint

    runs = [load_detector(PRETRAINED / f"{model}-seed{seed}") for seed in range(5)]
    assert len({fingerprint(run) for run in runs}) == 1


@pytest.fixture(scope="module")
def maad(tmp_path_factory) -> Path:
    """The frozen preset the shipped runs were trained on, regenerated (deterministic)."""
    out = tmp_path_factory.mktemp("data") / "maad"
    generate(get_preset("maad-v4"), seed=0, out=out, progress=False)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("model", ["saber-vae", ENSEMBLE, FORECASTER, CONFLICT])
def test_a_regenerated_preset_reproduces_a_shipped_runs_test_auroc(maad, model):
    meta = read_meta(maad)
    assert meta["content_hash"] == REPORT["dataset"]["content_hash"]
    path, ckpt = load_finished_run(PRETRAINED / f"{model}-seed0")
    check_compatible(ckpt, meta, path)
    test = read_dataset(maad, ("test",))["test"]
    frames, _ = score_frames(detector_from_checkpoint(ckpt), frame_tensors(test, float(meta["dt"])))
    measured = run_metrics(frame_table(test), frames.assign(model=model, seed=0))["overall"].iloc[0]
    recorded = pd.DataFrame(REPORT["runs"]).set_index(["model", "seed"]).loc[(model, 0)]
    for metric in ("auroc", "aupr_abnormal"):
        assert measured[metric] == pytest.approx(recorded[metric], abs=1e-6)


@pytest.mark.slow
def test_every_shipped_run_has_trained_its_reconstruction(maad):
    """Where the paper's encoder sees a vehicle's motion (another vehicle within d: benchmarks/reconstruction.py),
    its reconstruction is far below an all-zero output's; a vehicle alone attends to itself only."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("reconstruction", ROOT / "benchmarks" / "reconstruction.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    val = frame_tensors(read_dataset(maad, ("val",))["val"], float(read_meta(maad)["dt"]))
    for run in TRAINED:
        e = bench.errors_by_neighbours(load_detector(run), val)
        seen = e["others"] > 0
        model, zero = e["reconstruction"][seen].mean(), e["zero"][seen].mean()
        assert model < 0.2 * zero, f"{run.name}: reconstruction {model:.2f} m against an all-zero output's {zero:.2f} m"


def test_stress_and_closed_loop_take_a_shipped_run_folder(tmp_path, capsys, closed_loop_sizes):
    run = str(PRETRAINED / "saber-vae-seed0")
    stress = ["stress", "--checkpoint", run, "--anomaly", "policies.extra_anomalies:SuddenBraking"]
    assert main([*stress, "--episodes", "1", "--normal-episodes", "1", "--no-progress"]) == 0
    assert "| saber-vae |" in capsys.readouterr().out
    closed = ["closed-loop", "--checkpoint", run, "--behaviours", "wrong_way", "--episodes", "1", "--no-progress"]
    assert main([*closed, *closed_loop_sizes, "--rates", "600", "--out", str(tmp_path / "cl")]) == 0
    assert (tmp_path / "cl" / "closed_loop.json").is_file()


def test_the_online_wrapper_scores_with_a_shipped_run_folder():
    import gymnasium as gym

    import envs  # noqa: F401  (registers saber/DividedHighway-v0)
    from saber_sim.online import AnomalyScoreWrapper

    env = AnomalyScoreWrapper(
        gym.make("saber/DividedHighway-v0", config={"ego": "agent", "background_vehicles": 8}),
        load_detector(PRETRAINED / "saber-vae-seed0"),
    )
    env.reset(seed=0)
    scores = [env.step(1)[4]["anomaly_score"] for _ in range(WINDOW + 2)]
    assert scores[-1] > 0.0 and all(math.isfinite(s) for s in scores)
    env.close()


ALARMS = sorted(PRETRAINED.glob("*/alarm.json"))


def test_the_alarm_rules_ship_beside_their_runs():
    every_seed = [f"{model}-seed{s}" for model in (ENSEMBLE, *STATISTICAL) for s in range(5)]
    assert sorted(p.parent.name for p in ALARMS) == sorted(["saber-ae-seed0", "saber-vae-seed0", *every_seed])


@pytest.mark.parametrize("path", ALARMS, ids=lambda p: p.parent.name)
def test_a_shipped_alarm_rule_fits_its_run_and_raises_alarms_in_the_wrapper(path):
    import gymnasium as gym

    import envs  # noqa: F401  (registers saber/DividedHighway-v0)
    from saber_sim.features import REGIMES
    from saber_sim.online import AnomalyScoreWrapper
    from saber_sim.online.alarms import AlarmRule
    from saber_sim.runs import detector_and_preset

    rule = AlarmRule.load(path)
    detector, preset = detector_and_preset(path.parent)
    rule.check_for(detector, preset.id)  # raises for any other run or preset
    assert rule.false_alarms_per_hour == 1.0 and rule.calibration["hours"] >= 10.0
    assert set(rule.references) == set(REGIMES)
    if path.parent.name.startswith(STATISTICAL):  # the statistical ensembles' rules hold their spike limit
        assert rule.spike is not None and rule.calibration["spike_share"] == 0.25
    env = AnomalyScoreWrapper(
        gym.make("saber/DividedHighway-v0", config={"ego": "agent", "background_vehicles": 4}),
        detector,
        alarm=rule,
        score_ego=False,
    )
    env.reset(seed=0)
    infos = [env.step(1)[4] for _ in range(WINDOW + 2)]
    assert all(set(i["anomaly_alarm_vehicles"]) <= set(i["vehicle_scores"]) for i in infos)
    env.close()
