"""fvla_drake.mkl_dispatch: MKL's kernels chosen by the CPU's instruction sets in the training command."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fvla_drake import mkl_dispatch as M

REPO = Path(__file__).resolve().parents[1]
AVX2 = {"sse4_2", "avx", "avx2", "fma"}


def test_the_choice_comes_from_the_command_line_then_the_environment():
    assert M.choice_from([], {}) == "auto"
    assert M.choice_from([], {M.VARIABLE: "library"}) == "library"
    assert M.choice_from(["--steps", "3", "--mkl-dispatch", "library"], {M.VARIABLE: "auto"}) == "library"
    assert M.choice_from(["--mkl-dispatch=library"], {}) == "library"
    assert M.choice_from(["--mkl-dispatch", "fast"], {}) == "fast"       # the parser names it, not this


def test_auto_applies_on_x86_cpus_with_avx2_whose_vendor_is_not_intel(monkeypatch):
    monkeypatch.setattr(M.sys, "platform", "linux")
    monkeypatch.setattr(M.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(M, "cpu_flags", lambda: AVX2 | {"avx512f"})
    monkeypatch.setattr(M, "cpu_info", lambda: {"vendor_id": "AuthenticAMD"})
    assert M.applies_here()
    monkeypatch.setattr(M, "cpu_info", lambda: {"vendor_id": "GenuineIntel"})   # MKL chooses by features there
    assert not M.applies_here()
    monkeypatch.setattr(M, "cpu_info", lambda: {"vendor_id": "AuthenticAMD"})
    monkeypatch.setattr(M, "cpu_flags", lambda: {"sse4_2", "avx"})
    assert not M.applies_here()
    monkeypatch.setattr(M, "cpu_flags", lambda: AVX2)
    monkeypatch.setattr(M.platform, "machine", lambda: "aarch64")
    assert not M.applies_here()


def test_a_choice_that_is_not_one_is_refused_with_the_choices():
    with pytest.raises(ValueError, match="auto, library"):
        M.enable("fast")


def test_without_a_compiler_the_shim_is_not_built_and_says_why(monkeypatch, tmp_path):
    monkeypatch.setattr(M, "compiler", lambda: None)
    with pytest.raises(OSError, match="no C compiler"):
        M.build_shim(tmp_path / "cache")
    assert not (tmp_path / "cache").exists()


def _status_in_a_fresh_process(code: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


PROBE = """
import json, fvla_drake.mkl_dispatch as M
{before}
got = M.enable({choice!r})
import torch
M.check_products()
print(json.dumps({{"enabled": got, "status": M.status(), "why_not": M.why_not(), "applies": M.applies_here(),
                  "compiler": M.compiler() is not None, "loaded": M.shim_loaded()}}))
"""


def test_auto_runs_mkl_by_the_cpu_features_and_library_keeps_mkl_s_choice():
    auto = _status_in_a_fresh_process(PROBE.format(before="", choice="auto"))
    library = _status_in_a_fresh_process(PROBE.format(before="", choice="library"))
    assert not library["loaded"]
    if auto["applies"] and auto["compiler"]:
        assert auto["loaded"] and auto["status"] == M.CPU_FEATURES
        assert library["status"] == M.VENDOR_GENERIC
    else:                     # an Intel CPU (MKL's choice is by features already), or nothing to load
        assert not auto["loaded"] and auto["status"] == library["status"]


def test_after_torch_is_imported_it_is_too_late_and_says_so():
    late = _status_in_a_fresh_process(PROBE.format(before="import torch", choice="auto"))
    assert not late["loaded"]
    if late["applies"]:
        assert late["status"] == M.VENDOR_GENERIC and "torch was imported" in late["why_not"]


def test_the_fvla_train_console_script_chooses_the_kernels_before_torch_as_the_module_does():
    code = """
import json, sys
sys.argv = ["fvla-train", "--help"]
from fvla_drake.cli import train
try:
    train()
except SystemExit:
    pass
import fvla_drake.mkl_dispatch as M
print(json.dumps({"status": M.status(), "applies": M.applies_here(), "compiler": M.compiler() is not None}))
"""
    got = _status_in_a_fresh_process(code)
    if got["applies"] and got["compiler"]:
        assert got["status"] == M.CPU_FEATURES
