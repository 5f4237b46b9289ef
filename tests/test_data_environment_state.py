"""Benchmark v2's dataset layout (issue 25 items 5, 6): observation.environment_state (privileged
labels that no model is fed), every non-image feature flat, and a v1 dataset refused by name."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fvla_drake.benchmark import BENCHMARK_VERSION, V1_COMMIT
from fvla_drake.data.environment_state import environment_state_layout, scatter
from fvla_drake.data.lerobot_v3 import ENVIRONMENT_STATE_KEY, DatasetError, DatasetSpec, LeRobotV3Writer
from fvla_drake.data.reader import LeRobotV3Dataset
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.tasks import TASK_NAMES, get_task

IMAGE = (32, 32)
NAMES = ("gear.x", "gear.qw", "dirt.markers_left", "bottle.z")
PER_TASK = (("press_bottle", ("bottle.z",)), ("assemble_gears", ("gear.x", "gear.qw")))
SPEC = DatasetSpec(image_shape=IMAGE, environment_state_names=NAMES, environment_state_tasks=PER_TASK)


def _episode(task: str, seed: int, with_state: bool = True):
    ep = make_synthetic_episode(task, seed=seed, length=12, image_shape=IMAGE)
    if with_state:
        fields = dict(PER_TASK)[task]
        values = np.random.default_rng(seed).normal(size=(ep.length, len(fields)))
        ep.environment_state = scatter(values, fields, NAMES)
    return ep


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("env") / "ds"
    w = LeRobotV3Writer(root, SPEC)
    w.write_episode(_episode("press_bottle", 1), 0)
    w.write_episode(_episode("assemble_gears", 2), 1)
    w.finalize()
    return root


def test_every_task_names_its_fields_and_the_union_holds_each_once():
    union, per_task = environment_state_layout()
    assert [t for t, _ in per_task] == list(TASK_NAMES)
    assert len(set(union)) == len(union)
    for task, fields in per_task:
        assert fields and set(fields) <= set(union), task
        assert all("." in f for f in fields), task          # self-describing: object.quantity
    assert {"gear.x", "gear.qz", "shaft.key_yaw", "bottle.z", "plate.qw", "board.x", "vase.x",
            "dirt.markers_left"} <= set(union)
    out = scatter(np.array([[1.0, 2.0]]), ("gear.qw", "gear.x"), NAMES)
    np.testing.assert_array_equal(out, [[2.0, 1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="not in the dataset's names"):
        scatter(np.zeros((1, 1)), ("shaft.x",), NAMES)


def test_environment_state_is_stored_named_and_read_back_but_never_a_sample_input(dataset):
    info = json.loads((dataset / "meta/info.json").read_text())
    assert info["fvla_benchmark_version"] == BENCHMARK_VERSION
    f = info["features"][ENVIRONMENT_STATE_KEY]
    assert f == {"dtype": "float32", "shape": [len(NAMES)], "names": list(NAMES)}
    assert info["fvla_environment_state_tasks"] == {t: list(n) for t, n in PER_TASK}
    stats = json.loads((dataset / "meta/stats.json").read_text())[ENVIRONMENT_STATE_KEY]
    assert np.asarray(stats["mean"]).shape == (len(NAMES),)

    ds = LeRobotV3Dataset(dataset, frame_cache="lru")
    assert ds.environment_state_names == list(NAMES)
    for i, task in enumerate(("press_bottle", "assemble_gears")):
        np.testing.assert_array_equal(ds.read_episode(i).environment_state, _episode(task, i + 1).environment_state)
    sample = ds[3]
    assert ENVIRONMENT_STATE_KEY not in sample
    assert not any("environment" in k for k in sample)
    assert tuple(sample["observation.force_history"].shape) == (30, 6)    # stored flat, the model's shape


def test_an_episode_without_the_spec_s_environment_state_is_refused(tmp_path):
    w = LeRobotV3Writer(tmp_path / "ds", SPEC)
    with pytest.raises(ValueError, match="environment_state: missing"):
        w.write_episode(_episode("press_bottle", 1, with_state=False), 0)
    plain = LeRobotV3Writer(tmp_path / "plain", DatasetSpec(image_shape=IMAGE))
    with pytest.raises(ValueError, match="names no environment-state fields"):
        plain.write_episode(_episode("press_bottle", 1), 0)


def _rewrite_info(root: Path, edit) -> None:
    """Edit meta/info.json and keep meta/fvla_checksums.json consistent (as the writer would)."""
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    edit(info)
    data = (json.dumps(info, indent=2) + "\n").encode()
    path.write_bytes(data)
    sums_path = root / "meta/fvla_checksums.json"
    sums = json.loads(sums_path.read_text())
    sums["files"]["meta/info.json"] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    sums_path.write_text(json.dumps(sums, indent=2) + "\n")


def test_a_v1_dataset_gets_a_clear_error_naming_its_version(dataset, tmp_path):
    import shutil
    root = tmp_path / "v1"
    shutil.copytree(dataset, root)
    def as_v1(info):           # what v1 wrote: no version, the force history as [30, 6]
        info.pop("fvla_benchmark_version")
        info["features"]["observation.force_history"].update(shape=[30, 6], names=["sample", "axis"])
    _rewrite_info(root, as_v1)
    with pytest.raises(DatasetError, match=r"benchmark v1 dataset .*v2 datasets.*" + V1_COMMIT[:7]):
        LeRobotV3Dataset(root, frame_cache="lru")
    _rewrite_info(root, lambda info: info.update(fvla_benchmark_version=3))
    with pytest.raises(DatasetError, match="benchmark v3 dataset"):
        LeRobotV3Dataset(root, frame_cache="lru")


def test_a_v2_dataset_whose_info_lost_the_version_key_is_still_v2(dataset, tmp_path):
    """LeRobot's editing tools rewrite info.json without the keys they do not know."""
    import shutil
    root = tmp_path / "edited"
    shutil.copytree(dataset, root)
    _rewrite_info(root, lambda info: info.pop("fvla_benchmark_version"))
    assert len(LeRobotV3Dataset(root, frame_cache="lru").episodes) == 2


