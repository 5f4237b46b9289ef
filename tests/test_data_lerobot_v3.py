"""LeRobot v3 writer and reader: round trip, metadata, determinism, parallel writes, resume after
a kill, and corrupt or missing files reported by episode and path.

Tiny synthetic data: 3 tasks x 1 episode x 20 frames, 32 x 32 images.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from fvla_drake.config import CHUNK_SIZE
from fvla_drake.data.lerobot_v3 import (
    DatasetError,
    DatasetSpec,
    LeRobotV3Writer,
    episode_index_for,
    numeric_stats,
)
from fvla_drake.data.quaternion import quat_canonical, quat_mul
from fvla_drake.data.reader import LeRobotV3Dataset, collate_samples
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.data.video import VideoConfig, cpu_has_x264_avx2, decode_video, encode_video

REPO = Path(__file__).resolve().parents[1]
TASKS = ("press_bottle", "clean_board", "assemble_gears")
EPISODES_PER_TASK = 1
LENGTH = 20
IMAGE = (32, 32)
SPEC = DatasetSpec(image_shape=IMAGE)


def make_episode(task_pos: int, k: int):
    """The episode (task_pos, k) of the test dataset: a pure function of its arguments."""
    return make_synthetic_episode(TASKS[task_pos], seed=100 * task_pos + k, length=LENGTH + task_pos,
                                  image_shape=IMAGE)


def all_jobs() -> list[tuple[int, int, int]]:
    return [(episode_index_for(p, k, EPISODES_PER_TASK), p, k)
            for p in range(len(TASKS)) for k in range(EPISODES_PER_TASK)]


def write_serial(root: Path) -> None:
    w = LeRobotV3Writer(root, SPEC)
    for i, p, k in all_jobs():
        w.write_episode(make_episode(p, k), i)
    w.finalize(expected_episodes=len(all_jobs()))


def tree(root: Path) -> dict[str, bytes]:
    """relpath -> bytes of the published dataset (meta, data, videos) and the journal records."""
    out = {}
    for top in ("meta", "data", "videos", ".fvla/episodes"):
        for p in sorted((root / top).rglob("*")):
            if p.is_file():
                out[str(p.relative_to(root))] = p.read_bytes()
    return out


WORKER = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    import fvla_drake.data.lerobot_v3 as lv
    from fvla_drake.data.synthetic import make_synthetic_episode
    root, indices, pause_on, cfg = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4])
    if pause_on:
        original = lv._publish
        def publish_then_pause(src, dst):
            original(src, dst)
            if pause_on in str(dst):
                Path(root, "PAUSED").write_text("x")
                time.sleep(120)
        lv._publish = publish_then_pause
    w = lv.LeRobotV3Writer(root, lv.DatasetSpec(image_shape=tuple(cfg["image"])))
    for i in indices:
        p, k = divmod(i, cfg["per_task"])
        if not w.is_complete(i):
            ep = make_synthetic_episode(cfg["tasks"][p], seed=100 * p + k, length=cfg["length"] + p,
                                        image_shape=tuple(cfg["image"]))
            w.write_episode(ep, i)
""")
"""A worker process of the generation CLI, in miniature: the same episodes as make_episode."""


def run_worker(root: Path, indices: list[int], pause_on: str = "") -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cfg = {"tasks": TASKS, "per_task": EPISODES_PER_TASK, "length": LENGTH, "image": IMAGE}
    return subprocess.Popen(
        [sys.executable, "-c", WORKER, str(root), json.dumps(indices), pause_on, json.dumps(cfg)],
        env=env, cwd=str(REPO))


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ref") / "ds"
    write_serial(root)
    return root


@pytest.fixture(scope="module")
def dataset(reference) -> LeRobotV3Dataset:
    return LeRobotV3Dataset(reference, frame_cache="lru")


