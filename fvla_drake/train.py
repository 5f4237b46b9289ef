"""Training command: ``python -m fvla_drake.train --config VARIANT --data DIR --out DIR``.

Trains one variant of the policy (docs/policy.md) on a LeRobot v3 dataset (docs/dataset.md)
with the settings of the paper's training table (appendix C: AdamW, cosine decay, EMA 0.99,
seed 42, batch 32, 30 000 steps) and openpi's optimiser details (anchors.md: betas 0.9 / 0.95,
gradient-norm clipping at 1.0, linear warm-up). See the "Training" section of docs/policy.md.

What a run writes (only rank 0 writes anything)::

    OUT/config.json                       the run: arguments, policy config, dataset, versions
    OUT/loss.csv                          step, loss, every info value, lr, grad_norm, timings
    OUT/loss.png                          the loss curves (written at the end of the command)
    OUT/checkpoints/step_XXXXXX/          a policy directory (save_pretrained, EMA weights)
                    step_XXXXXX/training_state.pt   raw weights, optimiser, scheduler, EMA,
                                                    RNG states, data position
    OUT/checkpoints/last -> step_XXXXXX   relative symlink to the newest checkpoint
    OUT/final/                            the EMA weights at the last step (save_pretrained)

Checkpoints are written into a temporary sibling directory and published with ``os.replace``,
and ``last`` is swapped atomically, so a crash never leaves a half-written checkpoint behind
``last``. ``--resume`` continues from ``last`` and reproduces an uninterrupted run bit for bit
on the CPU (the data order, the augmentations and the flow-matching noise are functions of the
seed and the step, never of the process history). The exported weights (``step_XXXXXX/`` and
``final/``) are the exponential moving average of the trained weights (the paper's EMA decay
0.99, appendix C; openpi likewise exports its EMA parameters).

Under ``torchrun`` (WORLD_SIZE > 1) the command runs data-parallel with
DistributedDataParallel: gloo on the CPU, NCCL on CUDA. ``--batch-size`` is the *global* batch:
each of the W ranks takes its own contiguous 1/W of every global batch, so the samples of a
step, and with them the schedule, do not depend on W.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import hashlib
import json
import logging
import math
import os
import platform
import random
import shutil
import sys
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from fvla_drake.data.augment import ImageAugmentation
from fvla_drake.data.lerobot_v3 import DatasetError
from fvla_drake.data.reader import LeRobotV3Dataset
from fvla_drake.policy.checkpoint import CheckpointError, read_config
from fvla_drake.policy.configuration import PolicyConfig, make_config, tiny_config, VARIANTS
from fvla_drake.policy.modeling import ForceVLA2Policy, build_policy, load_pretrained
from fvla_drake.policy.normalize import (
    ACP_TARGET_KEY,
    ACTION_KEY,
    ACTION_PAD_KEY,
    FORCE_KEY,
    STATE_KEY,
    Stats,
    compute_stats,
    validate_stats,
)

logger = logging.getLogger("fvla_drake.train")

CHECKPOINTS_DIR = "checkpoints"
LAST_LINK = "last"
FINAL_DIR = "final"
TRAINING_STATE_FILE = "training_state.pt"
RUN_CONFIG_FILE = "config.json"
LOSS_CSV = "loss.csv"
LOSS_PNG = "loss.png"
TRAINING_STATE_VERSION = 1
"""Version of training_state.pt; bump when its layout changes."""

# Streams of the seed tree: every random draw of a step is a function of (seed, stream, ...).
_STREAM_DATA = 1
_STREAM_NOISE = 2
_STREAM_TORCH = 3

ACP_STATS_MAX_CHUNKS = 20_000
"""ACP's label statistics (``acp_target``) are taken over at most this many evenly strided
chunk start frames (they need the chunks themselves, not the reader's exact moments)."""

TRAJECTORY_FIELDS: tuple[str, ...] = ("batch_size", "seed", "decay_steps", "final_lr_ratio", "augment")
"""Run settings besides the policy config that a resumed run must share with its checkpoint."""


class TrainingError(RuntimeError):
    """A problem with the command's inputs (arguments, dataset, output folder, checkpoint)."""


# ----------------------------------------------------------------------------- settings
@dataclass
class TrainConfig:
    """Settings of one training run (the command-line arguments).

    The optimiser settings that belong to the model (peak learning rate, betas, weight decay,
    clipping norm, warm-up, EMA decay) live in `PolicyConfig` and so in every checkpoint's
    config.json; ``lr`` and ``warmup`` here override them when given.
    """

    variant: str
    data: Path
    out: Path
    steps: int = 30_000
    """Total optimiser steps (the paper: 30 000)."""
    batch_size: int = 32
    """Global batch size, split evenly across the ranks (the paper: 32)."""
    lr: float | None = None
    """Peak learning rate; None = the policy config's ``optimizer_lr`` (3e-4)."""
    warmup: int | None = None
    """Linear warm-up steps; None = the config's ``scheduler_warmup_steps`` (500)."""
    decay_steps: int | None = None
    """Length of the cosine schedule (warm-up included); None = ``steps``. Fix it to extend a
    finished run with --resume --steps MORE without changing the learning rates it used."""
    final_lr_ratio: float = 0.1
    """The cosine decays from the peak to peak * ratio (openpi: 2.5e-5 -> 2.5e-6)."""
    seed: int = 42
    """The paper's seed: model initialisation, data order, augmentations, flow noise."""
    save_every: int = 1000
    log_every: int = 50
    keep_last: int = 0
    """Keep only the newest N step checkpoints (0 = keep all)."""
    num_workers: int = 1
    """DataLoader worker processes per rank (0 = load in the training process)."""
    device: str = "auto"
    threads: int | None = None
    """torch intra-op threads of the training process (None = torch's default)."""
    resume: bool = False
    stop_after: int | None = None
    """End this invocation after this global step (checkpoint written; continue with
    --resume): a run split into time slices equals one uninterrupted run."""
    tiny: bool = False
    """Use `tiny_config(variant)` (smoke tests: 32 px views, width 32)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """PolicyConfig fields to override (``--set key=value``)."""
    augment: bool = True
    frame_cache: str = "memmap"
    cache_dir: Path | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        self.data = Path(self.data)
        self.out = Path(self.out)
        if self.cache_dir is not None:
            self.cache_dir = Path(self.cache_dir)
        if self.variant not in VARIANTS:
            raise TrainingError(f"unknown --config {self.variant!r}; known: {', '.join(sorted(VARIANTS))}")
        checks = [
            (self.steps >= 1, "--steps must be >= 1"),
            (self.batch_size >= 1, "--batch-size must be >= 1"),
            (self.save_every >= 1, "--save-every must be >= 1"),
            (self.log_every >= 1, "--log-every must be >= 1"),
            (self.num_workers >= 0, "--num-workers must be >= 0"),
            (self.keep_last >= 0, "--keep-last must be >= 0"),
            (self.lr is None or self.lr > 0, "--lr must be > 0"),
            (self.warmup is None or self.warmup >= 0, "--warmup must be >= 0"),
            (self.decay_steps is None or self.decay_steps >= 1, "--decay-steps must be >= 1"),
            (0.0 <= self.final_lr_ratio <= 1.0, "--final-lr-ratio must be in [0, 1]"),
            (self.stop_after is None or 1 <= self.stop_after, "--stop-after must be >= 1"),
            (self.threads is None or self.threads >= 1, "--threads must be >= 1"),
            (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:"),
             "--device must be auto, cpu, cuda or cuda:N"),
            (self.frame_cache in ("memmap", "lru"), "--frame-cache must be memmap or lru"),
        ]
        for ok, message in checks:
            if not ok:
                raise TrainingError(message)

    @property
    def schedule_steps(self) -> int:
        return self.decay_steps if self.decay_steps is not None else self.steps

    def policy_config(self) -> PolicyConfig:
        """The requested PolicyConfig (vocab_size still 0: the tokenizer sets it)."""
        overrides = dict(self.overrides)
        if self.lr is not None:
            overrides["optimizer_lr"] = self.lr
        if self.warmup is not None:
            overrides["scheduler_warmup_steps"] = self.warmup
        make = tiny_config if self.tiny else make_config
        try:
            return make(self.variant, **overrides)
        except (TypeError, ValueError) as exc:
            raise TrainingError(f"--config {self.variant} with {overrides}: {exc}") from None

    def trajectory(self) -> dict[str, Any]:
        """The run settings (besides the policy config) that decide the trained weights."""
        out = {name: getattr(self, name) for name in TRAJECTORY_FIELDS if name != "decay_steps"}
        out["decay_steps"] = self.schedule_steps
        return out

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


# ----------------------------------------------------------------------------- distributed
@dataclass(frozen=True)
class DistInfo:
    """This process's place in the job (world_size 1 when not launched by torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device_arg: str) -> tuple[DistInfo, torch.device]:
    """Read torchrun's environment, pick the device and, for WORLD_SIZE > 1, initialise the
    process group (NCCL on CUDA, gloo on the CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    info = DistInfo(rank, world, local)
    if device_arg == "auto":
        device_arg = "cuda" if torch.cuda.is_available() else "cpu"
    if device_arg.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainingError("--device cuda: torch sees no CUDA device (use --device cpu or auto)")
        device = torch.device(f"cuda:{local}") if device_arg == "cuda" else torch.device(device_arg)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if info.enabled and not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        kwargs: dict[str, Any] = {"backend": backend}
        if device.type == "cuda":
            kwargs["device_id"] = device
        dist.init_process_group(**kwargs)
    return info, device


def _barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


# ----------------------------------------------------------------------------- seeds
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
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


# ----------------------------------------------------------------------------- schedule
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


def make_scheduler(optimizer: torch.optim.Optimizer, config: PolicyConfig, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up + cosine decay of every parameter group's learning rate."""
    fn = WarmupCosine(config.scheduler_warmup_steps, cfg.schedule_steps, cfg.final_lr_ratio)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, fn)


