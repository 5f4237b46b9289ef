"""The training step in float32 against bf16 autocast, interleaved in one process (issue 21).

    python benchmarks/precision_speed.py [--blocks 10] [--steps-per-block 4] [--set KEY=JSON ...]

One ForceVLA2 policy (default: the configuration `results/v2_main` trains: the `v2_kp8` front end's
shape, 8 keypoints a view, frozen, on cached maps) and one synthetic batch of 32; the step
(forward under `fvla_drake.train.precision_context`, backward, clipping, AdamW) alternates between
the two precisions in blocks (ABBA order), so both see the same machine: on a shared machine
separate runs scatter by more than the difference. Prints both medians, then one JSON object on
the last line with the CPU (family, model, vector units) and whether it computes bf16 natively.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import torch

from fvla_drake.policy.configuration import make_config, parse_override
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy.processor import IMAGE_FEATURES_KEY, IMAGE_KEY_PREFIX
from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch
from fvla_drake.train import native_bf16_cpu, precision_context

from common import cpu_name

THREADS = 2
BATCH = 32
V2_FRONT_END = {"vision_readout": "keypoints", "vision_keypoints": 8, "vision_frozen": True}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blocks", type=int, default=10, help="blocks per precision (alternating)")
    ap.add_argument("--steps-per-block", type=int, default=4)
    ap.add_argument("--set", dest="overrides", action="append", type=parse_override, default=[], metavar="KEY=VALUE",
                    help="a PolicyConfig field (JSON value) over the v2 front end's settings, repeatable")
    args = ap.parse_args()
    if args.blocks < 1 or args.steps_per_block < 1:
        ap.error("--blocks and --steps-per-block must be >= 1")
    torch.set_num_threads(THREADS)
    torch.manual_seed(0)
    warnings.simplefilter("ignore")          # a stats-less policy's fallback-normalisation warnings
    cfg = make_config("forcevla2", **{**V2_FRONT_END, **dict(args.overrides)})
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS)).train()
    opt = policy.make_optimizer()
    batch = synthetic_batch(cfg, BATCH, torch.Generator().manual_seed(0))
    if cfg.vision_frozen and cfg.vision_readout == "keypoints":      # what `train --vision-cache` feeds
        with torch.no_grad():
            images = policy.processor._images(batch)
            maps = policy.model.vision.features(images.flatten(0, 1))
        batch = {k: v for k, v in batch.items() if not k.startswith(IMAGE_KEY_PREFIX)}
        batch[IMAGE_FEATURES_KEY] = maps.reshape(BATCH, images.shape[1], *maps.shape[1:]).to(torch.float16)
    cpu = torch.device("cpu")

    def step(precision: str) -> float:
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with precision_context(precision, cpu):
            loss, _ = policy(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        opt.step()
        return time.perf_counter() - t0

    times: dict[str, list[float]] = {"float32": [], "bfloat16": []}
    for p in times:                                   # warm-up (page faults, first-call dispatch)
        for _ in range(3):
            step(p)
    for block in range(2 * args.blocks):
        p = ("float32", "bfloat16", "bfloat16", "float32")[block % 4]
        times[p] += [step(p) for _ in range(args.steps_per_block)]
    med = {p: statistics.median(v) for p, v in times.items()}
    result = {"benchmark": "precision_speed", "cpu": cpu_name(), "native_bf16": native_bf16_cpu(),
              "threads": THREADS, "batch": BATCH, "overrides": {**V2_FRONT_END, **dict(args.overrides)},
              "steps_each": len(times["float32"]),
              "float32_step_s": round(med["float32"], 4), "bfloat16_step_s": round(med["bfloat16"], 4),
              "float32_min_s": round(min(times["float32"]), 4), "bfloat16_min_s": round(min(times["bfloat16"]), 4),
              "bf16_speedup": round(med["float32"] / med["bfloat16"], 3)}
    print(f"training step, batch {BATCH}, {THREADS} threads, {result['steps_each']} steps each, interleaved: "
          f"float32 {1e3 * med['float32']:.0f} ms, bf16 autocast {1e3 * med['bfloat16']:.0f} ms "
          f"({result['bf16_speedup']}x); CPU {result['cpu']}, native bf16: {result['native_bf16']}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