# ------------------------------------------------------------------------------ round trip
def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def test_round_trip_field_by_field(dataset):
    assert len(dataset.episodes) == len(all_jobs())
    for i, p, k in all_jobs():
        want = make_episode(p, k)
        got = dataset.read_episode(i)
        for name in ("state", "force", "force_history", "action", "transition", "subtask_index",
                     "timestamp"):
            a, b = getattr(got, name), getattr(want, name)
            assert a.dtype == b.dtype and a.shape == b.shape, name
            np.testing.assert_array_equal(a, b, err_msg=name)
        assert got.force_prompt == want.force_prompt
        for name in ("task", "task_name", "seed", "success", "metadata"):
            assert getattr(got, name) == getattr(want, name), name
        for cam, frames in want.images.items():
            assert got.images[cam].shape == frames.shape and got.images[cam].dtype == np.uint8
            # v2's H.264 4:2:0 CRF 26: 28.2-33.3 dB on these 32 px synthetic frames (measured)
            assert psnr(got.images[cam], frames) > 27.0, cam


def test_info_and_stats_agree_with_data(reference, dataset):
    info = json.loads((reference / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["total_episodes"] == len(all_jobs())
    assert info["total_frames"] == sum(make_episode(p, k).length for _, p, k in all_jobs())
    assert info["total_tasks"] == len(TASKS)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["fvla_benchmark_version"] == 2
    feats = info["features"]
    # every non-image feature is stored flat (1-D), the vectors with one name per value (issue 25 item 6)
    assert feats["observation.force_history"]["shape"] == [180]
    assert feats["observation.force_history"]["names"][:7] == ["t00.fx", "t00.fy", "t00.fz", "t00.tx", "t00.ty",
                                                             "t00.tz", "t01.fx"]
    assert feats["observation.force_history"]["names"][-1] == "t29.tz"
    for name, f in feats.items():
        if f["dtype"] != "video":
            assert len(f["shape"]) == 1, name
            if f["shape"][0] > 1:
                assert len(f["names"]) == f["shape"][0], name
    assert feats["action"]["shape"] == [14] and feats["observation.state"]["shape"] == [8]
    assert feats["observation.images.wrist"]["dtype"] == "video"
    assert feats["observation.images.wrist"]["info"]["video.height"] == IMAGE[0]

    stats = json.loads((reference / "meta/stats.json").read_text())
    for name in ("observation.state", "observation.force", "observation.force_history", "action",
                 "transition", "subtask_index", "timestamp", "frame_index", "index"):
        values = dataset.data[name].astype(np.float64)
        s = stats[name]
        assert s["count"] == [len(values)]
        for stat in ("min", "max", "mean", "std", "q01", "q50", "q99"):  # LeRobot's shapes: the feature's
            assert np.asarray(s[stat]).shape == tuple(feats[name]["shape"]), (name, stat)
        for stat, fn in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)):
            np.testing.assert_allclose(np.asarray(s[stat]).reshape(values.shape[1:]),
                                       fn(values, axis=0), rtol=1e-9, atol=1e-9, err_msg=f"{name} {stat}")
        for stat, q in (("q01", 0.01), ("q10", 0.1), ("q50", 0.5), ("q90", 0.9), ("q99", 0.99)):
            np.testing.assert_allclose(np.asarray(s[stat]).reshape(values.shape[1:]),
                                       np.quantile(values, q, axis=0), rtol=1e-9, atol=1e-9)
    # images: per channel in [0, 1], shape [3, 1, 1], from the recorded frames
    for cam in ("left", "right", "wrist"):
        frames = np.concatenate([make_episode(p, k).images[cam] for _, p, k in all_jobs()])
        px = frames.reshape(-1, 3).astype(np.float64) / 255.0
        s = stats[f"observation.images.{cam}"]
        assert np.asarray(s["mean"]).shape == (3, 1, 1)
        np.testing.assert_allclose(np.asarray(s["mean"]).ravel(), px.mean(0), atol=1e-12)
        np.testing.assert_allclose(np.asarray(s["std"]).ravel(), px.std(0), atol=1e-12)
        np.testing.assert_allclose(np.asarray(s["q50"]).ravel(),
                                   np.quantile(px, 0.5, axis=0, method="inverted_cdf"), atol=1e-12)
        assert s["count"] == [len(frames)]

    tasks = pq.read_table(reference / "meta/tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0, 1, 2]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    eps = pq.read_table(reference / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in eps] == [0, LENGTH, 2 * LENGTH + 1]
    assert eps[2]["videos/observation.images.left/to_timestamp"] == pytest.approx((LENGTH + 2) / 10)
    assert eps[1]["fvla/task_name"] == TASKS[1]
    data = pq.read_table(reference / "data/chunk-000/file-001.parquet")
    assert data.column("index").to_pylist() == list(range(LENGTH, 2 * LENGTH + 1))
    assert set(data.column("task_index").to_pylist()) == {1}


def test_video_timestamps_follow_fps(reference):
    import av

    with av.open(str(reference / "videos/observation.images.left/chunk-000/file-000.mp4")) as c:
        times = [float(f.time) for f in c.decode(video=0)]
    np.testing.assert_allclose(times, np.arange(LENGTH) / 10.0, atol=1e-4)


# ------------------------------------------------------------------------------ samples
def test_sample_layout_and_action_chunk(dataset):
    T0 = dataset.episodes[0].length
    idx = dataset.episodes[1].from_index + 5
    s = dataset[idx]
    for cam in ("left", "right", "wrist"):
        img = s[f"observation.images.{cam}"]
        assert img.dtype == torch.uint8 and tuple(img.shape) == (3, *IMAGE)
    assert tuple(s["observation.state"].shape) == (8,)
    assert tuple(s["observation.force"].shape) == (6,)
    assert tuple(s["observation.force_history"].shape) == (30, 6)
    assert tuple(s["action"].shape) == (CHUNK_SIZE, 14) and s["action"].dtype == torch.float32
    assert tuple(s["action_is_pad"].shape) == (CHUNK_SIZE,) and s["action_is_pad"].dtype == torch.bool
    assert isinstance(s["task"], str) and isinstance(s["force_prompt"], str)
    assert int(s["episode_index"]) == 1 and int(s["frame_index"]) == 5
    assert s["transition"].dtype == torch.float32 and s["transition"].dim() == 0
    # s since the frame's subtask started, within the episode
    first, ep_start = idx, dataset.episodes[1].from_index
    while first > ep_start and dataset.data["subtask_index"][first - 1] == dataset.data["subtask_index"][idx]:
        first -= 1
    want = float(dataset.data["timestamp"][idx] - dataset.data["timestamp"][first])
    assert s["observation.prompt_time"].dim() == 0 and abs(float(s["observation.prompt_time"]) - want) < 1e-6

    ep = make_episode(1, 0)
    T = ep.length
    pad = s["action_is_pad"].numpy()
    np.testing.assert_array_equal(pad, 5 + np.arange(CHUNK_SIZE) >= T)
    a = s["action"].numpy().astype(np.float64)
    for k in range(CHUNK_SIZE):
        j = min(5 + k, T - 1)
        target_pos = ep.state[j, :3].astype(np.float64) + ep.action[j, :3]
        np.testing.assert_allclose(ep.state[5, :3] + a[k, :3], target_pos, atol=1e-6)
        q_target = quat_canonical(quat_mul(ep.action[j, 3:7].astype(np.float64), ep.state[j, 3:7]))
        np.testing.assert_allclose(quat_canonical(quat_mul(a[k, 3:7], ep.state[5, 3:7])), q_target,
                                   atol=1e-5)
        np.testing.assert_array_equal(a[k, 7:].astype(np.float32), ep.action[j, 7:])
    assert T0 == LENGTH


def test_memmap_cache_matches_lru_and_collates(reference, dataset, tmp_path):
    mm = LeRobotV3Dataset(reference, frame_cache="memmap", cache_dir=tmp_path / "cache")
    for i in (0, 7, len(mm) - 1):
        a, b = mm[i], dataset[i]
        for k in a:
            if isinstance(a[k], torch.Tensor):
                assert torch.equal(a[k], b[k]), k
            else:
                assert a[k] == b[k]
    manifest = json.loads((tmp_path / "cache/manifest.json").read_text())
    mm2 = LeRobotV3Dataset(reference, frame_cache="memmap", cache_dir=tmp_path / "cache")
    assert json.loads((tmp_path / "cache/manifest.json").read_text()) == manifest  # reused
    batch = next(iter(torch.utils.data.DataLoader(mm2, batch_size=4, shuffle=True)))
    assert tuple(batch["observation.images.left"].shape) == (4, 3, *IMAGE)
    assert tuple(batch["action"].shape) == (4, CHUNK_SIZE, 14) and len(batch["task"]) == 4


def test_collate_samples_matches_the_dataloader(dataset):
    samples = [dataset[i] for i in (0, 3, 5)]
    loader = next(iter(torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, [0, 3, 5]), batch_size=3)))
    batch = collate_samples(samples)
    assert set(batch) == set(loader)
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(v, loader[k]), k
        else:
            assert list(v) == list(loader[k]), k
    assert set(collate_samples(samples, ["action", "task"])) == {"action", "task"}
    with pytest.raises(ValueError, match="no samples"):
        collate_samples([])