# ----------------------------------------------------------------------------- EMA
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


# ----------------------------------------------------------------------------- data
def dataset_prompts(ds: LeRobotV3Dataset) -> list[str]:
    """Every task prompt (meta/tasks.parquet) and force prompt (the data files) of a dataset."""
    return sorted(set(ds.tasks) | set(ds.force_prompts))


def dataset_stats(ds: LeRobotV3Dataset, config: PolicyConfig) -> Stats:
    """Normalisation statistics of the training set, in the policy's format.

    The state and wrench come from meta/stats.json (exact over every frame), the action from
    the reader's statistics of the delta-action chunks (`action_chunk_stats`, exact, valid steps
    only: the chunks are what the policy predicts). ACP's labels (``acp_target``) are derived
    by `compute_stats` from up to ACP_STATS_MAX_CHUNKS strided chunks.
    """
    meta = ds.stats
    missing = [k for k in (STATE_KEY, FORCE_KEY) if k not in meta]
    if missing:
        raise TrainingError(f"{ds.root}/meta/stats.json lacks {missing}")
    stats: Stats = {STATE_KEY: meta[STATE_KEY], FORCE_KEY: meta[FORCE_KEY], ACTION_KEY: ds.action_chunk_stats()}
    if config.action_space == "acp":
        stride = max(1, math.ceil(len(ds) / ACP_STATS_MAX_CHUNKS))
        chunks = [ds.action_chunk(i) for i in range(0, len(ds), stride)]
        source = {ACTION_KEY: np.stack([a for a, _ in chunks]), ACTION_PAD_KEY: np.stack([p for _, p in chunks])}
        stats[ACP_TARGET_KEY] = compute_stats(source, keys=(ACTION_KEY,), config=config)[ACP_TARGET_KEY]
    try:
        return validate_stats(stats)
    except ValueError as exc:
        raise TrainingError(f"{ds.root}: unusable statistics: {exc}") from None


