"""The Ray backend on a local 2-CPU Ray: byte-identical to serial, a killed worker retried, missing-Ray error."""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading
import time
import weakref
from contextlib import contextmanager
from pathlib import Path

import pandas as pd
import pytest
import ray

from saber_sim.cli import main
from saber_sim.data.generator import generate
from saber_sim.util.backends import Backend, init_ray, run_tasks
from saber_sim.util.portable import (
    NUMPY_FEATURES_VARIABLE,
    TORCH_CAPABILITY_VARIABLE,
    active_avx512_kernels,
    avx512_targets,
)

pytestmark = pytest.mark.slow  # a Ray instance per module: run in CI (-m slow), not in the everyday suite


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance for the module (starting one takes seconds)."""
    init_ray(num_cpus=2, object_store_memory=200 * 2**20)
    yield
    ray.shutdown()


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_local_instance_runs_its_workers_at_this_process_niceness(local_ray):
    niceness = ray.remote(lambda: os.nice(0)).remote()  # os.nice(0) reads the niceness
    assert ray.get(niceness) == os.nice(0)


def test_ray_workers_run_numpy_without_avx512_kernels(local_ray):
    seen = ray.get(ray.remote(lambda: (os.environ.get(NUMPY_FEATURES_VARIABLE), active_avx512_kernels())).remote())
    assert set(avx512_targets()) <= set(seen[0].split()) and seen[1] == []


def test_ray_workers_run_torch_without_avx512_kernels(local_ray):
    def capability() -> str:
        import torch

        torch.ones(3).sum()
        return torch.backends.cpu.get_cpu_capability()

    assert ray.get(ray.remote(capability).remote()) != "AVX512"


def test_ray_gets_the_kernel_setting_beside_a_callers_own_runtime_env(monkeypatch):
    calls = []
    monkeypatch.setattr(ray, "init", lambda **kwargs: calls.append(kwargs))
    monkeypatch.setenv(NUMPY_FEATURES_VARIABLE, "AVX2")
    monkeypatch.setenv(TORCH_CAPABILITY_VARIABLE, "default")
    init_ray(address="ray://head:10001", runtime_env={"env_vars": {"TZ": "UTC"}, "working_dir": "."})
    runtime_env = calls[0]["runtime_env"]
    assert runtime_env["working_dir"] == "." and runtime_env["env_vars"]["TZ"] == "UTC"
    assert runtime_env["env_vars"][NUMPY_FEATURES_VARIABLE].split() == ["AVX2", *avx512_targets()]
    assert runtime_env["env_vars"][TORCH_CAPABILITY_VARIABLE] == "default"  # the caller's torch setting passed on


def test_ray_output_is_byte_identical_to_serial(tmp_path, local_ray, small_preset):
    generate(small_preset, 1, tmp_path / "serial", progress=False)
    generate(small_preset, 1, tmp_path / "ray", backend="ray", shard_episodes=2, progress=False)
    assert _files(tmp_path / "serial") == _files(tmp_path / "ray")


def _descends_from_this_process(pid: int) -> bool:
    me = os.getpid()
    while pid > 1:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return False
        pid = int(stat.rsplit(")", 1)[1].split()[1])  # ppid, after the parenthesised command name
        if pid == me:
            return True
    return False


def _kill_first_worker(task: str, killed: list[int], stop: threading.Event, when=lambda: True) -> None:
    """SIGKILL the first worker of this test's Ray seen running ``task`` (titled ``ray::<task>``) once ``when()``."""
    title_wanted = f"ray::{task}".encode()
    while not stop.is_set() and not killed:
        if not when():
            time.sleep(0.02)
            continue
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                title = (entry / "cmdline").read_bytes().split(b"\0")[0]
            except OSError:
                continue
            if title == title_wanted and _descends_from_this_process(int(entry.name)):
                os.kill(int(entry.name), signal.SIGKILL)
                killed.append(int(entry.name))
                return
        time.sleep(0.02)


@contextmanager
def _killing(task: str, when=lambda: True):
    """While the block runs, SIGKILL the first worker running ``task`` once ``when()``; yields the killed pids."""
    killed: list[int] = []
    stop = threading.Event()
    killer = threading.Thread(target=_kill_first_worker, args=(task, killed, stop, when))
    killer.start()
    try:
        yield killed
    finally:
        stop.set()
        killer.join()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the worker through /proc")
def test_a_killed_worker_is_retried_without_losing_or_repeating_an_episode(tmp_path, local_ray, small_preset):
    generate(small_preset, 2, tmp_path / "serial", progress=False)
    with _killing("run_shard") as killed:
        generate(small_preset, 2, tmp_path / "ray", backend="ray", shard_episodes=1, progress=False)
    assert killed, "no shard was running to kill"
    assert _files(tmp_path / "serial") == _files(tmp_path / "ray")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the worker through /proc")
def test_seeds_on_ray_resume_a_killed_run_and_give_the_serial_metrics(tmp_path, local_ray, tiny_dataset):
    argv = ["evaluate", "--data", str(tiny_dataset), "--models", "saber-vae", "cvm", "--seeds", "2", "--epochs", "6"]
    argv += ["--no-plots", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "serial")]) == 0
    first = tmp_path / "ray" / "runs" / "saber-vae-seed0" / "checkpoint.pt"
    with _killing("_train_or_resume", when=first.exists) as killed:  # after its first epoch's checkpoint
        assert main([*argv, "--out", str(tmp_path / "ray"), "--backend", "ray"]) == 0
    assert killed, "no training run was running to kill"
    assert (tmp_path / "ray" / "metrics.json").read_bytes() == (tmp_path / "serial" / "metrics.json").read_bytes()


def test_missing_ray_is_one_line_naming_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    out = tmp_path / "ds"
    assert main(["generate", "--preset", "tiny", "--backend", "ray", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'saber-sim[ray]'" in err[0]
    assert not out.exists()


def _frame(i: int) -> pd.DataFrame:
    return pd.DataFrame({"i": [i] * 1000})


def test_ray_results_are_not_kept_once_handed_over(local_ray):
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import the tests
    refs: list[weakref.ref] = []
    for i, df in enumerate(run_tasks(_frame, [(i,) for i in range(6)], Backend("ray"))):
        gc.collect()
        assert all(r() is None for r in refs)  # no earlier result is held while the run goes on
        assert (df["i"] == i).all()
        refs.append(weakref.ref(df))
        del df
