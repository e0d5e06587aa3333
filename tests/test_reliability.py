"""A hostile-but-honest user, round two: no user file deleted, nothing outside --out, no silent wrong figure,
no hang, no traceback after the work.

Each class of defect has its cases (the first round's stay in ``test_faults.py``): the real command runs
in-process, and the test asserts the exit status, the one ``saber-sim <cmd>: error:`` line naming the file,
the model or the flag and the fix, and the files afterwards. Faults of the machine are injected: a disk that
fills (``ENOSPC`` while an output is flushed, or a kernel file-size limit in a child process) and a Ray
cluster that is not there or goes away.
"""

from __future__ import annotations

import errno
import json
import math
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pandas as pd
import pytest
from cli_errors import fails, one_line

import saber_sim.data.layout
import saber_sim.online.closed_loop
from saber_sim.cli import main
from saber_sim.data import generator
from saber_sim.data.generator import DATASET
from saber_sim.data.io import read_dataset, read_meta
from saber_sim.models import load_checkpoint, load_detector
from saber_sim.models.cvm import CVM
from saber_sim.offline.metrics import frame_table
from saber_sim.offline.stress import STRESS_REPORT
from saber_sim.offline.training import train_run, train_runs
from saber_sim.online import AnomalyScoreWrapper
from saber_sim.online.alarms import AlarmRule
from saber_sim.online.closed_loop.report import CLOSED_LOOP_OUTPUT
from saber_sim.util.atomic import output_path
from saber_sim.util.backends import RAY_POLL_S, _in_order, _RayPool
from saber_sim.util.errors import UserError
from saber_sim.util.limits import most_planned, usable_cores

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "pretrained" / "saber-vae-seed0"
STRESS = ["--anomaly", "policies.extra_anomalies:SuddenBraking", "--episodes", "1", "--normal-episodes", "1"]
#: sizes a closed-loop run to seconds, its budget left to the caller
DRIVES = ["--calibration-hours", "0.01", "--normal-hours", "0.005", "--rates", "600", "--one-reference"]
CLOSED_LOOP = ["closed-loop", "--model", "cvm", "--preset", "tiny", "--episodes", "1", "--behaviours", "wrong_way"]
CLOSED_LOOP += ["--background-vehicles", "1", *DRIVES, "--no-progress"]
SMALL = ["generate", "--preset", "tiny", "--train-episodes", "1", "--val-episodes", "1", "--test-per-class", "0"]
SMALL += ["--maad-export", "--no-progress"]


@pytest.fixture(scope="module")
def cvm_run(tiny_dataset, tmp_path_factory) -> Path:
    return Path(train_run("cvm", tiny_dataset, tmp_path_factory.mktemp("runs") / "cvm", progress=False)).parent


def argv_of(kind: str, tiny_dataset: Path, cvm_run: Path) -> list[str]:
    """The command that writes an output of ``kind`` (``--out`` to be appended)."""
    return {
        "dataset": SMALL,
        "evaluation": ["evaluate", "--data", str(tiny_dataset), "--runs", str(cvm_run), "--no-plots"],
        "stress report": ["stress", "--checkpoint", str(cvm_run), *STRESS, "--no-progress"],
        "closed-loop output": [*CLOSED_LOOP, "--false-alarms-per-hour", "600"],
    }[kind]


@pytest.fixture(scope="module")
def written(tiny_dataset, cvm_run, tmp_path_factory) -> dict[str, Path]:
    """One output folder of each command, written once: a dataset with part folders and its MAAD export, an
    evaluation, a stress report and a closed-loop output."""
    root = tmp_path_factory.mktemp("written")
    folders = {}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(saber_sim.data.layout, "PART_ROWS", 100)  # every split in parts
        for kind in ("dataset", "evaluation", "stress report", "closed-loop output"):
            folders[kind] = root / kind.replace(" ", "-")
            assert main([*argv_of(kind, tiny_dataset, cvm_run), "--out", str(folders[kind])]) == 0
    return folders


