"""Training reader of our LeRobot v3.0 datasets: validated metadata, random access to samples.

A sample is the observation at frame t and the action chunk t .. t+H-1 (H = CHUNK_SIZE = 30)
re-expressed relative to the state at t (docs/conventions.md, "delta actions"):

    pos part:  target_pos(t+k) - pos(t)        = dp(t+k) + pos(t+k) - pos(t)
    rot part:  q_target(t+k) * conj(q(t))      = dq(t+k) * q(t+k) * conj(q(t)), w >= 0
    force and gripper targets: unchanged (absolute)

Steps past the episode's end repeat its last action (re-expressed the same way, i.e. "hold the
last target") and are flagged in `action_is_pad`.

Frames: decoding mp4 per sample is far too slow for random access, and the full dataset's
decoded frames (1000 episodes x 250 frames x 3 views x 96 x 96 x 3 B = 20.7 GB) do not fit the
8 GB memory budget. Two caches, chosen by `frame_cache`:

- "memmap" (default, for training): every video is decoded once into one uint8 file per camera,
  `[total_frames, H, W, 3]`, in `cache_dir` (default `<root>/.cache/frames`), and read through
  `np.memmap`. A sample copies 3 x 27 KB; the process's own (anonymous) memory stays at the
  numeric arrays (~0.9 KB per frame, ~0.25 GB for 250 K frames); the mapped pages are
  reclaimable page cache that the kernel shares between DataLoader workers and evicts under
  pressure. The cache is keyed by a fingerprint of meta/ and rebuilt when the dataset changes.
- "lru": episodes are decoded on first use and kept in an LRU cache of at most `lru_bytes`
  bytes. No disk writes; right for small datasets, evaluation and tests.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset

from fvla_drake.benchmark import BENCHMARK_VERSION, V1_COMMIT
from fvla_drake.config import CAMERA_NAMES, CHUNK_SIZE
from fvla_drake.data.episode import Episode, prompt_time
from fvla_drake.data.lerobot_v3 import (
    BENCHMARK_VERSION_KEY,
    CHECKSUMS_PATH,
    ENVIRONMENT_STATE_KEY,
    ENVIRONMENT_STATE_TASKS_KEY,
    MODEL_SHAPES,
    CODEBASE_VERSION,
    DATA_SCHEMA,
    INFO_PATH,
    NUMERIC_FEATURES,
    REPAIR_HINT,
    STATS_PATH,
    TASKS_PATH,
    DatasetError,
    column_to_numpy,
    image_key,
    sha256_file,
)
from fvla_drake.data.quaternion import quat_canonical, quat_conj, quat_mul
from fvla_drake.data.video import VideoDecodeError, decode_video
from fvla_drake.utils.atomic import atomic_write_text, temporary_path

REQUIRED_FEATURES: dict[str, tuple[str, tuple[int, ...]]] = {
    k: NUMERIC_FEATURES[k]
    for k in ("observation.state", "observation.force", "observation.force_history", "action",
              "transition", "subtask_index", "timestamp", "frame_index", "episode_index",
              "index", "task_index")
}
_CACHE_FORMAT = 1


@dataclass(frozen=True)
class EpisodeInfo:
    """One row of meta/episodes: where an episode lies and what it is."""

    episode_index: int
    length: int
    from_index: int
    """Dataset-wide index of its first frame."""
    task: str
    task_name: str
    seed: int
    success: bool
    metadata: dict
    data_path: Path
    video_paths: dict[str, Path]
    video_sha256: dict[str, str]


def reexpress_action_chunk(
    actions: np.ndarray, states: np.ndarray, state_t: np.ndarray
) -> np.ndarray:
    """Re-express stored per-frame actions relative to the state at the chunk's first frame.

    Args:
        actions: [..., H, 14] stored actions at frames t+k, each relative to the state at t+k.
        states: [..., H, 8] states at frames t+k.
        state_t: [..., 8] state at frame t.

    Returns:
        [..., H, 14] float32: `[target_pos - pos(t), q_target * conj(q(t)) (w >= 0), f, gripper]`.
    """
    a = np.asarray(actions, dtype=np.float64)
    s = np.asarray(states, dtype=np.float64)
    s0 = np.asarray(state_t, dtype=np.float64)[..., None, :]
    out = a.copy()
    out[..., 0:3] = a[..., 0:3] + s[..., 0:3] - s0[..., 0:3]
    q_target = quat_mul(a[..., 3:7], s[..., 3:7])
    q = quat_mul(q_target, quat_conj(s0[..., 3:7]))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    out[..., 3:7] = quat_canonical(q)
    return out.astype(np.float32)


def collate_samples(samples: list[dict], keys: list[str] | None = None) -> dict:
    """A batch from dataset samples: tensors stacked on a new leading dim, anything else (the
    task prompt, the episode's task name) kept as a list. `keys` picks a subset (default: all)."""
    if not samples:
        raise ValueError("collate_samples: no samples")
    return {k: (torch.stack([s[k] for s in samples]) if isinstance(samples[0][k], torch.Tensor)
                else [s[k] for s in samples]) for k in (keys if keys is not None else samples[0])}


def dataset_version(info: dict) -> int:
    """The benchmark version of a dataset from its meta/info.json: `fvla_benchmark_version`, or
    where that is absent, from the layout: a 2-D `observation.force_history` is v1 (which wrote no
    version), a flat one v2 (LeRobot's editing tools rewrite info.json without keys they do not know)."""
    if BENCHMARK_VERSION_KEY in info:
        return info[BENCHMARK_VERSION_KEY]
    shape = (info.get("features", {}).get("observation.force_history") or {}).get("shape")
    return 1 if shape is not None and len(shape) == 2 else BENCHMARK_VERSION


class LeRobotV3Dataset(Dataset):
    """Random-access training samples of a finalized dataset (see the module docstring).

    `ds[i]` is the sample at dataset-wide frame i, a dict of torch tensors:

    | key | shape | dtype |
    |---|---|---|
    | observation.images.{left,right,wrist} | [3, H, W] | uint8 |
    | observation.state | [8] | float32 |
    | observation.force | [6] | float32 (N, Nm) |
    | observation.force_history | [30, 6] | float32 (stored flat, 180 values; reshaped here) |
    | observation.prompt_time | [] | float32 (s since the current force prompt started) |
    | action | [H_chunk, 14] | float32, relative to the state at t |
    | action_is_pad | [H_chunk] | bool |
    | measured_force_chunk | [H_chunk, 6] | float32 (N, Nm): observation.force at the chunk's frames (the last frame repeated past the episode's end): a label (ACP's), never a policy input |
    | transition | [] | float32 |
    | subtask_index, episode_index, frame_index, index, task_index | [] | int64 |
    | timestamp | [] | float32 (s) |
    | task, force_prompt | str | |

    `observation.environment_state` (the privileged labels, when the dataset has them) is never
    in a sample: it is `self.environment_state` [N, E] with `environment_state_names`, for
    analysis and label heads that read it on purpose.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        chunk_size: int = CHUNK_SIZE,
        frame_cache: str = "memmap",
        cache_dir: str | Path | None = None,
        lru_bytes: int = 2 << 30,
        transform: Callable[..., dict] | None = None,
        seed: int = 0,
        verify: bool = True,
        load_frames: bool = True,
    ):
        """Open and validate a dataset.

        Args:
            root: dataset directory (with meta/, data/, videos/).
            chunk_size: action horizon H of a sample.
            frame_cache: "memmap" or "lru" (see the module docstring).
            cache_dir: where the memmap cache lives (default `<root>/.cache/frames`).
            lru_bytes: byte budget of the "lru" cache.
            transform: applied to each sample as `transform(sample, generator=g)`, with `g` a
                torch.Generator seeded from (seed, epoch, index), so augmentation is
                reproducible whatever the DataLoader's worker split (see `set_epoch`).
            seed: base seed of the transform's generators.
            verify: also check every video file's SHA-256 (catches corrupt or replaced files
                at open time; about 1 s per GB). The data and meta files are always checked
                against meta/fvla_checksums.json when the dataset has one (they are small).
            load_frames: False skips frames altogether (numeric data only, e.g. statistics);
                image keys are then absent from samples.

        Raises:
            DatasetError: naming the episode and file that is missing, corrupt or inconsistent.
        """
        self.root = Path(root)
        self.chunk_size = int(chunk_size)
        self.transform = transform
        self.seed = int(seed)
        self.epoch = 0
        self.load_frames = load_frames
        if frame_cache not in ("memmap", "lru"):
            raise ValueError(f"frame_cache must be 'memmap' or 'lru', got {frame_cache!r}")
        self.frame_cache = frame_cache
        self.lru_bytes = int(lru_bytes)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self.root / ".cache" / "frames"

        self.checksums = self._load_checksums()
        """relpath -> {"sha256", "bytes"} of meta/fvla_checksums.json ({} for datasets without it)."""
        self._check_files({rel: None for rel in self.checksums if rel.startswith("meta/")})
        self.info = self._load_info()
        self.fps = float(self.info["fps"])
        self.video_keys = [k for k, v in self.info["features"].items() if v["dtype"] == "video"]
        self.cameras = [k.removeprefix("observation.images.") for k in self.video_keys]
        self.image_shapes = {k: tuple(self.info["features"][k]["shape"]) for k in self.video_keys}
        env = self.info["features"].get(ENVIRONMENT_STATE_KEY)
        self.environment_state_names: list[str] = list(env["names"]) if env else []
        """The fields of `observation.environment_state` ([] when the dataset has none)."""
        self.environment_state_tasks: dict[str, list[str]] = dict(self.info.get(ENVIRONMENT_STATE_TASKS_KEY, {}))
        """Per task name, the fields that apply to it (the others are 0 in its frames)."""
        self.tasks = self._load_tasks()
        self.episodes = self._load_episodes()
        owners: dict[str, int | None] = {}
        for ep in self.episodes:
            owners[ep.data_path.relative_to(self.root).as_posix()] = ep.episode_index
            if verify:
                owners.update({p.relative_to(self.root).as_posix(): ep.episode_index for p in ep.video_paths.values()})
        self._check_files(owners)
        self._ep_from = np.array([e.from_index for e in self.episodes], dtype=np.int64)
        self._ep_len = np.array([e.length for e in self.episodes], dtype=np.int64)
        self.num_frames = int(self._ep_len.sum())
        if self.num_frames != int(self.info["total_frames"]):
            raise DatasetError(f"episodes hold {self.num_frames} frames, info.json says "
                               f"{self.info['total_frames']}", path=self.root / INFO_PATH)
        self._load_numeric()
        starts = np.zeros(self.num_frames, dtype=bool)
        starts[self._ep_from[self._ep_len > 0]] = True
        self.prompt_time = prompt_time(self.data["subtask_index"], self.data["timestamp"], starts)
        """[N] float32: s since the current force prompt started (`observation.prompt_time`)."""
        if verify and not self.checksums:
            self.verify_videos()
        self._mm: dict[str, np.memmap] | None = None
        self._features: tuple[str, Path, tuple[int, ...], str] | None = None
        self._features_mm: np.memmap | None = None
        self._lru: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._lru_used = 0
        if load_frames and frame_cache == "memmap":
            self.build_frame_cache()

    # ------------------------------------------------------------------ metadata
    def _load_checksums(self) -> dict[str, dict]:
        path = self.root / CHECKSUMS_PATH
        if not path.exists():
            return {}
        try:
            doc = json.loads(path.read_text())
            files = doc["files"]
            if doc.get("algorithm") != "sha256" or not all(
                    isinstance(v.get("sha256"), str) and isinstance(v.get("bytes"), int) for v in files.values()):
                raise ValueError("not a list of sha256 and bytes per file")
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise DatasetError(f"unreadable ({exc}); {REPAIR_HINT}", path=path) from exc
        return files

    def _check_files(self, owners: dict[str, int | None]) -> None:
        """Check the files `owners` names (relpath -> owning episode or None) against
        meta/fvla_checksums.json (a file it does not list is not checked)."""
        for rel, episode in owners.items():
            want = self.checksums.get(rel)
            if want is None:
                continue
            path = self.root / rel
            kind = ("data file" if rel.startswith("data/") else
                    f"video {rel.split('/')[1]}" if rel.startswith("videos/") else rel)
            if not path.is_file():
                raise DatasetError(f"{kind} is missing; {REPAIR_HINT}", episode, path)
            if path.stat().st_size != want["bytes"] or sha256_file(path) != want["sha256"]:
                raise DatasetError(f"{kind} does not match its SHA-256 in {CHECKSUMS_PATH} (corrupt or "
                                   f"modified); {REPAIR_HINT}", episode, path)

    def _load_info(self) -> dict:
        path = self.root / INFO_PATH
        if not path.exists():
            raise DatasetError("meta/info.json is missing (was finalize() run?)", path=path)
        try:
            info = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"unreadable ({exc})", path=path) from exc
        if info.get("codebase_version") != CODEBASE_VERSION:
            raise DatasetError(f"codebase_version {info.get('codebase_version')!r}, expected "
                               f"{CODEBASE_VERSION!r}", path=path)
        version = dataset_version(info)
        if version != BENCHMARK_VERSION:
            raise DatasetError(
                f"a benchmark v{version} dataset ({BENCHMARK_VERSION_KEY} "
                f"{'absent, 2-D force history: v1' if BENCHMARK_VERSION_KEY not in info else repr(version)}); this code reads "
                f"v{BENCHMARK_VERSION} datasets (flat force history, environment state): regenerate it with "
                f"`fvla-generate`, or read it with the v{version} code (`git checkout {V1_COMMIT[:7]}` for v1)",
                path=path)
        feats = info.get("features", {})
        for name, (dtype, shape) in REQUIRED_FEATURES.items():
            f = feats.get(name)
            if f is None or f["dtype"] != dtype or tuple(f["shape"]) != shape:
                raise DatasetError(f"feature {name!r} is {f}, expected dtype {dtype} shape "
                                   f"{list(shape)}", path=path)
        env = feats.get(ENVIRONMENT_STATE_KEY)
        if env is not None and (env.get("dtype") != "float32" or len(env.get("shape", ())) != 1
                                or len(env.get("names") or ()) != env["shape"][0]):
            raise DatasetError(f"feature {ENVIRONMENT_STATE_KEY!r} is {env}, expected float32 [E] with E names",
                               path=path)
        for cam in CAMERA_NAMES:
            f = feats.get(image_key(cam))
            if f is None or f["dtype"] != "video" or len(f["shape"]) != 3 or f["shape"][2] != 3:
                raise DatasetError(f"video feature {image_key(cam)!r} is {f}", path=path)
        for key in ("fps", "total_episodes", "total_frames", "data_path", "video_path"):
            if key not in info:
                raise DatasetError(f"key {key!r} is missing", path=path)
        return info

    def _load_tasks(self) -> list[str]:
        path = self.root / TASKS_PATH
        try:
            t = pq.read_table(path)
        except FileNotFoundError as exc:
            raise DatasetError("meta/tasks.parquet is missing", path=path) from exc
        except (pa.ArrowException, OSError) as exc:
            raise DatasetError(f"corrupt ({exc})", path=path) from exc
        name = "task" if "task" in t.column_names else "__index_level_0__"
        if name not in t.column_names or "task_index" not in t.column_names:
            raise DatasetError(f"columns {t.column_names}, expected task and task_index", path=path)
        tasks = t.column(name).to_pylist()
        idx = t.column("task_index").to_pylist()
        if idx != list(range(len(tasks))):
            raise DatasetError("task_index is not 0 .. n-1 in order", path=path)
        return tasks

    def _load_episodes(self) -> list[EpisodeInfo]:
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise DatasetError("no meta/episodes/*/*.parquet", path=self.root / "meta" / "episodes")
        tables = []
        for f in files:
            try:
                tables.append(pq.read_table(f))
            except (pa.ArrowException, OSError) as exc:
                raise DatasetError(f"corrupt ({exc})", path=f) from exc
        rows = pa.concat_tables(tables, promote_options="default").to_pylist()
        n = int(self.info["total_episodes"])
        if len(rows) != n:
            raise DatasetError(f"{len(rows)} episode rows, info.json says {n}", path=files[0])
        out: list[EpisodeInfo] = []
        expected_from = 0
        for i, r in enumerate(rows):
            if r["episode_index"] != i:
                raise DatasetError(f"row {i} holds episode_index {r['episode_index']}", i, files[0])
            T = int(r["length"])
            if r["dataset_from_index"] != expected_from or r["dataset_to_index"] != expected_from + T:
                raise DatasetError("frame range is not contiguous with the previous episode",
                                   i, files[0])
            data_path = self.root / self.info["data_path"].format(
                chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
            video_paths = {
                k: self.root / self.info["video_path"].format(
                    video_key=k, chunk_index=r[f"videos/{k}/chunk_index"],
                    file_index=r[f"videos/{k}/file_index"])
                for k in self.video_keys
            }
            for k in self.video_keys:
                if abs(float(r[f"videos/{k}/from_timestamp"])) > 1e-9:
                    raise DatasetError("videos holding several episodes are not supported by this "
                                       "reader (from_timestamp != 0)", i, video_paths[k])
            task = r["tasks"][0]
            out.append(EpisodeInfo(
                episode_index=i, length=T, from_index=expected_from, task=task,
                task_name=r.get("fvla/task_name") or task,
                seed=int(r.get("fvla/seed") or 0),
                success=bool(r.get("fvla/success")),
                metadata=json.loads(r.get("fvla/metadata") or "{}"),
                data_path=data_path, video_paths=video_paths,
                video_sha256={k: r.get(f"fvla/video_sha256/{k}") for k in self.video_keys},
            ))
            expected_from += T
        return out

    def _load_numeric(self) -> None:
        """Read every data file into contiguous numpy arrays (one per feature)."""
        N = self.num_frames
        features = dict(REQUIRED_FEATURES)
        if self.environment_state_names:
            features[ENVIRONMENT_STATE_KEY] = ("float32", (len(self.environment_state_names),))
        arrays = {name: np.empty((N,) + (shape if shape != (1,) else ()), dtype=dtype)
                  for name, (dtype, shape) in features.items()}
        prompts: dict[str, int] = {}
        prompt_codes = np.empty(N, dtype=np.int32)
        for ep in self.episodes:
            path = ep.data_path
            if not path.exists():
                raise DatasetError("data file is missing", ep.episode_index, path)
            try:
                table = pq.read_table(path)
            except (pa.ArrowException, OSError) as exc:
                raise DatasetError(f"data file is corrupt ({exc})", ep.episode_index, path) from exc
            if table.num_rows != ep.length:
                raise DatasetError(f"data file has {table.num_rows} rows, expected {ep.length}",
                                   ep.episode_index, path)
            missing = [c for c in list(DATA_SCHEMA.names) + list(features) if c not in table.column_names]
            if missing:
                raise DatasetError(f"data file lacks columns {missing}", ep.episode_index, path)
            sl = slice(ep.from_index, ep.from_index + ep.length)
            try:
                for name, (dtype, shape) in features.items():
                    arrays[name][sl] = column_to_numpy(table.column(name), shape, dtype)
            except (ValueError, pa.ArrowException) as exc:
                raise DatasetError(f"data file has malformed columns ({exc})",
                                   ep.episode_index, path) from exc
            for j, s in enumerate(table.column("force_prompt").to_pylist()):
                prompt_codes[ep.from_index + j] = prompts.setdefault(s, len(prompts))
            T = ep.length
            checks = {
                "episode_index": np.full(T, ep.episode_index),
                "frame_index": np.arange(T),
                "index": np.arange(ep.from_index, ep.from_index + T),
            }
            for name, want in checks.items():
                if not np.array_equal(arrays[name][sl], want):
                    raise DatasetError(f"column {name!r} disagrees with meta/episodes",
                                       ep.episode_index, path)
            ti = arrays["task_index"][sl]
            if np.any(ti < 0) or np.any(ti >= len(self.tasks)) or np.any(
                np.asarray(self.tasks, dtype=object)[ti] != ep.task
            ):
                raise DatasetError("task_index disagrees with meta/tasks.parquet (was finalize() "
                                   "run?)", ep.episode_index, path)
        self.environment_state = arrays.pop(ENVIRONMENT_STATE_KEY, None)
        """[N, E] float32 privileged labels (`environment_state_names`), or None; never in a sample."""
        for name, shape in MODEL_SHAPES.items():  # stored flat, the model's shape here
            arrays[name] = arrays[name].reshape((N,) + shape)
        self.data = arrays
        self.force_prompts = list(prompts)
        self._prompt_codes = prompt_codes

    def verify_videos(self) -> None:
        """Check that every video exists and matches its SHA-256 in meta/episodes.

        Raises:
            DatasetError: naming the episode and the video file.
        """
        for ep in self.episodes:
            for k, path in ep.video_paths.items():
                if not path.exists():
                    raise DatasetError(f"video {k} is missing", ep.episode_index, path)
                want = ep.video_sha256.get(k)
                if want and sha256_file(path) != want:
                    raise DatasetError(f"video {k} does not match its SHA-256 in meta/episodes "
                                       "(corrupt or replaced)", ep.episode_index, path)

    @property
    def stats(self) -> dict:
        """meta/stats.json (per feature: min, max, mean, std, count, q01 .. q99)."""
        return json.loads((self.root / STATS_PATH).read_text())

    # ------------------------------------------------------------------ frames
    def decode_episode(self, episode_index: int) -> dict[str, np.ndarray]:
        """Decode one episode's videos: {video_key: [T, H, W, 3] uint8}.

        Raises:
            DatasetError: naming the episode and the video file that does not decode.
        """
        ep = self.episodes[episode_index]
        out = {}
        for k in self.video_keys:
            path = ep.video_paths[k]
            if not path.exists():
                raise DatasetError(f"video {k} is missing", episode_index, path)
            try:
                frames = decode_video(path, expected_frames=ep.length)
            except VideoDecodeError as exc:
                raise DatasetError(f"video {k} is corrupt ({exc})", episode_index, path) from exc
            if frames.shape[1:] != self.image_shapes[k]:
                raise DatasetError(f"video {k} frames are {frames.shape[1:]}, expected "
                                   f"{self.image_shapes[k]}", episode_index, path)
            out[k] = frames
        return out

    def _fingerprint(self) -> str:
        h = hashlib.sha256()
        h.update(f"fvla-frame-cache-{_CACHE_FORMAT}".encode())
        for rel in (INFO_PATH, *sorted(
                str(p.relative_to(self.root)) for p in (self.root / "meta" / "episodes").glob("*/*.parquet"))):
            h.update(rel.encode())
            h.update((self.root / rel).read_bytes())
        return h.hexdigest()

    def build_frame_cache(self, progress: bool = False) -> Path:
        """Make sure the memmap frame cache exists and matches the dataset; return its folder.

        Decodes every video once (file lock held, so concurrent processes build it once).
        """
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DatasetError(f"cannot create the frame cache ({exc}); pass cache_dir= a writable "
                               "folder, or frame_cache='lru'", path=self.cache_dir) from exc
        manifest_path = self.cache_dir / "manifest.json"
        fingerprint = self._fingerprint()

        def valid() -> bool:
            try:
                m = json.loads(manifest_path.read_text())
            except (OSError, json.JSONDecodeError):
                return False
            return m.get("fingerprint") == fingerprint and all(
                (self.cache_dir / f"{k}.u8").exists() for k in self.video_keys)

        if not valid():
            with open(self.cache_dir / "lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                try:
                    if not valid():
                        self._build_cache_files(fingerprint, manifest_path, progress)
                finally:
                    fcntl.flock(lock, fcntl.LOCK_UN)
        return self.cache_dir

    def _build_cache_files(self, fingerprint: str, manifest_path: Path, progress: bool) -> None:
        with contextlib.suppress(FileNotFoundError):
            manifest_path.unlink()
        tmp_paths = {}
        maps = {}
        for k in self.video_keys:
            tmp = temporary_path(self.cache_dir / f"{k}.u8")
            tmp_paths[k] = tmp
            maps[k] = np.memmap(tmp, dtype=np.uint8, mode="w+",
                                shape=(max(self.num_frames, 1),) + self.image_shapes[k])
        it = self.episodes
        if progress:
            from tqdm import tqdm
            it = tqdm(it, desc="decoding videos into the frame cache", unit="episode")
        for ep in it:
            for k in self.video_keys:
                path = ep.video_paths[k]
                sl = slice(ep.from_index, ep.from_index + ep.length)
                try:
                    decode_video(path, expected_frames=ep.length, out=maps[k][sl])
                except VideoDecodeError as exc:
                    for t in tmp_paths.values():
                        with contextlib.suppress(FileNotFoundError):
                            t.unlink()
                    raise DatasetError(f"video {k} is corrupt ({exc})", ep.episode_index, path) from exc
        for k in self.video_keys:
            maps[k].flush()
            del maps[k]
            os.replace(tmp_paths[k], self.cache_dir / f"{k}.u8")
        manifest = {"format": _CACHE_FORMAT, "fingerprint": fingerprint,
                    "num_frames": self.num_frames,
                    "shapes": {k: list(self.image_shapes[k]) for k in self.video_keys}}
        atomic_write_text(manifest_path, json.dumps(manifest, indent=2))

    def _memmaps(self) -> dict[str, np.memmap]:
        if self._mm is None:
            self._mm = {
                k: np.memmap(self.cache_dir / f"{k}.u8", dtype=np.uint8, mode="r",
                             shape=(max(self.num_frames, 1),) + self.image_shapes[k])
                for k in self.video_keys
            }
        return self._mm

    def _episode_frames_lru(self, episode_index: int) -> dict[str, np.ndarray]:
        hit = self._lru.get(episode_index)
        if hit is not None:
            self._lru.move_to_end(episode_index)
            return hit
        frames = self.decode_episode(episode_index)
        size = sum(a.nbytes for a in frames.values())
        while self._lru and self._lru_used + size > self.lru_bytes:
            _, old = self._lru.popitem(last=False)
            self._lru_used -= sum(a.nbytes for a in old.values())
        self._lru[episode_index] = frames
        self._lru_used += size
        return frames

    def frames_at(self, index: int) -> dict[str, np.ndarray]:
        """The [H, W, 3] uint8 frames of every camera at dataset-wide frame `index`."""
        if self.frame_cache == "memmap":
            return {k: np.array(m[index]) for k, m in self._memmaps().items()}
        ep = self.episode_of(index)
        frames = self._episode_frames_lru(ep)
        t = index - int(self._ep_from[ep])
        return {k: frames[k][t] for k in self.video_keys}

    def attach_frame_features(self, key: str, path: str | Path, shape: tuple[int, ...], dtype: str) -> None:
        """Serve a per-frame array file in place of the frames: from now on every sample holds
        ``key`` (a [*shape] tensor of `path`'s row at its index, a raw ``dtype`` array of
        [num_frames, *shape]) and no image keys; the transform still runs. What
        `fvla_drake.policy.feature_cache` attaches: a frozen encoder's feature maps.

        Raises:
            DatasetError: the file does not hold num_frames rows of that shape and dtype.
        """
        path = Path(path)
        want = self.num_frames * int(np.prod(shape)) * np.dtype(dtype).itemsize
        size = path.stat().st_size if path.is_file() else -1
        if size != want:
            raise DatasetError(f"per-frame features {path} hold {size} bytes, expected {want} "
                               f"({self.num_frames} frames of {list(shape)} {dtype}); rebuild them", path=path)
        self._features = (key, path, tuple(int(x) for x in shape), str(dtype))
        self._features_mm = None
        self.load_frames = False

    def _frame_features(self, index: int) -> tuple[str, torch.Tensor] | None:
        if self._features is None:
            return None
        key, path, shape, dtype = self._features
        if self._features_mm is None:
            self._features_mm = np.memmap(path, dtype=dtype, mode="r", shape=(self.num_frames, *shape))
        return key, torch.from_numpy(np.array(self._features_mm[index]))

    # ------------------------------------------------------------------ samples
    @property
    def prompt_codes(self) -> np.ndarray:
        """[N] int32: per frame, the index of its force prompt in `force_prompts`."""
        return self._prompt_codes

    @property
    def episode_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(first frame, length) of every episode, [E] int64 each."""
        return self._ep_from, self._ep_len

    def __len__(self) -> int:
        return self.num_frames

    def episode_of(self, index: int) -> int:
        """Episode index of dataset-wide frame `index`."""
        return int(np.searchsorted(self._ep_from, index, side="right") - 1)

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose augmentation draws the transform uses (reproducible runs)."""
        self.epoch = int(epoch)

    def action_chunk(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(action [H, 14] relative to the state at `index`, action_is_pad [H] bool)."""
        ep = self.episode_of(index)
        start, T = int(self._ep_from[ep]), int(self._ep_len[ep])
        k = index - start + np.arange(self.chunk_size)
        pad = k >= T
        rows = start + np.minimum(k, T - 1)
        act = reexpress_action_chunk(self.data["action"][rows], self.data["observation.state"][rows],
                                     self.data["observation.state"][index])
        return act, pad

    def measured_force_chunk(self, index: int) -> np.ndarray:
        """observation.force [H, 6] at the frames of the chunk starting at `index` (the episode's
        last frame repeated past its end, as `action_chunk` pads)."""
        ep = self.episode_of(index)
        start, T = int(self._ep_from[ep]), int(self._ep_len[ep])
        rows = start + np.minimum(index - start + np.arange(self.chunk_size), T - 1)
        return np.asarray(self.data["observation.force"][rows], dtype=np.float32)

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = int(index)
        if not 0 <= index < self.num_frames:
            raise IndexError(f"index {index} out of range [0, {self.num_frames})")
        ep = self.episode_of(index)
        d = self.data
        action, pad = self.action_chunk(index)
        sample: dict[str, Any] = {}
        if self.load_frames:
            for k, frame in self.frames_at(index).items():
                sample[k] = torch.from_numpy(np.ascontiguousarray(frame.transpose(2, 0, 1)))
        features = self._frame_features(index)
        if features is not None:
            sample[features[0]] = features[1]
        sample.update({
            "observation.state": torch.from_numpy(d["observation.state"][index].copy()),
            "observation.force": torch.from_numpy(d["observation.force"][index].copy()),
            "observation.force_history": torch.from_numpy(d["observation.force_history"][index].copy()),
            "observation.prompt_time": torch.tensor(float(self.prompt_time[index]), dtype=torch.float32),
            "task": self.episodes[ep].task,
            "force_prompt": self.force_prompts[self._prompt_codes[index]],
            "subtask_index": torch.tensor(int(d["subtask_index"][index]), dtype=torch.int64),
            "action": torch.from_numpy(action),
            "action_is_pad": torch.from_numpy(pad),
            "measured_force_chunk": torch.from_numpy(self.measured_force_chunk(index)),
            "transition": torch.tensor(float(d["transition"][index]), dtype=torch.float32),
            "episode_index": torch.tensor(ep, dtype=torch.int64),
            "frame_index": torch.tensor(int(d["frame_index"][index]), dtype=torch.int64),
            "index": torch.tensor(index, dtype=torch.int64),
            "task_index": torch.tensor(int(d["task_index"][index]), dtype=torch.int64),
            "timestamp": torch.tensor(float(d["timestamp"][index]), dtype=torch.float32),
        })
        if self.transform is not None:
            sample = self.transform(sample, generator=self._generator(index))
        return sample

    def _generator(self, index: int) -> torch.Generator:
        """The transform's generator of frame `index` in the current epoch."""
        seq = np.random.SeedSequence([self.seed, self.epoch, index])
        return torch.Generator().manual_seed(int(seq.generate_state(1, dtype=np.uint64)[0] >> 1))

    def __getitems__(self, indices: list[int]) -> list[dict[str, Any]]:
        """`[self[i] for i in indices]` (torch's DataLoader fetches a batch with it): the same
        samples, with a transform that has a ``batch(samples, generators)`` method (as
        `ImageAugmentation`) applied once to the whole batch."""
        batch_fn = getattr(self.transform, "batch", None)
        if batch_fn is None:
            return [self[i] for i in indices]
        transform, self.transform = self.transform, None
        try:
            samples = [self[i] for i in indices]
        finally:
            self.transform = transform
        return batch_fn(samples, [self._generator(int(i)) for i in indices])

    def __getstate__(self) -> dict:
        # DataLoader workers reopen the memmaps and start with an empty LRU cache
        state = self.__dict__.copy()
        state["_mm"] = None
        state["_features_mm"] = None
        state["_lru"] = OrderedDict()
        state["_lru_used"] = 0
        return state

    # ------------------------------------------------------------------ whole episodes
    def read_episode(self, episode_index: int) -> Episode:
        """The stored episode as an `Episode` (frames decoded from the videos; with
        `load_frames=False` its `images` dict is empty)."""
        ep = self.episodes[episode_index]
        sl = slice(ep.from_index, ep.from_index + ep.length)
        frames = self.decode_episode(episode_index) if self.load_frames else {}
        d = self.data
        return Episode(
            images={k.removeprefix("observation.images."): v for k, v in frames.items()},
            state=d["observation.state"][sl].copy(),
            force=d["observation.force"][sl].copy(),
            force_history=d["observation.force_history"][sl].copy(),
            action=d["action"][sl].copy(),
            transition=d["transition"][sl].copy(),
            subtask_index=d["subtask_index"][sl].copy(),
            timestamp=d["timestamp"][sl].copy(),
            force_prompt=[self.force_prompts[c] for c in self._prompt_codes[sl]],
            task=ep.task,
            task_name=ep.task_name,
            seed=ep.seed,
            success=ep.success,
            metadata=dict(ep.metadata),
            environment_state=(None if self.environment_state is None else self.environment_state[sl].copy()),
        )

    def action_chunk_stats(self, stride: int = 1) -> dict[str, list]:
        """LeRobot-style statistics of the re-expressed (delta) action chunks, over valid steps.

        These, not meta/stats.json's per-frame `action`, are what a policy that predicts
        chunks relative to the state at t should normalise with (openpi computes its norm stats
        after the delta-action transform). `stride` subsamples the chunk start frames.
        """
        from fvla_drake.data.lerobot_v3 import numeric_stats

        chunks = []
        for start in range(0, self.num_frames, 4096 * stride):
            idx = np.arange(start, min(start + 4096 * stride, self.num_frames), stride)
            ep = np.searchsorted(self._ep_from, idx, side="right") - 1
            k = (idx - self._ep_from[ep])[:, None] + np.arange(self.chunk_size)[None, :]
            T = self._ep_len[ep][:, None]
            valid = k < T
            rows = self._ep_from[ep][:, None] + np.minimum(k, T - 1)
            act = reexpress_action_chunk(self.data["action"][rows],
                                         self.data["observation.state"][rows],
                                         self.data["observation.state"][idx])
            chunks.append(act[valid])
        return numeric_stats(np.concatenate(chunks, axis=0))
