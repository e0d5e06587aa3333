"""Fault injection: bad input and crashes end in one line, lose nothing and leave nothing that looks complete.

Each case runs the real command (in-process ``main`` where the outcome is the message, a
subprocess where the process itself must die: ``kill -9`` at a chosen point of generation
and training) and asserts the exit status, the single ``saber-sim <cmd>: error:`` line and
the state of the files afterwards.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from cli_errors import fails

import saber_sim.offline.training
import saber_sim.util.atomic
from saber_sim.cli import main
from saber_sim.data import generator
from saber_sim.data.io import read_dataset, read_meta
from saber_sim.data.maad import export_maad
from saber_sim.models import load_checkpoint
from saber_sim.models.base import save_checkpoint
from saber_sim.offline.training import load_splits, make_detector, train_run
from saber_sim.util.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=ENV)


@pytest.fixture(scope="module")
def cvm_run(tiny_dataset, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "cvm"
    train_run("cvm", tiny_dataset, run, progress=False)
    return run


def copy_dataset(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def rehash(folder: Path) -> None:
    """Make meta.json's hashes match the files again (as if the generator itself had written them)."""
    meta = json.loads((folder / "meta.json").read_text())
    meta["files"] = {f: hashlib.sha256((folder / f).read_bytes()).hexdigest() for f in meta["files"]}
    (folder / "meta.json").write_text(json.dumps(meta))


# -- 1. --overwrite never deletes what saber-sim did not write --------------------------------------
def test_overwrite_refuses_a_folder_that_is_not_a_dataset_and_keeps_its_files(tmp_path, capsys):
    precious = tmp_path / "X" / "src" / "important.txt"
    precious.parent.mkdir(parents=True)
    precious.write_text("precious")
    line = fails(capsys, ["generate", "--preset", "tiny", "--out", str(tmp_path / "X"), "--overwrite", "--no-progress"])
    assert "is not a saber-sim dataset" in line and "--overwrite replaces only one" in line
    assert precious.read_text() == "precious" and sorted(p.name for p in tmp_path.iterdir()) == ["X"]


def test_every_output_folder_follows_the_same_rule(tiny_dataset, cvm_run, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "metrics.json").write_text("my own metrics")
    for argv in (
        ["evaluate", "--data", str(tiny_dataset), "--runs", str(cvm_run), "--no-plots"],
        ["stress", "--checkpoint", str(cvm_run), "--anomaly", "policies.extra_anomalies:SuddenBraking"],
    ):
        assert "exists; pass --overwrite" in fails(capsys, [*argv, "--out", str(mine)])
        assert "is not a saber-sim" in fails(capsys, [*argv, "--out", str(mine), "--overwrite"])
    export = tmp_path / "maad"
    with pytest.raises(UserError, match="not a saber-sim MAAD export"):
        export_maad(read_dataset(tiny_dataset), mine, overwrite=True)
    assert (mine / "metrics.json").read_text() == "my own metrics" and not export.exists()
    picture = tmp_path / "mine.png"
    picture.write_text("my picture")
    assert "exists; pass --overwrite" in fails(capsys, ["render", "--data", str(tiny_dataset), "--out", str(picture)])
    assert picture.read_text() == "my picture"


def test_an_output_folder_that_holds_an_input_is_refused_before_any_work(tiny_dataset, cvm_run, tmp_path, capsys):
    evaluation = tmp_path / "eval"
    base = ["evaluate", "--data", str(tiny_dataset), "--no-plots", "--out", str(evaluation)]
    assert main([*base, "--runs", str(cvm_run)]) == 0
    shipped = shutil.copytree(cvm_run, evaluation / "cvm-seed0")  # a run kept beside its evaluation's metrics.json
    capsys.readouterr()
    for argv in (
        [*base, "--runs", str(shipped), "--overwrite"],
        ["stress", "--checkpoint", str(shipped), "--anomaly", "Reversing", "--out", str(evaluation), "--overwrite"],
        ["closed-loop", "--checkpoint", str(shipped), "--out", str(evaluation), "--overwrite"],
    ):
        line = fails(capsys, argv)
        assert f"holds the input {shipped}" in line and "choose another --out" in line
    assert load_checkpoint(shipped / "checkpoint.pt")["complete"] and (evaluation / "metrics.json").is_file()
    line = fails(capsys, [*base, "--runs", str(cvm_run), "--overwrite"])  # nor is a folder a user keeps there
    assert "holds files an evaluation does not write (cvm-seed0)" in line and (shipped / "checkpoint.pt").is_file()
    runs = evaluation / "runs"  # an evaluation's own runs/ folder is kept when it is replaced
    runs.mkdir()
    shipped.rename(runs / "cvm-seed0")
    assert main([*base, "--runs", str(runs / "cvm-seed0"), "--overwrite"]) == 0
    assert (runs / "cvm-seed0" / "checkpoint.pt").is_file() and (evaluation / "metrics.json").is_file()


