"""Writer of the LeRobotDataset v3.0 layout, crash-safe and parallel by episode.

Layout under the dataset root (LeRobot v3.0 names; one episode per data and per video file so
that worker processes write independently):

    meta/info.json                                  codebase_version "v3.0", features, totals, paths
    meta/stats.json                                 per feature: min max mean std count q01 q10 q50 q90 q99
    meta/tasks.parquet                              task prompt (pandas index "task") -> task_index
    meta/episodes/chunk-000/file-000.parquet        one row per episode: frame range, file locations
    meta/fvla_checksums.json                        SHA-256 and size of every other file (ours)
    data/chunk-{c:03d}/file-{f:03d}.parquet         the frames of episode c * chunks_size + f
    videos/observation.images.{cam}/chunk-{c:03d}/file-{f:03d}.mp4
    .fvla/                                          the writer's journal (spec, episode records)

Features (benchmark v2): every non-image feature is stored 1-D with one name per value
(`observation.force_history` as 180 values `t00.fx` .. `t29.tz`, oldest sample first; the readers
reshape it with `MODEL_SHAPES`), and its statistics have the feature's shape, which is what
LeRobot's editing tools (`delete_episodes`, `split_dataset`, `merge_datasets`) require.
`meta/info.json` records `fvla_benchmark_version` and, with `observation.environment_state`, the
fields that apply to each task. Parquet: zstd, BYTE_STREAM_SPLIT floats (`_table_bytes`).

Commit protocol (crash safety and resume):
1. `stage_episode` builds every file of the episode in `.fvla/staging/<episode>-<pid>-<token>/`
   and returns a `StagedEpisode` whose record holds every file's SHA-256 (a worker process may
   stage; it never writes into the dataset itself).
2. `commit` (the dataset's one writer) checks the staged files against those hashes, moves the
   videos, then the data file, into place with `os.replace` (atomic on one filesystem, so no
   reader ever sees a truncated file), and
3. writes the episode's record `.fvla/episodes/episode_XXXXXX.json` (atomically, last): the
   record is the commit point. Files of an episode without a record are leftovers of an
   interrupted write; a rerun overwrites them and `finalize` deletes any that remain.
   `write_episode` is the two in one.
4. `finalize()` rebuilds `meta/` from the records alone and fills the dataset-wide columns
   (`index`, `task_index`) of each data file, after checking every video and data file against
   its record. It is idempotent, so an interrupted finalize is simply run again.

Integrity: `finalize` writes, last, `meta/fvla_checksums.json`: the SHA-256 and size of every data
file, every video and every other file under meta/. LeRobot ignores the file; our reader checks
the data and meta files against it at every open (and the videos with `verify=True`), so a
corrupt file is refused with its name instead of being read as wrong numbers. `damage(i)` tells
whether a committed episode's files still match its record (`generate --resume` redoes those
that do not).

Each episode's files depend only on its content and its pre-assigned episode index
(`episode_index_for`), and `finalize` only on the set of records, so any split of the episodes
over worker processes, in any order, with any number of kills and resumes, gives the same bytes
as one serial run (same pyarrow and PyAV/FFmpeg builds).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fvla_drake.benchmark import BENCHMARK_VERSION
from fvla_drake.config import (
    ACTION_DIM,
    CAMERA_NAMES,
    FORCE_DIM,
    RATES,
    STATE_DIM,
    camera_record,
)
from fvla_drake.data.episode import Episode
from fvla_drake.data.video import VideoConfig, encode_video, video_info
from fvla_drake.utils.atomic import atomic_write_bytes, is_temporary, write_file_synced

# atomic_write_bytes is re-exported: calibrate, traces, generate, replay and ship import it from here

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
CHECKSUMS_PATH = "meta/fvla_checksums.json"
CHECKSUMS_FORMAT = 1
JOURNAL_DIR = ".fvla"
RECORD_FORMAT = 1
REPAIR_HINT = ("restore the file, or rerun the `python -m fvla_drake.data.generate` command that made the "
               "dataset with --resume (it redoes damaged episodes and rewrites meta/), or regenerate it")
"""What a corrupt file's error tells the user to do."""

DEFAULT_CHUNKS_SIZE = 1000
"""Files per chunk directory (LeRobot's default); at most 1000 so `file-{:03d}` stays sortable."""
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 500
"""LeRobot's size caps per file, reported in info.json (our files hold one episode, far below)."""

STAT_QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}

STATE_NAMES = ["x", "y", "z", "qw", "qx", "qy", "qz", "gripper"]
WRENCH_NAMES = ["fx", "fy", "fz", "tx", "ty", "tz"]
ACTION_NAMES = [
    "dx", "dy", "dz", "dqw", "dqx", "dqy", "dqz",
    "f_fx", "f_fy", "f_fz", "f_tx", "f_ty", "f_tz", "gripper",
]

