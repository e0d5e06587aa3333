"""One dataset per seed, and one model per seed and config, on every x86-64 machine: numpy's AVX-512 kernels stay
off in the simulation, and torch's in training and scoring.

Where the CPU has AVX-512, numpy computes float64 ``sin``, ``cos``, ``tan``, ``arctan``, ``exp``,
``log``, ``power`` and others with its own AVX-512 (SVML) kernels; elsewhere with the C library's.
The two differ in the last bit for some inputs (https://github.com/numpy/numpy/issues/23523), and
a traffic simulation amplifies one bit into other trajectories: the same preset and seed gave two
datasets on an Intel Xeon and on an AVX2 AMD EPYC. Below AVX-512 the kernels agree with the C
library (docs/design.md, Datasets, "On any machine"), so with them off every machine generates the
same dataset.

numpy reads ``NPY_DISABLE_CPU_FEATURES`` once, when it is first imported: :func:`pin_numpy_kernels`
sets it while numpy is not yet loaded (the entry points call it first: the ``saber-sim`` command,
``train.py``, ``evaluate.py``, the benchmarks and the test suite; importing the library changes
no environment variable), and
:func:`require_portable_numpy` refuses to simulate a dataset in a process whose numpy was loaded
with AVX-512 kernels on.

torch picks its own kernels by the CPU as well, and its AVX-512 ones round otherwise than its AVX2
ones: forty epochs trained on an AVX-512 CPU end in other weights than on an AVX2 one. torch reads
``ATEN_CPU_CAPABILITY`` at its first kernel, so :func:`pin_torch_kernels`, called by the same entry
points, holds it to AVX2 where the CPU has AVX-512 (a value the user set is kept). This module
imports nothing outside the standard library.
"""

from __future__ import annotations

import os
import sys
from importlib import metadata

from saber_sim.util.errors import UserError

NUMPY_FEATURES_VARIABLE = "NPY_DISABLE_CPU_FEATURES"
TORCH_CAPABILITY_VARIABLE = "ATEN_CPU_CAPABILITY"
#: the CPU flags (``/proc/cpuinfo``) under which torch runs its AVX-512 kernels and can be held to its AVX2 ones
TORCH_AVX512_FLAGS = frozenset({"avx512f", "avx512vl", "avx512bw", "avx512dq", "avx2", "fma"})
#: numpy's AVX-512 dispatch targets, by the names numpy >= 2.4 uses and by those of earlier releases
#: (numpy warns about a name it does not dispatch on, so each release gets its own)
AVX512_TARGETS_V24 = ("X86_V4", "AVX512_ICL", "AVX512_SPR")
AVX512_TARGETS_OLD = (
    "AVX512F",
    "AVX512CD",
    "AVX512_KNL",
    "AVX512_KNM",
    "AVX512_SKX",
    "AVX512_CLX",
    "AVX512_CNL",
    "AVX512_ICL",
    "AVX512_SPR",
)


def avx512_targets() -> tuple[str, ...]:
    """The AVX-512 dispatch targets of the installed numpy, by its own names (read without importing it)."""
    major, minor = (int(part) for part in metadata.version("numpy").split(".")[:2])
    return AVX512_TARGETS_V24 if (major, minor) >= (2, 4) else AVX512_TARGETS_OLD


def portable_numpy_environment(environ: dict[str, str] | None = None) -> dict[str, str]:
    """``{NPY_DISABLE_CPU_FEATURES: ...}``: the variable as ``environ`` (default: this process's) has it, plus
    numpy's AVX-512 targets. Give it to processes started elsewhere (Ray workers) before they import numpy."""
    environ = os.environ if environ is None else environ
    present = environ.get(NUMPY_FEATURES_VARIABLE, "").replace(",", " ").split()
    return {NUMPY_FEATURES_VARIABLE: " ".join(dict.fromkeys([*present, *avx512_targets()]))}


def pin_numpy_kernels() -> None:
    """Turn numpy's AVX-512 kernels off for this process and its children, if numpy is not loaded yet."""
    if "numpy" not in sys.modules:
        os.environ.update(portable_numpy_environment())


def is_avx512_target(name: str) -> bool:
    """Whether numpy's dispatch target ``name`` is an AVX-512 one, by the names of any numpy release."""
    return name.startswith("AVX512") or name == "X86_V4"


def active_avx512_kernels() -> list[str]:
    """numpy's AVX-512 dispatch targets that this process runs (empty where the CPU lacks them or they are off)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [t for t in __cpu_dispatch__ if is_avx512_target(t) and __cpu_features__.get(t)]


def require_portable_numpy() -> None:
    """A one-line UserError if this process's numpy runs AVX-512 kernels, whose datasets no other CPU reproduces."""
    active = active_avx512_kernels()
    if active:
        value = portable_numpy_environment()[NUMPY_FEATURES_VARIABLE]
        raise UserError(
            f"numpy was imported with its AVX-512 kernels on ({' '.join(active)}), which would "
            "simulate a dataset that machines without AVX-512 do not reproduce; call "
            "saber_sim.util.portable.pin_numpy_kernels() before numpy is imported (the saber-sim command does), or "
            f"start Python with {NUMPY_FEATURES_VARIABLE}='{value}'"
        )


def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> frozenset[str]:
    """The CPU's feature flags as Linux lists them (empty where there is no such file)."""
    try:
        with open(cpuinfo, encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.partition(":")[2].split())
    except OSError:
        pass
    return frozenset()


def portable_torch_environment(
    environ: dict[str, str] | None = None, flags: frozenset[str] | None = None
) -> dict[str, str]:
    """``{ATEN_CPU_CAPABILITY: ...}``: the variable as ``environ`` (default: this process's) has it, else ``"avx2"``
    where the CPU (``flags``, default this machine's) would run torch's AVX-512 kernels; else ``{}``. Give it to
    processes started elsewhere (Ray workers) before they run torch."""
    environ = os.environ if environ is None else environ
    if TORCH_CAPABILITY_VARIABLE in environ:
        return {TORCH_CAPABILITY_VARIABLE: environ[TORCH_CAPABILITY_VARIABLE]}
    flags = cpu_flags() if flags is None else flags
    return {TORCH_CAPABILITY_VARIABLE: "avx2"} if TORCH_AVX512_FLAGS <= flags else {}


def pin_torch_kernels() -> None:
    """Hold torch to its AVX2 kernels for this process and its children where the CPU has AVX-512 (before torch
    runs its first kernel; a capability the user set is kept)."""
    os.environ.update(portable_torch_environment())