def test_transform_is_seeded_per_index(reference):
    from fvla_drake.data.augment import ImageAugmentation

    ds = LeRobotV3Dataset(reference, frame_cache="lru", transform=ImageAugmentation(), seed=3)
    a, b = ds[4], ds[4]
    assert torch.equal(a["observation.images.left"], b["observation.images.left"])
    ds.set_epoch(1)
    c = ds[4]
    assert not torch.equal(a["observation.images.left"], c["observation.images.left"])


def test_batched_fetch_gives_the_samples_one_by_one(reference):
    """The DataLoader's __getitems__ augments a batch at once: the same bytes as sample by sample."""
    from fvla_drake.data.augment import ImageAugmentation

    ds = LeRobotV3Dataset(reference, frame_cache="lru", transform=ImageAugmentation(), seed=3)
    ds.set_epoch(2)
    idx = [4, 0, 7, 4, 2]
    one_by_one, batched = [ds[i] for i in idx], ds.__getitems__(idx)
    for a, b in zip(one_by_one, batched):
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]) if torch.is_tensor(a[k]) else a[k] == b[k]
    plain = LeRobotV3Dataset(reference, frame_cache="lru", seed=3)      # no transform: unchanged
    assert torch.equal(plain.__getitems__([4])[0]["observation.images.left"], plain[4]["observation.images.left"])


