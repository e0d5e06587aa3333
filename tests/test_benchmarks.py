"""Every benchmark script imports and parses its command line, so that none breaks unseen."""

from __future__ import annotations

import importlib.util
import json
import multiprocessing
import os
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

from saber_sim.offline.training import load_splits, make_detector
from saber_sim.util.errors import UserError

BENCHMARKS = sorted((Path(__file__).parents[1] / "benchmarks").glob("*.py"))


def test_the_benchmarks_are_found():
    assert {"quality", "recipe", "scale", "closed_loop", "maad_reference"} <= {p.stem for p in BENCHMARKS}


def _load(script: Path, monkeypatch):
    spec = importlib.util.spec_from_file_location(f"benchmark_{script.stem}", script)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("script", BENCHMARKS, ids=lambda p: p.stem)
def test_benchmark_imports_and_prints_its_usage(script, monkeypatch, capsys):
    module = _load(script, monkeypatch)
    monkeypatch.setattr("sys.argv", [script.name, "--help"])
    with pytest.raises(SystemExit) as stop:
        module.main()
    assert stop.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: {script.name}")


def test_a_benchmark_reports_bad_input_as_one_line(tmp_path, monkeypatch, capsys):
    script = Path(__file__).parents[1] / "benchmarks" / "quality.py"
    argv = [str(script), "--models", "nope", "--data", str(tmp_path / "none"), "--out", str(tmp_path)]
    monkeypatch.setattr("sys.argv", argv)
    with pytest.raises(SystemExit) as stop:
        runpy.run_path(str(script), run_name="__main__")  # the script as run, its own __main__ block
    lines = capsys.readouterr().err.splitlines()
    assert stop.value.code == 2 and len(lines) == 1 and lines[0].startswith("quality.py: error: "), lines


def test_the_reconstruction_split_by_neighbours_adds_up_to_the_runs_reconstruction_error(tiny_dataset, monkeypatch):
    bench = _load(Path(__file__).parents[1] / "benchmarks" / "reconstruction.py", monkeypatch)
    val = load_splits(tiny_dataset, ("val",))["val"]
    det = make_detector("saber-vae", epochs=1, progress=False, eval_batch_size=100_000)  # one batch: the same mean
    det.fit(load_splits(tiny_dataset, ("train",))["train"], val)
    e = bench.errors_by_neighbours(det, val)
    model, zero = det.reconstruction_errors(val)
    assert e["reconstruction"].mean() == pytest.approx(model, rel=1e-5)
    assert e["zero"].mean() == pytest.approx(zero, rel=1e-5)
    assert set(np.unique(e["others"])) <= set(range(val.n_slots)) and len(np.unique(e["others"])) > 1


def test_the_closed_loop_benchmark_reports_a_saved_run_again(tmp_path, monkeypatch, capsys, closed_loop_sizes):
    from saber_sim.cli import main as cli

    loop = ["closed-loop", "--model", "cvm", "--preset", "tiny", "--behaviours", "wrong_way", "--episodes", "1"]
    out = tmp_path / "cl"
    assert cli([*argv_loop(loop, closed_loop_sizes, tmp_path / "cache", out), "--alarm-delay", "0", "1"]) == 0
    module = _load(next(p for p in BENCHMARKS if p.stem == "closed_loop"), monkeypatch)
    monkeypatch.setattr("sys.argv", ["closed_loop.py", "--from", str(out)])
    module.main()
    printed = capsys.readouterr().out
    assert "## Closed loop: cvm on tiny" in printed and "Targets (cvm)" in printed
    assert "| delayed alarms lower, paired difference beyond its interval | 0 s minus 1 s:" in printed
    spiky = tmp_path / "spiky"  # the same episodes under another rule: the two runs ranked together
    assert cli([*argv_loop(loop, closed_loop_sizes, tmp_path / "cache", spiky), "--spike-share", "0.5"]) == 0
    monkeypatch.setattr("sys.argv", ["closed_loop.py", "--from", str(out), str(spiky)])
    module.main()
    assert "| cvm (cl) minus cvm (spiky) |" in capsys.readouterr().out
    monkeypatch.setattr("sys.argv", ["closed_loop.py", "--from", str(tmp_path / "cache")])
    with pytest.raises(UserError, match="holds no closed-loop report .*: give the OUT folder of a closed-loop run"):
        module.main()


