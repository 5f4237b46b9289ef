"""The learning-rate schedule: linear warm-up, then a cosine decay to a floor."""

from __future__ import annotations

import math

import torch


class WarmupCosine:
    """LR multiplier of step s (0-based; the update number s + 1 uses it), optax/openpi style.

    Warm-up: (s + 1) / (warmup + 1) for s < warmup, so the first update is not at lr = 0;
    then a cosine from 1 at s = warmup to ``final_ratio`` at s = decay_steps, constant after.
    A callable object (not a closure) so that LambdaLR's state_dict stores its settings.
    """

    def __init__(self, warmup: int, decay_steps: int, final_ratio: float):
        self.warmup = int(warmup)
        self.decay_steps = int(decay_steps)
        self.final_ratio = float(final_ratio)

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return (step + 1) / (self.warmup + 1)
        span = max(self.decay_steps - self.warmup, 1)
        progress = min(max((step - self.warmup) / span, 0.0), 1.0)
        return self.final_ratio + (1.0 - self.final_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def warmup_cosine_scheduler(optimizer: torch.optim.Optimizer, warmup: int, decay_steps: int,
                            final_ratio: float) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up + cosine decay of every parameter group's learning rate."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(warmup, decay_steps, final_ratio))