FORCE_HISTORY_KEY = "observation.force_history"
FORCE_HISTORY_SHAPE = (RATES.force_samples_per_frame, FORCE_DIM)
"""The model's shape of one frame's force history, [30 samples, 6 axes]; stored flat (180 values)."""
FORCE_HISTORY_NAMES = [f"t{k:02d}.{axis}" for k in range(FORCE_HISTORY_SHAPE[0]) for axis in WRENCH_NAMES]
"""Names of the stored force history's values, oldest sample first (`t00.fx` .. `t29.tz`)."""
MODEL_SHAPES: dict[str, tuple[int, ...]] = {FORCE_HISTORY_KEY: FORCE_HISTORY_SHAPE}
"""Features stored flat (LeRobot's editing tools take 1-D features only) that the readers reshape
for the model: `values.reshape(-1, *MODEL_SHAPES[key])`, row-major (sample, axis)."""
ENVIRONMENT_STATE_KEY = "observation.environment_state"
"""Privileged world state of the task's objects and targets (labels for learning and analysis;
no policy reads it). Present when the spec names fields (`DatasetSpec.environment_state_names`)."""
BENCHMARK_VERSION_KEY = "fvla_benchmark_version"
ENVIRONMENT_STATE_TASKS_KEY = "fvla_environment_state_tasks"
"""info.json: {task name: the names of `observation.environment_state` that apply to it}."""

# per-frame numeric columns of the data files: name -> (dtype, shape); every one 1-D
NUMERIC_FEATURES: dict[str, tuple[str, tuple[int, ...]]] = {
    "observation.state": ("float32", (STATE_DIM,)),
    "observation.force": ("float32", (FORCE_DIM,)),
    FORCE_HISTORY_KEY: ("float32", (FORCE_HISTORY_SHAPE[0] * FORCE_HISTORY_SHAPE[1],)),
    "action": ("float32", (ACTION_DIM,)),
    "transition": ("float32", (1,)),
    "subtask_index": ("int64", (1,)),
    "timestamp": ("float32", (1,)),
    "frame_index": ("int64", (1,)),
    "episode_index": ("int64", (1,)),
    "index": ("int64", (1,)),
    "task_index": ("int64", (1,)),
}
STRING_FEATURES = ("force_prompt",)
DATA_COLUMNS = (
    "observation.state", "observation.force", "observation.force_history", "action",
    "transition", "subtask_index", "force_prompt",
    "timestamp", "frame_index", "episode_index", "index", "task_index",
)


class DatasetError(RuntimeError):
    """A dataset file is missing, corrupt or inconsistent; names the episode and the file."""

    def __init__(self, message: str, episode_index: int | None = None, path: str | Path | None = None):
        parts = []
        if episode_index is not None:
            parts.append(f"episode {episode_index}")
        if path is not None:
            parts.append(f"file {path}")
        prefix = (", ".join(parts) + ": ") if parts else ""
        super().__init__(prefix + message)
        self.episode_index = episode_index
        self.path = None if path is None else Path(path)


def image_key(camera: str) -> str:
    """The LeRobot feature key of a camera, `observation.images.<camera>`."""
    return f"observation.images.{camera}"


def episode_index_for(task_position: int, episode_in_task: int, episodes_per_task: int) -> int:
    """The episode index of the `episode_in_task`-th episode of the task at `task_position`.

    `task_position * episodes_per_task + episode_in_task`: a deterministic function of
    (task, episode within task), so that workers can be handed any subset of episodes.
    """
    if not 0 <= episode_in_task < episodes_per_task:
        raise ValueError(f"episode_in_task {episode_in_task} not in [0, {episodes_per_task})")
    if task_position < 0:
        raise ValueError(f"task_position {task_position} < 0")
    return task_position * episodes_per_task + episode_in_task


def episode_location(episode_index: int, chunks_size: int = DEFAULT_CHUNKS_SIZE) -> tuple[int, int]:
    """(chunk_index, file_index) of an episode's data and video files."""
    return divmod(int(episode_index), int(chunks_size))