def test_detection_writes_the_rule_a_closed_loop_run_of_the_same_cache_writes(
    tmp_path, monkeypatch, capsys, closed_loop_sizes
):
    from saber_sim.cli import main as cli

    loop = ["closed-loop", "--model", "cvm", "--preset", "tiny", "--behaviours", "wrong_way", "--episodes", "1"]
    cache, out = tmp_path / "cache", tmp_path / "cl"
    # one reference (the sizes' rule): a rule per regime needs more hours than a test drives
    assert cli(argv_loop(loop, closed_loop_sizes, cache, out)) == 0
    module = _load(next(p for p in BENCHMARKS if p.stem == "detection"), monkeypatch)
    argv = ["detection.py", "--cache", str(cache), "--model", "cvm", "--rates", "600", "--workers", "1"]
    monkeypatch.setattr("sys.argv", [*argv, "--alarms", str(tmp_path / "rules"), "--alarm-rate", "600", "--peaks"])
    module.main()
    printed = capsys.readouterr()
    assert "| cvm | 600 |" in printed.out and "warning" not in printed.err
    (peaks,) = [line for line in printed.out.splitlines() if "peak / threshold" in line]
    ratio, rising = peaks.split("|")[-2].split(",")  # the one class: its median peak over the threshold, % rising
    assert float(ratio) > 0 and 0 <= float(rising) <= 100
    written = tmp_path / "rules" / "alarm-0-cvm.json"
    assert written.read_text() == (out / "alarm.json").read_text()
    with pytest.raises(UserError, match="alarm-0-cvm.json exists; give another --alarms folder"):
        module.main()
    assert written.read_text() == (out / "alarm.json").read_text()

    def rules_from_both(flags: list[str], name: str) -> tuple[dict, dict]:
        """The rule detection.py writes with ``flags``, and the one a closed-loop run of the same cache writes."""
        assert cli([*argv_loop(loop, closed_loop_sizes, cache, tmp_path / f"cl-{name}"), *flags]) == 0
        monkeypatch.setattr("sys.argv", [*argv, *flags, "--alarms", str(tmp_path / name), "--alarm-rate", "600"])
        module.main()
        read = [tmp_path / name / "alarm-0-cvm.json", tmp_path / f"cl-{name}" / "alarm.json"]
        return tuple(json.loads(path.read_text()) for path in read)

    # another CUSUM reference: the same rule from both, its quantile recorded, its reference higher
    high, high_loop = rules_from_both(["--reference-quantile", "0.98"], "q98")
    assert high == high_loop
    low = json.loads(written.read_text())
    assert high["calibration"]["reference_quantile"] == 0.98 and low["calibration"]["reference_quantile"] == 0.95
    assert high["reference"] > low["reference"]
    # a spike limit: the same rule from both, its share recorded, the budget kept
    spiky, spiky_loop = rules_from_both(["--spike-share", "0.5"], "spike")
    assert spiky == spiky_loop
    assert spiky["calibration"]["spike_share"] == 0.5 and "spike" in spiky and "spike" not in low
    assert spiky["calibration"]["alarms"] <= 600 * spiky["calibration"]["hours"]  # within the budget
    meta = json.loads((cache / "meta.json").read_text())
    (cache / "meta.json").write_text(json.dumps({**meta, "code": "0" * 64}))  # recorded by other simulation code
    monkeypatch.setattr("sys.argv", argv)
    module.main()
    printed = capsys.readouterr()
    assert "| cvm | 600 |" in printed.out and "was recorded by other simulation code" in printed.err


def argv_loop(loop: list[str], sizes: list[str], cache: Path, out: Path) -> list[str]:
    """A closed-loop command line of ``loop`` at 600 alarms per hour with ``sizes``, its drives cached in ``cache``."""
    return [*loop, *sizes, "--rates", "600", "--cache", str(cache), "--out", str(out), "--no-progress"]


