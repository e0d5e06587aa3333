"""Dataset generation: reproducibility, parallelism, labels, atomic writes and bad input."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from policies.driver import DriverDistribution
from saber_sim.cli import main
from saber_sim.data import generator
from saber_sim.data.generator import generate
from saber_sim.data.io import read_dataset
from saber_sim.data.presets import MAAD_CLASSES, customise, customise_part, get_preset, scaled
from saber_sim.data.schema import COLUMNS
from saber_sim.runs import check_compatible
from saber_sim.util.errors import UserError


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_same_seed_is_byte_identical_and_workers_match_serial(tmp_path, small_preset):
    generate(small_preset, 1, tmp_path / "a", progress=False)
    generate(small_preset, 1, tmp_path / "b", progress=False)
    generate(small_preset, 1, tmp_path / "c", workers=2, progress=False)
    generate(small_preset, 2, tmp_path / "d", progress=False)
    a = _files(tmp_path / "a")
    assert a == _files(tmp_path / "b") == _files(tmp_path / "c")
    assert a["test.parquet"] != _files(tmp_path / "d")["test.parquet"]


def test_tiny_dataset_schema_splits_and_meta(tiny_dataset):
    tables = read_dataset(tiny_dataset)
    meta = json.loads((tiny_dataset / "meta.json").read_text())
    assert meta["preset"] == "tiny-v4" and meta["seed"] == 0 and "timestamp" not in json.dumps(meta)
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


def test_existing_output_is_refused_and_overwrite_replaces(tmp_path, small_preset):
    out = tmp_path / "ds"
    generate(small_preset, 0, out, progress=False)
    with pytest.raises(FileExistsError, match="--overwrite"):
        generate(small_preset, 0, out, progress=False)
    generate(small_preset, 3, out, overwrite=True, progress=False)
    assert json.loads((out / "meta.json").read_text())["seed"] == 3


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch, small_preset):
    real = generator.run_episode

    def failing(preset, task, env=None):
        if task.episode_id == 3:
            raise KeyboardInterrupt
        return real(preset, task, env)

    monkeypatch.setattr(generator, "run_episode", failing)
    with pytest.raises(KeyboardInterrupt):
        generate(small_preset, 0, tmp_path / "ds", progress=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--preset", "nope"], "unknown preset"),
        (["--behaviours", "moonwalk"], "unknown behaviour"),
        (["--train-episodes", "-2"], "non-negative"),
        (["--lane-width", "0"], "lane_width"),
        (["--lateral-speed-limit", "-1"], "lateral_speed_limit"),
        (["--intensity", "0.5", "1.5"], "intensity"),
        (["--workers", "0"], "--workers"),
        (["--scale", "0"], "--scale"),
        (["--shard-episodes", "0"], "--shard-episodes"),
        (["--address", "localhost:6379"], "--backend ray"),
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


def test_shard_size_and_workers_do_not_change_a_byte(tmp_path, small_preset):
    generate(small_preset, 4, tmp_path / "serial", progress=False)
    generate(small_preset, 4, tmp_path / "one", workers=2, shard_episodes=1, progress=False)
    generate(small_preset, 4, tmp_path / "three", workers=2, shard_episodes=3, progress=False)
    assert _files(tmp_path / "serial") == _files(tmp_path / "one") == _files(tmp_path / "three")


def test_a_large_split_is_written_in_parts_and_read_back_equal(tmp_path, monkeypatch, small_preset):
    from saber_sim.data import layout
    from saber_sim.data.generator import generate_tables
    from saber_sim.data.io import iter_split

    whole = generate(small_preset, 5, tmp_path / "whole", progress=False)
    monkeypatch.setattr(layout, "PART_ROWS", 150)  # a part closes after the episode that reaches 150 rows
    parted = generate(small_preset, 5, tmp_path / "parted", workers=2, shard_episodes=2, progress=False)
    parts = sorted(p.name for p in (tmp_path / "parted" / "train").iterdir())
    assert len(parts) >= 2 and parts[0] == "part-00000.parquet" and not (tmp_path / "parted" / "train.parquet").exists()
    on_disk = {p.relative_to(tmp_path / "parted").as_posix() for p in (tmp_path / "parted").rglob("*.parquet")}
    assert set(parted["files"]) == on_disk
    assert parted["counts"] == whole["counts"]
    tables = generate_tables(small_preset, 5, progress=False)
    for split, df in read_dataset(tmp_path / "parted").items():
        pd.testing.assert_frame_equal(df, tables[split], check_exact=True)
        pd.testing.assert_frame_equal(df, read_dataset(tmp_path / "whole")[split], check_exact=True)
    chunks = list(iter_split(tmp_path / "parted", "train", columns=["episode_id", "t"]))
    assert len(chunks) == len(parts) and all(list(c.columns) == ["episode_id", "t"] for c in chunks)
    episodes = [set(c["episode_id"]) for c in chunks]
    assert all(not (a & b) for i, a in enumerate(episodes) for b in episodes[i + 1 :])  # whole episodes per part
    last = tmp_path / "parted" / "train" / parts[-1]
    stray = last.with_name("part-99999.parquet")
    last.rename(stray)  # a copy that lost one part and holds one meta.json never recorded
    for verify in (True, False):
        with pytest.raises(UserError, match=f"missing: train/{parts[-1]}.*not recorded: train/part-99999"):
            read_dataset(tmp_path / "parted", ("train",), verify=verify)


def test_maad100x_is_maad_times_100_and_scale_keeps_the_class_balance():
    from collections import Counter
    from dataclasses import replace

    from saber_sim.data.generator import episode_tasks

    assert get_preset("maad100x").id == "maad100x-v4"
    assert replace(scaled(get_preset("maad"), 100), name="maad100x") == get_preset("maad100x")
    assert replace(scaled(get_preset("maad"), 4), name="maad4x", version=5) == get_preset("maad4x")
    tiny, tiny3 = get_preset("tiny"), scaled(get_preset("tiny"), 3)
    base = Counter((t.split, t.behaviour) for t in episode_tasks(tiny, 0))
    assert Counter((t.split, t.behaviour) for t in episode_tasks(tiny3, 0)) == {k: 3 * v for k, v in base.items()}
    assert tiny3.id == "tiny+x3-v4"


def test_cli_scale_multiplies_the_preset_before_explicit_counts(tmp_path, capsys):
    out = tmp_path / "ds"
    argv = ["generate", "--preset", "tiny", "--scale", "2", "--out", str(out), "--no-progress"]
    argv += ["--train-episodes", "1", "--val-episodes", "0", "--test-normal-episodes", "0"]
    assert main([*argv, "--behaviours", "wrong_way", "skidding"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["preset_name"] == "tiny+x2+custom"
    assert meta["counts"]["test"]["episodes_per_class"] == {"skidding": 2, "wrong_way": 2}
    assert meta["counts"]["train"]["episodes"] == 1


def test_a_killed_worker_process_is_replaced_without_losing_or_repeating_an_episode(tmp_path, small_preset):
    import multiprocessing as mp
    import os
    import signal
    import threading
    import time

    generate(small_preset, 2, tmp_path / "serial", progress=False)
    killed: list[int] = []
    stop = threading.Event()

    def kill_a_worker() -> None:
        while not stop.is_set() and not killed:
            workers = mp.active_children()  # the pool's processes, children of this one
            if workers:
                os.kill(workers[0].pid, signal.SIGKILL)
                killed.append(workers[0].pid)
            time.sleep(0.05)

    killer = threading.Thread(target=kill_a_worker)
    killer.start()
    try:
        generate(small_preset, 2, tmp_path / "pool", workers=2, shard_episodes=1, progress=False)
    finally:
        stop.set()
        killer.join()
    assert killed
    assert _files(tmp_path / "serial") == _files(tmp_path / "pool")


def test_training_tensors_read_file_by_file_equal_those_of_the_whole_split(tmp_path, monkeypatch, small_preset):
    from saber_sim.data import layout
    from saber_sim.features import frame_tensors
    from saber_sim.offline.training import load_splits

    monkeypatch.setattr(layout, "PART_ROWS", 150)
    generate(small_preset, 6, tmp_path / "parted", progress=False)
    assert len(list((tmp_path / "parted" / "train").iterdir())) >= 2
    whole = read_dataset(tmp_path / "parted", ("train", "val"))
    for split, frames in load_splits(tmp_path / "parted").items():
        expected = frame_tensors(whole[split], small_preset.dt)
        for name, value in vars(expected).items():
            np.testing.assert_array_equal(getattr(frames, name), value, err_msg=name)


def test_concat_frames_pads_vehicle_slots_as_frame_tensors_does(tiny_dataset):
    from saber_sim.features import concat_frames, frame_tensors

    train = read_dataset(tiny_dataset, ("train",))["train"]
    first, second = sorted(train["episode_id"].unique())[:2]
    wide = train[train["episode_id"] == first]
    narrow = train[(train["episode_id"] == second) & (train["vehicle_id"] == 0)]  # one vehicle only
    joined = concat_frames([frame_tensors(wide, 0.2), frame_tensors(narrow, 0.2)])
    expected = frame_tensors(pd.concat([wide, narrow]), 0.2)
    assert expected.n_slots == 2 and frame_tensors(narrow, 0.2).n_slots == 1
    for name, value in vars(expected).items():
        np.testing.assert_array_equal(getattr(joined, name), value, err_msg=name)


def test_a_lateral_speed_limit_slows_lane_changes_and_its_default_leaves_presets_as_they_were(tmp_path, small_preset):
    assert "lateral_speed_limit" not in small_preset.to_dict()["drivers"]  # the presets' configs do not change
    counts = ("train_episodes", "val_episodes", "test_normal_episodes", "behaviours")
    v2 = customise(get_preset("tiny-v2"), **{k: getattr(small_preset, k) for k in counts})
    limited = customise(v2, drivers=customise_part(v2.drivers, lateral_speed_limit=1.0))
    moves = {}
    for name, preset in (("default", v2), ("limited", limited)):
        meta = generate(preset, seed=0, out=tmp_path / name, progress=False)
        assert ("lateral_speed_limit" in meta["config"]["drivers"]) == (name == "limited")
        train = read_dataset(tmp_path / name, ("train",))["train"].sort_values(["episode_id", "vehicle_id", "t"])
        track = train.groupby(["episode_id", "vehicle_id"])
        changes = int((track["lane_id"].diff().fillna(0) != 0).sum())
        moving = (train["vy"].abs() > 0.5).groupby([train["episode_id"], train["vehicle_id"]]).sum()
        moves[name] = (changes, float(train["vy"].abs().max()), int(moving.max()))
    (changes, peak, longest), (changes_limited, peak_limited, longest_limited) = moves["default"], moves["limited"]
    assert changes >= 1 and changes_limited >= 1
    assert peak > 3.0 and peak_limited <= 1.05  # highway-env's controller: up to ~5 m/s
    assert longest_limited > 1.5 * longest  # steps moving across lanes: the same move takes longer
    runs_meta = json.loads((tmp_path / "default" / "meta.json").read_text())
    with pytest.raises(UserError, match="drivers"):
        check_compatible({"dataset": runs_meta}, json.loads((tmp_path / "limited" / "meta.json").read_text()), "run")


def test_a_lateral_speed_limit_must_be_a_positive_speed():
    for bad in (0.0, -1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="lateral_speed_limit"):
            DriverDistribution(lateral_speed_limit=bad)
