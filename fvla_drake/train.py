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

Interrupts: the first Ctrl-C (SIGINT) or SIGTERM lets the current optimiser step finish, writes
its checkpoint and exits with code 130, saying to continue with ``--resume`` (which then
reproduces the uninterrupted run, loss.csv included: the unlogged window of the loss log is part
of the checkpoint); a second one stops at once (the checkpoints written so far stay valid). The
run holds OUT's lock (`fvla_drake.utils.lock`): a second run on the same OUT exits with code 2,
naming the holder. Exit codes: 0 done, 2 bad arguments / dataset / output folder / checkpoint,
130 interrupted. The plumbing lives in `fvla_drake.training` (checkpoints, RNG streams, EMA,
schedule, batch plan, loss log, interrupts).

Under ``torchrun`` (WORLD_SIZE > 1) the command runs data-parallel with
DistributedDataParallel: gloo on the CPU, NCCL on CUDA. ``--batch-size`` is the *global* batch:
each of the W ranks takes its own contiguous 1/W of every global batch, so the samples of a
step, and with them the schedule, do not depend on W.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":
    # The training command: MKL's kernels chosen by the CPU's instruction sets, before torch loads
    # (fvla_drake.mkl_dispatch; --mkl-dispatch library keeps MKL's own choice).
    from fvla_drake import mkl_dispatch as _mkl_dispatch
    _mkl_dispatch.enable_for_command(sys.argv[1:])

import argparse
import contextlib
import dataclasses
import datetime as _dt
import gc
import hashlib
import json
import logging
import math
import os
import platform
import signal
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from fvla_drake import mkl_dispatch
from fvla_drake.cpu_dispatch import cpu_flags
from fvla_drake.data.augment import ImageAugmentation, StateShift, Transforms
from fvla_drake.data.lerobot_v3 import DatasetError
from fvla_drake.data.reader import LeRobotV3Dataset
from fvla_drake.policy.checkpoint import CheckpointError, read_config
from fvla_drake.policy.configuration import PolicyConfig, make_config, parse_override, tiny_config, VARIANTS
from fvla_drake.policy.labels import MEASURED_FORCE_CHUNK_KEY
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
from fvla_drake.training.batches import BatchPlan, flow_sample, iterate_batches, to_device
from fvla_drake.training.checkpoints import (
    CHECKPOINTS_DIR,
    LAST_LINK,
    TRAINING_STATE_FILE,
    TRAINING_STATE_VERSION,
    last_checkpoint,
    list_checkpoints,
    load_training_state,
    remove_stale_temporaries,
    save_checkpoint,
    step_dir_name,
)
from fvla_drake.training.ema import EMA
from fvla_drake.training.errors import TrainingError
from fvla_drake.training.interrupt import DeferredInterrupt
from fvla_drake.training.loss_log import LossLog, plot_loss
from fvla_drake.training.rng import STREAM_TORCH, derive_seed, rng_state, set_rng_state
from fvla_drake.training.schedule import WarmupCosine, warmup_cosine_scheduler
from fvla_drake.utils.atomic import atomic_write_text
from fvla_drake.utils.lock import FolderLock, FolderLockedError

logger = logging.getLogger("fvla_drake.train")

FINAL_DIR = "final"
RUN_CONFIG_FILE = "config.json"
LOSS_CSV = "loss.csv"
LOSS_PNG = "loss.png"
LOCK_WHAT = "fvla_drake.train"
"""The name a second run on the same --out is told holds the folder (fvla_drake.utils.lock)."""
EXIT_INTERRUPTED = 130

ACP_STATS_MAX_CHUNKS = 20_000
"""ACP's label statistics (``acp_target``) are taken over at most this many evenly strided
chunk start frames (they need the chunks themselves, not the reader's exact moments)."""

ATTENTION_KERNELS: tuple[str, ...] = ("auto", "default", "math")
"""--attention choices (TrainConfig.attention)."""
PRECISIONS: tuple[str, ...] = ("float32", "bfloat16")
"""--precision choices (TrainConfig.precision)."""
TRAJECTORY_FIELDS: tuple[str, ...] = ("batch_size", "seed", "decay_steps", "final_lr_ratio", "augment",
                                      "vision_cache", "state_shift_m", "attention", "precision")
