"""One action chunk under `torch.no_grad()` against `torch.inference_mode()` (issue 21's chunk).

`ForceVLA2Policy.predict_action_chunk` and `predict_transition` run under `torch.inference_mode()`,
which skips autograd's version counters and view tracking that `no_grad` still keeps. This
benchmark runs the same chunk (batch 1, H = 30, the config's flow steps, one observation of the
data contract) under each mode, interleaved for `--rounds` rounds in one process (the machine's
speed drifts), checks that both give the same bytes, and prints each mode's best round's median
and their ratio; the JSON object on the last line names the CPU.

Usage:
    python benchmarks/chunk_grad_mode.py [CHECKPOINT] [--threads 1] [--rounds 6] [--repeats 15]
"""

from __future__ import annotations

import argparse
import json
import warnings

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import torch

from fvla_drake.policy.modeling import ForceVLA2Policy, load_pretrained
from fvla_drake.policy.testing import synthetic_batch

from common import cpu_name, interleaved_rounds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", nargs="?", default="fvla_drake/checkpoints/forcevla2")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    policy = load_pretrained(args.checkpoint)
    policy.eval()
    policy.traced_inference = False      # the eager network under each mode (traces: traced_inference.py)
    inner = ForceVLA2Policy.predict_action_chunk.__wrapped__       # the method without its decorator
    obs = synthetic_batch(policy.config, 1, torch.Generator().manual_seed(0))

    def chunk(mode):
        with mode():
            return inner(policy, obs, generator=torch.Generator().manual_seed(1))

    a, b = chunk(torch.no_grad), chunk(torch.inference_mode)
    same = all(torch.equal(a[k], b[k]) for k in ("action", "transition"))
    modes = {"no_grad": torch.no_grad, "inference_mode": torch.inference_mode}
    rounds = interleaved_rounds(lambda name: chunk(modes[name]), modes, args.rounds, args.repeats)
    best = {k: min(v) for k, v in rounds.items()}
    ratio = best["no_grad"] / best["inference_mode"]
    for k, v in rounds.items():
        print(f"{k:>15}: rounds {', '.join(f'{x:.1f}' for x in v)} ms; best {best[k]:.2f} ms")
    print(f"same bytes: {same}; inference_mode is {ratio:.3f}x no_grad")
    print(json.dumps({"cpu": cpu_name(), "threads": args.threads, "checkpoint": args.checkpoint,
                      "chunk_ms_no_grad": round(best["no_grad"], 3),
                      "chunk_ms_inference_mode": round(best["inference_mode"], 3),
                      "speedup": round(ratio, 3), "same_bytes": same}))


if __name__ == "__main__":
    main()
