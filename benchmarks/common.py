"""Helpers shared by the benchmark scripts: the CPU's name, the v1 checkout to time against, and a
checkpoint loaded for a closed-loop check.

The scripts run as ``python benchmarks/NAME.py`` (this folder is then on sys.path).
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

from fvla_drake.cpu_dispatch import cpu_info

REPO = Path(__file__).resolve().parents[1]


def cpu_kind(info: dict[str, str] | None = None) -> str:
    """The vector units the figures depend on: "AMX", "AVX-512 with BF16", "AVX-512" or "AVX2"
    (what decides torch's kernels, OpenBLAS's and numpy's dispatch, and whether bf16 is native)."""
    flags = set((cpu_info() if info is None else info).get("flags", "").split())
    if "amx_bf16" in flags:
        return "AMX"
    if "avx512f" in flags:
        return "AVX-512 with BF16" if "avx512_bf16" in flags else "AVX-512"
    return "AVX2" if "avx2" in flags else "no AVX2"


def cpu_name() -> str:
    """lscpu's model name, with the family, model and vector units (`cpu_kind`) where
    /proc/cpuinfo tells them: one model name ("AMD EPYC") covers CPU kinds whose figures differ,
    e.g. "AMD EPYC (family 25 model 1, AVX2)" and "AMD EPYC (family 26 model 2, AVX-512 with BF16)".
    (platform.processor() says only x86_64 on Linux.)"""
    name = ""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            key, _, val = line.partition(":")
            if key.strip() == "Model name":
                name = val.strip()
                break
    except (OSError, subprocess.SubprocessError):
        pass
    name = name or platform.processor() or platform.machine()
    info = cpu_info()
    if "cpu family" in info and "model" in info:
        name += f" (family {info['cpu family']} model {info['model']}, {cpu_kind(info)})"
    return name


def default_baseline_dir() -> Path:
    from fvla_drake.benchmark import V1_COMMIT
    return REPO.parent / f"{REPO.name}-v1-{V1_COMMIT[:7]}"


def ensure_baseline(path: Path | None, marker: str = "fvla_drake/data/generate.py") -> Path:
    """The v1 checkout to time against: `path` if given (it must hold `marker`), else the
    default folder, made with `git worktree add --detach` at V1_COMMIT when absent."""
    from fvla_drake.benchmark import V1_COMMIT
    if path is not None:
        if not (path / marker).is_file():
            raise SystemExit(f"--baseline-code {path}: no {marker} there; pass a checkout of commit "
                             f"{V1_COMMIT} (git worktree add DIR {V1_COMMIT[:7]}) or --no-baseline")
        return path
    path = default_baseline_dir()
    if (path / marker).is_file():
        return path
    proc = subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), V1_COMMIT],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"cannot make the v1 checkout {path} (git worktree add at {V1_COMMIT[:7]}): "
                         f"{proc.stderr.strip()[-500:]}\npass --baseline-code DIR (a checkout of that "
                         "commit) or --no-baseline")
    return path


def env_for(code: Path) -> dict:
    """The environment of a subprocess that runs `code`'s fvla_drake."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(code)
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def interleaved_rounds(run, modes, rounds: int, repeats: int) -> dict[str, list[float]]:
    """Each mode's median time (ms) of `repeats` calls ``run(mode)``, per round, the modes taking
    turns for `rounds` rounds in this process (the machine's speed drifts over minutes)."""
    import time

    medians: dict[str, list[float]] = {m: [] for m in modes}
    for _ in range(rounds):
        for mode in modes:
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                run(mode)
                times.append(time.perf_counter() - t0)
            medians[mode].append(sorted(times)[len(times) // 2] * 1e3)
    return medians


def add_closed_loop_arguments(p, trials: int, time_limit_s: float, time_help: str) -> None:
    """The arguments the closed-loop checks share: the checkpoint (or 'expert'), how many
    development seeds from where, the trial length and the execution overrides."""
    from fvla_drake.seeds import DEV_SEED_START
    p.add_argument("checkpoint", nargs="?", default="forcevla2", help="checkpoint dir or name, or 'expert'")
    p.add_argument("--trials", type=int, default=trials)
    p.add_argument("--seed-start", type=int, default=DEV_SEED_START)
    p.add_argument("--time-limit", type=float, default=time_limit_s, help=time_help)
    p.add_argument("--replan-every", type=int, default=None)
    p.add_argument("--temporal-ensemble", action="store_true")


def load_checked_policy(p, checkpoint: str, replan_every: int | None,
                        temporal_ensemble: bool):
    """(policy, execution settings) of `checkpoint` ('expert': the demonstrator, no settings), its
    execution overridden by the flags given; a bad checkpoint or setting is a usage error."""
    import dataclasses

    if checkpoint == "expert":
        return "expert", {}
    from fvla_drake.policy_runtime import load_policy_for_scenarios
    try:
        policy = load_policy_for_scenarios(checkpoint)
    except ValueError as e:
        p.error(f"checkpoint {checkpoint!r}: {e}")
    changes = {k: v for k, v in (("replan_every", replan_every),
                                  ("temporal_ensemble", temporal_ensemble or None)) if v is not None}
    try:
        policy.execution = dataclasses.replace(policy.execution, **changes)
        policy.execution.validate()
    except ValueError as e:
        p.error(str(e))
    return policy, {"replan_every": policy.execution.replan_every,
                    "temporal_ensemble": policy.execution.temporal_ensemble}

