"""One arithmetic for the simulation on every x86-64 CPU kind: numpy's and OpenBLAS's kernels pinned.

numpy and its OpenBLAS choose their kernels by the CPU at run time, and the choice changes the last
bits of a result. Measured on the scripted demonstrator's 100 evaluation trials
(`results/cross_cpu/README.md`, "Which libraries make the difference"):

- OpenBLAS (numpy's BLAS, built DYNAMIC_ARCH) runs its SkylakeX kernels on the Intel Xeon
  (Skylake-SP, AVX-512) and its Haswell kernels on both AMD EPYC kinds (Zen 3 with AVX2 only; Zen 5
  with AVX-512). That is the whole Intel/AMD difference: 10 of the 20 assemble_gears trials differ in
  detail, and on the Zen 5 with ``OPENBLAS_CORETYPE=SkylakeX`` those 20 trials equal the Intel ones
  in every field.
- numpy's own AVX-512 loops (its ``X86_V4`` / ``AVX512_*`` dispatch targets) change the F/T log's bits
  of 2 of 20 press_bottle trials between Zen 5 and Zen 3; with them disabled, 20 of 20 bit-identical.

`pin` therefore sets, before numpy is first imported, ``OPENBLAS_CORETYPE=Haswell`` and
``NPY_DISABLE_CPU_FEATURES`` = numpy's dispatch targets above AVX2: kernels every x86-64 CPU with
AVX2 and FMA runs (Intel since 2013, AMD since 2015). On the AMD Zen 3 machines they are what the
libraries chose anyway, so everything made there (benchmark v2's dataset and tables) keeps its bytes.
It does not touch torch (MKL and oneDNN: the policy's arithmetic still follows the CPU, see
docs/reproducibility.md), a CPU without AVX2 or not x86-64, a variable the environment already sets
(the user's choice wins), or anything when ``FVLA_CPU_DISPATCH=native``. The package's
``__init__`` calls it, so every ``python -m fvla_drake...`` command and every worker it spawns (they
inherit the environment) runs pinned; a process that imported numpy before fvla_drake cannot be
pinned any more, and `pin` warns where that changes the arithmetic (an AVX-512 CPU).
"""

from __future__ import annotations

import os
import platform
import sys
import warnings
from importlib import metadata

OPENBLAS_CORE = "Haswell"
"""The OpenBLAS kernels every AVX2 + FMA CPU runs (``OPENBLAS_CORETYPE``)."""
OPT_OUT_VARIABLE = "FVLA_CPU_DISPATCH"
"""``native``: leave numpy's and OpenBLAS's own choice (results then differ in detail by CPU kind)."""
NUMPY_TARGETS_ABOVE_AVX2 = ("X86_V4", "AVX512_ICL", "AVX512_SPR")
"""numpy >= 2.4's x86 dispatch targets above ``X86_V3`` (AVX2, FMA3)."""
NUMPY_TARGETS_ABOVE_AVX2_BEFORE_2_4 = ("AVX512F", "AVX512CD", "AVX512_KNL", "AVX512_KNM", "AVX512_SKX",
                                       "AVX512_CLX", "AVX512_CNL", "AVX512_ICL", "AVX512_SPR")
"""The same for the numpy releases before 2.4, whose targets were named by feature."""


def cpu_info() -> dict[str, str]:
    """/proc/cpuinfo's first processor block ("cpu family", "model", "flags", ...); {} where the
    file is missing (not Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            block = f.read().split("\n\n")[0]
    except OSError:
        return {}
    info: dict[str, str] = {}
    for line in block.splitlines():
        key, _, val = line.partition(":")
        info.setdefault(key.strip(), val.strip())
    return info


def cpu_flags() -> set[str]:
    """/proc/cpuinfo's flags of the first processor (empty where the file is missing)."""
    return set(cpu_info().get("flags", "").split())


def numpy_targets_above_avx2() -> tuple[str, ...]:
    """numpy's dispatch targets above AVX2 for the installed numpy, read without importing it."""
    try:
        major, minor = (int(x) for x in metadata.version("numpy").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return NUMPY_TARGETS_ABOVE_AVX2
    return NUMPY_TARGETS_ABOVE_AVX2 if (major, minor) >= (2, 4) else NUMPY_TARGETS_ABOVE_AVX2_BEFORE_2_4


def pinned_environment() -> dict[str, str]:
    """The variables `pin` sets on this machine ({} where it sets none: see the module docstring)."""
    if os.environ.get(OPT_OUT_VARIABLE, "").strip().lower() == "native":
        return {}
    if platform.machine().lower() not in ("x86_64", "amd64") or not {"avx2", "fma"} <= cpu_flags():
        return {}
    return {"OPENBLAS_CORETYPE": OPENBLAS_CORE, "NPY_DISABLE_CPU_FEATURES": " ".join(numpy_targets_above_avx2())}


def numpy_loaded() -> bool:
    """Whether this process has imported numpy (then its dispatch and OpenBLAS's core are fixed)."""
    return "numpy" in sys.modules


def pin() -> dict[str, str]:
    """Set `pinned_environment()`'s variables that the environment does not set yet; returns those
    set now. Where numpy is imported already (too late for this process), sets nothing and warns
    if this CPU has AVX-512, where the pin would have changed the arithmetic."""
    wanted = {k: v for k, v in pinned_environment().items() if k not in os.environ}
    if not wanted:
        return {}
    if numpy_loaded():
        if "avx512f" in cpu_flags():
            warnings.warn("numpy was imported before fvla_drake, so its CPU dispatch is not pinned in this process: "
                          "simulation results may differ in detail from other CPU kinds' (fvla_drake.cpu_dispatch). "
                          "Import fvla_drake first, or set " + " ".join(f"{k}={v!r}" for k, v in wanted.items()),
                          RuntimeWarning, stacklevel=3)
        return {}
    os.environ.update(wanted)
    return wanted


def active() -> dict[str, object]:
    """What this process runs with, read from the loaded libraries (imports numpy): OpenBLAS's core
    and numpy's dispatch targets in use; for the reports of benchmarks and tests."""
    import numpy as np
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__   # numpy >= 2.0
    core = None
    try:
        import ctypes
        import glob
        libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*.so*"))
        for path in libs:
            lib = ctypes.CDLL(path)
            for name in ("scipy_openblas_get_corename64_", "openblas_get_corename64_", "openblas_get_corename"):
                fn = getattr(lib, name, None)
                if fn is not None:
                    fn.restype = ctypes.c_char_p
                    core = fn().decode()
                    break
            if core:
                break
    except OSError:
        pass
    return {"openblas_core": core, "numpy_dispatch": [t for t in __cpu_dispatch__ if __cpu_features__.get(t)],
            "environment": {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")}}