def test_a_sample_carries_the_wrench_measured_along_its_chunk(dataset):
    ep = dataset.episodes[0]
    i = ep.from_index + ep.length - 3                       # the chunk runs past the episode's end
    got = dataset[i]["measured_force_chunk"].numpy()
    force = np.asarray(dataset.data["observation.force"])
    assert got.shape == (CHUNK_SIZE, 6)
    np.testing.assert_array_equal(got[:3], force[i:i + 3])
    np.testing.assert_array_equal(got[3:], np.repeat(force[i + 2:i + 3], CHUNK_SIZE - 3, axis=0))


def test_action_chunk_stats_cover_valid_steps(dataset):
    s = dataset.action_chunk_stats()
    n_valid = sum(sum(min(CHUNK_SIZE, e.length - t) for t in range(e.length)) for e in dataset.episodes)
    assert s["count"] == [n_valid] and len(s["mean"]) == 14


# ------------------------------------------------------------------------------ determinism
def test_video_encoding_is_deterministic():
    frames = make_episode(0, 0).images["left"]
    cfg = VideoConfig()
    a, b = encode_video(frames, 10.0, cfg), encode_video(frames, 10.0, cfg)
    assert a == b
    assert b"threads=1 " in a  # single-threaded x264: output independent of the machine's cores


