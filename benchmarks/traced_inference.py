"""One action chunk eager against traced (issue 21's chunk): `ForceVLA2Policy.traced_inference`.

At batch 1 a flow step is ~60 small operator calls (30 action tokens of width 128), so Python's
dispatch sets the chunk's time, not arithmetic. `ForceVLA2Policy` therefore traces, on the CPU, its
VLM (`PrefixVLM`) and its 10 Euler steps (`FlowLoop`) once per input signature and replays the
traces afterwards, where they reproduce the eager bytes exactly. This benchmark runs the same chunk
(batch 1, H = 30, the config's flow steps, one observation of the data contract) in three modes,
interleaved for `--rounds` rounds in one process (the machine's speed drifts): ``eager``
(`traced_inference` off), ``flow`` (only the flow steps traced: the VLM and the rest of the
conditioning eager) and ``traced`` (the default); it checks that all three give the same bytes
(action, transition, routing) and prints each mode's best round's median; the JSON object on the
last line names the CPU.

Usage:
    python benchmarks/traced_inference.py [CHECKPOINT] [--threads 1] [--rounds 6] [--repeats 15]
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import torch

from fvla_drake.policy.modeling import load_pretrained
from fvla_drake.policy.testing import synthetic_batch

from common import cpu_name, interleaved_rounds


def _flatten(out: dict) -> list[torch.Tensor]:
    tensors = [out["action"], out["transition"]]
    for group in ("gates", "group_gates"):
        tensors += [out[group][k] for k in sorted(out[group])]
    return tensors


def _equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal elementwise, NaN equal to NaN (the routing of variants without the MoE is NaN)."""
    return a.shape == b.shape and a.dtype == b.dtype and bool(((a == b) | (a.isnan() & b.isnan())).all())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", nargs="?", default="fvla_drake/checkpoints/forcevla2")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")
    policy = load_pretrained(args.checkpoint)
    policy.eval()
    obs = synthetic_batch(policy.config, 1, torch.Generator().manual_seed(0))
    traced_condition = policy._condition

    def eager_condition(inputs):
        return policy.model.encode(inputs, train=False)

    def chunk(mode: str) -> dict:
        policy.traced_inference = mode != "eager"
        policy._condition = eager_condition if mode == "flow" else traced_condition
        return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))

    modes = ("eager", "flow", "traced")
    t0 = time.perf_counter()
    first = {m: chunk(m) for m in modes}            # the traced modes trace here (and check)
    trace_s = time.perf_counter() - t0
    again = {m: chunk(m) for m in modes}            # ... and run their traces from here on
    ref = _flatten(first["eager"])
    same = all(all(_equal(a, b) for a, b in zip(ref, _flatten(out)))
               for out in (*first.values(), *again.values()))
    graphs = policy.__dict__.get("_graphs", {})
    used = sorted(str(k[0]) for k, g in graphs.items() if g is not None)
    rounds = interleaved_rounds(chunk, modes, args.rounds, args.repeats)
    best = {m: min(v) for m, v in rounds.items()}
    for m, v in rounds.items():
        print(f"{m:>7}: rounds {', '.join(f'{x:.1f}' for x in v)} ms; best {best[m]:.2f} ms")
    print(f"traces in use: {used}; first calls (eager, tracing, checks) {trace_s:.2f} s")
    print(f"same bytes: {same}; traced {best['eager'] / best['traced']:.3f}x eager "
          f"(the flow alone {best['eager'] / best['flow']:.3f}x)")
    print(json.dumps({"cpu": cpu_name(), "threads": args.threads, "checkpoint": args.checkpoint,
                      "chunk_ms_eager": round(best["eager"], 3), "chunk_ms_flow_traced": round(best["flow"], 3),
                      "chunk_ms_traced": round(best["traced"], 3),
                      "speedup": round(best["eager"] / best["traced"], 3),
                      "speedup_flow_only": round(best["eager"] / best["flow"], 3),
                      "traces": used, "first_calls_s": round(trace_s, 3), "same_bytes": same}))
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
