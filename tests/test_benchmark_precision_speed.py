"""benchmarks/precision_speed.py: both precisions timed in one process, the JSON names the CPU."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "benchmarks" / "precision_speed.py"), *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_both_precisions_are_timed_alike_and_reported():
    proc = run("--blocks", "2", "--steps-per-block", "1", "--set", "vlm_depth=1", "--set", "expert_depth=1")
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["benchmark"] == "precision_speed" and result["steps_each"] == 2
    assert result["float32_step_s"] > 0 and result["bfloat16_step_s"] > 0
    assert result["bf16_speedup"] == pytest.approx(result["float32_step_s"] / result["bfloat16_step_s"], rel=2e-3)
    assert isinstance(result["native_bf16"], bool) and result["cpu"]
    assert result["overrides"]["vlm_depth"] == 1 and result["overrides"]["vision_readout"] == "keypoints"


def test_bad_arguments_are_refused_by_name():
    proc = run("--blocks", "0")
    assert proc.returncode == 2 and "--blocks and --steps-per-block must be >= 1" in proc.stderr
    proc = run("--set", "vlm_depth")
    assert proc.returncode == 2 and "--set" in proc.stderr