def test_outputs_get_the_modes_of_plain_files_and_folders_under_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        saber_sim.util.atomic.write_text(tmp_path / "a.txt", "x")
        with saber_sim.util.atomic.atomic_dir(tmp_path / "out") as tmp:
            (tmp / "b.txt").write_text("y")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "out").stat().st_mode & 0o777 == 0o750


def test_an_empty_output_folder_counts_as_absent(tmp_path, capsys):
    out = tmp_path / "empty"
    out.mkdir()
    argv = ["generate", "--preset", "tiny", "--train-episodes", "1", "--test-per-class", "0", "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    assert read_meta(out)["counts"]["train"]["episodes"] == 1


# -- 2. corrupt data is refused on read; a first-epoch non-finite loss is an error -------------------
def test_zeroed_bytes_that_still_parse_are_refused_by_the_sha256(tiny_dataset, tmp_path, capsys):
    data = copy_dataset(tiny_dataset, tmp_path / "zeroed")
    path = data / "train.parquet"
    group = pq.ParquetFile(path).metadata.row_group(0)
    column = next(group.column(i) for i in range(group.num_columns) if group.column(i).path_in_schema == "vx")
    raw = bytearray(path.read_bytes())
    # zstd stores incompressible floats as raw blocks: zeros there decode to other numbers
    middle = column.dictionary_page_offset + column.total_compressed_size // 2
    raw[middle : middle + 13] = bytes(13)
    path.write_bytes(raw)
    changed = pd.read_parquet(path)["vx"]  # still parses, with other values: only the hash can tell
    assert not changed.equals(pd.read_parquet(tiny_dataset / "train.parquet")["vx"])
    run = tmp_path / "run"
    line = fails(capsys, ["train", "--model", "saber-vae", "--data", str(data), "--out", str(run), "--epochs", "1"])
    assert "train.parquet does not match the sha256 in meta.json" in line and "regenerate" in line
    assert not (run / "checkpoint.pt").exists()


@pytest.mark.parametrize(
    "column, value, message",
    [
        ("vx", np.nan, "'vx' has 1 value(s) that are non-finite"),
        ("x", np.inf, "'x' has 1 value(s) that are non-finite"),
        ("vy", 7e200, "'vy' has 1 value(s)"),
        ("heading", 4.0, "'heading' has 1 value(s)"),
        ("label", 5, "'label' has 1 value(s)"),
    ],
)
def test_non_finite_or_impossible_values_are_refused_on_read(tiny_dataset, tmp_path, column, value, message):
    data = copy_dataset(tiny_dataset, tmp_path / "bad")
    df = pd.read_parquet(data / "train.parquet")
    df.loc[5, column] = value
    df.to_parquet(data / "train.parquet", index=False)
    rehash(data)
    with pytest.raises(UserError, match="train.parquet: column " + message.replace("(", r"\(").replace(")", r"\)")):
        read_dataset(data)


def test_a_non_finite_first_epoch_is_an_error_and_a_later_one_stops_training(tiny_dataset):
    splits = load_splits(tiny_dataset)
    bad = load_splits(tiny_dataset)["train"]
    bad.X[:] = np.nan  # bypasses the dataset checks, as a diverging optimiser would
    det = make_detector("saber-ae", epochs=3, progress=False)
    with pytest.raises(UserError, match="non-finite training loss in the first epoch, so nothing was trained"):
        det.fit(bad, splits["val"])
    assert det.threshold_ is None


# -- 3. a resumed run takes everything from its checkpoint ------------------------------------------
def kill_at(call: str, when: int, code: str, path: str | None = None) -> str:
    """Python that SIGKILLs itself at the ``when``-th call of ``os.replace`` (atomic writes; with ``path``, counting
    only the moves from or to it) or of an episode."""
    return textwrap.dedent(
        f"""
        import os, signal, sys
        import saber_sim.util.atomic as atomic
        import saber_sim.data.generator as generator
        calls = {{"n": 0}}
        def counting(real):
            def wrapped(*args, **kwargs):
                calls["n"] += {path!r} is None or {path!r} in map(str, args)
                if calls["n"] == {when}:
                    os.kill(os.getpid(), signal.SIGKILL)
                return real(*args, **kwargs)
            return wrapped
        if {call!r} == "replace":
            atomic.os.replace = counting(os.replace)
        else:
            generator.run_episode = counting(generator.run_episode)
        from saber_sim.cli import main
        sys.exit(main({code}))
        """
    )


@pytest.fixture(scope="module")
def killed_run(tiny_dataset, tmp_path_factory):
    """A saber-vae run (seed 3, 3 epochs) killed -9 while writing its 2nd checkpoint, and the same run uninterrupted."""
    root = tmp_path_factory.mktemp("killed")
    argv = ["train", "--model", "saber-vae", "--data", str(tiny_dataset), "--seed", "3", "--epochs", "3"]
    killed = python(kill_at("replace", 2, repr([*argv, "--out", str(root / "run"), "--no-progress"])), root)
    straight = root / "straight"
    assert main([*argv, "--out", str(straight), "--no-progress"]) == 0
    return root / "run", straight, killed


@pytest.mark.slow
def test_kill_9_while_writing_a_checkpoint_leaves_the_last_one_and_resume_finishes_it_identically(
    killed_run, tiny_dataset, tmp_path
):
    run, straight, killed = killed_run
    assert killed.returncode == -signal.SIGKILL
    leftovers = [p.name for p in run.iterdir() if p.name != "checkpoint.pt"]
    assert len(leftovers) == 1 and leftovers[0].startswith(".checkpoint.pt.saber-tmp-")  # the 2nd, unfinished
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert not ckpt["complete"] and ckpt["training"]["epoch"] == 1  # the 1st, whole
    copy = shutil.copytree(run, tmp_path / "copy")
    assert main(["train", "--model", "saber-vae", "--data", str(tiny_dataset), "--out", str(copy), "--resume"]) == 0
    assert sorted(p.name for p in copy.iterdir()) == ["checkpoint.pt"]  # the leftover is cleaned up
    resumed, reference = load_checkpoint(copy / "checkpoint.pt"), load_checkpoint(straight / "checkpoint.pt")
    assert resumed["complete"] and resumed["seed"] == 3 and resumed["config"]["train"]["seed"] == 3
    assert resumed["history"] == reference["history"]
    for k, v in reference["state"]["state_dict"].items():
        assert v.equal(resumed["state"]["state_dict"][k]), k


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--seed", "5"], "--seed 5 (the run has 3) contradicts the interrupted run"),
        (["--epochs", "9"], "--epochs 9 (the run has 3) contradicts"),
        (["--device", "cuda"], "--device 'cuda' (the run has 'cpu')"),
    ],
)
@pytest.mark.slow
def test_resume_with_a_contradicting_flag_is_an_error(killed_run, tiny_dataset, tmp_path, capsys, flags, message):
    run = shutil.copytree(killed_run[0], tmp_path / "run")
    before = (run / "checkpoint.pt").read_bytes()
    base = ["train", "--model", "saber-vae", "--data", str(tiny_dataset), "--out", str(run), "--resume"]
    assert message in fails(capsys, [*base, *flags])
    assert (run / "checkpoint.pt").read_bytes() == before