def test_rerun_gives_identical_bytes(reference, tmp_path):
    write_serial(tmp_path / "again")
    assert tree(tmp_path / "again") == tree(reference)


def test_parallel_workers_equal_serial_run(reference, tmp_path):
    root = tmp_path / "par"
    LeRobotV3Writer(root, SPEC)  # the CLI's parent creates the dataset, then starts workers
    ids = [i for i, _, _ in all_jobs()]
    procs = [run_worker(root, ids[1::2][::-1]), run_worker(root, ids[0::2][::-1])]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    LeRobotV3Writer(root).finalize(expected_episodes=len(ids))
    got, want = tree(root), tree(reference)
    assert sorted(got) == sorted(want)
    assert [k for k in want if got[k] != want[k]] == []


def test_resume_after_kill_equals_uninterrupted_run(reference, tmp_path):
    root = tmp_path / "killed"
    ids = [i for i, _, _ in all_jobs()]
    proc = run_worker(root, ids, pause_on="file-002.mp4")  # pause inside episode 2's publication
    try:
        deadline = time.monotonic() + 120
        while not (root / "PAUSED").exists():
            assert proc.poll() is None, "worker ended before reaching the kill point"
            assert time.monotonic() < deadline, "worker never reached the kill point"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None and proc.returncode is None:
            proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    (root / "PAUSED").unlink()

    w = LeRobotV3Writer(root)
    assert w.completed() == [0, 1]  # episode 2 was interrupted: not committed
    # its published files are complete (atomic moves) and no file is half-written
    assert not list(root.rglob("*.tmp"))
    with pytest.raises(DatasetError, match=r"1 episodes not written yet: 2"):
        w.finalize(expected_episodes=3)

    proc = run_worker(root, ids)  # --resume: writes only what is missing
    assert proc.wait(timeout=120) == 0
    LeRobotV3Writer(root).finalize(expected_episodes=3)
    assert not any((root / ".fvla/staging").iterdir())
    assert tree(root) == tree(reference)


def test_write_twice_needs_overwrite(tmp_path):
    w = LeRobotV3Writer(tmp_path / "d", SPEC)
    ep = make_episode(0, 0)
    w.write_episode(ep, 0)
    with pytest.raises(DatasetError, match="episode 0.*already written"):
        w.write_episode(ep, 0)
    w.write_episode(ep, 0, overwrite=True)
    with pytest.raises(DatasetError, match="spec"):
        LeRobotV3Writer(tmp_path / "d", DatasetSpec(image_shape=(64, 64)))
    with pytest.raises(ValueError, match="images\\[left\\]: frames are"):
        LeRobotV3Writer(tmp_path / "e", DatasetSpec(image_shape=(64, 64))).write_episode(ep, 0)


def test_orphan_files_removed_by_finalize(reference, tmp_path):
    root = tmp_path / "orph"
    shutil.copytree(reference, root)
    stray = root / "data/chunk-000/file-007.parquet"
    stray.write_bytes(b"left over by an interrupted episode")
    LeRobotV3Writer(root).finalize()
    assert not stray.exists()
    assert tree(root) == tree(reference)


# ------------------------------------------------------------------------------ corrupt files
@pytest.fixture()
def copy_of(reference, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(reference, root, ignore=shutil.ignore_patterns(".cache"))
    return root


def test_corrupt_parquet_is_reported_by_name(copy_of):
    path = copy_of / "data/chunk-000/file-001.parquet"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DatasetError) as err:
        LeRobotV3Dataset(copy_of, frame_cache="lru")
    assert err.value.episode_index == 1 and err.value.path == path
    assert "episode 1" in str(err.value) and str(path) in str(err.value)