def test_the_horizon_variants_are_runs_of_their_settings_and_a_bad_one_writes_nothing(
    tiny_dataset, tmp_path, monkeypatch, capsys
):
    from saber_sim.runs import load_finished_run

    bench = _load(Path(__file__).parents[1] / "benchmarks" / "horizons.py", monkeypatch)
    out = tmp_path / "variants"
    monkeypatch.setattr(
        "sys.argv",
        [
            "horizons.py",
            "--data",
            str(tiny_dataset),
            "--out",
            str(out),
            *"--variants 3,6:3 --across-weight 1 2".split(),
        ],
    )
    bench.main()
    for weight in (1, 2):
        _, ckpt = load_finished_run(out / f"multi-horizon-3-6-history3-across{weight}")
        config = ckpt["config"]
        assert config["horizons"] == [3, 6] and config["history"] == 3 and config["per_axis"]
        assert config["across_weight"] == weight and ckpt["dataset"]["preset"] and ckpt["complete"]
    bad = ["horizons.py", "--data", str(tiny_dataset), "--out", str(tmp_path / "bad"), "--variants", "5,20"]
    monkeypatch.setattr("sys.argv", bad)
    with pytest.raises(UserError, match="from 1 to 13 steps"):
        bench.main()
    assert not (tmp_path / "bad").exists()


def test_the_slow_machine_runs_the_command_beside_spinners_and_passes_its_exit_status_on(monkeypatch, capsys):
    bench = _load(Path(__file__).parents[1] / "benchmarks" / "slow_machine.py", monkeypatch)
    monkeypatch.setattr(bench, "PROBE_ITERATIONS", 100_000)
    cores = os.cpu_count()
    assert bench.spinners_for(1, cores) == 0 and bench.spinners_for(3, 2) == 4 and bench.spinners_for(1.5, 2) == 1
    status = bench.main(["--factor", "2", "--", sys.executable, "-c", "import sys; sys.exit(3)"])
    assert status == 3 and f"{cores} cores, {cores} spinners: factor asked 2, measured " in capsys.readouterr().out
    assert not multiprocessing.active_children()  # the spinners stopped with the command
    with pytest.raises(SystemExit, match="--factor must be at least 1, got 0.5"):
        bench.main(["--factor", "0.5", "--", "true"])
    with pytest.raises(SystemExit, match="no-such-command-here: no such command; give the command to time after --"):
        bench.main(["--factor", "1", "--", "no-such-command-here"])
    assert not multiprocessing.active_children()


def test_maads_code_reads_each_scene_with_one_agent_set(tmp_path, monkeypatch):
    bench = _load(Path(__file__).parents[1] / "benchmarks" / "maad_reference.py", monkeypatch)
    export = tmp_path / "maad"
    (export / "test").mkdir(parents=True)
    (export / "train").mkdir()
    row = "{f}\t{t}\t{a}\t1.5\t2.5\t0\t-1\n"
    whole = "".join(row.format(f=f, t=f / 5, a=a) for f in range(4) for a in (0, 1))
    early = "".join(row.format(f=f, t=f / 5, a=a) for f in range(5) for a in (0, 1) if a == 0 or f < 2)
    (export / "train" / "normal_000000.txt").write_text(whole)
    (export / "test" / "abnormal_000001.txt").write_text(early)
    (tmp_path / "in" / "test").mkdir(parents=True)
    (tmp_path / "in" / "notes.md").write_text("mine")
    with pytest.raises(SystemExit, match="notes.md was not written by this script; choose another --out"):
        bench.constant_agents(export, tmp_path / "in")
    (tmp_path / "in" / "notes.md").unlink()
    (tmp_path / "in" / "test" / "stale.txt").write_text("from an earlier run")
    cut = bench.constant_agents(export, tmp_path / "in")
    assert cut == {"test/abnormal_000001.txt": 3}  # frames 2, 3 and 4 lack agent 1
    assert (tmp_path / "in" / "train" / "normal_000000.txt").read_text() == whole
    kept = (tmp_path / "in" / "test" / "abnormal_000001.txt").read_text().splitlines()
    assert [line.split("\t")[:3] for line in kept] == [
        ["0", "0.0", "0"],
        ["0", "0.0", "1"],
        ["1", "0.2", "0"],
        ["1", "0.2", "1"],
    ]
    assert not (tmp_path / "in" / "test" / "stale.txt").exists()


