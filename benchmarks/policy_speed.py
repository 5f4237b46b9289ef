"""Speed of the policy on the CPU: parameters, chunk-inference latency, training-step time.

Measures, with torch.set_num_threads(THREADS):

- the median latency of one ``predict_action_chunk`` (batch 1, 3 views at the config's
  resolution, H = 30, ``num_inference_steps`` Euler steps, conditioning computed once);
- the median time of one training step at batch 32 (forward, backward, gradient clipping,
  AdamW step) on random data of the data contract.

Targets (issue 4): <= 30 ms per chunk, <= 0.4 s per training step. Also: the training step's
floating-point operations (torch's FlopCounterMode: matmuls, convolutions and attention, forward
and backward), this machine's measured fp32 matmul rate on the same threads, and the fraction of
it the step reaches (issue 21). Levers to measure, off by default: `--compile` (torch.compile of
the network, `ForceVLA2Policy.compile_network`), `--sdpa math|flash` (the attention kernel),
`--precision bfloat16` (bf16 autocast of the forward, `fvla_drake.train --precision`), `--channels-last` (the images' memory
layout for the convolutions), `--cached-features` (with `--set vision_frozen=true`: the step on the
frozen conv stack's cached maps, as `fvla_drake.train --vision-cache` trains). Prints a
human-readable summary, then one JSON object on the last line naming the CPU (lscpu's model name,
family, model and vector units).

Issue 21's figures against the v1 code in the same run: `--baseline-code DIR` (a checkout of
`fvla_drake.benchmark.V1_COMMIT`; default: a worktree beside this repository, made when absent)
runs v1's own `benchmarks/policy_speed.py` in a subprocess, alternating with this code's
measurement for `--rounds` rounds; each side's best round is kept (the machine's speed drifts
over minutes) and the speed-ups are their ratios. With `--data DIR` (a dataset of this code) it
also times the real training loop, `python -m fvla_drake.train` for `--real-steps` steps with
its loader and augmentation, and the v1 code's on a v1 dataset of the same task and seeds
(`--baseline-data`, else recorded by the v1 code into a temporary folder).

Usage:
    python benchmarks/policy_speed.py [--variant forcevla2] [--set KEY=JSON ...] [--repeats 30]
        [--train-repeats 10] [--compile] [--sdpa auto|default|math|flash] [--precision float32|bfloat16]
        [--channels-last] [--cached-features]
        [--baseline-code DIR | --no-baseline] [--rounds 2] [--data DIR [--baseline-data DIR]]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
from fvla_drake import mkl_dispatch

if __name__ == "__main__":          # as the training command does: MKL's kernels chosen before torch loads
    mkl_dispatch.enable_for_command(sys.argv[1:])

import torch

from fvla_drake.policy.configuration import DEFAULT_VARIANT, make_config, parse_override
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch

from common import REPO, cpu_name, ensure_baseline, env_for

THREADS = 2
"""CPU threads (the project's machines have 2 cores)."""
TRAIN_BATCH = 32
"""Training batch size (paper appendix C and openpi: 32)."""
TARGET_CHUNK_S = 0.030
TARGET_TRAIN_STEP_S = 0.4

def matmul_gflops(n: int = 1024, repeats: int = 20) -> float:
    """This machine's fp32 matmul rate on torch's current threads, GFLOP/s (best of `repeats`)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


def resolved_sdpa(kind: str) -> str:
    """`kind`, with "auto" made the kernel `fvla_drake.train` trains with on this CPU
    (`train.auto_attention_kernel`)."""
    if kind != "auto":
        return kind
    from fvla_drake.train import auto_attention_kernel
    return auto_attention_kernel(torch.device("cpu"))


def sdpa_context(kind: str):
    """A context that holds scaled_dot_product_attention to one CPU kernel ("default": torch's choice;
    "auto": see `resolved_sdpa`)."""
    kind = resolved_sdpa(kind)
    if kind == "default":
        return contextlib.nullcontext()
    from torch.nn.attention import SDPBackend, sdpa_kernel
    return sdpa_kernel({"math": SDPBackend.MATH, "flash": SDPBackend.FLASH_ATTENTION}[kind])


def measure(args: argparse.Namespace, overrides: dict) -> dict:
    """This code's chunk latency and training step on synthetic data of the data contract."""
    torch.set_num_threads(THREADS)
    torch.manual_seed(0)
    warnings.simplefilter("ignore")  # the fallback-normalisation warnings of a stats-less policy
    cfg = make_config(args.variant, **overrides)
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS))
    gen = torch.Generator().manual_seed(0)
    if args.compile:
        policy.compile_network()         # the network compiles at its first call (in the warm-up)

    policy.eval()
    obs = synthetic_batch(cfg, 1, gen)
    for _ in range(args.warmup):
        policy.predict_action_chunk(obs, generator=gen)
    chunk_times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        policy.predict_action_chunk(obs, generator=gen)
        chunk_times.append(time.perf_counter() - t0)

    policy.train()
    opt = policy.make_optimizer()
    batch = synthetic_batch(cfg, TRAIN_BATCH, gen)
    if args.cached_features:          # what `train --vision-cache` feeds: the frozen stack's float16 maps
        from fvla_drake.policy.processor import IMAGE_FEATURES_KEY, IMAGE_KEY_PREFIX
        with torch.no_grad():
            images = policy.processor._images(batch)
            maps = policy.model.vision.features(images.flatten(0, 1))
        batch = {k: v for k, v in batch.items() if not k.startswith(IMAGE_KEY_PREFIX)}
        batch[IMAGE_FEATURES_KEY] = maps.reshape(TRAIN_BATCH, images.shape[1], *maps.shape[1:]).to(torch.float16)
    if args.channels_last:
        policy = policy.to(memory_format=torch.channels_last)
        batch = {k: (v.contiguous(memory_format=torch.channels_last) if torch.is_tensor(v) and v.dim() == 4 else v)
                 for k, v in batch.items()}

    from fvla_drake.train import precision_context
    precision = args.precision

    def train_step():
        opt.zero_grad(set_to_none=True)
        with precision_context(precision, torch.device("cpu")):
            loss, _ = policy(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        opt.step()

    from torch.utils.flop_counter import FlopCounterMode
    with sdpa_context(args.sdpa):
        counter = FlopCounterMode(display=False)
        with counter:
            train_step()                                  # (also the compile, when asked: untimed)
        if args.compile:
            train_step()                                  # (eval -> train: the backward's compile)
        step_flops = counter.get_total_flops()
        step_times = []
        for i in range(args.warmup + args.train_repeats):
            t0 = time.perf_counter()
            train_step()
            if i >= args.warmup:
                step_times.append(time.perf_counter() - t0)
    peak = matmul_gflops()

    chunk_ms = 1e3 * statistics.median(chunk_times)
    step_s = statistics.median(step_times)
    return {
        "variant": cfg.variant,
        "overrides": overrides,
        "params": policy.num_parameters(),
        "threads": THREADS,
        "image_size": cfg.image_size,
        "views": len(cfg.camera_names),
        "vision_readout": cfg.vision_readout,
        "vision_tokens": cfg.num_vision_tokens,
        "chunk_size": cfg.chunk_size,
        "flow_steps": cfg.num_inference_steps,
        "vlm": f"{cfg.vlm_width}x{cfg.vlm_depth}",
        "expert": f"{cfg.expert_width}x{cfg.expert_depth}",
        "chunk_latency_ms": round(chunk_ms, 2),
        "chunk_target_ms": 1e3 * TARGET_CHUNK_S,
        "train_step_s": round(step_s, 4),
        "train_batch": TRAIN_BATCH,
        "train_step_target_s": TARGET_TRAIN_STEP_S,
        "meets_targets": chunk_ms <= 1e3 * TARGET_CHUNK_S and step_s <= TARGET_TRAIN_STEP_S,
        "train_step_gflop": round(step_flops / 1e9, 2),
        "train_step_gflops_per_s": round(step_flops / 1e9 / step_s, 1),
        "matmul_fp32_gflops_per_s": round(peak, 1),
        "fraction_of_matmul_peak": round(step_flops / 1e9 / step_s / peak, 3),
        "levers": {"compile": args.compile, "sdpa": resolved_sdpa(args.sdpa), "precision": precision,
                   "mkl_dispatch": mkl_dispatch.status(),
                   "channels_last": args.channels_last,
                   "cached_features": args.cached_features},
    }


def baseline_env(code: Path, mkl: str) -> dict:
    """`env_for(code)`, with MKL's kernels chosen by the CPU's features when `mkl` is "cpu-features"
    (the shim preloaded, so the v1 code, which has no such choice, runs the same products as this
    code's training: the code's own share of a speed-up)."""
    env = env_for(code)
    if mkl == mkl_dispatch.CPU_FEATURES and mkl_dispatch.applies_here():
        env["LD_PRELOAD"] = " ".join(x for x in (env.get("LD_PRELOAD"), str(mkl_dispatch.build_shim())) if x)
    return env


def baseline_synthetic(code: Path, args: argparse.Namespace) -> dict:
    """The v1 code's own policy_speed.py (its default variant and sizes), in a subprocess."""
    cmd = [sys.executable, str(code / "benchmarks" / "policy_speed.py"), "--repeats", str(args.repeats),
           "--train-repeats", str(args.train_repeats)]
    proc = subprocess.run(cmd, cwd=code, env=baseline_env(code, args.baseline_mkl_dispatch), capture_output=True,
                          text=True)
    if proc.returncode != 0:
        raise SystemExit(f"the baseline's policy_speed.py failed ({proc.returncode}): {proc.stderr.strip()[-1500:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def record_v1_dataset(code: Path, out: Path) -> Path:
    """A small v1 dataset (assemble_gears, 4 episodes from development data seed 500,000) recorded
    by the v1 code, for its training loop."""
    cmd = [sys.executable, "-m", "fvla_drake.data.generate", "--tasks", "assemble_gears", "--episodes-per-task", "4",
           "--seed", "500000", "--workers", "2", "--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, cwd=code, env=env_for(code), capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"recording the v1 dataset failed ({proc.returncode}): {proc.stderr.strip()[-1500:]}")
    return out


def real_training(code: Path, data: Path, steps: int, overrides: dict, extra: tuple[str, ...] = (),
                  env: dict | None = None) -> dict:
    """`python -m fvla_drake.train` of `code` on `data` for `steps` steps at batch 32 on THREADS
    threads (one loader worker, augmentation on): the median of loss.csv's step_s over its windows
    after the first (start-up, first batches)."""
    out = Path(tempfile.mkdtemp(prefix="fvla_policy_speed_")) / "run"
    window = max(1, steps // 4)
    cmd = [sys.executable, "-m", "fvla_drake.train", "--config", "forcevla2", "--data", str(data), "--out", str(out),
           "--steps", str(steps), "--batch-size", str(TRAIN_BATCH), "--seed", "42", "--save-every", str(10 * steps),
           "--device", "cpu", "--threads", str(THREADS), "--no-progress", "--log-every", str(window)]
    for k, v in overrides.items():
        cmd += ["--set", f"{k}={json.dumps(v)}"]
    cmd += list(extra)
    try:
        proc = subprocess.run(cmd, cwd=code, env=env_for(code) if env is None else env, capture_output=True,
                              text=True)
        if proc.returncode != 0:
            raise SystemExit(f"training with {code} on {data} failed ({proc.returncode}): {proc.stderr.strip()[-1500:]}")
        rows = list(csv.DictReader((out / "loss.csv").open()))
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)
    later = rows[1:] or rows
    return {"code": str(code), "data": str(data), "steps": steps,
            "step_s": round(statistics.median(float(r["step_s"]) for r in later), 4),
            "data_wait_s": round(statistics.median(float(r["data_s"]) for r in later), 4)}


def _override(text: str) -> tuple[str, object]:
    try:
        return parse_override(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default=DEFAULT_VARIANT)
    parser.add_argument("--set", dest="overrides", action="append", type=_override, default=[], metavar="KEY=VALUE",
                        help="override a PolicyConfig field of this code's policy (JSON value), repeatable")
    parser.add_argument("--repeats", type=int, default=30, help="timed chunk inferences")
    parser.add_argument("--train-repeats", type=int, default=10, help="timed training steps")
    parser.add_argument("--warmup", type=int, default=4, help="untimed runs first (page faults)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the network (ForceVLA2Policy.compile_network; the compile is untimed)")
    parser.add_argument("--sdpa", choices=("auto", "default", "math", "flash"), default="auto",
                        help="the training step's attention kernel (auto: what fvla_drake.train chooses on this CPU; "
                             "default: torch's choice)")
    parser.add_argument("--precision", choices=("float32", "bfloat16"), default="float32",
                        help="the training step's forward arithmetic (fvla_drake.train --precision; bfloat16: autocast)")
    parser.add_argument("--channels-last", action="store_true", help="images in channels-last memory layout")
    parser.add_argument("--cached-features", action="store_true",
                        help="the training step on a frozen encoder's cached feature maps (train --vision-cache; "
                             "needs --set vision_frozen=true); the chunk still renders from images")
    parser.add_argument("--mkl-dispatch", choices=mkl_dispatch.CHOICES, default="auto",
                        help="how MKL chooses its kernels in this process, as fvla_drake.train --mkl-dispatch (the "
                             "chunk's figure too: evaluation runs MKL's own choice, so time it with library)")
    parser.add_argument("--baseline-mkl-dispatch", choices=(mkl_dispatch.VENDOR_GENERIC, mkl_dispatch.CPU_FEATURES),
                        default=mkl_dispatch.VENDOR_GENERIC,
                        help="the v1 code's MKL kernels on a non-Intel CPU: vendor-generic (MKL's own choice, the v1 "
                             "code as it is) or cpu-features (the shim preloaded: the code's own share of a speed-up)")
    parser.add_argument("--baseline-code", type=Path, default=None, metavar="DIR",
                        help="checkout of the v1 commit to time against (default: a worktree beside the repo)")
    parser.add_argument("--no-baseline", action="store_true", help="do not time the v1 code")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds of this code and the baseline")
    parser.add_argument("--data", type=Path, default=None, help="a dataset of this code: also time the real training loop")
    parser.add_argument("--baseline-data", type=Path, default=None, help="a v1 dataset for the v1 code's training loop")
    parser.add_argument("--real-steps", type=int, default=40, help="steps of each real training-loop run")
    args = parser.parse_args()
    if args.baseline_code is not None and args.no_baseline:
        parser.error("--baseline-code and --no-baseline exclude each other")
    if args.rounds < 1 or args.real_steps < 2:
        parser.error("--rounds must be >= 1 and --real-steps >= 2")
    if args.data is not None and not (args.data / "meta" / "info.json").is_file():
        parser.error(f"--data {args.data}: no meta/info.json there (a dataset of fvla_drake.data.generate)")
    overrides = dict(args.overrides)
    try:
        frozen = make_config(args.variant, **overrides).vision_frozen
    except (TypeError, ValueError) as e:
        parser.error(f"--set: {e}")
    if args.cached_features and not frozen:
        parser.error("--cached-features needs a frozen encoder: add --set vision_frozen=true")
    baseline = None if args.no_baseline else ensure_baseline(args.baseline_code, "benchmarks/policy_speed.py")

    ours, theirs = [], []
    for _ in range(args.rounds):
        ours.append(measure(args, overrides))
        if baseline is not None:
            theirs.append(baseline_synthetic(baseline, args))
    result = min(ours, key=lambda r: r["train_step_s"])
    result["chunk_latency_ms"] = min(r["chunk_latency_ms"] for r in ours)
    result["rounds"] = args.rounds
    if baseline is not None:
        result["baseline_code"] = str(baseline)
        result["baseline_mkl_dispatch"] = (args.baseline_mkl_dispatch if mkl_dispatch.applies_here()
                                           else mkl_dispatch.status())
        result["baseline_train_step_s"] = min(r["train_step_s"] for r in theirs)
        result["baseline_chunk_latency_ms"] = min(r["chunk_latency_ms"] for r in theirs)
        result["train_step_speedup_vs_v1"] = round(result["baseline_train_step_s"] / result["train_step_s"], 3)
        result["chunk_speedup_vs_v1"] = round(result["baseline_chunk_latency_ms"] / result["chunk_latency_ms"], 3)
    if args.data is not None:
        extra = (("--vision-cache",) if args.cached_features else ()) + ("--precision", args.precision,
                                                                          "--mkl-dispatch", args.mkl_dispatch)
        real = [real_training(REPO, args.data, args.real_steps, overrides, extra) for _ in range(args.rounds)]
        result["real_train_step_s"] = min(r["step_s"] for r in real)
        result["real_runs"] = real
        if baseline is not None:
            tmp = None
            bdata = args.baseline_data
            if bdata is None:
                tmp = Path(tempfile.mkdtemp(prefix="fvla_v1_data_"))
                bdata = record_v1_dataset(baseline, tmp / "ds")
            try:
                benv = baseline_env(baseline, args.baseline_mkl_dispatch)
                breal = [real_training(baseline, bdata, args.real_steps, {}, env=benv) for _ in range(args.rounds)]
            finally:
                if tmp is not None:
                    shutil.rmtree(tmp, ignore_errors=True)
            result["baseline_real_train_step_s"] = min(r["step_s"] for r in breal)
            result["baseline_real_runs"] = breal
            result["real_train_step_speedup_vs_v1"] = round(result["baseline_real_train_step_s"] / result["real_train_step_s"], 3)
    result["torch"] = torch.__version__
    result["cpu"] = cpu_name()

    print(f"{result['variant']} {overrides or ''}: {result['params'] / 1e6:.2f} M parameters, {result['vision_tokens']} vision tokens")
    print(f"chunk inference (batch 1, {result['flow_steps']} steps): {result['chunk_latency_ms']:.1f} ms (best round)")
    print(f"training step (batch {TRAIN_BATCH}): {result['train_step_s'] * 1e3:.0f} ms; "
          f"{result['train_step_gflop']} GFLOP, {result['train_step_gflops_per_s']} GFLOP/s = "
          f"{100 * result['fraction_of_matmul_peak']:.0f} % of this machine's fp32 matmul "
          f"({result['matmul_fp32_gflops_per_s']} GFLOP/s, {THREADS} threads)")
    if baseline is not None:
        print(f"v1 code ({baseline}): chunk {result['baseline_chunk_latency_ms']:.1f} ms, step "
              f"{result['baseline_train_step_s'] * 1e3:.0f} ms -> speed-up {result['chunk_speedup_vs_v1']}x chunk, "
              f"{result['train_step_speedup_vs_v1']}x training step")
    if "real_train_step_s" in result:
        how = "loader, cached maps, no augmentation" if args.cached_features else "loader + augmentation"
        line = f"real training loop ({args.real_steps} steps, {how}): {result['real_train_step_s'] * 1e3:.0f} ms a step"
        if "baseline_real_train_step_s" in result:
            line += (f"; v1 code {result['baseline_real_train_step_s'] * 1e3:.0f} ms -> "
                     f"{result['real_train_step_speedup_vs_v1']}x")
        print(line)
    print(f"CPU: {result['cpu']}; MKL's kernels: {result['levers']['mkl_dispatch']} (this code), "
          f"{result.get('baseline_mkl_dispatch', '-')} (v1 code)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