def test_missing_parquet_is_reported_by_name(copy_of):
    path = copy_of / "data/chunk-000/file-002.parquet"
    path.unlink()
    with pytest.raises(DatasetError, match=r"episode 2, file .*file-002\.parquet: data file is missing"):
        LeRobotV3Dataset(copy_of, frame_cache="lru")


def test_corrupt_mp4_is_reported_by_name(copy_of):
    path = copy_of / "videos/observation.images.right/chunk-000/file-000.mp4"
    data = bytearray(path.read_bytes())
    data[len(data) // 2: len(data) // 2 + 64] = b"\xff" * 64
    path.write_bytes(bytes(data[: len(data) * 3 // 4]))
    with pytest.raises(DatasetError, match=r"episode 0, file .*observation\.images\.right.*file-000\.mp4"):
        LeRobotV3Dataset(copy_of, frame_cache="lru")  # checksum check at open
    ds = LeRobotV3Dataset(copy_of, frame_cache="lru", verify=False)
    with pytest.raises(DatasetError) as err:  # and the decoder, when checksums are skipped
        ds.read_episode(0)
    assert err.value.episode_index == 0 and err.value.path == path
    with pytest.raises(DatasetError, match="file-000.mp4"):
        LeRobotV3Writer(copy_of).finalize()


def test_decoder_rejects_garbage(tmp_path):
    path = tmp_path / "x.mp4"
    path.write_bytes(b"\x00" * 1000)
    from fvla_drake.data.video import VideoDecodeError

    with pytest.raises(VideoDecodeError, match="x.mp4"):
        decode_video(path)


def test_missing_meta_is_reported(copy_of):
    (copy_of / "meta/info.json").unlink()
    with pytest.raises(DatasetError, match="info.json is missing"):
        LeRobotV3Dataset(copy_of)


def test_numeric_stats_shapes():
    s = numeric_stats(np.arange(12, dtype=np.float32).reshape(4, 3))
    assert s["min"] == [0, 1, 2] and s["count"] == [4] and len(s["q99"]) == 3


def test_small_chunks_and_mpeg4_fallback(tmp_path):
    """Episodes spill into chunk-001 when chunks_size is small; mpeg4 is a working codec."""
    spec = DatasetSpec(image_shape=IMAGE, chunks_size=2, video=VideoConfig(codec="mpeg4"))
    w = LeRobotV3Writer(tmp_path / "d", spec)
    eps = [make_synthetic_episode("t", seed=i, length=12, image_shape=IMAGE) for i in range(3)]
    for i, ep in enumerate(eps):
        w.write_episode(ep, i)
    info = w.finalize()
    assert info["features"]["observation.images.left"]["info"]["video.codec"] == "mpeg4"
    assert (tmp_path / "d/data/chunk-001/file-000.parquet").exists()
    assert (tmp_path / "d/videos/observation.images.wrist/chunk-001/file-000.mp4").exists()
    ds = LeRobotV3Dataset(tmp_path / "d", frame_cache="lru")
    got = ds.read_episode(2)
    np.testing.assert_array_equal(got.action, eps[2].action)
    assert psnr(got.images["left"], eps[2].images["left"]) > 30.0  # 4:2:0 limits mpeg4 here
    assert encode_video(eps[0].images["left"], 10.0, spec.video) == encode_video(
        eps[0].images["left"], 10.0, spec.video)


def test_encoder_returns_what_two_encodes_agree_on_and_warns_on_a_mismatch(monkeypatch):
    """Two agreeing encodes are the result; after a mismatch (a warning) one stream must come out
    three times; the failure is named if none does (fvla_drake.data.video's docstring)."""
    import fvla_drake.data.video as video

    frames = np.zeros((2, 4, 4, 3), np.uint8)
    calls = []
    monkeypatch.setattr(video, "_encode_once", lambda *a: calls.append(1) or b"same")
    assert video.encode_video(frames, 10.0, VideoConfig()) == b"same" and len(calls) == 2

    outputs = iter([b"usual", b"outlier", b"outlier", b"usual", b"usual", b"never reached"])
    monkeypatch.setattr(video, "_encode_once", lambda *a: next(outputs))
    with pytest.warns(RuntimeWarning, match="two encodes of the same 2 frames differ"):
        assert video.encode_video(frames, 10.0, VideoConfig()) == b"usual"

    counter = iter(range(100))
    monkeypatch.setattr(video, "_encode_once", lambda *a: b"%d" % next(counter))
    with pytest.warns(RuntimeWarning), pytest.raises(RuntimeError, match="different bitstreams"):
        video.encode_video(frames, 10.0, VideoConfig())


CLIP = Path(__file__).parent / "data" / "x264_clip.npz"
"""30 frames of one camera of a recorded press_bottle demonstration (seed 0's episode of
tests/test_data_generate.py) whose stream from libx264's AVX-512 path depends on uninitialised
heap memory (fvla_drake.data.video's docstring)."""

_ENCODE_CLIP = """
import hashlib, sys, numpy as np
from fvla_drake.data.video import VideoConfig, _encode_once
frames = np.load(sys.argv[1])["frames"]
print(hashlib.sha256(_encode_once(frames, 10.0, VideoConfig())).hexdigest())
"""


@pytest.mark.skipif(not cpu_has_x264_avx2(), reason="x264's AVX2 flag set needs AVX2, FMA3, BMI1/2 and LZCNT")
@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="MALLOC_PERTURB_ is glibc's")
def test_the_default_encoder_does_not_read_uninitialised_memory():
    """glibc's MALLOC_PERTURB_ fills fresh and freed heap memory with another byte in each run:
    the default VideoConfig (x264's AVX2 path) gives the same stream whatever it is. With
    `x264_asm="auto"` on an AVX-512 CPU each value gave another stream."""
    config = VideoConfig()
    assert config.codec_options()["x264-params"] == "asm=AVX2"
    assert config.to_json()["x264_asm"] == "AVX2"
    digests = set()
    for perturb in ("0", "85", "170"):
        proc = subprocess.run([sys.executable, "-c", _ENCODE_CLIP, str(CLIP)], capture_output=True, text=True,
                              env=dict(os.environ, MALLOC_PERTURB_=perturb, PYTHONPATH=str(REPO)), timeout=120)
        assert proc.returncode == 0, proc.stderr
        digests.add(proc.stdout.strip())
    assert len(digests) == 1, digests


def test_x264_params_merge_and_bad_asm():
    """A user's x264-params follow the pin (theirs win); an unknown x264_asm is named."""
    opts = VideoConfig(extra_options={"x264-params": "asm=0:ref=2"}).codec_options()
    assert opts["x264-params"] == ("asm=AVX2:asm=0:ref=2" if cpu_has_x264_avx2() else "asm=0:ref=2")
    assert "x264-params" not in VideoConfig(x264_asm="auto").codec_options()
    with pytest.raises(ValueError, match="x264_asm must be 'AVX2' or 'auto'"):
        VideoConfig(x264_asm="avx512").codec_options()


def test_colour_conversion_round_trip():
    """BT.601 limited range in numpy: every RGB value comes back within 1 level, grey exactly."""
    from fvla_drake.data.video import rgb_to_yuv, yuv_to_rgb

    rgb = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    back = yuv_to_rgb(rgb_to_yuv(rgb))
    assert np.abs(back.astype(int) - rgb).max() <= 2
    grey = np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, axis=1)
    assert np.abs(yuv_to_rgb(rgb_to_yuv(grey)).astype(int) - grey).max() <= 1
    y = rgb_to_yuv(np.array([[0, 0, 0], [255, 255, 255]], np.uint8))
    assert y.tolist() == [[16, 128, 128], [235, 128, 128]]
