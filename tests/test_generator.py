"""Dataset generation: reproducibility, parallelism, labels, atomic writes and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from saber_sim.cli import main
from saber_sim.data import generator
from saber_sim.data.generator import generate
from saber_sim.data.io import read_dataset
from saber_sim.data.presets import MAAD_CLASSES, customise, get_preset
from saber_sim.data.schema import COLUMNS

SMALL = customise(
    get_preset("tiny"),
    train_episodes=3,
    val_episodes=1,
    test_normal_episodes=1,
    behaviours=("wrong_way", "tailgating", "skidding"),
)


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_same_seed_is_byte_identical_and_workers_match_serial(tmp_path):
    generate(SMALL, 1, tmp_path / "a", progress=False)
    generate(SMALL, 1, tmp_path / "b", progress=False)
    generate(SMALL, 1, tmp_path / "c", workers=2, progress=False)
    generate(SMALL, 2, tmp_path / "d", progress=False)
    a = _files(tmp_path / "a")
    assert a == _files(tmp_path / "b") == _files(tmp_path / "c")
    assert a["test.parquet"] != _files(tmp_path / "d")["test.parquet"]


def test_tiny_dataset_schema_splits_and_meta(tiny_dataset):
    tables = read_dataset(tiny_dataset)
    meta = json.loads((tiny_dataset / "meta.json").read_text())
    assert meta["preset"] == "tiny-v2" and meta["seed"] == 0 and "timestamp" not in json.dumps(meta)
    assert set(meta["files"]) == {"train.parquet", "val.parquet", "test.parquet"}
    for _split, df in tables.items():
        assert list(df.columns)[: len(COLUMNS)] == list(COLUMNS)
        assert df.groupby(["episode_id", "t", "vehicle_id"]).size().max() == 1  # one row per vehicle per step
        assert ((df["heading"] > -np.pi) & (df["heading"] <= np.pi)).all()
    ids = [set(df["episode_id"]) for df in tables.values()]
    assert not (ids[0] & ids[1] or ids[0] & ids[2] or ids[1] & ids[2])
    test_classes = set(tables["test"]["behavior"]) - {"normal"}
    assert test_classes == set(MAAD_CLASSES)
    assert meta["counts"]["test"]["episodes_per_class"]["wrong_way"] == 1


def test_normal_splits_are_clean(tiny_dataset):
    for _split, df in read_dataset(tiny_dataset, ("train", "val")).items():
        assert (df["label"] == 0).all() and (df["behavior"] == "normal").all()
        assert not df["crashed"].any() and df["on_road"].all()
        steps = df.groupby("episode_id")["t"].max() + 1
        assert steps.between(25, 80).all()


def test_only_the_acting_vehicle_is_labelled(tiny_dataset):
    test = read_dataset(tiny_dataset, ("test",))["test"]
    for _, ep in test.groupby("episode_id"):
        acting = ep[ep["behavior"] != "normal"]["vehicle_id"].unique()
        assert len(acting) <= 1
        others = ep[~ep["vehicle_id"].isin(acting)]
        assert (others["label"] == 0).all()
        if len(acting):
            lab = ep[ep["vehicle_id"] == acting[0]].sort_values("t")["label"].to_numpy()
            first_flag = np.argmax(lab != 0)
            assert lab[0] == 0 and lab[first_flag] == 2  # normal, then the ignore band
            assert (lab == 1).any()


def test_existing_output_is_refused_and_overwrite_replaces(tmp_path):
    out = tmp_path / "ds"
    generate(SMALL, 0, out, progress=False)
    with pytest.raises(FileExistsError, match="--overwrite"):
        generate(SMALL, 0, out, progress=False)
    generate(SMALL, 3, out, overwrite=True, progress=False)
    assert json.loads((out / "meta.json").read_text())["seed"] == 3


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    real = generator.run_episode

    def failing(preset, task, env=None):
        if task.episode_id == 3:
            raise KeyboardInterrupt
        return real(preset, task, env)

    monkeypatch.setattr(generator, "run_episode", failing)
    with pytest.raises(KeyboardInterrupt):
        generate(SMALL, 0, tmp_path / "ds", progress=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--preset", "nope"], "unknown preset"),
        (["--behaviours", "moonwalk"], "unknown behaviour"),
        (["--train-episodes", "-2"], "non-negative"),
        (["--lane-width", "0"], "lane_width"),
        (["--intensity", "0.5", "1.5"], "intensity"),
        (["--workers", "0"], "--workers"),
    ],
)
def test_cli_bad_input_is_one_clear_line(tmp_path, capsys, argv, message):
    out = tmp_path / "ds"
    assert main(["generate", "--preset", "tiny", "--out", str(out), "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists()


def test_cli_refuses_output_under_a_file(tmp_path, capsys):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    assert main(["generate", "--preset", "tiny", "--out", str(blocker / "ds"), "--no-progress"]) == 2
    assert "file.txt" in capsys.readouterr().err


def test_vx_vy_are_position_differences(tiny_dataset):
    df = read_dataset(tiny_dataset, ("train",))["train"].sort_values(["episode_id", "vehicle_id", "t"])
    g = df.groupby(["episode_id", "vehicle_id"])
    dx = g["x"].diff() / 0.2
    ok = dx.notna()
    np.testing.assert_allclose(df.loc[ok, "vx"], dx[ok], atol=1e-9)


def test_generating_data_does_not_import_torch(tmp_path):
    import subprocess
    import sys

    code = (
        "import sys; from saber_sim.cli import main; "
        "main(['generate', '--preset', 'tiny', '--train-episodes', '1', "
        f"'--out', r'{tmp_path / 'ds'}', '--no-progress']); "
        "assert 'torch' not in sys.modules, 'torch was imported'"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
