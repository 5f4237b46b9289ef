"""A frozen front end's feature maps, computed once per dataset (`fvla_drake.train --vision-cache`).

A policy whose conv encoder is frozen (`PolicyConfig.vision_frozen`, typically a front end
pretrained with `fvla_drake.policy.pretrain` and loaded with `--vision-init`) computes the same
conv-stack feature maps for a frame at every epoch. `build_feature_cache` runs the frozen stack
once over every frame of a dataset, each view preprocessed exactly as the policy's processor does
(uint8 -> [-1, 1], resized to `image_size`), and stores the maps [V, C, G, G] of every frame as
float16 in one raw file; `attach_feature_cache` makes the dataset serve them as
``observation.image_features`` in place of the images, which the policy reads through its
encoder's trainable read-out (`ConvVisionEncoder.readout`, `KeypointVisionEncoder.readout`). A
training step then runs no convolution and the loader decodes and augments no image.

What it changes, by construction:
- no image augmentation (the pixels are never seen again in training; the front end's own
  pretraining was augmented);
- the feature maps are rounded to float16 (relative error ~5e-4; `tests/test_feature_cache.py`
  bounds the policy's outputs against the image path);
- nothing at inference: the closed loop renders images and runs the same frozen stack on them.

The cache lives in ``<dataset>/.cache/features/<key>/`` (beside the frame cache), named by a key
that hashes the dataset's frame-cache fingerprint, the frozen weights and the preprocessing, so a
changed dataset or front end never reads stale maps. It is written to a temporary file and renamed
(an interrupted build leaves nothing that could be read), under a file lock (concurrent runs build
it once).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fvla_drake.data.reader import LeRobotV3Dataset
from fvla_drake.policy.processor import IMAGE_FEATURES_KEY, IMAGE_KEY_PREFIX
from fvla_drake.utils.atomic import atomic_write_text, temporary_path

FORMAT = 1
DTYPE = "float16"
FEATURES_FILE = "features.f16"
MANIFEST_FILE = "manifest.json"


class FeatureCacheError(ValueError):
    """The policy or dataset cannot use a feature cache (the message names the fix)."""


@dataclass(frozen=True)
class FeatureCache:
    """One built cache: `path` holds [num_frames, *shape] float16 rows."""

    path: Path
    shape: tuple[int, ...]
    num_frames: int
    key: str


def _frozen_stack(policy) -> torch.nn.Module:
    cfg = policy.config
    if not cfg.vision_frozen:
        raise FeatureCacheError("a feature cache needs a frozen conv encoder: the policy trains its encoder "
                                "(add --set vision_frozen=true, usually with --vision-init DIR)")
    return policy.model.vision.features


def cache_key(ds: LeRobotV3Dataset, policy) -> str:
    """The hash that names a dataset's cache for a policy: the frames, the frozen weights, the
    views and the preprocessing."""
    cfg = policy.config
    h = hashlib.sha256()
    h.update(f"fvla-feature-cache-{FORMAT}-{DTYPE}".encode())
    h.update(ds._fingerprint().encode())
    h.update(json.dumps({"cameras": list(cfg.camera_names), "image_size": cfg.image_size,
                         "channels": list(cfg.vision_channels), "patch": cfg.vision_stem_patch}).encode())
    for name, t in sorted(_frozen_stack(policy).state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:20]


def _views(ds: LeRobotV3Dataset, policy) -> list[str]:
    keys = [IMAGE_KEY_PREFIX + cam for cam in policy.config.camera_names]
    missing = [k for k in keys if k not in ds.video_keys]
    if missing:
        raise FeatureCacheError(f"the dataset {ds.root} has no {missing} (its views: {ds.video_keys}); "
                                "the policy's camera_names must be among them")
    return keys


def _episode_frames(ds: LeRobotV3Dataset, episode_index: int, keys: list[str]) -> dict[str, np.ndarray]:
    """[T, H, W, 3] uint8 per view: from the memmap frame cache when there is one, else decoded."""
    ep = ds.episodes[episode_index]
    if ds.frame_cache == "memmap":
        sl = slice(ep.from_index, ep.from_index + ep.length)
        return {k: ds._memmaps()[k][sl] for k in keys}
    return ds.decode_episode(episode_index)


def build_feature_cache(ds: LeRobotV3Dataset, policy, cache_root: str | Path | None = None,
                        batch_frames: int = 64, progress: bool = False) -> FeatureCache:
    """Make sure the cache of `policy`'s frozen conv stack over `ds` exists; return it.

    Args:
        ds: the training dataset (opened with its frames: the memmap or LRU cache).
        policy: a `ForceVLA2Policy` whose config has ``vision_frozen``.
        cache_root: folder of the caches (default ``<dataset>/.cache/features``).
        batch_frames: frames per forward pass of the stack.
        progress: a progress bar over the episodes.

    Raises:
        FeatureCacheError: the encoder is not frozen, or the dataset lacks a view of the policy.
    """
    stack = _frozen_stack(policy)
    keys = _views(ds, policy)
    cfg = policy.config
    shape = (len(keys), cfg.vision_channels[-1], cfg.vision_grid, cfg.vision_grid)
    key = cache_key(ds, policy)
    folder = Path(cache_root) if cache_root is not None else ds.root / ".cache" / "features"
    folder = folder / key
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FeatureCacheError(f"cannot create the feature cache {folder} ({exc}); give a writable folder") from exc
    cache = FeatureCache(folder / FEATURES_FILE, shape, ds.num_frames, key)

    def valid() -> bool:
        try:
            m = json.loads((folder / MANIFEST_FILE).read_text())
        except (OSError, json.JSONDecodeError):
            return False
        want = ds.num_frames * int(np.prod(shape)) * np.dtype(DTYPE).itemsize
        return (m.get("key") == key and cache.path.is_file() and cache.path.stat().st_size == want)

    if not valid():
        with open(folder / "lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                if not valid():
                    _build(ds, policy, stack, keys, cache, batch_frames, progress)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    return cache


@torch.no_grad()
def _build(ds, policy, stack, keys, cache: FeatureCache, batch_frames: int, progress: bool) -> None:
    folder = cache.path.parent
    with contextlib.suppress(FileNotFoundError):
        (folder / MANIFEST_FILE).unlink()
    tmp = temporary_path(cache.path)
    out = np.memmap(tmp, dtype=DTYPE, mode="w+", shape=(max(cache.num_frames, 1), *cache.shape))
    was_training = stack.training
    stack.eval()
    device = policy.processor.device
    episodes = range(len(ds.episodes))
    if progress:
        from tqdm import tqdm
        episodes = tqdm(episodes, desc="frozen front end: feature maps of every frame", unit="episode")
    try:
        for e in episodes:
            ep = ds.episodes[e]
            frames = _episode_frames(ds, e, keys)
            for a in range(0, ep.length, batch_frames):
                b = min(a + batch_frames, ep.length)
                batch = {k: torch.from_numpy(np.array(frames[k][a:b])).permute(0, 3, 1, 2).to(device)
                         for k in keys}
                images = policy.processor._images(batch)                 # [n, V, 3, S, S], the policy's own
                f = stack(images.flatten(0, 1)).reshape(b - a, *cache.shape)
                out[ep.from_index + a: ep.from_index + b] = f.to("cpu", torch.float16).numpy()
        out.flush()
        del out
        os.replace(tmp, cache.path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    finally:
        stack.train(was_training)
    manifest = {"format": FORMAT, "key": cache.key, "dtype": DTYPE, "num_frames": cache.num_frames,
                "shape": list(cache.shape), "views": keys, "dataset": str(ds.root)}
    atomic_write_text(folder / MANIFEST_FILE, json.dumps(manifest, indent=1))


def attach_feature_cache(ds: LeRobotV3Dataset, policy, cache_root: str | Path | None = None,
                         progress: bool = False) -> FeatureCache:
    """Build (or find) the cache and make `ds` serve it as ``observation.image_features``."""
    cache = build_feature_cache(ds, policy, cache_root, progress=progress)
    ds.attach_frame_features(IMAGE_FEATURES_KEY, cache.path, cache.shape, DTYPE)
    return cache