@pytest.mark.slow
def test_resume_of_a_finished_run_with_other_flags_is_an_error(killed_run, tiny_dataset, capsys):
    straight = killed_run[1]
    base = ["train", "--data", str(tiny_dataset), "--out", str(straight), "--resume"]
    assert "is a 'saber-vae' run, not 'saber-ae'" in fails(capsys, [*base, "--model", "saber-ae"])
    assert "--epochs 5 (the run has 3) contradicts the finished run" in fails(
        capsys, [*base, "--model", "saber-vae", "--epochs", "5"]
    )
    assert main([*base, "--model", "saber-vae", "--seed", "3"]) == 0  # agreeing flags: a no-op


# -- kill -9 of generation --------------------------------------------------------------------------
def test_kill_9_mid_generation_leaves_no_dataset_and_the_next_run_cleans_up(tmp_path):
    out, unbroken = tmp_path / "ds", tmp_path / "unbroken"
    small = ["generate", "--preset", "tiny", "--train-episodes", "1", "--test-per-class", "0", "--no-progress"]
    argv = [*small, "--out", str(out)]  # six episodes
    killed = python(kill_at("episode", 4, repr(argv)), tmp_path)
    assert killed.returncode == -signal.SIGKILL
    left = [p.name for p in tmp_path.iterdir()]
    assert len(left) == 1 and left[0].startswith(".ds.saber-tmp-")  # the unfinished temporary folder only
    assert main(argv) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]
    assert main([*small, "--out", str(unbroken)]) == 0
    assert read_meta(out)["content_hash"] == read_meta(unbroken)["content_hash"]


