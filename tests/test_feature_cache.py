"""fvla_drake.policy.feature_cache and `train --vision-cache`: a frozen encoder's feature maps,
computed once per dataset, stand in for the images and give the policy the same outputs."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from fvla_drake import train as T
from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.reader import LeRobotV3Dataset, collate_samples
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.policy.configuration import tiny_config
from fvla_drake.policy.feature_cache import (FeatureCacheError, attach_feature_cache, build_feature_cache,
                                             cache_key)
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy.processor import IMAGE_FEATURES_KEY, IMAGE_KEY_PREFIX
from fvla_drake.policy.testing import save_front_end

IMAGE = (32, 32)
TASKS = ("press_bottle", "assemble_gears")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("fc") / "ds"
    w = LeRobotV3Writer(root, DatasetSpec(image_shape=IMAGE))
    for i, task in enumerate(TASKS):
        w.write_episode(make_synthetic_episode(task, seed=i, length=36 + i, image_shape=IMAGE), i)
    w.finalize(expected_episodes=len(TASKS))
    return root


def _policy(ds: LeRobotV3Dataset, **kw):
    torch.manual_seed(0)
    cfg = tiny_config("forcevla2", vision_frozen=True, **kw)
    return build_policy(cfg, prompts=sorted(set(ds.force_prompts) | {e.task for e in ds.episodes})).eval()


@pytest.mark.parametrize("readout", [{}, {"vision_readout": "keypoints", "vision_keypoints": 4}])
def test_cached_maps_give_the_image_paths_outputs(dataset, tmp_path, readout):
    torch.set_num_threads(1)
    ds = LeRobotV3Dataset(dataset, verify=False, cache_dir=tmp_path / "frames")
    policy = _policy(ds, **readout)
    idx = [0, 7, 40, 70]
    with_images = collate_samples([ds[i] for i in idx])
    cache = attach_feature_cache(ds, policy, tmp_path / "features")
    with_maps = collate_samples([ds[i] for i in idx])
    assert not any(k.startswith(IMAGE_KEY_PREFIX) for k in with_maps)
    assert with_maps[IMAGE_FEATURES_KEY].dtype == torch.float16
    assert tuple(with_maps[IMAGE_FEATURES_KEY].shape) == (4, *cache.shape)
    cfg = policy.config
    assert cache.shape == (len(cfg.camera_names), cfg.vision_channels[-1], cfg.vision_grid, cfg.vision_grid)
    noise = torch.randn(4, cfg.chunk_size, cfg.model_action_dim, generator=torch.Generator().manual_seed(1))
    a = policy.predict_action_chunk(with_images, noise=noise)
    b = policy.predict_action_chunk(with_maps, noise=noise)
    scale = a["action"].abs().max()
    assert torch.allclose(a["action"], b["action"], atol=2e-3 * float(scale)), (a["action"] - b["action"]).abs().max()
    assert torch.allclose(a["transition"], b["transition"], atol=2e-3)
    # the stored maps are the frozen stack's maps of the processor's images, rounded to float16
    imgs = policy.processor._images(with_images)
    want = policy.model.vision.features(imgs.flatten(0, 1)).reshape(4, *cache.shape)
    assert torch.equal(with_maps[IMAGE_FEATURES_KEY], want.to(torch.float16))


def test_the_cache_is_built_once_named_by_weights_and_rebuilt_when_torn(dataset, tmp_path):
    ds = LeRobotV3Dataset(dataset, verify=False, cache_dir=tmp_path / "frames")
    policy = _policy(ds)
    root = tmp_path / "features"
    first = build_feature_cache(ds, policy, root)
    stamp = os.stat(first.path).st_mtime_ns
    assert build_feature_cache(ds, policy, root).path == first.path and os.stat(first.path).st_mtime_ns == stamp
    manifest = json.loads((first.path.parent / "manifest.json").read_text())
    assert manifest["key"] == first.key and manifest["num_frames"] == ds.num_frames
    # other frozen weights: another cache, never the stale one
    w = policy.model.vision.features[0].weight
    kept = w.detach().clone()
    with torch.no_grad():
        w.add_(0.01)
    assert cache_key(ds, policy) != first.key
    assert build_feature_cache(ds, policy, root).path != first.path
    with torch.no_grad():
        w.copy_(kept)
    # a torn file (the size of an interrupted copy) is rebuilt, not read
    good = first.path.read_bytes()
    first.path.write_bytes(good[: len(good) // 2])
    assert build_feature_cache(ds, policy, root).path.read_bytes() == good
    with pytest.raises(Exception, match="expected"):
        ds.attach_frame_features(IMAGE_FEATURES_KEY, tmp_path / "nothing.f16", first.shape, "float16")


def test_what_cannot_use_a_cache_is_named(dataset, tmp_path):
    ds = LeRobotV3Dataset(dataset, verify=False, cache_dir=tmp_path / "frames")
    trains = build_policy(tiny_config("forcevla2"), prompts=["x"])
    with pytest.raises(FeatureCacheError, match="vision_frozen=true"):
        build_feature_cache(ds, trains, tmp_path / "f")
    sample = collate_samples([ds[0]])
    maps = {k: v for k, v in sample.items() if not k.startswith(IMAGE_KEY_PREFIX)}
    cfg = trains.config
    maps[IMAGE_FEATURES_KEY] = torch.zeros(1, 3, cfg.vision_channels[-1], cfg.vision_grid, cfg.vision_grid)
    with pytest.raises(ValueError, match="vision_frozen"):
        trains.processor.prepare_inputs(maps)
    frozen = _policy(ds)
    maps[IMAGE_FEATURES_KEY] = torch.zeros(1, 3, 5, 2, 2)
    with pytest.raises(ValueError, match="observation.image_features.*must be"):
        frozen.processor.prepare_inputs(maps)


def _cfg(data, out, **kw):
    base = dict(variant="forcevla2", data=data, out=out, tiny=True, steps=4, batch_size=8, warmup=1, save_every=2,
                log_every=1, num_workers=0, device="cpu", progress=False, vision_cache=True,
                overrides={"vision_frozen": True})
    base.update(kw)
    return T.TrainConfig(**base)


def test_train_vision_cache_trains_resumes_exactly_and_keeps_the_encoder(dataset, tmp_path):
    torch.set_num_threads(1)
    cfg = _cfg(dataset, tmp_path / "run", cache_dir=tmp_path / "cache" / "frames")
    assert cfg.augment is False                                   # the cached maps are never augmented
    final = T.train(cfg)
    doc = json.loads((tmp_path / "run" / T.RUN_CONFIG_FILE).read_text())
    assert doc["train"]["vision_cache"] is True and doc["train"]["augment"] is False
    assert list((tmp_path / "cache" / "features").glob("*/features.f16"))
    assert not list((tmp_path / "cache" / "frames").glob("*.u8"))      # no frame cache: each episode decoded once
    # split into two invocations (the second in a DataLoader worker): the same weights, bit for bit
    T.train(_cfg(dataset, tmp_path / "split", cache_dir=tmp_path / "cache" / "frames", stop_after=2))
    T.train(_cfg(dataset, tmp_path / "split", cache_dir=tmp_path / "cache" / "frames", resume=True, num_workers=1))
    a, b = load_file(str(final / "model.safetensors")), load_file(str(tmp_path / "split" / "final" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # the frozen stack is the front end it started from; the read-out trained
    fe = save_front_end(tmp_path / "fe", tiny_config("forcevla2"))
    run = T.train(_cfg(dataset, tmp_path / "from_fe", cache_dir=tmp_path / "cache" / "frames", vision_init=fe, steps=2))
    trained = load_file(str(run / "model.safetensors"))
    for k, v in load_file(str(fe / "front_end.safetensors")).items():
        if k.startswith("vision.features."):
            assert torch.equal(trained[f"model.{k}"], v), k
    assert len(list((tmp_path / "cache" / "features").glob("*/features.f16"))) == 2   # other weights, other maps
    with pytest.raises(T.TrainingError, match="--resume: .*vision_cache"):
        T.train(_cfg(dataset, tmp_path / "split", cache_dir=tmp_path / "cache" / "frames", resume=True,
                     vision_cache=False, steps=6))


def test_train_vision_cache_needs_a_frozen_encoder(dataset, tmp_path):
    with pytest.raises(T.TrainingError, match="vision_frozen=true"):
        T.train(_cfg(dataset, tmp_path / "run", overrides={}))
