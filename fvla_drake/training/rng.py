"""The seed tree of a training run and the process's global RNG states.

Every random draw of a step is a function of (seed, stream, ...) through `derive_seed`, never of
the process's history, so a resumed run draws what an uninterrupted one would.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

STREAM_DATA = 1
"""The epoch permutations of the samples (`BatchPlan`)."""
STREAM_NOISE = 2
"""The flow-matching noise and time of a step (`flow_sample`)."""
STREAM_TORCH = 3
"""The global torch generator at the start of a step (dropout and anything else drawing from it)."""


def derive_seed(*words: int) -> int:
    """A 63-bit seed from a tuple of non-negative integers (numpy's SeedSequence hash)."""
    state = np.random.SeedSequence([int(w) for w in words]).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


def rng_state() -> dict[str, Any]:
    """The global RNG states (python, numpy, torch, CUDA), in torch.load(weights_only)-safe types."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": [kind, torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the states `rng_state` returned."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))
