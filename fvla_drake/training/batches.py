"""The deterministic order of the training samples, their loader, and the flow-matching noise.

Which samples a global step trains on, and which noise it draws, are functions of (seed, step)
alone (`fvla_drake.training.rng`), so a resumed run, or one with another number of processes,
sees the same samples and noise at every step.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator, Mapping
from typing import Any

import torch
from torch import Tensor

from fvla_drake.training.errors import TrainingError
from fvla_drake.training.rng import STREAM_DATA, STREAM_NOISE, derive_seed


class BatchPlan:
    """The deterministic order of the training samples.

    Epoch e is a permutation of every frame index, drawn from (seed, e); its first
    ``steps_per_epoch * batch_size`` entries form the global batches of that epoch (the rest,
    fewer than one batch, is dropped, as DataLoader's drop_last). Global step s uses batch
    ``s % steps_per_epoch`` of epoch ``s // steps_per_epoch``; rank r of W takes the contiguous
    slice ``[r * B / W, (r + 1) * B / W)`` of it (a DistributedSampler-like split whose union
    is exactly the 1-process batch).
    """

    def __init__(self, num_samples: int, batch_size: int, seed: int, rank: int = 0, world_size: int = 1):
        if batch_size % world_size:
            raise TrainingError(f"--batch-size {batch_size} is not divisible by the {world_size} processes")
        if num_samples < batch_size:
            raise TrainingError(f"the dataset has {num_samples} frames, fewer than one batch of {batch_size}")
        self.num_samples = num_samples
        self.batch_size = batch_size
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.per_rank = batch_size // world_size
        self.steps_per_epoch = num_samples // batch_size

    def position(self, step: int) -> tuple[int, int]:
        """(epoch, batch within the epoch) of global step `step` (0-based)."""
        return divmod(step, self.steps_per_epoch)

    def epoch_batches(self, epoch: int) -> list[list[int]]:
        """This rank's index lists of every batch of `epoch`."""
        g = torch.Generator().manual_seed(derive_seed(self.seed, STREAM_DATA, epoch))
        perm = torch.randperm(self.num_samples, generator=g)[: self.steps_per_epoch * self.batch_size]
        batches = perm.view(self.steps_per_epoch, self.batch_size)
        lo = self.rank * self.per_rank
        return batches[:, lo : lo + self.per_rank].tolist()


def iterate_batches(ds: Any, plan: BatchPlan, start_step: int, num_workers: int,
                    pin_memory: bool) -> Iterator[dict[str, Any]]:
    """This rank's batches of dataset `ds` from global step `start_step` on, epoch after epoch.

    A new DataLoader per epoch, after ``ds.set_epoch(epoch)``, so that the workers (forked
    copies of the dataset) draw that epoch's augmentations.
    """
    epoch, pos = plan.position(start_step)
    while True:
        ds.set_epoch(epoch)
        batches = plan.epoch_batches(epoch)[pos:]
        loader = torch.utils.data.DataLoader(
            ds, batch_sampler=batches, num_workers=num_workers, pin_memory=pin_memory,
            persistent_workers=False, prefetch_factor=2 if num_workers > 0 else None,
            worker_init_fn=_leave_interrupts_to_the_parent if num_workers > 0 else None,
        )
        yield from loader
        epoch, pos = epoch + 1, 0


def _leave_interrupts_to_the_parent(worker_id: int) -> None:
    """A DataLoader worker ignores Ctrl-C: the training process checkpoints and stops them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """The batch's tensors on `device` (anything else as is)."""
    non_blocking = device.type == "cuda"
    return {k: (v.to(device, non_blocking=non_blocking) if isinstance(v, Tensor) else v) for k, v in batch.items()}


def flow_sample(policy: Any, plan: BatchPlan, step: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """The flow-matching noise [B/W, H, A] and time [B/W] of this rank at global `step`.

    Drawn for the whole global batch from (seed, step) and sliced like the data, so that the
    samples of a step see the same noise whatever the number of processes.
    """
    cfg = policy.config
    g = torch.Generator().manual_seed(derive_seed(plan.seed, STREAM_NOISE, step))
    noise = torch.randn(plan.batch_size, cfg.chunk_size, cfg.model_action_dim, generator=g)
    t = policy.sample_time(plan.batch_size, generator=g).cpu()
    lo = plan.rank * plan.per_rank
    sl = slice(lo, lo + plan.per_rank)
    return noise[sl].to(device), t[sl].to(device)