def files_of(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# -- 1. --overwrite replaces a folder only if every entry in it is the command's ----------------------------
@pytest.mark.parametrize("kind", ["dataset", "evaluation", "stress report", "closed-loop output"])
@pytest.mark.parametrize("foreign", ["notes.txt", "my_figs/fig.png", "a link"])
def test_overwrite_refuses_an_earlier_output_that_holds_a_users_file_and_deletes_nothing(
    written, tiny_dataset, cvm_run, tmp_path, capsys, kind, foreign
):
    out = shutil.copytree(written[kind], tmp_path / "out")
    mine = out / foreign
    mine.parent.mkdir(exist_ok=True)
    if foreign == "a link":
        mine.symlink_to(tiny_dataset)  # a link to the user's data: never followed, never deleted
    else:
        mine.write_text("precious")
    before = files_of(out)
    line = fails(capsys, [*argv_of(kind, tiny_dataset, cvm_run), "--out", str(out), "--overwrite"])
    assert f"does not write ({foreign.split('/')[0]}), which --overwrite would delete" in line
    assert "move them out of" in line and "choose another --out" in line
    assert files_of(out) == before and mine.is_symlink() == (foreign == "a link")


@pytest.mark.parametrize(
    "kind, inside, named",
    [
        ("dataset", "train/notes.txt", "train/notes.txt"),  # a split's part folder
        ("dataset", "maad/test/notes.txt", "maad/test/notes.txt"),  # the MAAD export inside a dataset
        ("dataset", "maad/my_figs/fig.png", "maad/my_figs"),
        ("evaluation", "episodes/notes.txt", "episodes/notes.txt"),
    ],
)
def test_a_users_file_deep_inside_an_earlier_output_is_found_too(
    written, tiny_dataset, cvm_run, tmp_path, capsys, kind, inside, named
):
    out = shutil.copytree(written[kind], tmp_path / "out")
    (out / inside).parent.mkdir(parents=True, exist_ok=True)
    (out / inside).write_text("precious")
    line = fails(capsys, [*argv_of(kind, tiny_dataset, cvm_run), "--out", str(out), "--overwrite"])
    assert f"does not write ({named}), which --overwrite would delete" in line
    assert (out / inside).read_text() == "precious"


def test_a_maad_export_that_holds_a_users_file_is_not_replaced(written, tmp_path):
    from saber_sim.data.maad import export_maad

    out = shutil.copytree(written["dataset"] / "maad", tmp_path / "maad")
    (out / "notes.txt").write_text("precious")
    with pytest.raises(UserError, match=r"holds files a MAAD export does not write \(notes.txt\)"):
        export_maad(read_dataset(written["dataset"]), out, overwrite=True)
    assert (out / "notes.txt").read_text() == "precious"


def test_an_output_of_the_command_alone_is_still_replaced(written, tmp_path, capsys):
    out = shutil.copytree(written["dataset"], tmp_path / "ds")
    assert DATASET.foreign(out) is None and (out / "train").is_dir() and (out / "maad" / "train").is_dir()
    assert main([*SMALL, "--seed", "1", "--out", str(out), "--overwrite"]) == 0
    assert read_meta(out)["seed"] == 1 and [p.name for p in tmp_path.iterdir()] == ["ds"]
    stress = tmp_path / "stress"  # a stress report with its closed-loop section's files
    stress.mkdir()
    for name in (
        "metrics.json",
        "metrics.md",
        "scores.parquet",
        *(p.name for p in written["closed-loop output"].iterdir()),
    ):
        (stress / name).write_text("")
    assert STRESS_REPORT.foreign(stress) == "alarm.json"  # without the section, its files are not the report's
    assert STRESS_REPORT.with_entries(CLOSED_LOOP_OUTPUT.entries).foreign(stress) is None


@pytest.mark.parametrize("command", ["generate", "evaluate", "stress", "closed-loop"])
@pytest.mark.parametrize("where", [".", ".."])
def test_the_current_folder_or_one_holding_it_is_refused_as_out_before_any_work(
    written, tiny_dataset, cvm_run, tmp_path, monkeypatch, capsys, command, where
):
    kind = {"generate": "dataset", "evaluate": "evaluation", "stress": "stress report"}.get(
        command, "closed-loop output"
    )
    out = shutil.copytree(written[kind], tmp_path / "out")
    (out / "sub").mkdir()
    monkeypatch.chdir(out if where == "." else out / "sub")
    episodes = []
    monkeypatch.setattr(generator, "run_episode", lambda *a: episodes.append(a))
    monkeypatch.setattr(saber_sim.online.closed_loop, "run_drives", lambda *a, **k: episodes.append(a))
    line = fails(capsys, [*argv_of(kind, tiny_dataset, cvm_run), "--out", where, "--overwrite"])
    assert f"--out {where} is or holds the current folder" in line and episodes == []
    assert (out / "sub").is_dir() and any(out.iterdir())


def test_an_out_that_holds_the_dataset_or_a_score_file_is_refused(tiny_dataset, cvm_run, tmp_path, capsys):
    data = shutil.copytree(tiny_dataset, tmp_path / "mine" / "tiny")
    scores = tmp_path / "mine" / "scores.csv"
    frame_table(read_dataset(data, ("test",))["test"]).assign(model="m", seed=0, score=1.0).to_csv(scores)
    base = ["evaluate", "--data", str(data), "--out", str(tmp_path / "mine"), "--overwrite"]
    assert f"holds the input {data}" in fails(capsys, [*base, "--runs", str(cvm_run)])
    assert f"holds the input {scores}" in fails(
        capsys,
        [
            "evaluate",
            "--data",
            str(tiny_dataset),
            "--scores",
            str(scores),
            "--out",
            str(tmp_path / "mine"),
            "--overwrite",
        ],
    )
    assert read_meta(data) and scores.is_file()


# -- 2. a name that becomes a path stays one file name inside --out ------------------------------------------
@pytest.mark.parametrize("name", ["../../../x", "a/b", "..", ".", ".hidden", "", "  ", "x" * 256, "back\\slash"])
def test_a_name_that_would_leave_the_output_folder_is_refused(tmp_path, name):
    with pytest.raises(UserError, match="cannot be a file name inside the output folder.*; rename it"):
        output_path(tmp_path, name, "model", "rename it")
    assert output_path(tmp_path, "saber-vae_episode3.png", "model", "rename it") == tmp_path / "saber-vae_episode3.png"


def test_an_outside_model_named_as_a_path_writes_nothing_outside_out(tiny_dataset, tmp_path, capsys):
    labels = frame_table(read_dataset(tiny_dataset, ("test",))["test"])
    scores = tmp_path / "in" / "scores.parquet"
    scores.parent.mkdir()
    labels.assign(model="../../escaped", seed=0, score=labels["t"].astype(float)).to_parquet(scores)
    out = tmp_path / "a" / "b" / "eval"
    line = fails(capsys, ["evaluate", "--data", str(tiny_dataset), "--scores", str(scores), "--out", str(out)])
    assert f"{scores}: model '../../escaped' cannot be a file name" in line and "rename it in the score file" in line
    assert [p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if not p.is_dir()] == ["in/scores.parquet"]
    assert not out.exists() and not any("escaped" in p.name for p in tmp_path.parent.rglob("*"))


def test_a_run_name_or_plug_in_name_that_is_a_path_is_refused(tiny_dataset, cvm_run, tmp_path, monkeypatch, capsys):
    with pytest.raises(UserError, match="unknown model '../escaped'"):
        train_runs(["../escaped"], [0], tiny_dataset, tmp_path / "runs", progress=False)
    assert list(tmp_path.iterdir()) == []
    ckpt = load_checkpoint(cvm_run / "checkpoint.pt")  # a checkpoint whose model name is a path
    import torch

    (tmp_path / "run").mkdir()
    torch.save({**ckpt, "model": "../escaped"}, tmp_path / "run" / "checkpoint.pt")
    line = fails(
        capsys, ["evaluate", "--data", str(tiny_dataset), "--runs", str(tmp_path / "run"), "--out", str(tmp_path / "e")]
    )
    assert "unknown model '../escaped'" in line and not (tmp_path / "e").exists()
    (tmp_path / "escape_plugin.py").write_text(
        textwrap.dedent(
            """
            from policies.behaviour import Behaviour

            class Escape(Behaviour):
                name = "../../escaped"
                layouts = ("following",)

                def control(self, driver):
                    return None
            """
        )
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, "escape_plugin", raising=False)
    line = fails(capsys, ["stress", "--checkpoint", str(cvm_run), "--anomaly", "escape_plugin:Escape", "--out", "s"])
    assert "name must be a snake_case string" in line and not (tmp_path / "s").exists()


# -- 3. no silent wrong figure ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def labels(tiny_dataset) -> pd.DataFrame:
    return frame_table(read_dataset(tiny_dataset, ("test",))["test"])


def outside(labels: pd.DataFrame, path: Path, model: str = "mine", keep=None, **columns) -> Path:
    """A score file of ``model`` scoring the frames ``keep`` (default: all) with noisy labels."""
    score = np.random.default_rng(0).random(len(labels)) + 0.5 * (labels["label"] == 1)
    df = labels.assign(model=model, seed=0, score=np.where(keep if keep is not None else True, score, np.nan))
    df = df.assign(**columns)[["episode_id", "t", "model", "seed", "score"]]
    df.to_csv(path, index=False)
    return path


def test_outside_scores_that_skip_normal_frames_are_refused_or_shown_with_their_coverage(
    labels, tiny_dataset, cvm_run, tmp_path, capsys
):
    some = (labels["label"] == 1) | (np.random.default_rng(1).random(len(labels)) < 0.1)  # abnormal + 10 % normal
    partial = outside(labels, tmp_path / "partial.csv", keep=some.to_numpy())
    base = ["evaluate", "--data", str(tiny_dataset), "--runs", str(cvm_run), "--no-plots", "--out", str(tmp_path / "e")]
    line = fails(capsys, [*base, "--scores", str(partial)])
    assert f"{partial}: model 'mine' seed 0 scores" in line and "of the normal and 100.0% of the abnormal" in line
    assert "--allow-partial-scores" in line and not (tmp_path / "e").exists()
    assert main([*base, "--scores", str(partial), "--allow-partial-scores"]) == 0
    printed = capsys.readouterr().out
    shown = (labels["label"] == 0) & (labels["t"] > labels.groupby("episode_id")["t"].transform("min"))
    share = f"{100 * some[shown].mean():.1f}"
    for table in (printed, (tmp_path / "e" / "table1.md").read_text()):
        row = next(line for line in table.splitlines() if line.startswith("| mine |"))
        assert "normal frames scored | abnormal frames scored |" in table and row.endswith(f"| {share} | 100.0 |")
    assert "| mine | mine (frames scored) |" in (tmp_path / "e" / "table3.md").read_text()
    coverage = json.loads((tmp_path / "e" / "metrics.json").read_text())["coverage"]["overall"]
    assert {r["model"]: round(r["normal"], 3) for r in coverage} == {"cvm": 1.0, "mine": round(some[shown].mean(), 3)}


def test_complete_outside_scores_add_no_coverage_columns(labels, tiny_dataset, tmp_path, capsys):
    full = outside(labels, tmp_path / "full.csv")
    assert (
        main(
            ["evaluate", "--data", str(tiny_dataset), "--scores", str(full), "--no-plots", "--out", str(tmp_path / "e")]
        )
        == 0
    )
    assert "frames scored" not in capsys.readouterr().out + (tmp_path / "e" / "table1.md").read_text()


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda df: df.assign(score=df["score"].astype(object).where(df.index != 4, "high")),
            "column 'score' holds 'high' in row 5, not a number; write a number, or NaN",
        ),
        (
            lambda df: df.assign(model=df["model"].where(df.index != 2, "")),
            "column 'model' is empty in row 3; name the model",
        ),
        (
            lambda df: pd.concat([df, df.iloc[[7]]]),
            "model 'mine' seed 0 has several scores for frame (episode_id, t) = [",
        ),
        (lambda df: df.assign(model="cvm"), "model 'cvm' seed 0 is also in "),
        (lambda df: df.assign(t=df["t"] + 1000), "model 'mine' scores "),
        (
            lambda df: df.assign(seed=df["seed"].astype(object).where(df.index != 1, "one")),
            "column 'seed' must hold integers, got 'one' in row 2",
        ),
        (lambda df: df.assign(score=np.inf), "column 'score' holds inf in row 1; scores must be finite"),
    ],
)
def test_a_bad_score_file_is_one_line_naming_the_file_and_the_model_before_any_training(
    labels, tiny_dataset, cvm_run, tmp_path, monkeypatch, capsys, edit, message
):
    trained = []
    monkeypatch.setattr(saber_sim.offline.training, "train_run", lambda *a, **k: trained.append(a))
    path = tmp_path / "scores.csv"
    edit(pd.read_csv(outside(labels, path))).to_csv(path, index=False)
    argv = [
        "evaluate",
        "--data",
        str(tiny_dataset),
        "--runs",
        str(cvm_run),
        "--models",
        "saber-ae",
        "--scores",
        str(path),
    ]
    line = fails(capsys, [*argv, "--out", str(tmp_path / "e")])
    assert f"{path}: " in line and message in line and trained == []


