"""One dataset per seed on every CPU: the entry points turn numpy's AVX-512 kernels off before numpy loads,
the kernels below AVX-512 give the same dataset, and a process whose numpy runs AVX-512 kernels is
refused before it simulates anything; and torch is held to its AVX2 kernels where the CPU has AVX-512."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

from saber_sim.data.generator import generate
from saber_sim.util import portable
from saber_sim.util.errors import UserError
from saber_sim.util.portable import (
    NUMPY_FEATURES_VARIABLE,
    TORCH_CAPABILITY_VARIABLE,
    avx512_targets,
    cpu_flags,
    is_avx512_target,
    portable_numpy_environment,
    portable_torch_environment,
)

PROBE = (
    "import json, os, sys\n"
    "{first}\n"
    "from numpy._core._multiarray_umath import __cpu_features__\n"
    "from saber_sim.util.portable import active_avx512_kernels\n"
    "print(json.dumps({{'variable': os.environ.get('NPY_DISABLE_CPU_FEATURES'), 'active': active_avx512_kernels(), "
    "'features': {{k: bool(v) for k, v in __cpu_features__.items()}}}}))\n"
)


def _probe(first: str, environ: dict[str, str] | None = None) -> dict:
    """What a fresh interpreter sees after ``first`` (its first imports) and numpy."""
    env = {k: v for k, v in os.environ.items() if k != NUMPY_FEATURES_VARIABLE}
    env.update(environ or {})
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(first=first)], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def _lower_dispatch_target() -> str:
    """A dispatch target below AVX-512 that this CPU runs (every x86-64 CPU with AVX2 has one)."""
    lower = [t for t in __cpu_dispatch__ if __cpu_features__.get(t) and not is_avx512_target(t)]
    assert lower, f"numpy dispatches nothing below AVX-512 on this CPU ({__cpu_dispatch__})"
    return lower[0]


def test_importing_the_command_line_first_turns_numpy_avx512_kernels_off():
    seen = _probe("import saber_sim.cli")
    assert seen["variable"].split() == list(avx512_targets())
    assert seen["active"] == []


def test_the_variable_is_what_numpy_reads_and_a_users_own_value_is_kept():
    lower = _lower_dispatch_target()
    seen = _probe("import saber_sim.cli", {NUMPY_FEATURES_VARIABLE: lower})
    assert seen["variable"].split() == [lower, *avx512_targets()]
    assert seen["features"][lower] is False  # numpy honoured the variable: that kernel level is off


def test_numpy_loaded_first_is_left_as_it_is():
    assert _probe("import numpy\nimport saber_sim.cli")["variable"] is None


def test_importing_the_library_changes_no_environment_variable():
    assert _probe("import saber_sim, saber_sim.data.generator, saber_sim.online")["variable"] is None


def test_the_environment_for_other_processes_merges_without_repeats(monkeypatch):
    targets = avx512_targets()
    assert portable_numpy_environment({}) == {NUMPY_FEATURES_VARIABLE: " ".join(targets)}
    merged = portable_numpy_environment({NUMPY_FEATURES_VARIABLE: f"AVX2,{targets[0]}"})
    assert merged[NUMPY_FEATURES_VARIABLE].split() == ["AVX2", *targets]
    monkeypatch.setattr(portable.metadata, "version", lambda name: "2.3.5")
    assert "AVX512_SKX" in avx512_targets() and "X86_V4" not in avx512_targets()
    monkeypatch.setattr(portable.metadata, "version", lambda name: "2.4.0rc1")
    assert avx512_targets() == ("X86_V4", "AVX512_ICL", "AVX512_SPR")


@pytest.mark.slow
def test_numpy_kernels_below_avx512_give_the_same_dataset(tmp_path):
    script = (
        "import sys\n"
        "from saber_sim.util.portable import pin_numpy_kernels\n"
        "pin_numpy_kernels()\n"
        "from saber_sim.data.generator import generate\n"
        "from saber_sim.data.presets import customise, get_preset\n"
        "preset = customise(get_preset('tiny'), train_episodes=2, val_episodes=1, test_normal_episodes=1, "
        "behaviours=('wrong_way', 'skidding'))\n"
        "generate(preset, seed=3, out=sys.argv[1], progress=False)\n"
    )
    lower = _lower_dispatch_target()
    hashes = []
    for name, environ in (("default", {}), ("lower_off", {NUMPY_FEATURES_VARIABLE: lower})):
        env = {k: v for k, v in os.environ.items() if k != NUMPY_FEATURES_VARIABLE} | environ
        subprocess.run([sys.executable, "-c", script, str(tmp_path / name)], env=env, check=True)
        hashes.append(json.loads((tmp_path / name / "meta.json").read_text())["content_hash"])
    assert hashes[0] == hashes[1]


def test_generation_refuses_a_numpy_running_avx512_kernels_and_writes_nothing(tmp_path, monkeypatch, small_preset):
    monkeypatch.setattr(portable, "active_avx512_kernels", lambda: ["X86_V4"])
    with pytest.raises(UserError, match="AVX-512 kernels on \\(X86_V4\\).*pin_numpy_kernels\\(\\) before numpy") as err:
        generate(small_preset, seed=0, out=tmp_path / "data", progress=False)
    assert "\n" not in str(err.value) and NUMPY_FEATURES_VARIABLE in str(err.value)
    assert not (tmp_path / "data").exists()


AVX2_FLAGS = frozenset({"sse4_2", "avx", "avx2", "fma"})
AVX512_FLAGS = AVX2_FLAGS | {"avx512f", "avx512vl", "avx512bw", "avx512dq", "avx512cd"}


def test_torch_is_held_to_avx2_only_where_it_would_run_avx512_and_a_users_own_choice_is_kept():
    assert portable_torch_environment({}, AVX512_FLAGS) == {TORCH_CAPABILITY_VARIABLE: "avx2"}
    assert portable_torch_environment({}, AVX2_FLAGS) == {}  # torch runs AVX2 there anyway
    assert portable_torch_environment({}, AVX512_FLAGS - {"avx512vl"}) == {}  # torch's AVX-512 needs VL too
    assert portable_torch_environment({}, frozenset()) == {}  # flags unknown (no /proc/cpuinfo): nothing assumed
    chosen = {TORCH_CAPABILITY_VARIABLE: "default"}
    assert portable_torch_environment(chosen, AVX512_FLAGS) == chosen  # the user's choice, passed on as it is


def test_cpu_flags_are_read_from_the_cpuinfo_flags_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: fpu sse2 avx2 fma\n\nprocessor\t: 1\n")
    assert cpu_flags(str(info)) == {"fpu", "sse2", "avx2", "fma"}
    assert cpu_flags(str(tmp_path / "absent")) == frozenset()


def _torch_capability(first: str) -> str:
    """torch's kernel level in a fresh interpreter after ``first``, with no capability set from outside."""
    env = {k: v for k, v in os.environ.items() if k != TORCH_CAPABILITY_VARIABLE}
    script = f"{first}\nimport torch\ntorch.ones(3).sum()\nprint(torch.backends.cpu.get_cpu_capability())"
    return subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()


def test_importing_the_command_line_first_holds_torch_to_avx2_where_it_would_run_avx512():
    unpinned, pinned = _torch_capability("pass"), _torch_capability("import saber_sim.cli")
    assert pinned == ("AVX2" if unpinned == "AVX512" else unpinned)
    assert (unpinned == "AVX512") == bool(portable_torch_environment({}))  # the flags read as torch reads them
