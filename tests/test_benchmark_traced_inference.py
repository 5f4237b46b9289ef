"""benchmarks/traced_inference.py runs on a checkpoint and finds the traced chunk's bytes equal to eager."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import torch

from fvla_drake.policy.testing import save_tiny_checkpoint

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))          # the script imports its neighbour `common`
_spec = importlib.util.spec_from_file_location("traced_inference", BENCH / "traced_inference.py")
ti = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ti)


def test_benchmark_reports_both_traces_and_equal_bytes(tmp_path, capsys):
    threads = torch.get_num_threads()
    try:
        save_tiny_checkpoint(tmp_path / "ckpt", "pi0")
        assert ti.main([str(tmp_path / "ckpt"), "--rounds", "1", "--repeats", "2"]) == 0
    finally:
        torch.set_num_threads(threads)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["same_bytes"] is True
    assert [t.split("'")[1] for t in out["traces"]] == ["flow", "vlm"]
    assert out["chunk_ms_eager"] > 0 and out["chunk_ms_traced"] > 0 and out["cpu"]