@pytest.mark.parametrize(
    "env_id, config, message",
    [
        (
            "highway-v0",
            {},
            "the env runs at policy_frequency 1 Hz, but cvm was trained on data at simulation_frequency "
            "15 Hz and policy_frequency 5 Hz",
        ),
        ("highway-v0", {"simulation_frequency": 10, "policy_frequency": 5}, "runs at simulation_frequency 10 Hz"),
        ("highway-v0", {"simulation_frequency": 15, "policy_frequency": 5}, None),
    ],
)
def test_the_wrapper_refuses_an_env_stepping_at_another_frequency_than_the_training_data(
    cvm_run, env_id, config, message
):
    import highway_env  # noqa: F401  (registers highway-v0, which steps at 1 Hz)

    detector = load_detector(cvm_run)
    assert detector.training_frequencies == {"simulation_frequency": 15, "policy_frequency": 5}
    env = AnomalyScoreWrapper(gym.make(env_id, config=config), detector)
    if message is None:
        env.reset(seed=0)
        assert "anomaly_score" in env.step(1)[-1]
        return
    with pytest.raises(UserError, match=message) as err:
        env.reset(seed=0)
    assert "config={'simulation_frequency': 15, 'policy_frequency': 5}" in str(err.value)
    assert "check_frequencies=False" in str(err.value)
    unchecked = AnomalyScoreWrapper(gym.make(env_id, config=config), detector, check_frequencies=False)
    assert unchecked.reset(seed=0)[1]["anomaly_warmup"]
    assert AnomalyScoreWrapper(gym.make(env_id, config=config), CVM(), threshold=1.0).reset(seed=0)  # no data known