"""Run settings besides the policy config that a resumed run must share with its checkpoint."""
TRAJECTORY_DEFAULTS: dict[str, Any] = {"vision_cache": False, "state_shift_m": 0.0, "attention": "default",
                                       "precision": "float32"}
"""What a checkpoint written before a trajectory field existed trained with."""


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
    vision_init: Path | None = None
    """A pretrained front end (`fvla_drake.policy.pretrain`'s OUT) to start the encoder from, in a
    fresh run (a resumed one has its weights)."""
    vision_cache: bool = False
    """Train on the frozen conv encoder's feature maps, computed once per dataset
    (`fvla_drake.policy.feature_cache`) instead of on the images: needs ``vision_frozen``; no
    image augmentation (``augment`` is set False)."""
    state_shift_m: float = 0.0
    """Radius (m) of the horizontal shift of the proprioceptive position in training, with the
    action chunk re-expressed so its targets stay put (`fvla_drake.data.augment.StateShift`); 0
    (the default) trains on the states as recorded. Works with or without the feature cache."""
    compile: bool = False
    """Run the network through `torch.compile` (`ForceVLA2Policy.compile_network`): the first
    step compiles (about a minute or two on the CPU); numerically close to eager, not bit-equal."""
    attention: str = "auto"
    """The training step's attention kernel (`F.scaled_dot_product_attention`'s backend):
    ``"default"`` (torch's choice: its fused flash kernel on the CPU), ``"math"`` (its matrix
    products and softmax), or ``"auto"``: `auto_attention_kernel` for a fresh run, the
    checkpoint's kernel for a resumed one. Inference always uses the default kernel."""
    precision: str = "float32"
    """The forward pass's arithmetic: ``"float32"`` (the default) or ``"bfloat16"`` (`torch.autocast`:
    matrix products and attention in bf16; the weights, the optimiser, the norms and the loss in
    float32), an option to measure by machine (docs/performance.md). A resumed run must use its
    checkpoint's. Inference is float32 always."""
    mkl_dispatch: str = "auto"
    """How MKL chooses its matrix-product kernels in the training process (`fvla_drake.mkl_dispatch`):
    ``"auto"`` (by the CPU's instruction sets, also on AMD CPUs: the command loads the shim before
    torch) or ``"library"`` (MKL's own choice: a generic path on non-Intel CPUs). It takes effect
    only when the training command starts (``python -m fvla_drake.train``, ``fvla-train``); a run
    records the path it trained with (config.json's ``mkl_dispatch``)."""

    def __post_init__(self) -> None:
        self.data = Path(self.data)
        self.out = Path(self.out)
        if self.cache_dir is not None:
            self.cache_dir = Path(self.cache_dir)
        if self.vision_init is not None:
            self.vision_init = Path(self.vision_init)
        if self.vision_cache:
            self.augment = False          # the cached maps are of the stored images, never augmented
        if self.variant not in VARIANTS:
            raise TrainingError(f"unknown --config {self.variant!r}; known: {', '.join(sorted(VARIANTS))}")
        checks = [
            (self.steps >= 1, "--steps must be >= 1"),
            (self.batch_size >= 1, "--batch-size must be >= 1"),
            (self.save_every >= 1, "--save-every must be >= 1"),
            (math.isfinite(self.state_shift_m) and self.state_shift_m >= 0.0,
             f"--state-shift must be a distance >= 0 in m, got {self.state_shift_m}"),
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
            (self.attention in ATTENTION_KERNELS, f"--attention must be one of {', '.join(ATTENTION_KERNELS)}"),
            (self.precision in PRECISIONS, f"--precision must be one of {', '.join(PRECISIONS)}"),
            (self.mkl_dispatch in mkl_dispatch.CHOICES,
             f"--mkl-dispatch must be one of {', '.join(mkl_dispatch.CHOICES)}"),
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


def make_scheduler(optimizer: torch.optim.Optimizer, config: PolicyConfig, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up + cosine decay of every parameter group's learning rate."""
    return warmup_cosine_scheduler(optimizer, config.scheduler_warmup_steps, cfg.schedule_steps, cfg.final_lr_ratio)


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
        starts = range(0, len(ds), stride)
        chunks = [ds.action_chunk(i) for i in starts]
        source = {ACTION_KEY: np.stack([a for a, _ in chunks]), ACTION_PAD_KEY: np.stack([p for _, p in chunks]),
                  MEASURED_FORCE_CHUNK_KEY: np.stack([ds.measured_force_chunk(i) for i in starts])}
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


# ----------------------------------------------------------------------------- resume checks
def _config_differences(saved: PolicyConfig, wanted: PolicyConfig) -> list[str]:
    a, b = saved.to_dict(), wanted.to_dict()
    return [f"{k}: checkpoint {a[k]!r}, now {b[k]!r}" for k in a if k != "vocab_size" and a[k] != b[k]]


def auto_attention_kernel(device: torch.device) -> str:
    """The faster attention kernel of the training step on `device`, by what the processor can do.

    On a CPU without AVX-512 (AVX2 only: the AMD EPYC machines) the math path's batched matrix
    products beat torch's fused flash kernel at these sequence lengths (30-59 tokens; the cached
    keypoint step 5-8 % faster, docs/performance.md); with AVX-512 (the Intel machines) the flash
    kernel was the faster; on a GPU torch's own choice. Decided by the CPU, not by timing, so
    that the same command on the same kind of machine trains the same bytes.
    """
    if device.type != "cpu":
        return "default"
    return "default" if torch.backends.cpu.get_cpu_capability().startswith("AVX512") else "math"


def attention_context(kernel: str):
    """The context a training step runs in for `kernel` ("default" or "math")."""
    if kernel == "math":
        from torch.nn.attention import SDPBackend, sdpa_kernel
        return sdpa_kernel(SDPBackend.MATH)
    return contextlib.nullcontext()


def native_bf16_cpu() -> bool:
    """Whether this CPU computes bf16 products natively: AMX (Intel Sapphire Rapids and later) or
    AVX512_BF16 (AMD Zen 4 and later, Intel Cooper Lake), as /proc/cpuinfo's flags say. Without
    them torch emulates bf16 on the CPU, far slower than float32."""
    return bool(cpu_flags() & {"amx_bf16", "avx512_bf16"})


def precision_context(precision: str, device: torch.device):
    """The context a training step's forward pass runs in for `precision` ("float32" or "bfloat16")."""
    if precision == "bfloat16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def resolve_attention(cfg: TrainConfig, state: Mapping[str, Any] | None, device: torch.device) -> str:
    """`cfg.attention` made concrete: as given, else the resumed checkpoint's (checkpoints from
    before the setting trained with "default"), else `auto_attention_kernel(device)`."""
    if cfg.attention != "auto":
        return cfg.attention
    if state is not None:
        return str(dict(state.get("run", {})).get("attention", TRAJECTORY_DEFAULTS["attention"]))
    return auto_attention_kernel(device)


def check_mkl_dispatch(cfg: TrainConfig, state: Mapping[str, Any] | None) -> str:
    """The MKL kernels this training process runs (`mkl_dispatch.status`), checked and explained:
    with the shim loaded, a product against float64 (`mkl_dispatch.check_products`); where ``auto``
    could not take effect, why; on a resume, whether the checkpoint trained with other kernels
    (the run continues; its products then differ in the last bits from an uninterrupted run's)."""
    now = mkl_dispatch.status()
    if mkl_dispatch.shim_loaded():
        mkl_dispatch.check_products()
    if cfg.mkl_dispatch == "auto" and now == mkl_dispatch.VENDOR_GENERIC and mkl_dispatch.applies_here():
        logger.info("MKL runs its generic path for this CPU's vendor (%s); the training command "
                    "(python -m fvla_drake.train) chooses its kernels by the CPU's instruction sets, a faster "
                    "step (docs/performance.md)", mkl_dispatch.why_not() or "training started in-process")
    was = None if state is None else state.get("mkl_dispatch")
    if was is not None and was != now:
        logger.warning("--resume: the checkpoint trained with MKL's %s kernels, this process runs %s: the run "
                       "continues, its matrix products differ in the last bits from an uninterrupted run's", was, now)
    return now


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
    was = {k: run.get(k, TRAJECTORY_DEFAULTS.get(k)) for k in now}
    diffs += [f"{k}: checkpoint {was[k]!r}, now {now[k]!r}" for k in now if was[k] != now[k]]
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
    policy = build_policy(wanted, prompts=dataset_prompts(ds), stats=stats)
    if cfg.vision_init is not None:
        from fvla_drake.policy.pretrain import PretrainError, load_front_end
        try:
            load_front_end(policy, cfg.vision_init)
        except PretrainError as exc:
            raise TrainingError(str(exc)) from None
    return policy


def _attach_feature_cache(cfg: TrainConfig, info: DistInfo, ds: LeRobotV3Dataset, policy: ForceVLA2Policy) -> None:
    """--vision-cache: the frozen stack's maps of every frame (rank 0 builds them, the others wait)."""
    from fvla_drake.policy.feature_cache import DTYPE, FeatureCacheError, build_feature_cache
    from fvla_drake.policy.processor import IMAGE_FEATURES_KEY
    cache_root = cfg.cache_dir.parent / "features" if cfg.cache_dir is not None else None
    try:
        if info.is_main:
            t0 = time.perf_counter()
            cache = build_feature_cache(ds, policy, cache_root, progress=cfg.progress)
            logger.info("--vision-cache: feature maps %s of %d frames in %s (%.0f s)", list(cache.shape),
                        cache.num_frames, cache.path, time.perf_counter() - t0)
        _barrier(info)
        if not info.is_main:                 # built by rank 0: found, not rebuilt
            cache = build_feature_cache(ds, policy, cache_root)
        ds.attach_frame_features(IMAGE_FEATURES_KEY, cache.path, cache.shape, DTYPE)
    except (FeatureCacheError, DatasetError, OSError) as exc:
        raise TrainingError(f"--vision-cache: {exc}") from exc


class TrainingInterrupted(Exception):
    """The run stopped at a signal (Ctrl-C, SIGTERM) after writing a checkpoint of its last step."""

    def __init__(self, step: int, checkpoint: Path | None, signal_name: str):
        self.step = step
        self.checkpoint = checkpoint
        self.signal_name = signal_name
        where = f"checkpoint {checkpoint} written" if checkpoint is not None else "checkpoint written by rank 0"
        super().__init__(f"interrupted ({signal_name}) after step {step}: {where}; continue with the same "
                         f"command and --resume")


def train(cfg: TrainConfig, command: Sequence[str] | None = None) -> Path:
    """Run (or continue) one training run.

    Args:
        cfg: the run's settings.
        command: the command line, recorded in OUT/config.json.

    Returns:
        The final policy directory (OUT/final), or the newest checkpoint's when ``stop_after``
        ended the invocation before ``steps``.

    Raises:
        TrainingError: unusable arguments, dataset, output folder or checkpoint, or another run
            holds the output folder (its lock, `fvla_drake.utils.lock`).
        TrainingInterrupted: a SIGINT or SIGTERM stopped the run after a complete step; that
            step's checkpoint is written, so ``--resume`` continues exactly there.
    """
    is_main = int(os.environ.get("RANK", "0")) == 0
    lock = FolderLock(cfg.out, LOCK_WHAT) if is_main else None
    if lock is not None:
        try:
            lock.acquire()
        except FolderLockedError as exc:
            raise TrainingError(f"--out {exc}") from None
    try:
        info, device = init_distributed(cfg.device)
        try:
            result = _train(cfg, info, device, list(command or []))
            if info.enabled:
                # The DDP wrapper's reducer holds the group and sits in reference cycles: every rank
                # frees it while the group is alive, and closes the group only once all have (a rank
                # once aborted with "terminate called without an active exception" after a
                # finished run, its peer still holding the connection).
                gc.collect()
                dist.barrier()
            return result
        finally:
            if info.enabled and dist.is_initialized():
                gc.collect()
                dist.destroy_process_group()
    finally:
        if lock is not None:
            lock.release()


def _resume_point(cfg: TrainConfig, wanted: PolicyConfig, fingerprint: str,
                  device: torch.device) -> tuple[Path | None, dict[str, Any] | None]:
    """The checkpoint to continue and its training state, or (None, None) for a fresh run; sets
    ``cfg.attention`` to the kernel the run trains with (`resolve_attention`)."""
    out = cfg.out
    step_dir = last_checkpoint(out)
    if cfg.resume:
        if step_dir is None:
            raise TrainingError(f"--resume: no checkpoint to resume in {out / CHECKPOINTS_DIR} "
                                f"(no '{LAST_LINK}' link); run without --resume to start")
        state = load_training_state(step_dir)
        cfg.attention = resolve_attention(cfg, state, device)
        check_resume(step_dir, state, cfg, wanted, fingerprint)
        return step_dir, state
    if step_dir is not None or (out / FINAL_DIR).exists() or list_checkpoints(out):
        raise TrainingError(f"--out {out} already holds a run; pass --resume to continue it, or choose another --out")
    cfg.attention = resolve_attention(cfg, None, device)
    if cfg.precision == "bfloat16" and device.type == "cpu" and not native_bf16_cpu():
        logger.warning("--precision bfloat16 on a CPU without native bf16 (no AMX or AVX512_BF16): torch "
                       "emulates it, far slower than float32")
    return None, None


def _open_dataset(cfg: TrainConfig, wanted: PolicyConfig) -> LeRobotV3Dataset:
    transforms = ([ImageAugmentation()] if cfg.augment else []) + ([StateShift(cfg.state_shift_m)]
                                                                 if cfg.state_shift_m > 0 else [])
    transform = None if not transforms else transforms[0] if len(transforms) == 1 else Transforms(tuple(transforms))
    # --vision-cache reads each frame once, to build the feature maps: decoded episode by episode,
    # without the memmap frame cache (13 GB for the 1,000-episode dataset)
    frame_cache = "lru" if cfg.vision_cache else cfg.frame_cache
    try:
        return LeRobotV3Dataset(cfg.data, chunk_size=wanted.chunk_size, frame_cache=frame_cache,
                                cache_dir=cfg.cache_dir, transform=transform, seed=cfg.seed, verify=True)
    except (DatasetError, OSError) as exc:
        raise TrainingError(f"--data {cfg.data}: {exc}") from exc


@dataclass
class _Run:
    """Everything one invocation trains with, and the checkpoint of a step."""

    cfg: TrainConfig
    info: DistInfo
    device: torch.device
    ds: LeRobotV3Dataset
    plan: BatchPlan
    fingerprint: str
    policy: ForceVLA2Policy
    model: nn.Module
    export: ForceVLA2Policy
    ema: EMA
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    start_step: int
    resumed: bool
    window: _Window = field(default_factory=_Window)

    @classmethod
    def build(cls, cfg: TrainConfig, info: DistInfo, device: torch.device, ds: LeRobotV3Dataset,
              wanted: PolicyConfig, fingerprint: str, step_dir: Path | None,
              state: dict[str, Any] | None) -> "_Run":
        """Model, optimiser, schedule and EMA: fresh, or restored from `state` (same draws of the
        global RNG in the same order either way, so a fresh and a resumed run agree)."""
        plan = BatchPlan(len(ds), cfg.batch_size, cfg.seed, info.rank, info.world_size)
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
        window = _Window()
        if state is not None:
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            ema.load_state_dict(state["ema"])
            set_rng_state(state["rng"])
            start_step = int(state["step"])
            saved_window = state.get("log_window")
            if saved_window:
                window.steps = int(saved_window["steps"])
                window.sums = {str(k): float(v) for k, v in saved_window["sums"].items()}
            if int(state.get("world_size", 1)) != info.world_size and info.is_main:
                logger.warning("resuming a %d-process run with %d processes: same samples per step, but the "
                               "gradient averaging differs, so the result is not bit-identical",
                               int(state["world_size"]), info.world_size)
        if cfg.compile:
            policy.compile_network()
        model: nn.Module = policy
        if info.enabled:
            # find_unused_parameters: the sparse top-1 MoE may leave an expert without tokens in
            # a step; the buffers are constant normalisation statistics, not broadcast.
            model = nn.parallel.DistributedDataParallel(
                policy, device_ids=[device.index] if device.type == "cuda" else None,
                find_unused_parameters=True, broadcast_buffers=False)
        return cls(cfg=cfg, info=info, device=device, ds=ds, plan=plan, fingerprint=fingerprint, policy=policy,
                   model=model, export=export, ema=ema, optimizer=optimizer, scheduler=scheduler,
                   start_step=start_step, resumed=state is not None, window=window)

    def run_document(self, command: list[str], end_step: int) -> dict[str, Any]:
        """OUT/config.json: the command, the settings, the dataset, the versions."""
        cfg, ds, policy = self.cfg, self.ds, self.policy
        return {
            "command": command,
            "train": cfg.to_dict(),
            "policy": policy.config.to_dict(),
            "num_parameters": policy.num_parameters(),
            "dataset": {"root": str(cfg.data.resolve()), "fingerprint": self.fingerprint, "frames": len(ds),
                        "episodes": len(ds.episodes), "tasks": list(ds.tasks),
                        "steps_per_epoch": self.plan.steps_per_epoch},
            "world_size": self.info.world_size,
            "device": str(self.device),
            "mkl_dispatch": mkl_dispatch.status(),
            "resumed_from_step": self.start_step if self.resumed else None,
            "versions": {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__},
            "started": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        }

    def state(self, step: int) -> dict[str, Any]:
        """The training state of `step` (training_state.pt), the unlogged window included."""
        epoch, pos = self.plan.position(step)
        cfg = self.cfg
        return {
            "format_version": TRAINING_STATE_VERSION,
            "step": step,
            "run": cfg.trajectory(),
            "mkl_dispatch": mkl_dispatch.status(),
            "dataset_fingerprint": self.fingerprint,
            "world_size": self.info.world_size,
            "model": {k: v.detach().cpu() for k, v in self.policy.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "ema": self.ema.state_dict(),
            "rng": rng_state(),
            "data": {"epoch": epoch, "batch_in_epoch": pos, "samples_seen": step * cfg.batch_size,
                     "steps_per_epoch": self.plan.steps_per_epoch, "seed": cfg.seed},
            "log_window": {"steps": self.window.steps, "sums": dict(self.window.sums)},
        }

    def checkpoint(self, step: int) -> Path | None:
        """Write the checkpoint of `step` (rank 0; every rank waits for it)."""
        _barrier(self.info)
        path = None
        if self.info.is_main:
            self.ema.copy_to(self.policy, self.export)
            path = save_checkpoint(self.cfg.out, step, self.export, self.state(step), self.cfg.keep_last)
        _barrier(self.info)
        return path

    def step(self, batch: Mapping[str, Any], step: int, data_s: float) -> None:
        """One optimiser step on `batch` (global step `step`, 0-based), added to the window."""
        cfg, info, policy, optimizer = self.cfg, self.info, self.policy, self.optimizer
        torch.manual_seed(derive_seed(cfg.seed, STREAM_TORCH, step, info.rank))
        noise, t = flow_sample(policy, self.plan, step, self.device)
        lr = optimizer.param_groups[0]["lr"]
        with attention_context(cfg.attention):
            with precision_context(cfg.precision, self.device):
                loss, values = self.model(batch, noise=noise, time=t)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"step {step + 1}: the loss is {float(loss)} ({values})")
            loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.optimizer_grad_clip_norm)
        optimizer.step()
        self.scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        self.ema.update(policy)
        self.window.add({**values, "lr": lr, "grad_norm": float(grad_norm)}, data_s)

    def log_row(self, step: int, log: LossLog | None, bar: Any) -> None:
        """Write the window's means as the loss.csv row of `step` and start a new window."""
        cfg, window = self.cfg, self.window
        means = _reduce_means(window, self.info, self.device)
        elapsed = time.perf_counter() - window.t0
        if self.info.is_main:
            row: dict[str, Any] = {"step": step, "loss": means.pop("loss")}
            lr_mean, gn = means.pop("lr"), means.pop("grad_norm")
            row.update(means)
            row.update({"lr": lr_mean, "grad_norm": gn, "epoch": self.plan.position(step - 1)[0],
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
        self.window = _Window()

    def agree(self, flag: bool) -> bool:
        """`flag` of any rank (every rank stops at the same step)."""
        if not self.info.enabled:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)


def _train(cfg: TrainConfig, info: DistInfo, device: torch.device, command: list[str]) -> Path:
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = cfg.out
    if not (cfg.data / "meta" / "info.json").is_file():
        raise TrainingError(f"--data {cfg.data}: not a dataset (no meta/info.json)")
    wanted = cfg.policy_config()
    # The policy records the cameras its data was recorded with (None: v1's, see PolicyConfig.cameras).
    cameras = json.loads((cfg.data / "meta" / "info.json").read_text()).get("fvla_cameras")
    wanted = dataclasses.replace(wanted, cameras=cameras)
    if cfg.vision_cache and not wanted.vision_frozen:
        raise TrainingError("--vision-cache trains on a frozen encoder's feature maps: add --set vision_frozen=true "
                            "(usually with --vision-init DIR, a pretrained front end)")
    fingerprint = dataset_fingerprint(cfg.data)
    step_dir, state = _resume_point(cfg, wanted, fingerprint, device)
    if device.type == "cpu":
        check_mkl_dispatch(cfg, state)
    if info.is_main:
        remove_stale_temporaries(out)
    ds = _open_dataset(cfg, wanted)
    run = _Run.build(cfg, info, device, ds, wanted, fingerprint, step_dir, state)
    del state
    if cfg.vision_cache:
        _attach_feature_cache(cfg, info, ds, run.policy)
    _barrier(info)

    start_step = run.start_step
    end_step = min(cfg.steps, cfg.stop_after) if cfg.stop_after is not None else cfg.steps
    log: LossLog | None = None
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / RUN_CONFIG_FILE, json.dumps(run.run_document(command, end_step), indent=1))
        log = LossLog(out / LOSS_CSV, start_step if run.resumed else None)
        logger.info("%s: %s parameters, %d frames (%d episodes), %d steps/epoch, global batch %d on %d "
                    "process(es), device %s, steps %d -> %d", run.policy.config.variant,
                    f"{run.policy.num_parameters():,}", len(ds), len(ds.episodes), run.plan.steps_per_epoch,
                    cfg.batch_size, info.world_size, device, start_step, end_step)

    step = start_step
    saved_at = start_step if run.resumed else None
    bar = None
    if info.is_main and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start_step, desc=f"train {run.policy.config.variant}", unit="step",
                   dynamic_ncols=True, file=sys.stderr)
    batches = iterate_batches(ds, run.plan, start_step, cfg.num_workers, device.type == "cuda")
    run.policy.train()
    with DeferredInterrupt() as interrupt:
        try:
            while step < end_step:
                t_data = time.perf_counter()
                batch = to_device(next(batches), device)
                run.step(batch, step, time.perf_counter() - t_data)
                step += 1
                if bar is not None:
                    bar.update(1)
                if step % cfg.log_every == 0 or step == end_step:
                    run.log_row(step, log, bar)
                if step % cfg.save_every == 0 or step == end_step:
                    run.checkpoint(step)
                    saved_at = step
                if step < end_step and run.agree(interrupt.requested is not None):
                    path = run.checkpoint(step) if saved_at != step else (
                        out / CHECKPOINTS_DIR / step_dir_name(step) if info.is_main else None)
                    raise TrainingInterrupted(step, path, interrupt.name or "a signal on another rank")
        finally:
            batches.close()
            if bar is not None:
                bar.close()

        if saved_at != step:
            run.checkpoint(step)
        result = out / CHECKPOINTS_DIR / step_dir_name(step)
        if step >= cfg.steps:
            if info.is_main:
                run.ema.copy_to(run.policy, run.export)
                run.export.save_pretrained(out / FINAL_DIR)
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
    try:
        return parse_override(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m fvla_drake.train",
        description="Train a policy variant on a LeRobot v3 dataset (AdamW, warm-up + cosine decay, "
                    "EMA, atomic checkpoints, --resume, DDP under torchrun). See docs/policy.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        epilog="example: fvla-train --config forcevla2 --data data/forcevla2_sim --out runs/forcevla2-30000 "
               "--steps 30000 --batch-size 32   (add --resume to continue from runs/.../checkpoints/last)",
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
    p.add_argument("--state-shift", dest="state_shift_m", type=float, default=0.0, metavar="M",
                   help="shift the state's TCP position by up to M m horizontally in training, the action's "
                        "targets kept in place (StateShift; default 0: off)")
    p.add_argument("--frame-cache", default="memmap", choices=("memmap", "lru"), help="the reader's frame cache")
    p.add_argument("--cache-dir", type=Path, default=None, help="memmap cache folder (default DATA/.cache/frames)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="log lines instead of a progress bar")
    p.add_argument("--compile", action="store_true", help="torch.compile the network (the first step compiles)")
    p.add_argument("--attention", default="auto", choices=ATTENTION_KERNELS,
                   help="the training step's attention kernel: auto (by the CPU: math on AVX2-only CPUs, else "
                        "torch's default; a resumed run keeps its checkpoint's), default or math")
    p.add_argument("--precision", default="float32", choices=PRECISIONS,
                   help="the forward pass's arithmetic: float32 (default) or bfloat16 (torch.autocast; weights, "
                        "optimiser and loss stay float32; a resumed run must use its checkpoint's)")
    p.add_argument("--mkl-dispatch", default=mkl_dispatch.choice_from([]), choices=mkl_dispatch.CHOICES,
                   help="how MKL chooses its float32 matrix-product kernels: auto (by the CPU's instruction sets, "
                        "also on AMD CPUs, where MKL's own choice is a generic path; fvla_drake.mkl_dispatch) or "
                        "library (MKL's own choice). Also FVLA_MKL_DISPATCH")
    p.add_argument("--vision-init", type=Path, default=None, metavar="DIR",
                   help="start the encoder from a pretrained front end (python -m fvla_drake.policy.pretrain's --out); "
                        "--set vision_frozen=true keeps it fixed")
    p.add_argument("--vision-cache", action="store_true",
                   help="with a frozen encoder (--set vision_frozen=true): compute its feature maps of every frame "
                        "once (DATA/.cache/features) and train on them, no convolution or image augmentation per step")
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        variant=args.config, data=args.data, out=args.out, steps=args.steps, batch_size=args.batch_size,
        lr=args.lr, warmup=args.warmup, decay_steps=args.decay_steps, final_lr_ratio=args.final_lr_ratio,
        seed=args.seed, save_every=args.save_every, log_every=args.log_every, keep_last=args.keep_last,
        num_workers=args.num_workers, device=args.device, threads=args.threads, resume=args.resume,
        stop_after=args.stop_after, tiny=args.tiny, overrides=dict(args.overrides), augment=args.augment,
        frame_cache=args.frame_cache, cache_dir=args.cache_dir, progress=args.progress, compile=args.compile,
        vision_init=args.vision_init, vision_cache=args.vision_cache, state_shift_m=args.state_shift_m,
        attention=args.attention, precision=args.precision, mkl_dispatch=args.mkl_dispatch,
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
    except TrainingInterrupted as exc:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a further Ctrl-C must not cut the exit short
        logger.warning("%s", exc)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            last = last_checkpoint(args.out)
        except TrainingError:
            last = None
        kept = (f"the newest checkpoint is {last}; continue with the same command and --resume" if last is not None
                else "no checkpoint was written yet; rerun the command to start again")
        logger.warning("interrupted: %s", kept)
        return EXIT_INTERRUPTED
    return 0


if __name__ == "__main__":
    sys.exit(main())
