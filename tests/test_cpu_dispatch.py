"""fvla_drake.cpu_dispatch: numpy's and OpenBLAS's kernels pinned to AVX2 before numpy loads."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from fvla_drake import cpu_dispatch as C

REPO = Path(__file__).resolve().parents[1]
AVX2 = {"sse4_2", "avx", "avx2", "fma"}
VARIABLES = ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", C.OPT_OUT_VARIABLE)


@pytest.fixture
def clean_env(monkeypatch):
    for k in VARIABLES:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr(C.platform, "machine", lambda: "x86_64")
    return monkeypatch


def test_the_pin_is_avx2_kernels_on_x86_with_avx2_and_nothing_elsewhere(clean_env):
    clean_env.setattr(C, "cpu_flags", lambda: AVX2 | {"avx512f"})
    env = C.pinned_environment()
    assert env["OPENBLAS_CORETYPE"] == "Haswell"
    assert set(env["NPY_DISABLE_CPU_FEATURES"].split()) == set(C.numpy_targets_above_avx2())
    clean_env.setattr(C, "cpu_flags", lambda: {"sse4_2", "avx"})            # no AVX2: Haswell kernels would not run
    assert C.pinned_environment() == {}
    clean_env.setattr(C, "cpu_flags", lambda: AVX2)
    clean_env.setattr(C.platform, "machine", lambda: "aarch64")
    assert C.pinned_environment() == {}
    clean_env.setattr(C.platform, "machine", lambda: "x86_64")
    clean_env.setenv(C.OPT_OUT_VARIABLE, "native")
    assert C.pinned_environment() == {}


def test_the_numpy_targets_follow_the_installed_numpy(monkeypatch):
    monkeypatch.setattr(C.metadata, "version", lambda name: "2.4.6")
    assert C.numpy_targets_above_avx2() == ("X86_V4", "AVX512_ICL", "AVX512_SPR")
    monkeypatch.setattr(C.metadata, "version", lambda name: "1.26.4")
    assert "AVX512_SKX" in C.numpy_targets_above_avx2() and "X86_V4" not in C.numpy_targets_above_avx2()


def test_pin_keeps_what_the_environment_sets_and_warns_when_numpy_came_first(clean_env):
    clean_env.setattr(C, "cpu_flags", lambda: AVX2 | {"avx512f"})
    clean_env.setenv("OPENBLAS_CORETYPE", "SkylakeX")
    clean_env.setattr(C, "numpy_loaded", lambda: False)
    assert C.pin() == {"NPY_DISABLE_CPU_FEATURES": " ".join(C.numpy_targets_above_avx2())}
    assert os.environ["OPENBLAS_CORETYPE"] == "SkylakeX"                 # the user's choice wins
    clean_env.delenv("NPY_DISABLE_CPU_FEATURES")
    clean_env.setattr(C, "numpy_loaded", lambda: True)
    with pytest.warns(RuntimeWarning, match="numpy was imported before fvla_drake"):
        assert C.pin() == {}
    assert "NPY_DISABLE_CPU_FEATURES" not in os.environ                  # too late: nothing half-set
    clean_env.setattr(C, "cpu_flags", lambda: AVX2)                      # AVX2 only: the pin changes nothing here
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert C.pin() == {}


def test_a_fresh_process_runs_the_avx2_kernels():
    env = {k: v for k, v in os.environ.items() if k not in VARIABLES}
    code = "import fvla_drake, json; from fvla_drake import cpu_dispatch as c; print(json.dumps(c.active()))"
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True, check=True)
    active = json.loads(out.stdout.strip().splitlines()[-1])
    if not C.pinned_environment():
        pytest.skip("no pin on this CPU (not x86-64 with AVX2)")
    assert not set(active["numpy_dispatch"]) & set(C.numpy_targets_above_avx2()), active
    assert active["openblas_core"] in (None, "Haswell"), active
    assert active["environment"]["OPENBLAS_CORETYPE"] == "Haswell"


def test_every_benchmark_imports_fvla_drake_before_numpy():
    """A benchmark that loads numpy first runs unpinned (and its workers with it)."""
    import re
    late = []
    for path in sorted((REPO / "benchmarks").glob("*.py")):
        lines = path.read_text().splitlines()
        heavy = next((i for i, l in enumerate(lines) if re.match(r"^(import (numpy|torch|cv2)\b|from (numpy|torch|pydrake)\b)", l)), None)
        pinned = next((i for i, l in enumerate(lines) if re.match(r"^(import fvla_drake\b|from fvla_drake\b|from common import|import common\b)", l)), None)
        if heavy is not None and (pinned is None or pinned > heavy):
            late.append(path.name)
    assert late == []