def test_the_shipped_checkpoints_know_their_training_frequencies():
    assert load_detector(PRETRAINED).training_frequencies == {"simulation_frequency": 15, "policy_frequency": 5}


@pytest.mark.parametrize("detector", ["cvm", 3, None])
def test_a_wrapper_given_a_models_name_says_how_to_load_one(detector):
    import envs

    with pytest.raises(TypeError, match=r"detector must be a Detector .*load_detector\(path\).*detector_class\("):
        AnomalyScoreWrapper(gym.make(envs.ENV_ID), detector)


def test_closed_loop_reports_the_budget_of_the_alarm_it_was_given(written, tmp_path, capsys):
    rule = AlarmRule.load(written["closed-loop output"] / "alarm.json")
    assert rule.false_alarms_per_hour == 600  # not the default budget, 1 per hour
    out = tmp_path / "cl"
    assert main([*CLOSED_LOOP, "--alarm", str(written["closed-loop output"] / "alarm.json"), "--out", str(out)]) == 0
    report = json.loads((out / "closed_loop.json").read_text())
    assert report["false_alarms_per_hour"] == 600 and report["alarm"]["false_alarms_per_hour"] == 600
    assert "Egos at 600 false alarm(s) per hour" in capsys.readouterr().out
    assert "Egos at 600 false alarm(s) per hour" in (out / "closed_loop.md").read_text()
    argv = [*CLOSED_LOOP, "--alarm", str(written["closed-loop output"] / "alarm.json"), "--false-alarms-per-hour", "30"]
    line = fails(capsys, [*argv, "--out", str(tmp_path / "other")])
    assert "--false-alarms-per-hour 30 contradicts --alarm" in line and "calibrated to 600 per hour" in line


