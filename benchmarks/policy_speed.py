"""Speed of the policy on the CPU: parameters, chunk-inference latency, training-step time.

Measures, with torch.set_num_threads(THREADS):

- the median latency of one ``predict_action_chunk`` (batch 1, 3 views at the config's
  resolution, H = 30, ``num_inference_steps`` Euler steps, conditioning computed once);
- the median time of one training step at batch 32 (forward, backward, gradient clipping,
  AdamW step) on random data of the data contract.

Targets (issue 4): <= 30 ms per chunk, <= 0.4 s per training step. Prints a human-readable
summary, then one JSON object on the last line.

Usage:
    python benchmarks/policy_speed.py [--variant forcevla2] [--repeats 20] [--train-repeats 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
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
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default=DEFAULT_VARIANT)
    parser.add_argument("--repeats", type=int, default=30, help="timed chunk inferences")
    parser.add_argument("--train-repeats", type=int, default=10, help="timed training steps")
    parser.add_argument("--warmup", type=int, default=4, help="untimed runs first (page faults)")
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
    step_times = []
    for i in range(args.warmup + args.train_repeats):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss, _ = policy(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        opt.step()
        if i >= args.warmup:
            step_times.append(time.perf_counter() - t0)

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
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
    }
    print(f"{cfg.variant}: {result['params'] / 1e6:.2f} M parameters")
    print(f"chunk inference (batch 1, {cfg.num_inference_steps} steps): {chunk_ms:.1f} ms median (target <= 30)")
    print(f"training step (batch {TRAIN_BATCH}): {step_s * 1e3:.0f} ms median (target <= 400)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