def test_member_weights_divide_one_members_scale_and_refuse_what_they_cannot_weight(
    tiny_dataset, tmp_path, monkeypatch, capsys
):
    from saber_sim.models import load_detector
    from saber_sim.offline.training import train_run

    bench = _load(Path(__file__).parents[1] / "benchmarks" / "member_weights.py", monkeypatch)
    run = train_run("lane-residual+cvm", tiny_dataset, tmp_path / "ens", progress=False).parent
    out = tmp_path / "variants"
    monkeypatch.setattr("sys.argv", ["member_weights.py", "--run", str(run), "--member", "lane-residual"])
    monkeypatch.setattr("sys.argv", [*sys.argv, "--weights", "0.5", "2", "--out", str(out)])
    bench.main()
    base = load_detector(run).scales
    for w in (0.5, 2.0):
        variant = load_detector(out / f"ens-lane-residual{w:g}").scales
        assert variant[0] == pytest.approx(base[0] / w) and variant[1] == base[1]
    with pytest.raises(UserError, match="ens-lane-residual0.5 exists; give another --out"):
        bench.main()
    ckpt = bench.load_checkpoint(run / "checkpoint.pt")
    with pytest.raises(UserError, match="'saber-vae' is not a member of lane-residual\\+cvm"):
        bench.weighted(ckpt, "saber-vae", 0.5)
    with pytest.raises(UserError, match="a member weight must be a finite number > 0, got 0.0"):
        bench.weighted(ckpt, "cvm", 0.0)
    cvm = bench.load_checkpoint(train_run("cvm", tiny_dataset, tmp_path / "cvm", progress=False))
    with pytest.raises(UserError, match="cvm is not an ensemble run"):
        bench.weighted(cvm, "cvm", 0.5)


def test_the_closed_loop_cost_times_the_first_detector_alone_and_all_fresh_and_cached(
    monkeypatch, capsys, closed_loop_sizes
):
    bench = _load(Path(__file__).parents[1] / "benchmarks" / "closed_loop_cost.py", monkeypatch)
    loop = ["--model", "cvm", "cvm", "--preset", "tiny", "--behaviours", "wrong_way", "--episodes", "1"]
    bench.main([*loop, *closed_loop_sizes, "--rates", "600", "--delays", "0", "1", "--workers", "1"])
    printed = capsys.readouterr().out.splitlines()
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")[1:] for line in printed if line.startswith("| ")}
    assert {"fresh", "cached"} <= set(rows)
    assert all(float(rows[run][i]) > 0 for run in ("fresh", "cached") for i in (0, 1))
    parts = {label: [float(x.strip(" |")) for x in rows[label]] for label in bench.PARTS.values()}
    alone, both = (sum(p[i] for p in parts.values()) for i in (0, 1))  # the fresh runs' parts
    rounding = 0.05 * (len(parts) + 1)  # every figure is printed to 0.1 s
    assert 0 < alone <= float(rows["fresh"][0]) + rounding and 0 < both <= float(rows["fresh"][1]) + rounding
    shared, alarms = (parts[bench.PARTS[p]] for p in ("shared", "alarms"))
    assert shared[0] > 0 and alarms[0] > 0 and shared[2] < shared[0]  # the cached runs drive no shared drive
    assert printed[-1].startswith("Target: an added detector at most 25% of the first one's run time: ")
    with pytest.raises(UserError, match="give at least two detectors"):
        bench.main(["--model", "cvm", "--preset", "tiny"])


def test_the_shared_scoring_benchmark_times_both_ways_and_finds_them_equal(tiny_dataset, tmp_path, monkeypatch, capsys):
    from saber_sim.cli import main as cli

    run = tmp_path / "run"
    assert cli(["train", "--model", "saber-ae", "--data", str(tiny_dataset), "--out", str(run), "--epochs", "1"]) == 0
    capsys.readouterr()
    bench = _load(Path(__file__).parents[1] / "benchmarks" / "shared_scoring.py", monkeypatch)
    bench.main(["--data", str(tiny_dataset), "--runs", str(run), "--repeats", "1"])
    rows = [line.split(" | ") for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {run} ")]
    assert [r[1] for r in rows] == ["score_vehicles", "causal_vehicle_scores"]
    for row in rows:
        assert float(row[2]) > 0 and float(row[3]) > 0
        assert float(row[5].strip(" |")) < 1e-6  # the same scores both ways
