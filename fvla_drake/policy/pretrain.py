"""Pretrain the visual front end on the benchmark's own images: the encoder learns where the objects are.

    python -m fvla_drake.policy.pretrain --data data/forcevla2_sim --out runs/front_end [--steps 3000]
        [--batch-size 32] [--lr 1e-3] [--seed 0] [--threads N] [--no-augment] [--keypoints K]

The paper's methods share a pretrained SigLIP / PaliGemma front end; ours is trained from scratch
inside each policy, and the v1 diagnostics found its features localise the gear to ~9 mm, where
the grasp needs ~3 mm (issue 21). This trains the policy's own `ConvVisionEncoder` (the same
channels, stem and token width as `PolicyConfig`) on every frame of a benchmark-v2 dataset to
regress, from the three views' tokens through one linear map, the world positions of the frame's
task objects: every `*.x`, `*.y`, `*.z` field of `observation.environment_state` that applies to
the frame's task (`info.json`'s `fvla_environment_state_tasks`), standardised per field, the
squared error averaged over the fields that apply. The privileged state is a training target
here only, as the brief allows labels; no policy reads it. With `--keypoints K` the encoder is the
spatial-softmax keypoint read-out (`KeypointVisionEncoder`, K tokens a view: each keypoint's
position and descriptor), trained whole, for a policy with that read-out.

The output folder holds `front_end.safetensors` (the encoder's weights: `vision.*`, the names of
`FlowMatchingVLA.vision`), `front_end.json` (its shape settings, the dataset, the fields, the
steps, the losses) and `loss.csv`. `fvla_drake.train --vision-init OUT` starts a policy's encoder
from it (`PolicyConfig.vision_frozen` keeps it fixed). Deterministic on the CPU: the data order,
the augmentations and the initialisation come from `--seed`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

FRONT_END_WEIGHTS = "front_end.safetensors"
FRONT_END_DOC = "front_end.json"
POSITION_SUFFIXES = (".x", ".y", ".z")


class PretrainError(RuntimeError):
    """A pretraining run cannot start or a front end cannot be used; the message says why and what to do."""


@dataclass
class PretrainConfig:
    """Settings of one pretraining run (the CLI's options)."""

    data: Path
    out: Path
    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    """AdamW peak learning rate (linear warm-up over the first 5 % of the steps, cosine to 10 %)."""
    weight_decay: float = 1e-4
    seed: int = 0
    threads: int | None = None
    augment: bool = True
    """The training augmentation (`ImageAugmentation`): the encoder then sees what the policy sees."""
    log_every: int = 100
    keypoints: int = 0
    """0: the grid read-out (`ConvVisionEncoder`, 36 tokens a view); K > 0: the spatial-softmax
    keypoint read-out (`KeypointVisionEncoder`, K tokens a view), trained whole (conv stack, heat
    maps, token projection), for a policy with ``vision_readout="keypoints"``, ``vision_keypoints=K``."""

    def __post_init__(self) -> None:
        self.data, self.out = Path(self.data), Path(self.out)
        if self.keypoints < 0:
            raise PretrainError(f"--keypoints must be >= 0 (0: the grid read-out), got {self.keypoints}")
        if self.steps < 1 or self.batch_size < 1 or not self.lr > 0 or self.log_every < 1:
            raise PretrainError(f"--steps, --batch-size and --log-every must be >= 1 and --lr > 0, got {self.steps}, "
                                f"{self.batch_size}, {self.log_every}, {self.lr}")


def position_targets(ds: Any) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(field names, targets [N, F] float32, applies [N, F] bool) of a dataset: the position
    fields of `observation.environment_state` and, per frame, whether the field belongs to the
    frame's task."""
    from fvla_drake.data.lerobot_v3 import ENVIRONMENT_STATE_TASKS_KEY
    if ds.environment_state is None:
        raise PretrainError(f"{ds.root}: the dataset has no observation.environment_state (benchmark v1, or "
                            "recorded without it); record a benchmark-v2 dataset with fvla_drake.data.generate")
    names = list(ds.environment_state_names)
    fields = [i for i, n in enumerate(names) if n.endswith(POSITION_SUFFIXES)]
    per_task = ds.info.get(ENVIRONMENT_STATE_TASKS_KEY) or {}
    applies_by_task = {task: np.array([names[i] in set(own) for i in fields]) for task, own in per_task.items()}
    applies = np.zeros((len(ds), len(fields)), dtype=bool)
    for ep in ds.episodes:
        if ep.task_name not in applies_by_task:
            raise PretrainError(f"{ds.root}: info.json's {ENVIRONMENT_STATE_TASKS_KEY} does not list task {ep.task_name!r}")
        applies[ep.from_index:ep.from_index + ep.length] = applies_by_task[ep.task_name]
    keep = applies.any(0)
    targets = np.asarray(ds.environment_state, dtype=np.float32)[:, fields][:, keep]
    return [names[i] for i, k in zip(fields, keep) if k], targets, applies[:, keep]


class FrontEndRegressor(nn.Module):
    """The policy's encoder on each view, then one linear map from all views' tokens to the fields."""

    def __init__(self, channels: tuple[int, ...], patch: int, width: int, views: int, tokens_per_view: int,
                 fields: int, keypoints: int = 0):
        super().__init__()
        from fvla_drake.policy.layers import ConvVisionEncoder, KeypointVisionEncoder
        if keypoints:
            self.vision = KeypointVisionEncoder(channels, patch, width, keypoints)
            tokens_per_view = keypoints
        else:
            self.vision = ConvVisionEncoder(channels, patch, width)
        self.head = nn.Linear(views * tokens_per_view * width, fields)

    def forward(self, images: Tensor) -> Tensor:
        """images [B, V, 3, S, S] in [-1, 1] -> standardised field estimates [B, F]."""
        b, v = images.shape[:2]
        z = self.vision(images.flatten(0, 1)).reshape(b, -1)
        return self.head(z)


def _images(batch: dict, cameras: Sequence[str], size: int) -> Tensor:
    """[B, V, 3, size, size] in [-1, 1] from uint8 views, as `PolicyProcessor` prepares them
    (other sizes resized bilinearly with antialiasing)."""
    import torch.nn.functional as F
    views = []
    for cam in cameras:
        img = batch[f"observation.images.{cam}"].to(torch.float32) / 255.0
        if img.shape[-2:] != (size, size):
            img = F.interpolate(img, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
        views.append(img * 2.0 - 1.0)
    return torch.stack(views, dim=1)


def pretrain(cfg: PretrainConfig) -> dict[str, Any]:
    """Run one pretraining; returns the summary written to OUT/front_end.json."""
    from fvla_drake.data.augment import ImageAugmentation
    from fvla_drake.data.reader import LeRobotV3Dataset
    from fvla_drake.policy.configuration import PolicyConfig
    from fvla_drake.utils.atomic import atomic_write_text
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if (cfg.out / FRONT_END_WEIGHTS).exists():
        raise PretrainError(f"--out {cfg.out} already holds a front end; choose another --out")
    try:
        ds = LeRobotV3Dataset(cfg.data, transform=ImageAugmentation() if cfg.augment else None, seed=cfg.seed,
                              verify=False)
    except Exception as exc:      # DatasetError, OSError: name the folder
        raise PretrainError(f"--data {cfg.data}: {exc}") from exc
    names, targets, applies = position_targets(ds)
    n_app = applies.sum(0).clip(min=1)
    mean = (targets * applies).sum(0) / n_app
    std = np.sqrt((((targets - mean) * applies) ** 2).sum(0) / n_app).clip(min=1e-3)
    y_all = torch.from_numpy((targets - mean) / std)
    m_all = torch.from_numpy(applies.astype(np.float32))

    pc = PolicyConfig()
    cameras = list(pc.camera_names)
    torch.manual_seed(cfg.seed)
    model = FrontEndRegressor(pc.vision_channels, pc.vision_stem_patch, pc.vlm_width, len(cameras),
                              pc.vision_grid ** 2, len(names), cfg.keypoints)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    warm = max(1, cfg.steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warm) * (
        0.1 + 0.45 * (1 + math.cos(math.pi * min(1.0, s / cfg.steps)))))
    cfg.out.mkdir(parents=True, exist_ok=True)
    log = (cfg.out / "loss.csv").open("w", newline="")
    writer = csv.writer(log)
    writer.writerow(["step", "loss", "rmse_mm", "step_s"])
    g = torch.Generator().manual_seed(cfg.seed)
    order: list[int] = []
    window, t0, epoch = [], time.perf_counter(), 0
    model.train()
    for step in range(cfg.steps):
        if len(order) < cfg.batch_size:
            ds.set_epoch(epoch)
            order += torch.randperm(len(ds), generator=g).tolist()
            epoch += 1
        idx, order = order[:cfg.batch_size], order[cfg.batch_size:]
        samples = ds.__getitems__(idx)
        images = _images({f"observation.images.{c}": torch.stack([s[f"observation.images.{c}"] for s in samples])
                          for c in cameras}, cameras, pc.image_size)
        y, m = y_all[idx], m_all[idx]
        pred = model(images)
        loss = (((pred - y) ** 2) * m).sum() / m.sum().clamp_min(1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        err_m = ((pred.detach() - y) * torch.from_numpy(std)) ** 2 * m
        window.append((float(loss.detach()), float(err_m.sum() / m.sum().clamp_min(1.0))))
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            losses, sq = zip(*window)
            row = [step + 1, float(np.mean(losses)), 1e3 * math.sqrt(float(np.mean(sq))),
                   (time.perf_counter() - t0) / len(window)]
            writer.writerow(row)
            log.flush()
            print(f"step {row[0]}/{cfg.steps} loss {row[1]:.4f} rmse {row[2]:.1f} mm {row[3]:.2f} s/step", flush=True)
            window, t0 = [], time.perf_counter()
    log.close()
    from safetensors.torch import save_file
    state = {f"vision.{k}": v.detach().clone().contiguous() for k, v in model.vision.state_dict().items()}
    tmp = cfg.out / (FRONT_END_WEIGHTS + ".tmp")
    save_file(state, str(tmp))
    tmp.replace(cfg.out / FRONT_END_WEIGHTS)
    doc = {
        "format": 1,
        "what": "fvla_drake.policy.pretrain: the policy's visual encoder trained to regress task object positions",
        "vision_readout": "keypoints" if cfg.keypoints else "grid", "vision_keypoints": cfg.keypoints or None,
        "vision_channels": list(pc.vision_channels), "vision_stem_patch": pc.vision_stem_patch,
        "vlm_width": pc.vlm_width, "image_size": pc.image_size, "camera_names": cameras,
        "fields": names, "field_mean": mean.tolist(), "field_std": std.tolist(),
        "data": str(cfg.data), "episodes": len(ds.episodes), "frames": len(ds),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
        "final_loss": row[1], "final_rmse_mm": row[2],
    }
    atomic_write_text(cfg.out / FRONT_END_DOC, json.dumps(doc, indent=1) + "\n")
    return doc


def load_front_end(policy: Any, folder: str | Path) -> dict[str, Any]:
    """Copy a pretrained front end (OUT of `pretrain`) into `policy.model.vision`; returns its
    front_end.json. A front end of the policy's own read-out is taken whole (a grid's conv stack and
    token projection; a keypoint front end's conv stack, heat maps and projection, for the same
    number of keypoints); a grid front end into a keypoint read-out (`vision_readout="keypoints"`)
    gives the conv stack, and the heat maps and token projection start fresh on its feature map.
    Raises PretrainError when the folder is not one, a keypoint front end meets another read-out,
    or the shapes differ from the policy's (other channels, stem or width)."""
    from safetensors.torch import load_file
    folder = Path(folder)
    if not (folder / FRONT_END_WEIGHTS).is_file() or not (folder / FRONT_END_DOC).is_file():
        raise PretrainError(f"--vision-init {folder}: no {FRONT_END_WEIGHTS} and {FRONT_END_DOC} there "
                            "(make one with python -m fvla_drake.policy.pretrain)")
    doc = json.loads((folder / FRONT_END_DOC).read_text())
    cfg = policy.config
    readout = doc.get("vision_readout", "grid")          # front ends before the field are grids
    if readout == "keypoints" and (cfg.vision_readout != "keypoints" or cfg.vision_keypoints != doc.get("vision_keypoints")):
        raise PretrainError(f"--vision-init {folder}: a front end pretrained with {doc.get('vision_keypoints')} keypoints a "
                            f"view fits a policy with vision_readout=\"keypoints\" and vision_keypoints="
                            f"{doc.get('vision_keypoints')} (this one: {cfg.vision_readout!r}, {cfg.vision_keypoints})")
    want = {"vision_channels": list(cfg.vision_channels), "vision_stem_patch": cfg.vision_stem_patch,
            "vlm_width": cfg.vlm_width}
    stack_only = cfg.vision_readout == "keypoints" and readout == "grid"
    if stack_only:
        want.pop("vlm_width")                    # the keypoints' own projection is not taken
    have = {k: doc.get(k) for k in want}
    if have != want:
        raise PretrainError(f"--vision-init {folder}: its encoder {have} does not fit the policy's {want} "
                            "(a front end fits a policy with the same vision_channels, vision_stem_patch and, "
                            "unless a grid front end goes into a keypoint read-out, vlm_width)")
    state = load_file(str(folder / FRONT_END_WEIGHTS))
    own = policy.model.vision.state_dict()
    loaded = {k.removeprefix("vision."): v for k, v in state.items()}
    if stack_only:
        loaded = {k: v for k, v in loaded.items() if k.startswith("features.")}
        own = {k: v for k, v in own.items() if k.startswith("features.")}
    if set(loaded) != set(own) or any(loaded[k].shape != own[k].shape for k in own):
        raise PretrainError(f"--vision-init {folder}: {FRONT_END_WEIGHTS}'s tensors do not match the policy's encoder")
    policy.model.vision.load_state_dict(loaded, strict=not stack_only)
    return doc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fvla_drake.policy.pretrain", description=__doc__.splitlines()[0],
                                epilog="example: python -m fvla_drake.policy.pretrain --data data/forcevla2_sim "
                                       "--out runs/front_end --steps 3000")
    p.add_argument("--data", required=True, type=Path, help="a benchmark-v2 dataset (with observation.environment_state)")
    p.add_argument("--out", required=True, type=Path, help="output folder (must not hold a front end yet)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--log-every", type=int, default=100)
    p.add_argument("--no-augment", dest="augment", action="store_false", help="no image augmentation")
    p.add_argument("--keypoints", type=int, default=0, metavar="K",
                   help="pretrain the spatial-softmax keypoint read-out with K keypoints a view (0: the grid)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        doc = pretrain(PretrainConfig(data=args.data, out=args.out, steps=args.steps, batch_size=args.batch_size,
                                      lr=args.lr, seed=args.seed, threads=args.threads, augment=args.augment,
                                      log_every=args.log_every, keypoints=args.keypoints))
    except PretrainError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: doc[k] for k in ("fields", "episodes", "frames", "final_loss", "final_rmse_mm")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
