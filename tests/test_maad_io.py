"""MAAD text interop: export -> load round trip, MAAD's frame, malformed folders."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import policies.anomalies  # noqa: F401  (registers the built-in behaviours)
from policies.behaviour import MAAD_CODES, REGISTRY
from saber_sim.data.generator import generate_tables
from saber_sim.data.maad import COLUMNS, MAAD_GEOMETRY, MARKER, export_maad, load_maad
from saber_sim.data.presets import customise, get_preset
from saber_sim.data.schema import COLUMNS as SCHEMA
from saber_sim.features import LANE_NODE_COLUMNS

KEYS = ["episode_id", "t", "vehicle_id"]


@pytest.fixture(scope="module")
def generated():
    behaviours = tuple(b for b in ("right_spreading", "left_spreading") if b in REGISTRY)
    preset = customise(get_preset("tiny"), behaviours=behaviours)
    return preset, generate_tables(preset, seed=0, progress=False)


@pytest.fixture(scope="module")
def exported(generated, tmp_path_factory):
    _, tables = generated
    return export_maad(tables, tmp_path_factory.mktemp("maad") / "out")


def _sorted(df: pd.DataFrame) -> pd.DataFrame:
    return df.sort_values(KEYS).reset_index(drop=True)


def test_export_writes_maads_text_format(generated, exported):
    _, tables = generated
    assert sorted(p.name for p in exported.iterdir()) == [MARKER, "test", "train", "val"]
    test_files = sorted(p.name for p in (exported / "test").iterdir())
    kinds = tables["test"].groupby("episode_id")["behavior"].agg(lambda b: (b != "normal").any())
    assert test_files == sorted(f"{'abnormal' if a else 'normal'}_{e:06d}.txt" for e, a in kinds.items())
    first = (exported / "test" / test_files[0]).read_text().splitlines()
    assert all(len(line.split("\t")) == len(COLUMNS) for line in first)  # no header: every line is data
    data = np.array([[float(v) for v in line.split("\t")] for line in first])
    episode = int(test_files[0].split("_")[1][:6])
    rows = _sorted(tables["test"][tables["test"]["episode_id"] == episode])
    d = pd.DataFrame(data, columns=COLUMNS).sort_values(["frame-id", "agent-id"]).reset_index(drop=True)
    assert (d["major-label"].to_numpy() == rows["label"].to_numpy()).all()
    acting = (rows["behavior"] != "normal") & (rows["label"] > 0)
    codes = rows["behavior"].map(MAAD_CODES).where(acting, -1).to_numpy()
    assert (d["minor-label"].to_numpy() == codes).all()
    assert acting.any() and (d["minor-label"] == -1).any()


def test_round_trip_preserves_positions_labels_and_lane_nodes(generated, exported):
    preset, tables = generated
    back = load_maad(exported, geometry=preset.road, transform=None, dt=preset.dt, block=preset.block)
    assert sorted(back) == ["test", "train", "val"]
    for split, original in tables.items():
        a, b = _sorted(original), _sorted(back[split])
        assert list(b.columns) == list(SCHEMA)
        for c in KEYS + [
            "time_s",
            "x",
            "y",
            "label",
            "behavior",
            "on_road",
            "lane_from",
            "lane_to",
            "lane_id",
            *LANE_NODE_COLUMNS,
        ]:
            assert (a[c].to_numpy() == b[c].to_numpy()).all(), (split, c)
        later = a.duplicated(["episode_id", "vehicle_id"])  # the generator's first rows hold the simulator's velocity
        np.testing.assert_allclose(b.loc[later, ["vx", "vy"]], a.loc[later, ["vx", "vy"]], atol=1e-9)
        assert (b["intensity"] == 0.0).all() and not b["crashed"].any()


def test_timestep_inferred_from_timestamps(generated, exported):
    preset, _ = generated
    back = load_maad(exported, geometry=preset.road, transform=None)
    t = back["test"]
    np.testing.assert_allclose(t["time_s"], t["t"] * preset.dt, atol=1e-9)


def test_export_refuses_existing_output_and_overwrites_atomically(generated, exported):
    _, tables = generated
    with pytest.raises(FileExistsError, match="overwrite"):
        export_maad(tables, exported)
    small = {s: df[df["episode_id"] == df["episode_id"].min()] for s, df in tables.items() if s != "val"}
    export_maad(small, exported.parent / "small")
    export_maad(small, exported.parent / "small", overwrite=True)
    assert sorted(p.name for p in (exported.parent / "small").iterdir()) == [MARKER, "test", "train"]
    assert not [p for p in exported.parent.iterdir() if p.name.startswith(".")]  # no temp folders left
    bad = {**small, "test": small["test"].assign(label=5)}
    with pytest.raises(ValueError, match="label codes \\[5\\]"):
        export_maad(bad, exported.parent / "bad")
    assert not (exported.parent / "bad").exists()


def _write(folder: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text)
    return folder


def _scene(rows) -> str:
    return "".join("\t".join(str(v) for v in r) + "\n" for r in rows)


# MAAD's frame: y up, centre line at y = 33, traffic in +x below it; lanes 50/6 m wide.
W = 50 / 6
EAST_OUTER = 33 - 1.5 * W  # eastbound lane next to the verge
WEST_INNER = 33 + 0.5 * W  # westbound lane next to the centre line
MAAD_SCENE = _scene(
    [(f, 0.25 * f, 0, 100 + 5 * f, EAST_OUTER, 0, -1) for f in range(4)]
    + [(f, 0.25 * f, 1, 300 - 4 * f, WEST_INNER, 1 if f >= 2 else 0, 9 if f >= 2 else -1) for f in range(4)]
)


def test_load_maad_frame_defaults(tmp_path):
    root = _write(tmp_path, {"train/normal_1.txt": MAAD_SCENE, "test/abnormal_1.txt": MAAD_SCENE})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tables = load_maad(root)
    assert sorted(tables) == ["test", "train"]
    df = tables["test"]
    # normal_1 and abnormal_1 share a number: scenes are numbered in (split, name) order
    assert tables["train"]["episode_id"].unique().tolist() == [0] and df["episode_id"].unique().tolist() == [1]
    east, west = df[df["vehicle_id"] == 0], df[df["vehicle_id"] == 1]
    assert east[["lane_from", "lane_to", "lane_id"]].values.tolist() == [["e0", "e1", 1]] * 4
    assert west[["lane_from", "lane_to", "lane_id"]].values.tolist() == [["w0", "w1", 0]] * 4
    np.testing.assert_allclose(east["y"], MAAD_GEOMETRY.lane_centre_y(+1, 1))
    np.testing.assert_allclose(east[["vx", "vy", "speed", "heading"]], [[20.0, 0.0, 20.0, 0.0]] * 4, atol=1e-9)
    np.testing.assert_allclose(west[["vx", "speed", "heading"]], [[-16.0, 16.0, np.pi]] * 4, atol=1e-9)
    np.testing.assert_allclose(df["time_s"], df["t"] * 0.25)
    assert west["behavior"].tolist() == ["wrong_way"] * 4 and east["behavior"].tolist() == ["normal"] * 4
    assert west["label"].tolist() == [0, 0, 1, 1] and df["on_road"].all()
    # the front node is the next 5 m block centre in the lane's own direction (westbound: decreasing x)
    length = MAAD_GEOMETRY.length
    np.testing.assert_allclose(west["front_x"], length - 5 * (np.floor((length - west["x"]) / 5) + 1.5))


def test_header_line_and_gaps_are_accepted(tmp_path):
    header = "\t".join(COLUMNS) + "\n"
    scene = _scene([(0, 0.0, 3, 0.0, 2.0, 0, -1), (2, 0.2, 3, 1.0, 2.0, 0, -1), (4, 0.4, 3, 3.0, 2.0, 0, -1)])
    root = _write(tmp_path, {"train/normal_4.txt": header + scene, "test/normal_5.txt": scene})
    tables = load_maad(root, transform=None, dt=0.1)
    df = tables["train"]
    assert df["t"].tolist() == [0, 1, 2] and df["episode_id"].tolist() == [4] * 3  # frame-id rank
    np.testing.assert_allclose(df["vx"], [10.0, 10.0, 20.0])  # first row backfilled


def test_off_road_rows_warn_about_geometry(tmp_path):
    root = _write(tmp_path, {"train/normal_1.txt": MAAD_SCENE, "test/normal_2.txt": MAAD_SCENE})
    with pytest.warns(UserWarning, match="off the paved road"):
        load_maad(root, transform=None)


GOOD = _scene([(0, 0.0, 0, 1.0, 2.0, 0, -1), (1, 0.2, 0, 2.0, 2.0, 0, -1)])


@pytest.mark.parametrize(
    "files, match",
    [
        ({"train/normal_1.txt": GOOD}, "missing split folders \\['test'\\]"),
        ({"train/normal_1.txt": GOOD, "test/notes.md": "x"}, "notes.md: stray entry"),
        (
            {"train/normal_1.txt": GOOD, "test/normal_2.txt": "0\t0.0\t0\t1.0\t2.0\t0\n"},
            "normal_2.txt:1: 6 columns; expected 7",
        ),
        (
            {"train/normal_1.txt": GOOD, "test/normal_2.txt": GOOD + "2\t0.4\t0\tabc\t2.0\t0\t-1\n"},
            "normal_2.txt:3: non-numeric value",
        ),
        (
            {"train/normal_1.txt": GOOD, "test/abnormal_2.txt": GOOD.replace("\t0\t-1\n", "\t3\t-1\n", 1)},
            "abnormal_2.txt:1: unknown major label 3; expected 0 normal, 1 abnormal or 2 ignore",
        ),
        (
            {"train/normal_1.txt": GOOD, "test/abnormal_2.txt": GOOD.replace("\t0\t-1\n", "\t1\t12\n", 1)},
            "abnormal_2.txt:1: unknown minor label 12",
        ),
        ({"train/normal_1.txt": GOOD, "test/normal_2.txt": GOOD + GOOD}, "normal_2.txt:3: a second row"),
        (
            {"train/normal_1.txt": GOOD, "test/normal_2.txt": GOOD.replace("0\t0.0\t0\t1.0", "0.5\t0.0\t0\t1.0", 1)},
            "normal_2.txt:1: non-integer",
        ),
        ({"train/normal_1.txt": GOOD, "test/normal_2.txt": ""}, "normal_2.txt: no data lines"),
    ],
)
def test_malformed_folders_raise_one_line_errors(tmp_path, files, match):
    root = _write(tmp_path, files)
    with pytest.raises(ValueError, match=match) as err:
        load_maad(root, transform=None)
    assert "\n" not in str(err.value) and "expected" in str(err.value)


def test_inconsistent_timesteps_need_dt(tmp_path):
    slow = _scene([(0, 0.0, 0, 1.0, 2.0, 0, -1), (1, 0.5, 0, 2.0, 2.0, 0, -1)])
    root = _write(tmp_path, {"train/normal_1.txt": GOOD, "train/normal_3.txt": GOOD, "test/normal_2.txt": slow})
    with pytest.raises(ValueError, match="normal_2.txt: timestep 0.5 s differs"):
        load_maad(root, transform=None)
    assert len(load_maad(root, transform=None, dt=0.2)["test"]) == 2


def test_behaviour_from_minor_labels(tmp_path):
    void = _scene([(0, 0.0, 0, 1.0, 2.0, 0, -1), (1, 0.2, 0, 2.0, 2.0, 1, -1), (1, 0.2, 1, 9.0, 2.0, 0, 3)])
    root = _write(tmp_path, {"train/normal_1.txt": GOOD, "test/abnormal_2.txt": void})
    test = load_maad(root, transform=None)["test"]
    # void on an abnormal row: MAAD's catch-all class; a minor code on a normal row names no behaviour
    assert test["behavior"].tolist() == ["else", "else", "normal"]
    two = _scene([(0, 0.0, 0, 1.0, 2.0, 1, 2), (1, 0.2, 0, 2.0, 2.0, 1, 3)])
    _write(tmp_path, {"test/abnormal_2.txt": two})
    with pytest.raises(ValueError, match="abnormal_2.txt: agent 0 has minor labels \\[2, 3\\]"):
        load_maad(root, transform=None)