def dataset_fingerprint(root: Path) -> str:
    """SHA-256 over the dataset's metadata (info, stats, tasks, episodes): it changes whenever
    the data do."""
    h = hashlib.sha256()
    meta = root / "meta"
    files = [meta / "info.json", meta / "stats.json", meta / "tasks.parquet", *sorted((meta / "episodes").glob("*/*.parquet"))]
    for path in files:
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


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
        g = torch.Generator().manual_seed(derive_seed(self.seed, _STREAM_DATA, epoch))
        perm = torch.randperm(self.num_samples, generator=g)[: self.steps_per_epoch * self.batch_size]
        batches = perm.view(self.steps_per_epoch, self.batch_size)
        lo = self.rank * self.per_rank
        return batches[:, lo : lo + self.per_rank].tolist()


def iterate_batches(ds: LeRobotV3Dataset, plan: BatchPlan, start_step: int, num_workers: int,
                    pin_memory: bool) -> Iterator[dict[str, Any]]:
    """This rank's batches from global step `start_step` on, epoch after epoch.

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
        )
        yield from loader
        epoch, pos = epoch + 1, 0


def to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    non_blocking = device.type == "cuda"
    return {k: (v.to(device, non_blocking=non_blocking) if isinstance(v, Tensor) else v) for k, v in batch.items()}


def flow_sample(policy: ForceVLA2Policy, plan: BatchPlan, step: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """The flow-matching noise [B/W, H, A] and time [B/W] of this rank at global `step`.

    Drawn for the whole global batch from (seed, step) and sliced like the data, so that the
    samples of a step see the same noise whatever the number of processes.
    """
    cfg = policy.config
    g = torch.Generator().manual_seed(derive_seed(plan.seed, _STREAM_NOISE, step))
    noise = torch.randn(plan.batch_size, cfg.chunk_size, cfg.model_action_dim, generator=g)
    t = policy.sample_time(plan.batch_size, generator=g).cpu()
    lo = plan.rank * plan.per_rank
    sl = slice(lo, lo + plan.per_rank)
    return noise[sl].to(device), t[sl].to(device)


# ----------------------------------------------------------------------------- files
def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _publish_dir(tmp: Path, final: Path) -> None:
    """Move a finished directory into place (an existing one is moved aside, then deleted)."""
    from fvla_drake.policy.checkpoint import publish_directory
    publish_directory(tmp, final)
    _fsync_dir(final.parent)


def step_dir_name(step: int) -> str:
    return f"step_{step:06d}"


def list_checkpoints(out: Path) -> list[Path]:
    """The published step checkpoints of a run, oldest first."""
    ckdir = out / CHECKPOINTS_DIR
    if not ckdir.is_dir():
        return []
    return sorted(p for p in ckdir.iterdir() if p.name.startswith("step_") and p.is_dir() and not p.is_symlink())


def remove_stale_temporaries(out: Path) -> None:
    """Delete what an interrupted checkpoint write left behind (hidden temporary entries)."""
    ckdir = out / CHECKPOINTS_DIR
    if ckdir.is_dir():
        for p in ckdir.iterdir():
            if p.name.startswith(".") and (".tmp-" in p.name or ".old-" in p.name):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)


def last_checkpoint(out: Path) -> Path | None:
    """The directory OUT/checkpoints/last points to, or None when there is none."""
    link = out / CHECKPOINTS_DIR / LAST_LINK
    if not link.is_symlink() and not link.exists():
        return None
    target = link.resolve()
    if not target.is_dir():
        raise TrainingError(f"{link} points to {target}, which is not a checkpoint directory")
    return target


def save_checkpoint(out: Path, step: int, export: ForceVLA2Policy, state: dict[str, Any], keep_last: int) -> Path:
    """Write OUT/checkpoints/step_XXXXXX atomically and point ``last`` at it.

    The directory is built as a hidden temporary sibling (the policy via save_pretrained, then
    training_state.pt, fsynced) and moved into place with os.replace; then ``last`` (a relative
    symlink) is replaced atomically by a new link.
    """
    ckdir = out / CHECKPOINTS_DIR
    ckdir.mkdir(parents=True, exist_ok=True)
    name = step_dir_name(step)
    tmp = ckdir / f".{name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        export.save_pretrained(tmp)
        state_path = tmp / TRAINING_STATE_FILE
        with open(state_path, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        _fsync_dir(tmp)
        final = ckdir / name
        _publish_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    link_tmp = ckdir / f".{LAST_LINK}.tmp-{uuid.uuid4().hex[:8]}"
    os.symlink(name, link_tmp)
    os.replace(link_tmp, ckdir / LAST_LINK)
    _fsync_dir(ckdir)
    if keep_last:
        for old in list_checkpoints(out)[:-keep_last]:
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)
    return final


def load_training_state(step_dir: Path) -> dict[str, Any]:
    path = step_dir / TRAINING_STATE_FILE
    if not path.is_file():
        raise TrainingError(f"{step_dir}: missing {TRAINING_STATE_FILE} (not a training checkpoint)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated / foreign files
        raise TrainingError(f"{path}: cannot read the training state ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format_version") != TRAINING_STATE_VERSION:
        raise TrainingError(f"{path}: format_version {getattr(state, 'get', lambda _: None)('format_version')!r}, "
                            f"this code reads {TRAINING_STATE_VERSION}")
    return state


class LossLog:
    """OUT/loss.csv: one row per logged window; the header is fixed by the first row.

    On resume, rows after the resumed step (written after the checkpoint by a run that then
    died) are dropped, so the file describes exactly one trajectory.
    """

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        self.fields: list[str] | None = None
        self._rows: list[dict[str, str]] = []
        if resume_step is not None and path.exists():
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                self.fields = list(reader.fieldnames or []) or None
                self._rows = [r for r in reader if int(r["step"]) <= resume_step]
            self._rewrite()
        elif path.exists():
            path.unlink()

    def _rewrite(self) -> None:
        if self.fields is None:
            return
        tmp = self.path.parent / f".{self.path.name}.tmp"
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields)
            w.writeheader()
            w.writerows(self._rows)
        os.replace(tmp, self.path)

    def write(self, row: Mapping[str, float]) -> None:
        if self.fields is None:
            self.fields = list(row)
            self._rewrite()
        extra = [k for k in row if k not in self.fields]
        if extra:
            raise TrainingError(f"{self.path}: new columns {extra} (the file was written by another variant?)")
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields).writerow({k: _fmt_csv(row.get(k, "")) for k in self.fields})


def _fmt_csv(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def plot_loss(csv_path: Path, png_path: Path) -> Path | None:
    """Loss curves, learning rate and gradient norm of loss.csv as a PNG (matplotlib, Agg)."""
    if not csv_path.exists():
        return None
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    steps = np.array([int(r["step"]) for r in rows])
    col = lambda k: np.array([float(r[k]) for r in rows])  # noqa: E731
    loss_keys = [k for k in rows[0] if k == "loss" or k.endswith("_loss")]
    fig = Figure(figsize=(11, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax_loss, ax_lr, ax_grad = fig.subplots(1, 3)
    for k in loss_keys:
        y = col(k)
        if np.all(y > 0):
            ax_loss.plot(steps, y, label=k, lw=1.2 if k == "loss" else 0.8)
    ax_loss.set_yscale("log")
    ax_loss.set_xlabel("step")
    ax_loss.set_title("training loss (normalised units)")
    ax_loss.legend(fontsize=8)
    ax_loss.grid(alpha=0.3)
    ax_lr.plot(steps, col("lr"))
    ax_lr.set_xlabel("step")
    ax_lr.set_title("learning rate")
    ax_lr.grid(alpha=0.3)
    ax_grad.plot(steps, col("grad_norm"))
    ax_grad.set_xlabel("step")
    ax_grad.set_title("gradient norm (before clipping)")
    ax_grad.grid(alpha=0.3)
    fig.tight_layout()
    tmp = png_path.parent / f".{png_path.name}.tmp.png"
    fig.savefig(tmp)
    os.replace(tmp, png_path)
    return png_path


# ----------------------------------------------------------------------------- resume checks
def _config_differences(saved: PolicyConfig, wanted: PolicyConfig) -> list[str]:
    a, b = saved.to_dict(), wanted.to_dict()
    return [f"{k}: checkpoint {a[k]!r}, now {b[k]!r}" for k in a if k != "vocab_size" and a[k] != b[k]]


def check_resume(step_dir: Path, state: Mapping[str, Any], cfg: TrainConfig, wanted: PolicyConfig, fingerprint: str) -> PolicyConfig:
    """Refuse a checkpoint that is not a continuation of the requested run; return its config."""
    try:
        saved = read_config(step_dir)
    except CheckpointError as exc:
        raise TrainingError(f"--resume: {exc}") from None
    if saved.variant != cfg.variant:
        raise TrainingError(f"--resume: checkpoint {step_dir} was trained with --config {saved.variant}, "
                            f"not --config {cfg.variant}")
    diffs = _config_differences(saved, wanted)
    run = dict(state.get("run", {}))
    now = cfg.trajectory()
    diffs += [f"{k}: checkpoint {run.get(k)!r}, now {now[k]!r}" for k in now if run.get(k) != now[k]]
    if state.get("dataset_fingerprint") != fingerprint:
        diffs.append(f"dataset: {cfg.data} is not the dataset the checkpoint was trained on (metadata differ)")
    if diffs:
        hint = ""
        if any(d.startswith("decay_steps") for d in diffs):
            hint = " (to train longer than the original schedule, pass --decay-steps with its length)"
        raise TrainingError(f"--resume: checkpoint {step_dir} differs from the requested run: "
                            + "; ".join(diffs) + hint)
    return saved


# ----------------------------------------------------------------------------- the loop
@dataclass
class _Window:
    """Sums over the steps since the last log row."""

    steps: int = 0
    sums: dict[str, float] = field(default_factory=dict)
    data_s: float = 0.0
    t0: float = field(default_factory=time.perf_counter)

    def add(self, values: Mapping[str, float], data_s: float) -> None:
        self.steps += 1
        self.data_s += data_s
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)


def _reduce_means(window: _Window, info: DistInfo, device: torch.device) -> dict[str, float]:
    keys = sorted(window.sums)
    means = torch.tensor([window.sums[k] / window.steps for k in keys], dtype=torch.float64)
    if info.enabled:
        t = means.to(device)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        means = t.cpu() / info.world_size
    return dict(zip(keys, means.tolist()))


def _build_fresh(cfg: TrainConfig, ds: LeRobotV3Dataset, wanted: PolicyConfig) -> ForceVLA2Policy:
    torch.manual_seed(cfg.seed)
    stats = dataset_stats(ds, wanted)
    return build_policy(wanted, prompts=dataset_prompts(ds), stats=stats)


def train(cfg: TrainConfig, command: Sequence[str] | None = None) -> Path:
    """Run (or continue) one training run.

    Args:
        cfg: the run's settings.
        command: the command line, recorded in OUT/config.json.

    Returns:
        The final policy directory (OUT/final), or the newest checkpoint's when ``stop_after``
        ended the invocation before ``steps``.

    Raises:
        TrainingError: unusable arguments, dataset, output folder or checkpoint.
    """
    info, device = init_distributed(cfg.device)
    try:
        return _train(cfg, info, device, list(command or []))
    finally:
        if info.enabled and dist.is_initialized():
            dist.destroy_process_group()


def _train(cfg: TrainConfig, info: DistInfo, device: torch.device, command: list[str]) -> Path:
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = cfg.out
    if not (cfg.data / "meta" / "info.json").is_file():
        raise TrainingError(f"--data {cfg.data}: not a dataset (no meta/info.json)")
    wanted = cfg.policy_config()
    fingerprint = dataset_fingerprint(cfg.data)

    # --- the checkpoint to continue, or a fresh output folder --------------------------
    step_dir = last_checkpoint(out)
    state: dict[str, Any] | None = None
    if cfg.resume:
        if step_dir is None:
            raise TrainingError(f"--resume: no checkpoint to resume in {out / CHECKPOINTS_DIR} "
                                f"(no '{LAST_LINK}' link); run without --resume to start")
        state = load_training_state(step_dir)
        check_resume(step_dir, state, cfg, wanted, fingerprint)
    elif step_dir is not None or (out / FINAL_DIR).exists() or list_checkpoints(out):
        raise TrainingError(f"--out {out} already holds a run; pass --resume to continue it, or choose another --out")
    if info.is_main:
        remove_stale_temporaries(out)

    transform = ImageAugmentation() if cfg.augment else None
    try:
        ds = LeRobotV3Dataset(cfg.data, chunk_size=wanted.chunk_size, frame_cache=cfg.frame_cache,
                              cache_dir=cfg.cache_dir, transform=transform, seed=cfg.seed, verify=True)
    except (DatasetError, OSError) as exc:
        raise TrainingError(f"--data {cfg.data}: {exc}") from exc
    plan = BatchPlan(len(ds), cfg.batch_size, cfg.seed, info.rank, info.world_size)

    # --- model, optimiser, schedule, EMA --------------------------------------------------
    if state is not None:
        torch.manual_seed(cfg.seed)
        policy = load_pretrained(step_dir, variant=cfg.variant)  # tokenizer + stats of the run
        policy.load_state_dict(state["model"], strict=True)
        policy.train()
    else:
        policy = _build_fresh(cfg, ds, wanted)
    config = policy.config
    policy.to(device)
    export = build_policy(config, tokenizer=policy.tokenizer, stats=policy.stats).to(device).eval()
    for p in export.parameters():
        p.requires_grad_(False)
    ema = EMA(policy, config.ema_decay)
    optimizer = policy.make_optimizer()
    scheduler = make_scheduler(optimizer, config, cfg)
    start_step = 0
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        ema.load_state_dict(state["ema"])
        set_rng_state(state["rng"])
        start_step = int(state["step"])
        if int(state.get("world_size", 1)) != info.world_size and info.is_main:
            logger.warning("resuming a %d-process run with %d processes: same samples per step, but the "
                           "gradient averaging differs, so the result is not bit-identical",
                           int(state["world_size"]), info.world_size)
    model: nn.Module = policy
    if info.enabled:
        # find_unused_parameters: the sparse top-1 MoE may leave an expert without tokens in
        # a step; the buffers are constant normalisation statistics, not broadcast.
        model = nn.parallel.DistributedDataParallel(
            policy, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True, broadcast_buffers=False)
    _barrier(info)

    end_step = min(cfg.steps, cfg.stop_after) if cfg.stop_after is not None else cfg.steps
    run_doc = {
        "command": command,
        "train": cfg.to_dict(),
        "policy": config.to_dict(),
        "num_parameters": policy.num_parameters(),
        "dataset": {"root": str(cfg.data.resolve()), "fingerprint": fingerprint, "frames": len(ds),
                    "episodes": len(ds.episodes), "tasks": list(ds.tasks), "steps_per_epoch": plan.steps_per_epoch},
        "world_size": info.world_size,
        "device": str(device),
        "resumed_from_step": start_step if state is not None else None,
        "versions": {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__},
        "started": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
    }
    log: LossLog | None = None
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        _write_atomic(out / RUN_CONFIG_FILE, json.dumps(run_doc, indent=1))
        log = LossLog(out / LOSS_CSV, start_step if state is not None else None)
        logger.info("%s: %s parameters, %d frames (%d episodes), %d steps/epoch, global batch %d on %d "
                    "process(es), device %s, steps %d -> %d", config.variant, f"{policy.num_parameters():,}",
                    len(ds), len(ds.episodes), plan.steps_per_epoch, cfg.batch_size, info.world_size, device,
                    start_step, end_step)

    def make_state(step: int) -> dict[str, Any]:
        epoch, pos = plan.position(step)
        return {
            "format_version": TRAINING_STATE_VERSION,
            "step": step,
            "run": cfg.trajectory(),
            "dataset_fingerprint": fingerprint,
            "world_size": info.world_size,
            "model": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "ema": ema.state_dict(),
            "rng": rng_state(),
            "data": {"epoch": epoch, "batch_in_epoch": pos, "samples_seen": step * cfg.batch_size,
                     "steps_per_epoch": plan.steps_per_epoch, "seed": cfg.seed},
        }

    def checkpoint(step: int) -> Path | None:
        _barrier(info)
        path = None
        if info.is_main:
            ema.copy_to(policy, export)
            path = save_checkpoint(out, step, export, make_state(step), cfg.keep_last)
        _barrier(info)
        return path

    # --- the loop ---------------------------------------------------------------------------
    step = start_step
    saved_at = start_step if state is not None else None
    bar = None
    if info.is_main and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start_step, desc=f"train {config.variant}", unit="step",
                   dynamic_ncols=True, file=sys.stderr)
    batches = iterate_batches(ds, plan, start_step, cfg.num_workers, device.type == "cuda")
    window = _Window()
    policy.train()
    try:
        while step < end_step:
            t_data = time.perf_counter()
            batch = to_device(next(batches), device)
            data_s = time.perf_counter() - t_data
            torch.manual_seed(derive_seed(cfg.seed, _STREAM_TORCH, step, info.rank))
            noise, t = flow_sample(policy, plan, step, device)
            lr = optimizer.param_groups[0]["lr"]
            loss, values = model(batch, noise=noise, time=t)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"step {step + 1}: the loss is {float(loss)} ({values})")
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optimizer_grad_clip_norm)
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            ema.update(policy)
            step += 1
            window.add({**values, "lr": lr, "grad_norm": float(grad_norm)}, data_s)
            if bar is not None:
                bar.update(1)
            if step % cfg.log_every == 0 or step == end_step:
                means = _reduce_means(window, info, device)
                elapsed = time.perf_counter() - window.t0
                if info.is_main:
                    row: dict[str, Any] = {"step": step, "loss": means.pop("loss")}
                    lr_mean, gn = means.pop("lr"), means.pop("grad_norm")
                    row.update(means)
                    row.update({"lr": lr_mean, "grad_norm": gn, "epoch": plan.position(step - 1)[0],
                                "step_s": elapsed / window.steps, "data_s": window.data_s / window.steps,
                                "samples_per_s": window.steps * cfg.batch_size / elapsed})
                    assert log is not None
                    log.write(row)
                    if bar is not None:
                        bar.set_postfix(loss=f"{row['loss']:.4f}", lr=f"{lr_mean:.2e}",
                                        sps=f"{row['samples_per_s']:.1f}", refresh=False)
                    else:
                        logger.info("step %d/%d loss %.4f lr %.2e grad %.3f %.1f samples/s", step, cfg.steps,
                                    row["loss"], lr_mean, gn, row["samples_per_s"])
                window = _Window()
            if step % cfg.save_every == 0 or step == end_step:
                checkpoint(step)
                saved_at = step
    finally:
        batches.close()
        if bar is not None:
            bar.close()

    if saved_at != step:
        checkpoint(step)
    result = out / CHECKPOINTS_DIR / step_dir_name(step)
    if step >= cfg.steps:
        if info.is_main:
            ema.copy_to(policy, export)
            export.save_pretrained(out / FINAL_DIR)
            logger.info("finished %d steps: EMA weights in %s", step, out / FINAL_DIR)
        result = out / FINAL_DIR
    elif info.is_main:
        logger.info("stopped after step %d of %d; continue with --resume", step, cfg.steps)
    if info.is_main:
        plot_loss(out / LOSS_CSV, out / LOSS_PNG)
    _barrier(info)
    return result


# ----------------------------------------------------------------------------- CLI
def _parse_override(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m fvla_drake.train",
        description="Train a policy variant on a LeRobot v3 dataset (AdamW, warm-up + cosine decay, "
                    "EMA, atomic checkpoints, --resume, DDP under torchrun). See docs/policy.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--config", required=True, choices=sorted(VARIANTS), metavar="VARIANT",
                   help="policy variant (docs/policy.md's table), e.g. forcevla2, pi0, acp")
    p.add_argument("--data", required=True, type=Path, help="dataset directory (LeRobot v3)")
    p.add_argument("--out", required=True, type=Path, help="output directory of the run")
    p.add_argument("--steps", type=int, default=30_000, help="total optimiser steps")
    p.add_argument("--batch-size", type=int, default=32, help="global batch size (split across processes)")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the config's, 3e-4)")
    p.add_argument("--warmup", type=int, default=None, help="linear warm-up steps (default: the config's, 500)")
    p.add_argument("--decay-steps", type=int, default=None, help="cosine schedule length (default: --steps)")
    p.add_argument("--final-lr-ratio", type=float, default=0.1, help="final lr as a fraction of the peak")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--save-every", type=int, default=1000, help="checkpoint every N steps")
    p.add_argument("--keep-last", type=int, default=0, help="keep only the newest N checkpoints (0 = all)")
    p.add_argument("--log-every", type=int, default=50, help="one loss.csv row per N steps (window means)")
    p.add_argument("--num-workers", type=int, default=1, help="DataLoader worker processes per process")
    p.add_argument("--device", default="auto", help="auto (cuda when available), cpu, cuda or cuda:N")
    p.add_argument("--threads", type=int, default=None, help="torch threads of the training process")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last")
    p.add_argument("--stop-after", type=int, default=None,
                   help="end this invocation after global step N (checkpoint written; continue with --resume)")
    p.add_argument("--tiny", action="store_true", help="the variant's tiny config (smoke tests)")
    p.add_argument("--set", dest="overrides", action="append", type=_parse_override, default=[],
                   metavar="KEY=VALUE", help="override a PolicyConfig field (JSON value), repeatable")
    p.add_argument("--no-augment", dest="augment", action="store_false", help="train without image augmentation")
    p.add_argument("--frame-cache", default="memmap", choices=("memmap", "lru"), help="the reader's frame cache")
    p.add_argument("--cache-dir", type=Path, default=None, help="memmap cache folder (default DATA/.cache/frames)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="log lines instead of a progress bar")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        variant=args.config, data=args.data, out=args.out, steps=args.steps, batch_size=args.batch_size,
        lr=args.lr, warmup=args.warmup, decay_steps=args.decay_steps, final_lr_ratio=args.final_lr_ratio,
        seed=args.seed, save_every=args.save_every, log_every=args.log_every, keep_last=args.keep_last,
        num_workers=args.num_workers, device=args.device, threads=args.threads, resume=args.resume,
        stop_after=args.stop_after, tiny=args.tiny, overrides=dict(args.overrides), augment=args.augment,
        frame_cache=args.frame_cache, cache_dir=args.cache_dir, progress=args.progress,
    )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    rank = int(os.environ.get("RANK", "0"))
    logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING,
                        format=f"%(asctime)s [rank {rank}] %(levelname)s %(message)s", datefmt="%H:%M:%S")
    from tqdm.contrib.logging import logging_redirect_tqdm

    try:
        cfg = config_from_args(args)
        with logging_redirect_tqdm(loggers=[logging.root]):
            train(cfg, command=["python", "-m", "fvla_drake.train", *argv])
    except TrainingError as exc:
        logger.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