def test_the_processor_never_reads_the_environment_state():
    """A batch with NaN privileged labels gives the same network inputs as one without them."""
    from fvla_drake.policy import build_policy
    from fvla_drake.policy.configuration import VARIANTS, tiny_config
    from fvla_drake.policy.testing import synthetic_batch

    for variant in VARIANTS:
        cfg = tiny_config(variant)
        policy = build_policy(cfg, prompts=["a task", "a force prompt"])
        batch = synthetic_batch(cfg, 2, torch.Generator().manual_seed(0))
        poisoned = dict(batch, **{ENVIRONMENT_STATE_KEY: torch.full((2, 47), float("nan"))})
        a, b = policy.processor.prepare_inputs(batch), policy.processor.prepare_inputs(poisoned)
        for field in a.__dataclass_fields__:
            x, y = getattr(a, field), getattr(b, field)
            if isinstance(x, torch.Tensor):
                torch.testing.assert_close(x, y, msg=f"{variant}: {field}")


def test_the_processor_reshapes_the_flat_force_history():
    from fvla_drake.policy import build_policy
    from fvla_drake.policy.configuration import VARIANTS, tiny_config
    from fvla_drake.policy.testing import synthetic_batch

    variants = [v for v in VARIANTS if tiny_config(v).uses_force_history]
    assert variants
    for variant in variants:
        cfg = tiny_config(variant)
        policy = build_policy(cfg, prompts=["a task", "a force prompt"])
        batch = synthetic_batch(cfg, 2, torch.Generator().manual_seed(0))
        flat = dict(batch, **{"observation.force_history": batch["observation.force_history"].reshape(2, -1)})
        torch.testing.assert_close(policy.processor.prepare_inputs(flat).force_history,
                                   policy.processor.prepare_inputs(batch).force_history)