def test_kill_9_while_replacing_a_dataset_keeps_the_old_one(tmp_path):
    out = tmp_path / "ds"
    small = ["generate", "--preset", "tiny", "--train-episodes", "1", "--test-per-class", "0", "--no-progress"]
    assert main([*small, "--out", str(out)]) == 0
    old = read_meta(out)
    # the 1st move of the output folder takes the old dataset aside, the 2nd (where it is killed) would move the new
    # one in
    argv = [*small, "--seed", "1", "--out", str(out), "--overwrite"]
    killed = python(kill_at("replace", 2, repr(argv), path=str(out)), tmp_path)
    assert killed.returncode == -signal.SIGKILL and not out.exists()
    saber_sim.util.atomic.clean_stale(out)  # what the next write of this output does first
    assert read_meta(out) == old and [p.name for p in tmp_path.iterdir()] == ["ds"]


def test_an_evaluation_interrupted_while_moving_in_is_never_complete_looking(tiny_dataset, cvm_run, tmp_path, capsys):
    out = tmp_path / "eval"
    argv = ["evaluate", "--data", str(tiny_dataset), "--runs", str(cvm_run), "--out", str(out), "--no-plots"]
    real, moved = os.replace, []

    def crash_after_two(src, dst):  # the 3rd move of an output into the evaluation folder is interrupted
        if Path(dst).parent == out:
            if len(moved) == 2:
                raise KeyboardInterrupt
            moved.append(dst)
        real(src, dst)

    saber_sim.util.atomic.os.replace = crash_after_two
    try:
        assert main(argv) == 130
    finally:
        saber_sim.util.atomic.os.replace = real
    capsys.readouterr()
    assert len(moved) == 2 and not (out / "metrics.json").exists()  # some outputs, never the one marking completeness
    assert "exists; pass --overwrite" in fails(capsys, argv)
    assert main([*argv, "--overwrite"]) == 0 and json.loads((out / "metrics.json").read_text())["runs"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries left beside it


def test_stale_temporaries_of_live_processes_are_left_alone(tmp_path):
    out = tmp_path / "x.txt"
    dead = tmp_path / ".x.txt.saber-tmp-999999999-abc"
    live = tmp_path / f".x.txt.saber-tmp-{os.getpid()}-abc"
    dead.write_text("left by a crash")
    live.write_text("being written")
    saber_sim.util.atomic.write_text(out, "new")
    assert out.read_text() == "new" and not dead.exists() and live.exists()


# -- 4. plug-ins that misbehave -----------------------------------------------------------------------
PLUGINS = """
import math
from policies.behaviour import Behaviour
from policies.control import steer_along


class Fine(Behaviour):
    name = "fault_fine"
    layouts = ("following",)

    def control(self, driver):
        return {"steering": steer_along(driver, driver.lane), "acceleration": 0.0}


def command(**values):
    def control(self, driver):
        return values.get("returned", {"steering": 0.0, "acceleration": values.get("acceleration", 0.0)})
    return control


class Raises(Fine):
    name = "fault_raises"

    def control(self, driver):
        raise RuntimeError("boom")


class NanCommand(Fine):
    name = "fault_nan"
    control = command(acceleration=math.nan)


class InfCommand(Fine):
    name = "fault_inf"
    control = command(acceleration=math.inf)


class HugeCommand(Fine):
    name = "fault_huge"
    control = command(acceleration=1e300)


class WrongKeys(Fine):
    name = "fault_keys"
    control = command(returned={"steer": 0.0, "acc": 0.0})


class NotADict(Fine):
    name = "fault_not_dict"
    control = command(returned=3.0)


class EmptyDict(Fine):
    name = "fault_empty"
    control = command(returned={})


class NeverReady(Fine):
    name = "fault_never_ready"

    @classmethod
    def ready(cls, driver, partner):
        return False


class ReadyRaises(Fine):
    name = "fault_ready_raises"

    @classmethod
    def ready(cls, driver, partner):
        raise KeyError("partner")


class StartRaises(Fine):
    name = "fault_start_raises"

    def start(self, driver):
        1 / 0


class BadLabel(Fine):
    name = "fault_label"

    def label(self, t):
        return 7


class NanDynamics(Fine):
    name = "fault_dynamics"

    def dynamics(self, driver, dt):
        driver.position = driver.position * math.nan
        return True


class InitRaises(Fine):
    name = "fault_init"

    def __init__(self, *args):
        raise TypeError("bad init")
"""


@pytest.mark.parametrize(
    "cls, hook, problem",
    [
        ("Raises", "control", "raised RuntimeError: boom at fault_plugins.py:"),
        ("NanCommand", "control", "returned {'acceleration': nan}"),
        ("InfCommand", "control", "returned {'acceleration': inf}"),
        ("HugeCommand", "control", "returned {'acceleration': 1e+300}"),
        ("WrongKeys", "control", "returned keys ['acc', 'steer']"),
        ("NotADict", "control", "returned a float"),
        ("EmptyDict", "control", "returned keys []"),
        ("ReadyRaises", "ready", "raised KeyError: 'partner'"),
        ("StartRaises", "start", "raised ZeroDivisionError: division by zero"),
        ("BadLabel", "label", "returned 7; expected 0 normal, 1 abnormal or 2 ignore"),
        ("NanDynamics", "dynamics", "left the vehicle's position, heading or speed non-finite"),
        ("InitRaises", "__init__", "raised TypeError: bad init"),
    ],
)
def test_a_misbehaving_plug_in_is_one_line_naming_it_the_hook_and_the_episode(
    cvm_run, tmp_path, monkeypatch, capsys, cls, hook, problem
):
    (tmp_path / "fault_plugins.py").write_text(textwrap.dedent(PLUGINS))
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, "fault_plugins", raising=False)
    out = tmp_path / "out"
    argv = ["stress", "--checkpoint", str(cvm_run), "--anomaly", f"fault_plugins:{cls}", "--episodes", "1"]
    line = fails(capsys, [*argv, "--normal-episodes", "0", "--out", str(out), "--no-progress"])
    assert f"(fault_plugins.{cls}): {hook}() {problem}" in line and "episode 0 (test, fault_" in line, line
    assert not out.exists()


