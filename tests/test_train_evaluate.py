"""Smoke runs of the real train.py and evaluate.py on the tiny dataset, with tiny budgets."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from cli_errors import fails

from saber_sim.cli import main
from saber_sim.data.io import read_meta
from saber_sim.models import available, load_checkpoint, load_detector
from saber_sim.offline.training import load_splits, train_run
from saber_sim.runs import check_compatible

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / script), *args], capture_output=True, text=True, cwd=ROOT)


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "saber-vae-seed0"
    argv = ["--model", "saber-vae", "--data", str(tiny_dataset), "--epochs", "2", "--out", str(run), "--no-progress"]
    assert main(["train", *argv]) == 0  # train.py's own command line is run below, as a script
    return run


def test_train_writes_a_complete_checkpoint_with_the_dataset_meta(trained, tiny_dataset):
    ckpt = load_checkpoint(trained / "checkpoint.pt")
    meta = json.loads((tiny_dataset / "meta.json").read_text())
    assert ckpt["complete"] and ckpt["model"] == "saber-vae" and ckpt["dataset"] == meta
    assert len(ckpt["history"]) == 2 and ckpt["threshold"] is not None
    assert ckpt["config"]["train"]["epochs"] == 2


def test_existing_run_is_refused_and_resume_of_a_finished_run_is_a_no_op(trained, tiny_dataset):
    res = _run("train.py", "--model", "saber-vae", "--data", str(tiny_dataset), "--out", str(trained))
    assert res.returncode == 2 and "--resume" in res.stderr
    before = (trained / "checkpoint.pt").read_bytes()
    train_run("saber-vae", tiny_dataset, trained, resume=True, progress=False)
    assert (trained / "checkpoint.pt").read_bytes() == before


@pytest.mark.parametrize("model", [*(m for m in available() if m != "cvm"), "saber-vae+lane-residual+cvm"])
def test_every_trained_model_trains_resumably_and_its_checkpoint_scores(model, tiny_dataset, tmp_path):
    path = train_run(model, tiny_dataset, tmp_path / model, epochs=1, progress=False)
    det = load_detector(path)
    scores = det.decision_function(load_splits(tiny_dataset, ("test",))["test"])
    assert load_checkpoint(path)["complete"] and np.isfinite(scores).any()


def test_evaluate_trains_scores_and_writes_tables_scores_and_plots(trained, tiny_dataset, tmp_path):
    outside = tmp_path / "mine.parquet"
    test = pd.read_parquet(tiny_dataset / "test.parquet")
    frames = test.groupby(["episode_id", "t"])["speed"].max().reset_index(name="score")
    frames.assign(model="max-speed", seed=0).to_parquet(outside)
    out = tmp_path / "eval"
    res = _run(
        "evaluate.py",
        "--data",
        str(tiny_dataset),
        "--runs",
        str(trained),
        "--models",
        "cvm",
        "--scores",
        str(outside),
        "--out",
        str(out),
        "--no-progress",
    )
    assert res.returncode == 0, res.stderr
    assert "| saber-vae |" in res.stdout and "| cvm |" in res.stdout and "| max-speed |" in res.stdout
    report = json.loads((out / "metrics.json").read_text())
    assert {r["model"] for r in report["runs"]} == {"saber-vae", "cvm", "max-speed"}
    assert report["dataset"]["content_hash"] == json.loads((tiny_dataset / "meta.json").read_text())["content_hash"]
    scores = pd.read_parquet(out / "scores.parquet")
    assert {"episode_id", "t", "model", "seed", "score", "label", "behavior"} <= set(scores.columns)
    assert (out / "roc.png").stat().st_size > 0 and list((out / "episodes").glob("*.png"))
    assert list(out.glob("latent_saber-vae_seed0.png"))
    for name in ("table1.md", "table3.md", "table3_intensity.md"):
        assert "cvm" in (out / name).read_text()


def test_not_a_checkpoint_and_wrong_dataset_are_clear_errors(tmp_path, tiny_dataset, capsys):
    bogus = tmp_path / "checkpoint.pt"
    bogus.write_bytes(b"not a checkpoint")
    argv = ["evaluate", "--data", str(tiny_dataset), "--runs", str(bogus), "--out", str(tmp_path / "e")]
    assert "not a saber-sim checkpoint" in fails(capsys, argv)
    with pytest.raises(ValueError, match="preset_version"):
        check_compatible(
            {"dataset": {"preset_name": "tiny", "preset_version": 1, "dt": 0.2}},
            {"preset_name": "tiny", "preset_version": 2, "dt": 0.2},
            "run",
        )
    meta = read_meta(tiny_dataset)
    more = {**meta, "config": {**meta["config"], "test_per_class": 9, "behaviours": ["wrong_way"]}}
    check_compatible({"dataset": meta}, more, "run")  # other counts and classes of the same scenes
    busier = {**meta, "config": {**meta["config"], "background_vehicles": 4, "road": {}}}
    with pytest.raises(ValueError, match=r"other settings than the dataset's \(background_vehicles, road differ\)"):
        check_compatible({"dataset": meta}, busier, "run")


def test_unknown_model_lists_the_choices(tiny_dataset, tmp_path, capsys):
    argv = ["train", "--model", "gpt", "--data", str(tiny_dataset), "--out", str(tmp_path / "r")]
    assert "saber-vae" in fails(capsys, argv)
