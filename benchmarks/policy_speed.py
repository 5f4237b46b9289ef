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
the model), `--sdpa math|flash` (the attention kernel), `--channels-last` (the images' memory
layout for the convolutions). Prints a human-readable summary, then one JSON object on the
last line naming the CPU (lscpu's model name).

Usage:
    python benchmarks/policy_speed.py [--variant forcevla2] [--repeats 20] [--train-repeats 5]
        [--compile] [--sdpa default|math|flash] [--channels-last]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import statistics
import subprocess
import time
import warnings

import torch

from fvla_drake.policy.configuration import DEFAULT_VARIANT, make_config
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch

THREADS = 2
"""CPU threads (the project's machines have 2 cores)."""
TRAIN_BATCH = 32
"""Training batch size (paper appendix C and openpi: 32)."""
TARGET_CHUNK_S = 0.030
TARGET_TRAIN_STEP_S = 0.4

def cpu_name() -> str:
    """lscpu's model name (platform.processor() says only x86_64 on Linux)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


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


def sdpa_context(kind: str):
    """A context that holds scaled_dot_product_attention to one CPU kernel ("default": torch's choice)."""
    if kind == "default":
        return contextlib.nullcontext()
    from torch.nn.attention import SDPBackend, sdpa_kernel
    return sdpa_kernel({"math": SDPBackend.MATH, "flash": SDPBackend.FLASH_ATTENTION}[kind])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default=DEFAULT_VARIANT)
    parser.add_argument("--repeats", type=int, default=30, help="timed chunk inferences")
    parser.add_argument("--train-repeats", type=int, default=10, help="timed training steps")
    parser.add_argument("--warmup", type=int, default=4, help="untimed runs first (page faults)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the model (the compile is untimed)")
    parser.add_argument("--sdpa", choices=("default", "math", "flash"), default="default",
                        help="the attention kernel (default: torch's choice)")
    parser.add_argument("--channels-last", action="store_true", help="images in channels-last memory layout")
    args = parser.parse_args()

    torch.set_num_threads(THREADS)
    torch.manual_seed(0)
    warnings.simplefilter("ignore")  # the fallback-normalisation warnings of a stats-less policy
    cfg = make_config(args.variant)
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS))
    gen = torch.Generator().manual_seed(0)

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
    if args.channels_last:
        policy = policy.to(memory_format=torch.channels_last)
        batch = {k: (v.contiguous(memory_format=torch.channels_last) if torch.is_tensor(v) and v.dim() == 4 else v)
                 for k, v in batch.items()}
    model = torch.compile(policy) if args.compile else policy

    def train_step():
        opt.zero_grad(set_to_none=True)
        loss, _ = model(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        opt.step()

    from torch.utils.flop_counter import FlopCounterMode
    with sdpa_context(args.sdpa):
        counter = FlopCounterMode(display=False)
        with counter:
            train_step()                                  # (also the compile, when asked: untimed)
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
    result = {
        "variant": cfg.variant,
        "params": policy.num_parameters(),
        "threads": THREADS,
        "image_size": cfg.image_size,
        "views": len(cfg.camera_names),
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
        "levers": {"compile": args.compile, "sdpa": args.sdpa, "channels_last": args.channels_last},
        "torch": torch.__version__,
        "cpu": cpu_name(),
    }
    print(f"{cfg.variant}: {result['params'] / 1e6:.2f} M parameters")
    print(f"chunk inference (batch 1, {cfg.num_inference_steps} steps): {chunk_ms:.1f} ms median (target <= 30)")
    print(f"training step (batch {TRAIN_BATCH}): {step_s * 1e3:.0f} ms median (target <= 400); "
          f"{result['train_step_gflop']} GFLOP, {result['train_step_gflops_per_s']} GFLOP/s = "
          f"{100 * result['fraction_of_matmul_peak']:.0f} % of this machine's fp32 matmul "
          f"({result['matmul_fp32_gflops_per_s']} GFLOP/s, {THREADS} threads)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
