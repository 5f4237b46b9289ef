"""Exponential moving average of a module's parameters (the weights a run exports)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from fvla_drake.training.errors import TrainingError


class EMA:
    """Exponential moving average of a module's parameters: ema <- d * ema + (1 - d) * theta.

    Started from the initial weights and updated after every optimiser step (openpi's
    ``ema_decay`` convention; with d = 0.99 it averages over the last ~100 steps). Buffers are
    not averaged: `copy_to` copies them from the trained module.
    """

    def __init__(self, module: nn.Module, decay: float):
        if not 0.0 <= decay < 1.0:
            raise TrainingError(f"ema_decay must be in [0, 1), got {decay}")
        self.decay = float(decay)
        self.num_updates = 0
        self.shadow = {n: p.detach().clone() for n, p in module.named_parameters()}

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        weight = 1.0 - self.decay
        for name, p in module.named_parameters():
            self.shadow[name].lerp_(p.detach(), weight)
        self.num_updates += 1

    @torch.no_grad()
    def copy_to(self, source: nn.Module, target: nn.Module) -> None:
        """Load the averaged parameters (and `source`'s buffers) into `target`."""
        for name, p in target.named_parameters():
            p.copy_(self.shadow[name])
        for (_, b_src), (_, b_dst) in zip(source.named_buffers(), target.named_buffers()):
            b_dst.copy_(b_src)

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "num_updates": self.num_updates,
                "shadow": {n: t.detach().cpu() for n, t in self.shadow.items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        missing = sorted(set(self.shadow) - set(state["shadow"]))
        extra = sorted(set(state["shadow"]) - set(self.shadow))
        if missing or extra:
            raise TrainingError(f"EMA state does not match the model: missing {missing[:3]}, unexpected {extra[:3]}")
        self.decay = float(state["decay"])
        self.num_updates = int(state["num_updates"])
        for name, t in state["shadow"].items():
            self.shadow[name].copy_(t)