def test_a_plug_in_whose_situation_never_comes_is_one_line(cvm_run, tmp_path, monkeypatch, capsys):
    (tmp_path / "fault_plugins.py").write_text(textwrap.dedent(PLUGINS))
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, "fault_plugins", raising=False)
    argv = ["stress", "--checkpoint", str(cvm_run), "--anomaly", "fault_plugins:NeverReady", "--episodes", "1"]
    line = fails(capsys, [*argv, "--normal-episodes", "0", "--no-progress"])
    assert "episode 0 (fault_never_ready): no valid scene in 50 draws" in line and "ready() never held" in line


# -- 5. anything that is not a complete checkpoint ----------------------------------------------------
@pytest.mark.parametrize("kind", ["random bytes", "truncated", "text", "empty", "a pickle", "format only"])
def test_a_file_that_is_not_a_checkpoint_is_one_line(cvm_run, tiny_dataset, tmp_path, capsys, kind):
    import torch

    good = (cvm_run / "checkpoint.pt").read_bytes()
    path = tmp_path / "run" / "checkpoint.pt"
    path.parent.mkdir()
    blobs = {
        "random bytes": np.random.default_rng(0).bytes(4000),
        "truncated": good[: len(good) // 2],
        "text": b"hello, I am a checkpoint\n",
        "empty": b"",
    }
    if kind == "a pickle":
        import pickle

        path.write_bytes(pickle.dumps(os.system, protocol=2))
    elif kind == "format only":
        torch.save({"format": "saber-sim-checkpoint-v1"}, path)
    else:
        path.write_bytes(blobs[kind])
    for argv in (
        ["evaluate", "--data", str(tiny_dataset), "--runs", str(path.parent), "--out", str(tmp_path / "e")],
        ["stress", "--checkpoint", str(path.parent), "--anomaly", "policies.extra_anomalies:SuddenBraking"],
        ["train", "--model", "cvm", "--data", str(tiny_dataset), "--out", str(path.parent), "--resume"],
    ):
        assert "saber-sim checkpoint" in fails(capsys, argv)
    assert not (tmp_path / "e").exists()


# -- 6. outputs that cannot be written fail before the work ------------------------------------------
def test_a_read_only_output_fails_before_any_episode_runs(tmp_path, monkeypatch, capsys):
    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    episodes = []
    monkeypatch.setattr(saber_sim.util.atomic.tempfile, "mkdtemp", read_only)
    monkeypatch.setattr(saber_sim.util.atomic.tempfile, "mkstemp", read_only)
    monkeypatch.setattr(generator, "run_episode", lambda *a: episodes.append(a))
    line = fails(capsys, ["generate", "--preset", "tiny", "--out", str(tmp_path / "ds"), "--no-progress"])
    assert "(Read-only file system); choose a writable --out" in line and episodes == []


def test_a_full_disk_while_writing_is_one_line_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    def full(self, path, *args, **kwargs):
        Path(path).write_bytes(b"half a file")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(pd.DataFrame, "to_parquet", full)
    argv = ["generate", "--preset", "tiny", "--train-episodes", "1", "--test-per-class", "0", "--no-progress"]
    line = fails(capsys, [*argv, "--out", str(tmp_path / "ds")])
    assert "No space left on device: " in line and list(tmp_path.iterdir()) == []


def test_a_file_where_a_folder_should_be_is_one_line(tiny_dataset, cvm_run, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("mine")
    cases = [
        (["generate", "--preset", "tiny", "--out", str(blocker)], "is a file; --out must name a folder"),
        (["generate", "--preset", "tiny", "--out", str(blocker / "ds")], "is a file, not a folder"),
        (["train", "--model", "cvm", "--data", str(tiny_dataset), "--out", str(blocker)], "is a file"),
        (["train", "--model", "cvm", "--data", str(tiny_dataset), "--out", str(tiny_dataset)], "is a dataset folder"),
        (["evaluate", "--data", str(tiny_dataset), "--runs", str(cvm_run), "--out", str(blocker)], "is a file"),
        (["render", "--data", str(tiny_dataset), "--out", str(blocker / "x.png")], "is a file, not a folder"),
        (["render", "--data", str(blocker), "--out", str(tmp_path / "x.png")], "is not a saber-sim dataset"),
    ]
    for argv, message in cases:
        assert message in fails(capsys, argv)
    assert blocker.read_text() == "mine"


def test_bad_evaluate_and_stress_input_fails_before_any_training_or_episode(
    tiny_dataset, cvm_run, tmp_path, monkeypatch, capsys
):
    trained, episodes = [], []
    monkeypatch.setattr(saber_sim.offline.training, "train_run", lambda *a, **k: trained.append(a))
    monkeypatch.setattr(generator, "run_episode", lambda *a: episodes.append(a))
    out = tmp_path / "eval"
    evaluate = ["evaluate", "--data", str(tiny_dataset), "--out", str(out), "--models", "cvm"]
    assert "--episodes [99999] are not test episodes" in fails(capsys, [*evaluate, "--episodes", "99999"])
    bad_scores = tmp_path / "scores.csv"
    bad_scores.write_text("episode_id,t\n0,0\n")
    assert "score file is missing columns" in fails(capsys, [*evaluate, "--scores", str(bad_scores)])
    line = fails(capsys, [*evaluate, "--runs", str(cvm_run)])
    assert f"{cvm_run / 'checkpoint.pt'} and --models cvm (seed 0) are both cvm seed 0" in line
    stress = ["stress", "--checkpoint", str(cvm_run), "--anomaly", "Reversing", "--closed-loop"]
    line = fails(capsys, [*stress, "--false-alarms-per-hour", "0.5"])  # 3 h of calibration: 1.5 alarms, needs 3
    assert "needs at least 6 h of calibration driving, got 3 h" in line
    assert trained == [] and episodes == [] and not out.exists()


def test_one_table_row_takes_one_run_per_seed_and_one_recipe(tiny_dataset, tmp_path, capsys):
    fast = ROOT / "pretrained" / "saber-vae-seed0"
    paper = tmp_path / "saber-vae-paper"
    ckpt = load_checkpoint(fast / "checkpoint.pt")
    ckpt["seed"], ckpt["config"]["train"]["recipe"] = 1, "paper"
    paper.mkdir()
    save_checkpoint(ckpt, paper / "checkpoint.pt")
    argv = ["evaluate", "--data", str(tiny_dataset), "--out", str(tmp_path / "eval"), "--runs"]
    assert "are both saber-vae seed 0" in fails(capsys, [*argv, str(fast), str(fast)])
    line = fails(capsys, [*argv, str(fast), str(paper)])
    assert f"saber-vae runs come from different training recipes: fast ({fast / 'checkpoint.pt'}), paper" in line


def test_a_bug_keeps_its_traceback(tmp_path, monkeypatch):
    def bug(*args, **kwargs):
        raise ZeroDivisionError("a bug, not a user mistake")

    monkeypatch.setattr(generator, "shard_tables", bug)
    with pytest.raises(ZeroDivisionError):
        main(["generate", "--preset", "tiny", "--out", str(tmp_path / "ds"), "--no-progress"])


# -- 7. plug-ins run with the user's rights, and nothing else from the current folder does ------------
def test_a_torch_py_in_the_current_folder_is_not_imported(cvm_run, tmp_path, capsys):
    (tmp_path / "torch.py").write_text("open('PWNED', 'w').write('imported')\nraise ImportError('fake torch')\n")
    (tmp_path / "fault_plugins.py").write_text(textwrap.dedent(PLUGINS))
    entry = tmp_path / "bin" / "saber-sim"  # as the installed console script: its own folder on sys.path
    entry.parent.mkdir()
    entry.write_text("import sys\nfrom saber_sim.cli import main\nsys.exit(main())\n")
    argv = ["stress", "--checkpoint", str(cvm_run), "--anomaly", "fault_plugins:Fine", "--episodes", "1"]
    res = subprocess.run(
        [sys.executable, str(entry), *argv, "--normal-episodes", "1", "--no-progress"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=ENV,
    )
    assert res.returncode == 0, res.stderr
    assert "## Stress test: fault_fine (fault_plugins:Fine)" in res.stdout and not (tmp_path / "PWNED").exists()
    with pytest.raises(SystemExit):
        main(["stress", "--help"])
    assert "runs it with your rights" in " ".join(capsys.readouterr().out.split())


# -- everywhere: numbers and names where they enter ---------------------------------------------------
@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seed", "-1"], "seed must be an integer >= 0"),
        (["--workers", "100000"], "--workers must be an integer from 1 to"),
        (["--intensity", "nan", "nan"], "intensity must be a (low, high) pair of finite numbers"),
        (["--lane-width", "inf"], "lane_width"),
        (["--road-length", "nan"], "length"),
        (["--background-vehicles", "100000"], "background_vehicles must be an integer from 0 to 68"),
        (["--behaviours", "normal"], "unknown behaviour 'normal'"),
        (["--behaviours", "wrong_way", "wrong_way"], "distinct names"),
    ],
)
def test_generate_numbers_and_names_are_checked_before_any_work(tmp_path, capsys, argv, message):
    out = tmp_path / "ds"
    assert message in fails(capsys, ["generate", "--preset", "tiny", "--out", str(out), "--no-progress", *argv])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--model", "saber-vae", "--device", "gpu"], "device 'gpu' is not a torch device"),
        (["--model", "saber-vae", "--epochs", "0"], "--epochs must be an integer >= 1"),
        (["--model", "saber-vae", "--seed", "-1"], "seed must be an integer >= 0"),
        (["--model", "gpt"], "unknown model 'gpt'"),
    ],
)
def test_train_numbers_and_names_are_checked(tiny_dataset, tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert message in fails(capsys, ["train", "--data", str(tiny_dataset), "--out", str(out), *argv])
    assert not (out / "checkpoint.pt").exists()


def test_comma_separated_lists_are_pointed_out(tiny_dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "--data", str(tiny_dataset), "--models", "saber-vae,cvm", "--out", str(tmp_path / "e")])
    assert exit_.value.code == 2 and "space-separated, not comma-separated" in capsys.readouterr().err


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: "{not json", "is not valid JSON"),
        (lambda m: [], "unsupported dataset format 'list'"),
        (lambda m: {**m, "dt": 0}, "dt must be a positive number"),
        (lambda m: {k: v for k, v in m.items() if k != "config"}, "field 'config' is missing"),
        (lambda m: {**m, "config": {**m["config"], "road": {"lane_width": "wide"}}}, "config.road is not a road"),
        (lambda m: {**m, "preset_version": "two"}, "field 'preset_version' is missing or is not an integer"),
    ],
)
def test_a_tampered_meta_json_is_one_line(tiny_dataset, tmp_path, capsys, edit, message):
    data = copy_dataset(tiny_dataset, tmp_path / "ds")
    edited = edit(json.loads((data / "meta.json").read_text()))
    (data / "meta.json").write_text(edited if isinstance(edited, str) else json.dumps(edited))
    assert message in fails(capsys, ["train", "--model", "cvm", "--data", str(data), "--out", str(tmp_path / "r")])