@dataclass(frozen=True)
class DatasetSpec:
    """What every episode of a dataset shares: rates, cameras, image size, robot, encoding."""

    image_shape: tuple[int, int] = (96, 96)
    """(H, W) of every camera's frames, pixels (the policy's resolution)."""
    fps: float = RATES.frame_hz
    """Frame rate, Hz (docs/conventions.md: 10 Hz frames, so a chunk of 30 spans 3 s)."""
    cameras: tuple[str, ...] = CAMERA_NAMES
    robot_type: str = "flexiv_rizon4s"
    chunks_size: int = DEFAULT_CHUNKS_SIZE
    video: VideoConfig = field(default_factory=VideoConfig)
    environment_state_names: tuple[str, ...] = ()
    """The fields of `observation.environment_state`, in column order (the union over the
    dataset's tasks, `fvla_drake.data.environment_state`); () stores no such feature."""
    environment_state_tasks: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """(task name, the names that apply to it) per task; the others are 0 in its frames."""

    def __post_init__(self) -> None:
        if not 1 <= self.chunks_size <= 1000:
            raise ValueError(f"chunks_size must be in [1, 1000], got {self.chunks_size}")
        H, W = self.image_shape
        if H % 2 or W % 2 or H < 2 or W < 2:
            raise ValueError(f"image_shape must be even and >= 2, got {self.image_shape}")
        names = tuple(self.environment_state_names)
        if len(set(names)) != len(names):
            raise ValueError(f"environment_state_names has duplicates: {names}")
        for task, used in self.environment_state_tasks:
            unknown = [n for n in used if n not in names]
            if unknown:
                raise ValueError(f"environment_state_tasks[{task!r}] names {unknown}, which are not in "
                                 "environment_state_names")

    @property
    def video_keys(self) -> list[str]:
        return [image_key(c) for c in self.cameras]

    def numeric_features(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        """name -> (dtype, stored shape) of every numeric data column (all 1-D or scalar)."""
        out = dict(NUMERIC_FEATURES)
        if self.environment_state_names:
            out[ENVIRONMENT_STATE_KEY] = ("float32", (len(self.environment_state_names),))
        return out

    def data_columns(self) -> tuple[str, ...]:
        """The data files' columns, in order (`observation.environment_state` after the force
        history when the spec has one)."""
        if not self.environment_state_names:
            return DATA_COLUMNS
        i = DATA_COLUMNS.index(FORCE_HISTORY_KEY) + 1
        return DATA_COLUMNS[:i] + (ENVIRONMENT_STATE_KEY,) + DATA_COLUMNS[i:]

    def data_schema(self) -> pa.Schema:
        """Arrow schema of a data file."""
        return _data_schema(self.numeric_features(), self.data_columns())

    def features(self) -> dict[str, dict]:
        """The `features` block of meta/info.json (insertion order = column order)."""
        H, W = self.image_shape
        feats: dict[str, dict] = {}
        for key in self.video_keys:
            feats[key] = {
                "dtype": "video",
                "shape": [H, W, 3],
                "names": ["height", "width", "channels"],
                "info": video_info(self.video, H, W, self.fps),
            }
        names = {
            "observation.state": STATE_NAMES,
            "observation.force": WRENCH_NAMES,
            FORCE_HISTORY_KEY: FORCE_HISTORY_NAMES,
            ENVIRONMENT_STATE_KEY: list(self.environment_state_names),
            "action": ACTION_NAMES,
        }
        numeric = self.numeric_features()
        for name in self.data_columns():
            if name in STRING_FEATURES:
                feats[name] = {"dtype": "string", "shape": [1], "names": None}
            else:
                dtype, shape = numeric[name]
                feats[name] = {"dtype": dtype, "shape": list(shape), "names": names.get(name)}
        return feats

    def to_json(self) -> dict:
        out = {
            "image_shape": list(self.image_shape),
            "fps": self.fps,
            "cameras": list(self.cameras),
            "robot_type": self.robot_type,
            "chunks_size": self.chunks_size,
            "video": self.video.to_json(),
        }
        if self.environment_state_names:
            out["environment_state_names"] = list(self.environment_state_names)
            out["environment_state_tasks"] = {t: list(n) for t, n in self.environment_state_tasks}
        return out

    @classmethod
    def from_json(cls, d: dict) -> "DatasetSpec":
        v = dict(d["video"])
        return cls(
            image_shape=tuple(d["image_shape"]),
            fps=float(d["fps"]),
            cameras=tuple(d["cameras"]),
            robot_type=d["robot_type"],
            chunks_size=int(d["chunks_size"]),
            video=VideoConfig(
                codec=v["codec"], pix_fmt=v["pix_fmt"], crf=int(v["crf"]), qscale=int(v["qscale"]),
                gop=int(v["gop"]), preset=v["preset"], extra_options=dict(v["extra_options"]),
                x264_asm=v.get("x264_asm", "auto"),  # written before the AVX2 pin: x264's detection
            ),
            environment_state_names=tuple(d.get("environment_state_names", ())),
            environment_state_tasks=tuple((t, tuple(n)) for t, n in d.get("environment_state_tasks", {}).items()),
        )


# ---------------------------------------------------------------------------- file helpers
def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=False, ensure_ascii=False) + "\n").encode()


def _publish(src: Path, dst: Path) -> None:
    """Move a finished staging file into the dataset layout, atomically."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(src, dst)


PARQUET_COMPRESSION = "zstd"
PARQUET_COMPRESSION_LEVEL = 9
"""Every parquet file is zstd-compressed at this level (deterministic: same table, same bytes).
Float columns use the BYTE_STREAM_SPLIT encoding (the bytes of each float regrouped by
significance, which zstd compresses far better), the others dictionary/RLE; measured in
docs/dataset.md ("Size")."""


def _table_bytes(table: pa.Table) -> bytes:
    floats = [f.name for f in table.schema if _leaf_type(f.type) in (pa.float32(), pa.float64())]
    others = [f.name for f in table.schema if f.name not in floats]
    buf = io.BytesIO()
    pq.write_table(table, buf, compression=PARQUET_COMPRESSION, compression_level=PARQUET_COMPRESSION_LEVEL,
                   use_byte_stream_split=floats or False, use_dictionary=others or False)
    return buf.getvalue()


def _leaf_type(t: pa.DataType) -> pa.DataType:
    while pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t):
        t = t.value_type
    return t


def _data_schema(numeric: dict[str, tuple[str, tuple[int, ...]]] = NUMERIC_FEATURES,
                 columns: tuple[str, ...] = DATA_COLUMNS) -> pa.Schema:
    """Arrow schema of a data file (the types HF `datasets` gives LeRobot's features: a scalar,
    or a fixed-length `datasets.Sequence` for a 1-D feature)."""
    fields = []
    for name in columns:
        if name in STRING_FEATURES:
            fields.append(pa.field(name, pa.string()))
            continue
        dtype, shape = numeric[name]
        t = pa.from_numpy_dtype(np.dtype(dtype))
        if len(shape) != 1:
            raise ValueError(f"feature {name}: stored features are 1-D, got shape {shape}")
        if shape == (1,):
            fields.append(pa.field(name, t))
        else:
            fields.append(pa.field(name, pa.list_(t, shape[0])))  # datasets.Sequence(length=n)
    return pa.schema(fields)


DATA_SCHEMA = _data_schema()
"""The schema of a data file without `observation.environment_state` (`DatasetSpec.data_schema`
gives a dataset's own)."""


def _arrow_column(name: str, values: np.ndarray, schema: pa.Schema = DATA_SCHEMA) -> pa.Array:
    """An Arrow array for one numeric feature from its [T, ...] numpy values (flattened per frame)."""
    typ = schema.field(name).type
    values = np.ascontiguousarray(values)
    T = values.shape[0]
    if pa.types.is_fixed_size_list(typ):
        flat = values.reshape(T, -1)
        if flat.shape[1] != typ.list_size:
            raise ValueError(f"{name}: {flat.shape[1]} values per frame, expected {typ.list_size}")
        return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), typ.list_size)
    return pa.array(values.reshape(T), type=typ)