@pytest.mark.parametrize(
    "option",
    [
        ["--seeds", "3"],
        ["--epochs", "2"],
        ["--recipe", "paper"],
        ["--backend", "ray"],
        ["--workers", "2"],
        ["--device", "cpu"],
    ],
)
def test_an_evaluate_option_for_training_without_models_is_an_error(tiny_dataset, cvm_run, tmp_path, capsys, option):
    argv = ["evaluate", "--data", str(tiny_dataset), "--runs", str(cvm_run), "--out", str(tmp_path / "e"), *option]
    line = fails(capsys, argv)
    assert f"{option[0]} acts only with --models, which is not given; add --models, or drop {option[0]}" in line
    assert not (tmp_path / "e").exists()


@pytest.mark.parametrize(
    "option",
    ["--false-alarms-per-hour", "--calibration-hours", "--normal-hours", "--reference-quantile", "--spike-share"],
)
def test_a_stress_budget_option_without_closed_loop_is_an_error(cvm_run, tmp_path, monkeypatch, capsys, option):
    episodes = []
    monkeypatch.setattr(generator, "run_episode", lambda *a: episodes.append(a))
    argv = ["stress", "--checkpoint", str(cvm_run), *STRESS, option, "0.5", "--out", str(tmp_path / "s")]
    assert f"{option} acts only with --closed-loop" in fails(capsys, argv) and episodes == []