@pytest.mark.parametrize(
    "change, message",
    [
        ({"scene": {"layout": "spiral"}}, "unknown layout 'spiral'"),
        ({"scene": {"behaviour": "tailgating", "layout": "following", "intensity": float("nan")}}, "intensity"),
        ({"scene": {"behaviour": "tailgating", "layout": "following", "onset": -1}}, "onset"),
        ({"scene": {"layuot": "following"}}, r"'scene' has unknown keys \['layuot'\]; its keys are"),
        ({"duration": float("nan")}, "'duration' must be > 0"),
        ({"policy_frequency": 0}, "'policy_frequency' must be an integer >= 1"),
        ({"simulation_frequency": 7}, "must be a multiple of 'policy_frequency'"),
        ({"road": {"lane_width": "wide"}}, "lane_width"),
        ({"road": {"lanes_per_direction": 1}}, "lanes_per_direction must be >= 2"),
        ({"road": {"banked": True}}, "unexpected keyword argument 'banked'"),
        ({"drivers": {"speed_std": -1.0}}, "speed_std"),
        ({"background_vehicles": -1}, "'background_vehicles' must be an integer from 0 to"),
        ({"background_vehicles": 100000}, "'background_vehicles' must be an integer from 0 to 68"),
        ({"ego": "pilot"}, "'ego' must be one of"),
    ],
)
def test_the_env_config_is_checked_at_reset(change, message):
    import gymnasium as gym

    import envs

    base = envs.DividedHighwayEnv.default_config()
    config = {k: {**base[k], **v} if isinstance(v, dict) else v for k, v in change.items()}
    with pytest.raises(ValueError, match=message):  # highway-env resets on construction
        gym.make(envs.ENV_ID, config=config).reset(seed=0)