def column_to_numpy(column: pa.ChunkedArray | pa.Array, shape: tuple[int, ...], dtype: str) -> np.ndarray:
    """The [T, *shape] numpy values of a numeric data column (inverse of the writer's layout)."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    arr = column
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = arr.flatten()
    values = arr.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    if shape == (1,):
        return values.reshape(len(column))
    return values.reshape((len(column),) + tuple(shape))


def episode_table(
    episode: Episode, episode_index: int, first_index: int, task_index: int,
    spec: "DatasetSpec | None" = None,
) -> pa.Table:
    """The data-file table of an episode (columns `spec.data_columns()`, schema `spec.data_schema()`).

    Args:
        episode: validated episode.
        episode_index: its index in the dataset.
        first_index: dataset-wide index of its first frame (`index` column starts here).
        task_index: row of its task prompt in meta/tasks.parquet.
        spec: the dataset's spec (default `DatasetSpec()`: no environment state).
    """
    spec = spec if spec is not None else DatasetSpec()
    schema = spec.data_schema()
    T = episode.length
    frame_index = np.arange(T, dtype=np.int64)
    cols = {
        "observation.state": episode.state,
        "observation.force": episode.force,
        FORCE_HISTORY_KEY: episode.force_history,
        ENVIRONMENT_STATE_KEY: episode.environment_state,
        "action": episode.action,
        "transition": episode.transition,
        "subtask_index": episode.subtask_index,
        "timestamp": episode.timestamp,
        "frame_index": frame_index,
        "episode_index": np.full(T, episode_index, dtype=np.int64),
        "index": frame_index + int(first_index),
        "task_index": np.full(T, task_index, dtype=np.int64),
    }
    arrays = []
    for name in spec.data_columns():
        if name == "force_prompt":
            arrays.append(pa.array(list(episode.force_prompt), type=pa.string()))
        else:
            arrays.append(_arrow_column(name, cols[name], schema))
    return pa.Table.from_arrays(arrays, schema=schema)


# ---------------------------------------------------------------------------- statistics
def numeric_stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot statistics of a feature from its [N, *shape] values, reduced over axis 0.

    Returns lists shaped like the feature: min, max, mean, std (population, float64 maths),
    count ([N]) and the quantiles of `STAT_QUANTILES` (numpy's linear interpolation).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    out: dict[str, list] = {
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
        "mean": v.mean(axis=0).tolist(),
        "std": v.std(axis=0).tolist(),
        "count": [int(v.shape[0])],
    }
    qs = np.quantile(v, list(STAT_QUANTILES.values()), axis=0)
    for i, name in enumerate(STAT_QUANTILES):
        out[name] = qs[i].tolist()
    return out


def image_histogram(frames: np.ndarray) -> np.ndarray:
    """Per-channel 256-bin histogram [3, 256] (int64) of [T, H, W, 3] uint8 frames."""
    flat = frames.reshape(-1, 3)
    return np.stack([np.bincount(flat[:, c], minlength=256) for c in range(3)]).astype(np.int64)


def image_stats_from_histogram(hist: np.ndarray, n_frames: int) -> dict[str, list]:
    """LeRobot image statistics, per channel in [0, 1], shaped [3, 1, 1], from [3, 256] counts.

    The histogram makes every statistic exact: quantiles are the inverted-CDF order statistics
    (numpy `method="inverted_cdf"`) of all pixel values. `count` is the number of frames.
    """
    hist = np.asarray(hist, dtype=np.int64)
    levels = np.arange(256, dtype=np.float64) / 255.0
    total = hist.sum(axis=1).astype(np.float64)
    mean = (hist * levels).sum(axis=1) / total
    var = (hist * (levels[None, :] - mean[:, None]) ** 2).sum(axis=1) / total
    nz = hist > 0
    vmin = np.array([levels[np.argmax(nz[c])] for c in range(3)])
    vmax = np.array([levels[255 - np.argmax(nz[c][::-1])] for c in range(3)])
    cdf = np.cumsum(hist, axis=1)

    def shaped(x: np.ndarray) -> list:
        return np.asarray(x, dtype=np.float64).reshape(3, 1, 1).tolist()

    out = {
        "min": shaped(vmin),
        "max": shaped(vmax),
        "mean": shaped(mean),
        "std": shaped(np.sqrt(var)),
        "count": [int(n_frames)],
    }
    for name, q in STAT_QUANTILES.items():
        idx = [int(np.searchsorted(cdf[c], q * total[c], side="left")) for c in range(3)]
        out[name] = shaped(levels[idx])
    return out


# ---------------------------------------------------------------------------- the writer
class LeRobotV3Writer:
    """Writes episodes of one dataset; many instances (processes) may write one root at once.

    Typical use (the generation CLI): every worker makes a writer on the same root and spec,
    skips `is_complete(i)` episodes when resuming, writes its episodes with their pre-assigned
    indices (`episode_index_for`), and the parent calls `finalize()` once all workers are done.
    """

    def __init__(self, root: str | Path, spec: DatasetSpec | None = None):
        """Open (or create) the dataset at `root`.

        Args:
            root: dataset directory.
            spec: the dataset's spec. Required for a new dataset; for an existing one it must
                equal the recorded spec (None adopts it).

        Raises:
            DatasetError: the spec differs from the one the dataset was started with.
        """
        self.root = Path(root)
        self.journal = self.root / JOURNAL_DIR
        self.records_dir = self.journal / "episodes"
        self.staging_dir = self.journal / "staging"
        spec_path = self.journal / "spec.json"
        if spec_path.exists():
            recorded = DatasetSpec.from_json(json.loads(spec_path.read_text()))
            if spec is not None and spec.to_json() != recorded.to_json():
                raise DatasetError(
                    f"spec {spec.to_json()} differs from the dataset's {recorded.to_json()}",
                    path=spec_path,
                )
            self.spec = recorded
        else:
            if spec is None:
                raise DatasetError("new dataset: a DatasetSpec is required", path=spec_path)
            self.journal.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(spec_path, _json_bytes(spec.to_json()))
            self.spec = spec
        self.records_dir.mkdir(parents=True, exist_ok=True)
        self.staging_dir.mkdir(parents=True, exist_ok=True)

    # -------------------------------------------------------------- paths
    def record_path(self, episode_index: int) -> Path:
        return self.records_dir / f"episode_{episode_index:06d}.json"

    def data_relpath(self, episode_index: int) -> str:
        c, f = episode_location(episode_index, self.spec.chunks_size)
        return DATA_PATH.format(chunk_index=c, file_index=f)

    def video_relpath(self, episode_index: int, video_key: str) -> str:
        c, f = episode_location(episode_index, self.spec.chunks_size)
        return VIDEO_PATH.format(video_key=video_key, chunk_index=c, file_index=f)

    # -------------------------------------------------------------- status
    def is_complete(self, episode_index: int) -> bool:
        """Whether the episode was committed (its record exists)."""
        return self.record_path(episode_index).exists()

    def completed(self) -> list[int]:
        """Indices of the committed episodes, sorted."""
        out = []
        for p in self.records_dir.glob("episode_*.json"):
            m = re.fullmatch(r"episode_(\d{6})\.json", p.name)
            if m:
                out.append(int(m.group(1)))
        return sorted(out)

    def read_record(self, episode_index: int) -> dict:
        path = self.record_path(episode_index)
        try:
            return json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"unreadable episode record ({exc})", episode_index, path) from exc

    # -------------------------------------------------------------- writing
    def write_episode(self, episode: Episode, episode_index: int, overwrite: bool = False) -> dict:
        """Validate and write one episode; return its record (`stage_episode`, then `commit`).

        Args:
            episode: the demonstration (validated against the spec here).
            episode_index: its pre-assigned dataset index (`episode_index_for`).
            overwrite: replace an already committed episode (otherwise that is an error).

        Raises:
            ValueError: the episode breaks the data contract (names the field).
            DatasetError: the episode is already committed and `overwrite` is False.
        """
        record_path = self.record_path(episode_index)
        if record_path.exists() and not overwrite:
            raise DatasetError("already written (pass overwrite=True to replace it)", episode_index, record_path)
        staged = self.stage_episode(episode, episode_index)
        return self.commit(staged, overwrite=overwrite)

    def stage_episode(self, episode: Episode, episode_index: int) -> "StagedEpisode":
        """Build every file of one episode in the journal's staging folder; nothing is published.

        A worker process stages, the one writer of the dataset (the parent) `commit`s: a worker
        that outlives its parent can leave a staging folder behind, never a file in the dataset.

        Raises:
            ValueError: the episode breaks the data contract (names the field).
        """
        return self.stage_files(build_episode_files(self.spec, episode, episode_index))

    def stage_files(self, built: "EpisodeFiles") -> "StagedEpisode":
        """Write an episode's files built elsewhere (`build_episode_files`, e.g. on another
        machine) into the staging folder, for `commit`; nothing is published."""
        if built.spec_json != self.spec.to_json():
            raise ValueError(f"episode {built.episode_index} was built for another dataset spec "
                             f"({built.spec_json}) than this dataset's ({self.spec.to_json()})")
        prefix = f"{built.episode_index:06d}-"
        for stale in self.staging_dir.glob(prefix + "*"):
            shutil.rmtree(stale, ignore_errors=True)
        stage = self.staging_dir / f"{prefix}{os.getpid()}-{uuid.uuid4().hex[:8]}"
        stage.mkdir(parents=True)
        try:
            for name, _, data in built.files:
                write_file_synced(stage / name, data)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        return StagedEpisode(built.episode_index, str(stage), tuple((n, rel) for n, rel, _ in built.files),
                             built.record)

    def commit(self, staged: "StagedEpisode", overwrite: bool = False) -> dict:
        """Publish a staged episode into the dataset layout and write its record (the commit).

        Every staged file is checked against the SHA-256 its record holds first, so a file torn
        by a dying worker is refused, not published.

        Raises:
            DatasetError: a staged file is missing or does not match its record, or the episode is
                already committed and `overwrite` is False.
        """
        index = staged.episode_index
        stage = Path(staged.stage)
        record = staged.record
        record_path = self.record_path(index)
        try:
            if record_path.exists():
                if not overwrite:
                    raise DatasetError("already written (pass overwrite=True to replace it)", index, record_path)
                record_path.unlink()  # un-commit first: a crash below leaves the episode absent
            want = {record["data_path"]: record["data_sha256"],
                    **{v["path"]: v["sha256"] for v in record["videos"].values()}}
            for name, rel in staged.files:
                src = stage / name
                if not src.is_file() or sha256_file(src) != want.get(rel):
                    raise DatasetError("staged file is missing or does not match its record (its writer died "
                                       "while writing it?); generate the episode again", index, src)
            for name, rel in staged.files:
                _publish(stage / name, self.root / rel)
            atomic_write_bytes(record_path, _json_bytes(record))
        finally:
            shutil.rmtree(stage, ignore_errors=True)
        return record

    def uncommit(self, episode_index: int) -> None:
        """Forget a committed episode (its record goes; its files go at the next `finalize`)."""
        self.record_path(episode_index).unlink(missing_ok=True)

    def damage(self, episode_index: int) -> str | None:
        """What is wrong with a committed episode's files, or None when they match its record.

        Checks the videos' sizes and SHA-256 and the data file's values (`data_content_sha256`
        against the record; records written before that field existed are checked for
        readability only).
        """
        try:
            r = self.read_record(episode_index)
            for key, v in r["videos"].items():
                path = self.root / v["path"]
                if not path.is_file():
                    return f"video {key} is missing ({path})"
                if path.stat().st_size != v["bytes"] or sha256_file(path) != v["sha256"]:
                    return f"video {key} does not match its record ({path})"
            data_path = self.root / r["data_path"]
            table = _read_data_table(data_path, episode_index, r["length"], self.spec.data_schema())
            if "data_content_sha256" in r and data_content_sha256(table, self.spec) != r["data_content_sha256"]:
                return f"data file does not match its record ({data_path})"
        except (DatasetError, KeyError, TypeError) as exc:
            return str(exc)
        return None

    # -------------------------------------------------------------- finalize
    def finalize(self, expected_episodes: int | None = None) -> dict:
        """Build meta/ from the committed episodes and fill the dataset-wide data columns.

        Args:
            expected_episodes: the number of episodes the dataset must hold (indices
                0 .. expected_episodes - 1). None: the committed indices must be contiguous
                from 0.

        Returns:
            the info.json dict.

        Raises:
            DatasetError: an episode is missing, or a committed file is missing or corrupt.
        """
        spec = self.spec
        done = self.completed()
        n = expected_episodes if expected_episodes is not None else (done[-1] + 1 if done else 0)
        if n == 0:
            raise DatasetError("no committed episodes to finalize", path=self.records_dir)
        missing = sorted(set(range(n)) - set(done))
        if missing:
            shown = ", ".join(map(str, missing[:20])) + (" ..." if len(missing) > 20 else "")
            raise DatasetError(f"{len(missing)} episodes not written yet: {shown} (resume the run)",
                               path=self.records_dir)
        extra = [i for i in done if i >= n]
        if extra:
            raise DatasetError(f"records beyond the expected {n} episodes: {extra[:20]}",
                               path=self.records_dir)
        records = [self.read_record(i) for i in range(n)]

        # tasks: unique prompts in order of first appearance
        task_index: dict[str, int] = {}
        for r in records:
            task_index.setdefault(r["task"], len(task_index))

        referenced: set[Path] = set()
        numeric = spec.numeric_features()
        schema = spec.data_schema()
        columns = spec.data_columns()
        per_feature: dict[str, list[np.ndarray]] = {k: [] for k in numeric}
        episode_rows: list[dict[str, Any]] = []
        hist_total = {k: np.zeros((3, 256), dtype=np.int64) for k in spec.video_keys}
        checksums: dict[str, dict[str, Any]] = {}
        first = 0
        for r in records:
            i, T = r["episode_index"], r["length"]
            for key, v in r["videos"].items():
                path = self.root / v["path"]
                referenced.add(path.resolve())
                if not path.exists():
                    raise DatasetError(f"video {key} is missing", i, path)
                if path.stat().st_size != v["bytes"] or sha256_file(path) != v["sha256"]:
                    raise DatasetError(f"video {key} does not match its record (corrupt)", i, path)
            data_path = self.root / r["data_path"]
            referenced.add(data_path.resolve())
            table = _read_data_table(data_path, i, T, schema)
            if "data_content_sha256" in r and data_content_sha256(table, spec) != r["data_content_sha256"]:
                raise DatasetError("data file does not match its record (corrupt); rerun the generation "
                                   "with --resume to redo the episode", i, data_path)
            new = table.set_column(
                columns.index("index"), "index",
                _arrow_column("index", np.arange(first, first + T, dtype=np.int64), schema),
            ).set_column(
                columns.index("task_index"), "task_index",
                _arrow_column("task_index", np.full(T, task_index[r["task"]], dtype=np.int64), schema),
            )
            new_bytes = _table_bytes(new)
            if data_path.read_bytes() != new_bytes:
                atomic_write_bytes(data_path, new_bytes)
            checksums[r["data_path"]] = {"sha256": _sha256(new_bytes), "bytes": len(new_bytes)}
            for v in r["videos"].values():
                checksums[v["path"]] = {"sha256": v["sha256"], "bytes": v["bytes"]}

            row: dict[str, Any] = {
                "episode_index": i,
                "tasks": [r["task"]],
                "length": T,
                "data/chunk_index": episode_location(i, spec.chunks_size)[0],
                "data/file_index": episode_location(i, spec.chunks_size)[1],
                "dataset_from_index": first,
                "dataset_to_index": first + T,
            }
            for key in spec.video_keys:
                c, f = episode_location(i, spec.chunks_size)
                row[f"videos/{key}/chunk_index"] = c
                row[f"videos/{key}/file_index"] = f
                row[f"videos/{key}/from_timestamp"] = 0.0
                row[f"videos/{key}/to_timestamp"] = T / spec.fps
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            for name, (dtype, shape) in numeric.items():
                values = column_to_numpy(new.column(name), shape, dtype)
                per_feature[name].append(values)
                for stat, val in numeric_stats(values).items():
                    row[f"stats/{name}/{stat}"] = val
            for key in spec.video_keys:
                hist = np.asarray(r["image_histograms"][key], dtype=np.int64)
                hist_total[key] += hist
                for stat, val in image_stats_from_histogram(hist, T).items():
                    row[f"stats/{key}/{stat}"] = val
            row["fvla/task_name"] = r["task_name"]
            row["fvla/seed"] = r["seed"]
            row["fvla/success"] = r["success"]
            row["fvla/metadata"] = json.dumps(r["metadata"], sort_keys=True)
            for key in spec.video_keys:
                row[f"fvla/video_sha256/{key}"] = r["videos"][key]["sha256"]
            episode_rows.append(row)
            first += T
        total_frames = first

        self._remove_orphans(referenced)

        stats: dict[str, dict] = {}
        for key in spec.video_keys:
            stats[key] = image_stats_from_histogram(hist_total[key], total_frames)
        for name, chunks in per_feature.items():
            stats[name] = numeric_stats(np.concatenate(chunks, axis=0))
            per_feature[name] = []  # free as we go

        meta = self.root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(self.root / TASKS_PATH, _tasks_parquet_bytes(list(task_index)))
        atomic_write_bytes(
            self.root / EPISODES_PATH.format(chunk_index=0, file_index=0),
            _table_bytes(pa.Table.from_pylist(episode_rows)),
        )
        atomic_write_bytes(self.root / STATS_PATH, _json_bytes(stats))
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": spec.robot_type,
            "total_episodes": n,
            "total_frames": total_frames,
            "total_tasks": len(task_index),
            "chunks_size": spec.chunks_size,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": int(spec.fps) if float(spec.fps).is_integer() else spec.fps,
            "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": spec.features(),
            BENCHMARK_VERSION_KEY: BENCHMARK_VERSION,
            "fvla_cameras": camera_record(),
        }
        if spec.environment_state_names:
            info[ENVIRONMENT_STATE_TASKS_KEY] = {t: list(n) for t, n in spec.environment_state_tasks}
        atomic_write_bytes(self.root / INFO_PATH, _json_bytes(info))
        self._write_checksums(checksums)
        shutil.rmtree(self.staging_dir, ignore_errors=True)
        self.staging_dir.mkdir(parents=True, exist_ok=True)
        return info

    def _write_checksums(self, files: dict[str, dict[str, Any]]) -> None:
        """meta/fvla_checksums.json: SHA-256 and size of every data and video file and of every
        other file under meta/ (written last; LeRobot ignores it, our reader checks it)."""
        meta = self.root / "meta"
        out = dict(files)
        for p in sorted(meta.rglob("*")):
            rel = p.relative_to(self.root).as_posix()
            if p.is_file() and rel != CHECKSUMS_PATH and not is_temporary(p):
                data = p.read_bytes()
                out[rel] = {"sha256": _sha256(data), "bytes": len(data)}
        doc = {"format": CHECKSUMS_FORMAT, "algorithm": "sha256",
               "files": {k: out[k] for k in sorted(out)}}
        atomic_write_bytes(self.root / CHECKSUMS_PATH, _json_bytes(doc))

    def _remove_orphans(self, referenced: set[Path]) -> None:
        """Delete files under data/ and videos/ that no committed episode owns."""
        for top in ("data", "videos"):
            base = self.root / top
            if not base.exists():
                continue
            for p in sorted(base.rglob("*")):
                if p.is_file() and p.resolve() not in referenced:
                    p.unlink()


def _read_data_table(path: Path, episode_index: int, length: int, schema: pa.Schema = DATA_SCHEMA) -> pa.Table:
    """Read and check one episode's data file (against the dataset's schema)."""
    if not path.exists():
        raise DatasetError("data file is missing", episode_index, path)
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(f"data file is corrupt ({exc})", episode_index, path) from exc
    if table.schema.remove_metadata() != schema:
        raise DatasetError(f"data file has schema {table.schema}, expected {schema}",
                           episode_index, path)
    if table.num_rows != length:
        raise DatasetError(f"data file has {table.num_rows} rows, expected {length}",
                           episode_index, path)
    return table


def data_content_sha256(table: pa.Table, spec: "DatasetSpec | None" = None) -> str:
    """SHA-256 of an episode's data values: every column but the dataset-wide `index` and
    `task_index` (which `finalize` fills), independent of how the parquet file encodes them."""
    spec = spec if spec is not None else DatasetSpec()
    numeric = spec.numeric_features()
    h = hashlib.sha256()
    for name in spec.data_columns():
        if name in ("index", "task_index"):
            continue
        h.update(name.encode() + b"\0")
        if name in STRING_FEATURES:
            h.update("\0".join(table.column(name).to_pylist()).encode())
        else:
            dtype, shape = numeric[name]
            h.update(np.ascontiguousarray(column_to_numpy(table.column(name), shape, dtype)).tobytes())
    return h.hexdigest()


def build_episode_files(spec: DatasetSpec, episode: Episode, episode_index: int) -> "EpisodeFiles":
    """Every file of one episode, in memory: its videos, its data parquet and its record (which
    holds every file's SHA-256). A pure function of (spec, episode, index): the same bytes in any
    process on any machine with the same PyAV/FFmpeg build.

    Raises:
        ValueError: the episode breaks the data contract (names the field).
    """
    if episode_index < 0:
        raise ValueError(f"episode_index {episode_index} < 0")
    episode.validate(
        fps=spec.fps,
        cameras=spec.cameras,
        image_shapes={c: spec.image_shape for c in spec.cameras},
        environment_state_width=len(spec.environment_state_names),
    )
    videos: dict[str, dict] = {}
    histograms: dict[str, list] = {}
    files: list[tuple[str, str, bytes]] = []
    for cam in spec.cameras:
        key = image_key(cam)
        frames = episode.images[cam]
        data = encode_video(frames, spec.fps, spec.video)
        c, f = episode_location(episode_index, spec.chunks_size)
        rel = VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f)
        files.append((f"{cam}.mp4", rel, data))
        videos[key] = {"path": rel, "sha256": _sha256(data), "bytes": len(data)}
        histograms[key] = image_histogram(frames).tolist()
    # dataset-wide columns are provisional until finalize(): index from 0, task_index -1
    table = episode_table(episode, episode_index, first_index=0, task_index=-1, spec=spec)
    c, f = episode_location(episode_index, spec.chunks_size)
    data_rel = DATA_PATH.format(chunk_index=c, file_index=f)
    data_bytes = _table_bytes(table)
    files.append(("data.parquet", data_rel, data_bytes))
    record = {
        "format": RECORD_FORMAT,
        "episode_index": int(episode_index),
        "length": episode.length,
        "task": episode.task,
        "task_name": episode.task_name,
        "seed": int(episode.seed),
        "success": bool(episode.success),
        "metadata": dict(sorted(episode.metadata.items())),
        "data_path": data_rel,
        "data_sha256": _sha256(data_bytes),
        "data_content_sha256": data_content_sha256(table, spec),
        "videos": videos,
        "image_histograms": histograms,
    }
    return EpisodeFiles(int(episode_index), tuple(files), record, spec.to_json())


@dataclass(frozen=True)
class EpisodeFiles:
    """An episode's files in memory (`build_episode_files`; picklable: a remote worker returns it)."""

    episode_index: int
    files: tuple[tuple[str, str, bytes], ...]
    """(file name in the staging folder, path in the dataset, bytes) of every file."""
    record: dict
    """The episode's record (holds every file's SHA-256)."""
    spec_json: dict
    """The DatasetSpec it was built for (`DatasetSpec.to_json`)."""


@dataclass(frozen=True)
class StagedEpisode:
    """An episode's files built in the journal's staging folder by `stage_episode` (picklable:
    a worker process returns it to the writer that commits it)."""

    episode_index: int
    stage: str
    """The staging folder."""
    files: tuple[tuple[str, str], ...]
    """(file name in the staging folder, path in the dataset) of every file."""
    record: dict
    """The episode's record, written by `commit` (holds every file's SHA-256)."""


def _tasks_parquet_bytes(tasks: list[str]) -> bytes:
    """meta/tasks.parquet as pandas writes `DataFrame({"task_index"}, index=Index(tasks, name="task"))`.

    The pandas metadata makes `pd.read_parquet` restore "task" as the index (LeRobot looks
    tasks up by `tasks.loc[prompt]` and `tasks.iloc[i].name`); pyarrow readers see two columns.
    """
    table = pa.table({
        "task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
        "task": pa.array(tasks, type=pa.string()),
    })
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    return _table_bytes(table)