# -- 4. no hang: a Ray cluster that is not there, or goes away -------------------------------------------------
def closed_port() -> int:
    """A local port nothing listens on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    "address, message",
    [
        ("127.0.0.1:{port}", "no Ray cluster answers at 127.0.0.1:{port} (connection refused); start one there"),
        ("ray://127.0.0.1:{port}", "no Ray cluster answers at ray://127.0.0.1:{port}"),
        ("head-node", "--address 'head-node' is not a Ray address; give HOST:PORT"),
    ],
)
def test_an_unreachable_ray_address_is_one_line_before_any_work(tmp_path, capsys, address, message):
    pytest.importorskip("ray")
    port = closed_port()
    out = tmp_path / "ds"
    argv = [
        "generate",
        "--preset",
        "tiny",
        "--backend",
        "ray",
        "--address",
        address.format(port=port),
        "--out",
        str(out),
    ]
    assert message.format(port=port) in fails(capsys, argv) and not out.exists()


def test_joining_ray_has_a_deadline_even_where_ray_retries_forever(monkeypatch):
    ray = pytest.importorskip("ray")
    import time

    import saber_sim.util.backends as backends

    def retrying(**kwargs):  # as Ray's own connection loop: every Exception swallowed, retried
        while True:
            try:
                time.sleep(0.05)
            except Exception:
                pass

    monkeypatch.setattr(ray, "init", retrying)
    monkeypatch.setattr(backends, "RAY_INIT_TIMEOUT_S", 0.3)
    with pytest.raises(UserError, match="could not join the Ray cluster at 10.0.0.1:6379 within 0.3 s"):
        backends.init_ray(address="10.0.0.1:6379")


def test_workers_with_a_cluster_address_is_an_error(tmp_path, capsys):
    pytest.importorskip("ray")
    argv = [
        "generate",
        "--backend",
        "ray",
        "--address",
        "10.0.0.1:6379",
        "--workers",
        "2",
        "--out",
        str(tmp_path / "d"),
    ]
    assert "--workers sizes the local Ray saber-sim starts" in fails(capsys, argv) and not (tmp_path / "d").exists()


class FakeRay:
    """The Ray API :class:`saber_sim.util.backends._RayPool` calls, for a cluster that stops answering."""

    class exceptions:  # noqa: N801  (as ray.exceptions)
        class GetTimeoutError(Exception):
            pass

        class RayTaskError(Exception):
            pass

    def __init__(self, finishes: bool) -> None:
        self.finishes, self.timeouts, self.cancelled = finishes, [], []

    def remote(self, **resources):
        return lambda fn: type("Remote", (), {"remote": staticmethod(lambda *args: object())})

    def wait(self, refs, num_returns, timeout=None):
        self.timeouts.append(timeout)
        return (refs[:1] if self.finishes else []), refs

    def get(self, ref, timeout=None):
        self.timeouts.append(timeout)
        raise self.exceptions.GetTimeoutError

    def cancel(self, ref, force):
        self.cancelled.append(ref)


@pytest.mark.parametrize(
    "finishes, message",
    [
        (False, "the Ray cluster at 127.0.0.1:{port} stopped answering while 2 tasks ran"),
        (True, "the result of a finished task did not arrive from the Ray cluster at 127.0.0.1:{port}"),
    ],
)
def test_a_ray_cluster_that_goes_away_mid_run_is_one_error_and_every_call_has_a_timeout(finishes, message):
    port = closed_port()
    ray = FakeRay(finishes)
    pool = _RayPool(ray, abs, [(1,), (2,)], 1, 0, 0, f"127.0.0.1:{port}")
    with pytest.raises(UserError, match=message.format(port=port).replace("(", r"\(")):
        list(_in_order(2, pool, 1, None))
    assert ray.timeouts and None not in ray.timeouts and RAY_POLL_S in ray.timeouts
    assert len(ray.cancelled) == 2  # the tasks without a result are cancelled


# -- 5. everything that can be validated is, before the work -------------------------------------------------------
@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda d: {**d, "false_alarms_per_hour": math.nan},
            "false_alarms_per_hour must be a number in (0, 3600], got nan",
        ),
        (lambda d: {**d, "false_alarms_per_hour": "30"}, "false_alarms_per_hour must be a number, got '30'"),
        (lambda d: {**d, "reference": None}, "reference must be a number, got None"),
        (lambda d: {**d, "threshold": -1.0}, "needs a finite reference and threshold >= 0"),
        (lambda d: {k: v for k, v in d.items() if k != "threshold"}, "no field 'threshold'"),
        (lambda d: {**d, "colour": "red"}, "unknown fields ['colour']"),
        (
            lambda d: {**d, "calibration": {**d["calibration"], "hours": 0}},
            "calibration field 'hours' must be a number of hours > 0",
        ),
        (
            lambda d: {**d, "calibration": {**d["calibration"], "fingerprint": "abc"}},
            "'fingerprint' must be a sha256 in hex",
        ),
        (
            lambda d: {**d, "calibration": {**d["calibration"], "seed": -1}},
            "calibration field 'seed' must be an integer >= 0",
        ),
    ],
)
def test_every_field_of_an_alarm_json_is_checked_before_any_drive(
    written, tmp_path, monkeypatch, capsys, edit, message
):
    drives = []
    monkeypatch.setattr(saber_sim.online.closed_loop, "run_drives", lambda *a, **k: drives.append(a))
    rule = json.loads((written["closed-loop output"] / "alarm.json").read_text())
    bad = tmp_path / "alarm.json"
    bad.write_text(json.dumps(edit(rule)))
    line = fails(capsys, [*CLOSED_LOOP, "--alarm", str(bad), "--out", str(tmp_path / "cl")])
    assert f"{bad} is not a saber-sim alarm rule (" in line and message in line and "calibrate a new one" in line
    assert drives == [] and not (tmp_path / "cl").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["generate", "--preset", "maad", "--scale", "1000000000000"],
            "would have 2.31e+14 episodes; this machine can plan at most",
        ),
        (["generate", "--preset", "tiny", "--train-episodes", "10000000000"], "can plan at most"),
        (["generate", "--preset", "tiny", "--seed", str(2**63)], "seed must be an integer >= 0 and < 2**63"),
        (
            [
                "stress",
                "--checkpoint",
                "{run}",
                "--anomaly",
                "policies.extra_anomalies:SuddenBraking",
                "--episodes",
                "10000000000",
            ],
            "can plan at most",
        ),
        (
            [
                "stress",
                "--checkpoint",
                "{run}",
                "--anomaly",
                "policies.extra_anomalies:SuddenBraking",
                "--seed",
                str(2**64),
            ],
            "seed must be an integer >= 0 and < 2**63",
        ),
        ([*CLOSED_LOOP, "--calibration-hours", "1e12"], "--calibration-hours 1e+12 would have 9e+14 episodes"),
        ([*CLOSED_LOOP, "--episodes", "10000000000"], "each anomaly class would have 1e+10 episodes"),
        ([*CLOSED_LOOP, "--seed", "-1"], "seed must be an integer >= 0"),
        (
            ["evaluate", "--data", "{data}", "--models", "cvm", "--seeds", str(10**12)],
            "--seeds 1000000000000 would have 1e+12 training runs; this machine can plan at most",
        ),
        (
            ["train", "--model", "saber-ae", "--data", "{data}", "--seed", str(2**63)],
            "seed must be an integer >= 0 and < 2**63",
        ),
    ],
)
def test_counts_scales_and_seeds_beyond_the_machine_are_one_line_with_the_bound(
    tiny_dataset, cvm_run, tmp_path, monkeypatch, capsys, argv, message
):
    episodes = []
    monkeypatch.setattr(generator, "run_episode", lambda *a: episodes.append(a))
    monkeypatch.setattr(saber_sim.online.closed_loop, "run_drives", lambda *a, **k: episodes.append(a))
    argv = [a.format(run=cvm_run, data=tiny_dataset) for a in argv]
    line = fails(capsys, [*argv, "--out", str(tmp_path / "out")])
    assert message in line and episodes == [] and not (tmp_path / "out").exists()
    if "plan at most" in message:
        assert f"{most_planned():,}" in line and "GiB of memory" in line


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["train", "--model", "cvm", "--data", "d", "--out", "o", "--threads", "100000"],
            "argument --threads: must be an integer from 1 to {cores} (the CPU cores this process may use), got 100000",
        ),
        (
            ["evaluate", "--data", "d", "--out", "o", "--threads", "0"],
            "argument --threads: must be an integer from 1 to",
        ),
        (
            [*CLOSED_LOOP, "--workers", "100000"],
            "argument --workers: must be an integer from 1 to {workers} (4 per CPU",
        ),
    ],
)
def test_thread_and_process_counts_are_bounded_by_the_cores(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    line = one_line(capsys, argv[0])
    assert message.format(cores=usable_cores(), workers=4 * usable_cores()) in line


REAL_FSYNC = os.fsync


def flush_fails_after(monkeypatch, writes: int, path_part: str) -> list[str]:
    """Make the disk full when the ``writes+1``-th output whose path holds ``path_part`` is flushed (``ENOSPC`` from
    ``fsync``, where a full disk shows on file systems that allocate late); returns the flushed paths."""
    real, flushed = REAL_FSYNC, []

    def fsync(fd: int) -> None:
        name = os.readlink(f"/proc/self/fd/{fd}")
        if path_part in name:
            flushed.append(name)
            if len(flushed) > writes:
                raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return flushed


def test_a_full_disk_while_training_is_one_line_and_keeps_the_earlier_checkpoint(
    tiny_dataset, tmp_path, monkeypatch, capsys
):
    run = tmp_path / "run"
    flushed = flush_fails_after(monkeypatch, 1, "checkpoint.pt")  # the 1st epoch's checkpoint, then the final one
    argv = [
        "train",
        "--model",
        "saber-ae",
        "--data",
        str(tiny_dataset),
        "--epochs",
        "1",
        "--out",
        str(run),
        "--no-progress",
    ]
    line = fails(capsys, argv)
    assert line.endswith(
        f"No space left on device: {run / 'checkpoint.pt'}; free some space (or write to another disk) "
        "and run again; no earlier output was changed"
    )
    assert len(flushed) == 2 and [p.name for p in run.iterdir()] == ["checkpoint.pt"]  # no temporary left
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert not ckpt["complete"] and ckpt["training"]["epoch"] == 1  # the 1st epoch's, whole: --resume finishes it


def test_a_full_disk_at_any_output_is_one_line_and_leaves_the_old_output(
    written, tiny_dataset, cvm_run, tmp_path, monkeypatch, capsys
):
    old = shutil.copytree(written["evaluation"], tmp_path / "eval")
    before = files_of(old)
    for writes in range(3):  # the 1st, 2nd and 3rd output of the evaluation
        flush_fails_after(monkeypatch, writes, str(tmp_path))
        line = fails(capsys, [*argv_of("evaluation", tiny_dataset, cvm_run), "--out", str(old), "--overwrite"])
        assert "No space left on device: " in line and "no earlier output was changed" in line
        assert files_of(old) == before and sorted(p.name for p in tmp_path.iterdir()) == ["eval"]
    flush_fails_after(monkeypatch, 0, str(tmp_path))
    line = fails(capsys, ["render", "--data", str(tiny_dataset), "--out", str(tmp_path / "ep.png")])
    assert f"No space left on device: {tmp_path / 'ep.png'}" in line and sorted(p.name for p in tmp_path.iterdir()) == [
        "eval"
    ]


def _file_size_limit(limit: int):
    def apply() -> None:  # in the child: writes past ``limit`` bytes fail (EFBIG) instead of killing it
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    return apply


@pytest.mark.slow
def test_the_kernel_refusing_a_checkpoint_write_keeps_the_earlier_one(tiny_dataset, tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    flush_fails_after(monkeypatch, 1, "checkpoint.pt")
    argv = ["train", "--model", "saber-ae", "--data", str(tiny_dataset), "--epochs", "1", "--no-progress"]
    fails(capsys, [*argv, "--out", str(run)])
    monkeypatch.undo()
    before = (run / "checkpoint.pt").read_bytes()
    argv = [
        sys.executable,
        "-W",
        "ignore",
        "-m",
        "saber_sim.cli",
        "train",
        "--model",
        "saber-ae",
        "--data",
        str(tiny_dataset),
    ]
    res = subprocess.run(
        [*argv, "--out", str(run), "--resume", "--no-progress"],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=_file_size_limit(2**16),  # a torch.save to the file turns this into a RuntimeError
    )
    err = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(err) == 1, res.stderr
    assert err[0].startswith(f"saber-sim train: error: File too large: {run / 'checkpoint.pt'}; free some space")
    assert (run / "checkpoint.pt").read_bytes() == before and [p.name for p in run.iterdir()] == ["checkpoint.pt"]