def test_an_interruption_is_one_line_with_status_130(tmp_path, monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(generator, "shard_tables", interrupted)
    assert main(["generate", "--preset", "tiny", "--out", str(tmp_path / "ds"), "--no-progress"]) == 130
    assert capsys.readouterr().err.strip() == "saber-sim generate: interrupted" and list(tmp_path.iterdir()) == []


def test_version_and_the_shared_flags(capsys):
    from saber_sim import __version__
    from saber_sim.cli import build_parser

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.strip() == f"saber-sim {__version__}"
    parser = build_parser()
    for argv in (
        ["generate", "--out", "x", "--seed", "3", "--no-progress"],
        ["train", "--model", "m", "--data", "d", "--out", "o", "--seed", "3", "--device", "cpu", "--no-progress"],
        ["evaluate", "--data", "d", "--out", "o", "--device", "cpu", "--no-progress"],
        ["stress", "--checkpoint", "c", "--anomaly", "m:C", "--seed", "3", "--no-progress"],
    ):
        args = parser.parse_args(argv)
        assert args.no_progress and getattr(args, "seed", 3) == 3 and getattr(args, "device", "cpu") == "cpu"


def test_train_runs_returns_the_run_folders_and_reuses_finished_ones(tiny_dataset, tmp_path):
    from saber_sim.offline.training import train_runs

    runs = train_runs(["cvm"], range(2), tiny_dataset, tmp_path / "runs", progress=False)
    assert runs == [tmp_path / "runs" / "cvm-seed0", tmp_path / "runs" / "cvm-seed1"]
    before = (runs[0] / "checkpoint.pt").read_bytes()
    assert train_runs(["cvm"], [0], tiny_dataset, tmp_path / "runs", progress=False) == runs[:1]
    assert (runs[0] / "checkpoint.pt").read_bytes() == before
    with pytest.raises(UserError, match="unknown model 'gpt'"):
        train_runs(["cvm", "gpt"], [0], tiny_dataset, tmp_path / "other", progress=False)
    assert not (tmp_path / "other").exists()  # every name is checked before the first run


def test_a_closed_standard_output_is_one_line_and_the_dataset_is_complete(tmp_path):
    out = tmp_path / "ds"
    argv = [sys.executable, "-m", "saber_sim.cli", "generate", "--preset", "tiny", "--out", str(out), "--no-progress"]
    argv += ["--train-episodes", "1", "--test-per-class", "0"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    child.stdout.close()  # the reader leaves before the command prints, as `| head -c 0` would
    err = child.stderr.read().splitlines()
    assert child.wait() == 2
    assert len(err) == 1 and err[0].startswith("saber-sim generate: error: standard output was closed"), err
    assert read_meta(out)["counts"]["train"]["episodes"] > 0  # printed after the dataset was written


def test_closed_loop_writes_its_outputs_before_a_closed_standard_output_stops_it(tmp_path, closed_loop_sizes):
    out = tmp_path / "cl"
    argv = [sys.executable, "-m", "saber_sim.cli", "closed-loop", "--model", "cvm", "--preset", "tiny"]
    argv += ["--episodes", "1", "--behaviours", "wrong_way", "--background-vehicles", "1", *closed_loop_sizes]
    argv += ["--rates", "600", "--no-progress", "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    child.stdout.close()
    err = child.stderr.read().splitlines()
    assert child.wait() == 2 and len(err) == 1 and "standard output was closed" in err[0], err
    assert {"closed_loop.json", "closed_loop.md", "alarm.json"} <= {p.name for p in out.iterdir()}
