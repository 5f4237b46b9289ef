"""What a CPU's instruction set changes: hashes of one learned-policy trial and one demonstration.

    python benchmarks/cpu_reproducibility.py
    ATEN_CPU_CAPABILITY=avx2 python benchmarks/cpu_reproducibility.py
    ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_CBWR=AVX2 python benchmarks/cpu_reproducibility.py

Runs the shipped ForceVLA2 on press_bottle, evaluation seed 1,000,000, and the hybrid
demonstrator on press_bottle seed 3 with recording; prints (JSON, last line) the CPU, torch's
kernel capability, the trial's summary and SHA-256 prefixes of the trial's force log and of the
demonstration's frames (images, states, actions, labels) and force log. Run it under different
instruction-set caps, or on different machines, and compare the hashes (docs/reproducibility.md).
"""

from __future__ import annotations

import hashlib
import json
import os

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np
import torch

from common import cpu_name


def main() -> None:
    torch.set_num_threads(1)
    from fvla_drake.policy_runtime import load_policy_for_scenarios
    from fvla_drake.tasks.runner import run_episode

    out = {"cpu": cpu_name(), "torch_capability": torch.backends.cpu.get_cpu_capability(),
           "env": {k: os.environ.get(k) for k in ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_CBWR")}}
    r = run_episode("press_bottle", 1_000_000, policy=load_policy_for_scenarios("forcevla2"))
    out["policy_trial"] = {k: r.summary[k] for k in ("success", "max_force_N", "sim_time_s", "subtasks_completed")}
    out["policy_force_log_sha"] = hashlib.sha256(np.ascontiguousarray(r.force_log[1]).tobytes()).hexdigest()[:16]
    e = run_episode("press_bottle", 3, policy="expert", record=True)
    h = hashlib.sha256()
    for frame in e.frames:
        for k in sorted(frame):
            v = frame[k]
            h.update(v.tobytes() if isinstance(v, np.ndarray) else repr(v).encode())
    out["expert_frames_sha"] = h.hexdigest()[:16]
    out["expert_force_log_sha"] = hashlib.sha256(np.ascontiguousarray(e.force_log[1]).tobytes()).hexdigest()[:16]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
