"""Record the dataset from the scripted demonstrators, in parallel, resumably (issue 5).

    python -m fvla_drake.data.generate --tasks all|name[,name] --episodes-per-task N --out DIR
        [--seed S] [--workers K] [--resume] [--max-tries T] [--action-noise SIGMA_M]
        [--corrective-share F] [--no-progress]

Each episode is one trial of a task's scripted hybrid force-position demonstrator
(`fvla_drake.tasks.runner.run_episode(task, seed, policy="expert", record=True)`), converted to
the data contract of docs/conventions.md and written through `LeRobotV3Writer`
(docs/dataset.md). Everything in the output is a function of (tasks, N, S): the same command
gives the same bytes whatever the worker count, the order in which workers finish, or how often
the run was killed and resumed.

Seeds. Episode e (0 <= e < N) of a task tries the seeds S + e, S + e + N, S + e + 2N, ... (at most
T = `--max-tries`, default 5) until the demonstrator succeeds, so the dataset holds successful
demonstrations only and every worker knows its seeds without asking the others. Tasks draw
different scenes from the same seed (`Task.sample` mixes the task name into the seed). The
largest seed a run may try, S + T*N - 1, must stay below `EVALUATION_SEED_START` (1,000,000):
evaluation seeds are never seen in training. The seed used and the seeds tried are in each
episode's metadata and in the generation log.

Corrective demonstrations. `--action-noise SIGMA_M` (> 0) runs every trial with
`fvla_drake.systems.action_noise.ActionNoise` between the demonstrator and the set-point
interpolator (DART, Laskey et al. 2017): the arm executes the demonstrator's command plus a
smooth random horizontal offset during free-space transfers, the episode records the clean
command and the perturbed state, so its delta actions show the way back. The noise of a trial
is seeded by the trial's seed; the setting is part of `.fvla/generate.json` and of each
episode's metadata. Demonstrations that fail under the noise are retried on the next seed, as
any failure is. Its time structure is `ActionNoiseConfig`'s default mode ("held": an offset
held for most of a second, then released, so the clean command brings the arm back).
`--corrective-share F` perturbs only that share of the episodes: each trial's seed decides
(`is_corrective(seed, F)`), and every episode's metadata then says `corrective` (1/0) and its
`action_noise_m` (0 for a clean one), so analysis can split them.

Parallelism. A pool of K worker processes ("spawn" start method: pydrake and fork do not mix)
each simulate, convert and stage whole episodes under pre-assigned episode indices
(`episode_index_for(task position, e, N)`; tasks in the registry order of
`fvla_drake.tasks.TASK_NAMES`, whatever order `--tasks` lists them in); a fresh pool takes over
every K x `WORKER_MAX_EPISODES` episodes (memory). The parent is the dataset's one writer: it
commits each staged episode (checked against its hashes) as it arrives, shows a tqdm bar, writes
the generation log and calls `finalize()`. Workers ignore Ctrl-C and die with the parent
(`PR_SET_PDEATHSIG` on Linux, and a parent-pid watchdog), so a killed run leaves no worker that
could go on writing. The run holds DIR's lock (`fvla_drake.utils.lock`): a second run on the same
DIR is refused with exit code 2, naming the holder.

Resume. `--resume` skips the committed episodes (the writer's records) and redoes any that were
interrupted, and any whose files no longer match their record (corrupt; a warning names them);
the arguments must match the run being resumed (`.fvla/generate.json`). Without `--resume`, an
existing non-empty DIR is an error.

Outputs beside the LeRobot v3 layout:
- `meta/generation_log.jsonl`: one JSON line per episode (index order): task, episode within
  task, seed used, seeds tried, and the trial summary of every try (success, failure class,
  sim time, peak force, task figures). Deterministic (no wall-clock times), written atomically.
- `.fvla/generate.json` (the run's arguments) and `.fvla/generate/episode_XXXXXX.json` (the log
  entry of each episode, written before the episode is committed): the journal for `--resume`.
- `meta/fvla_checksums.json` (written by `finalize`): the SHA-256 of every data, video and meta
  file, checked by the reader.

Exit codes: 0 done; 1 generation failed (a task's demonstrator failed on every tried seed, or a
worker died), the committed episodes are kept, fix and rerun with `--resume`; 2 bad arguments;
130 interrupted (rerun with `--resume`).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import CancelledError, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from fvla_drake.config import RATES, ActionNoiseConfig, default_cameras
from fvla_drake.systems.force_prompt_supervisor import DEFAULT_TRANSITION_THRESHOLD
from fvla_drake.data.environment_state import scatter
from fvla_drake.data.episode import Episode, quantize_wrench
from fvla_drake.data.lerobot_v3 import (
    JOURNAL_DIR,
    DatasetError,
    DatasetSpec,
    LeRobotV3Writer,
    atomic_write_bytes,
    build_episode_files,
    episode_index_for,
)
from fvla_drake.data.quaternion import orientation_canonical, quat_canonical, quat_conj, quat_mul, quat_normalize
from fvla_drake.policy.labels import (  # the s_hat_t labelling of recorded subtasks, re-exported
    MIN_END_FORCE_N,
    TRANSITION_DISTANCE_UNIT_M,
    label_sources,
    subtask_force_range,
    subtask_transition_label,
)
from fvla_drake.tasks import TASK_NAMES
from fvla_drake.utils.ray_backend import add_backend_arguments, backend_problem
from fvla_drake.utils.workers import children_ignore_sigint as _children_ignore_sigint
from fvla_drake.utils.workers import stop_workers as _stop_workers
from fvla_drake.utils.workers import worker_init as _worker_init
from fvla_drake.utils.lock import LOCK_NAME, FolderLock, FolderLockedError

from fvla_drake.seeds import EVAL_SEED_START as EVALUATION_SEED_START  # re-exported

DEFAULT_MAX_TRIES = 5
"""Seeds tried per episode before the run fails (a demonstrator that fails this often on one
episode's seeds is broken, not unlucky: press_bottle's succeeds on essentially every seed)."""

POLICY = "expert"
"""The scripted hybrid demonstrator (`fvla_drake.tasks.base.POLICY_EXPERTS`)."""

GENERATION_LOG_PATH = "meta/generation_log.jsonl"
GENERATION_CONFIG_PATH = f"{JOURNAL_DIR}/generate.json"
LOCK_WHAT = "fvla_drake.data.generate"
"""The name a second run on the same --out is told holds the folder (fvla_drake.utils.lock)."""
GENERATION_ENTRIES_DIR = f"{JOURNAL_DIR}/generate"
CONFIG_FORMAT = 1

END_TRANSITION_WARN_BELOW = DEFAULT_TRANSITION_THRESHOLD
"""A subtask that another follows and whose s_hat_t at its last frame is below this is reported
(generation log, summary): the force-prompt supervisor advances when the predicted s_t reaches 0.9
(its default threshold), so a policy trained on such labels may never leave that subtask. An
episode's last subtask is not checked: nothing follows it (assemble_gears' seat ends with the
gear released, its force factor below 1 by then)."""


def low_end_transition(ends: list[float]) -> bool:
    """Whether an episode's `transition_at_subtask_end` (one value per subtask, in order) has a
    subtask that another follows ending below END_TRANSITION_WARN_BELOW."""
    return min(ends[:-1] or [1.0]) < END_TRANSITION_WARN_BELOW

_TIME_TOL_S = 1e-6
"""Tolerance on recorded frame times against frame_index / fps, s."""
_FORCE_MATCH_TOL = 1e-9
"""|newest force-history sample - the frame's contact wrench| accepted as the same sample."""


class GenerationError(RuntimeError):
    """Generation could not complete (names the task, the episode and the seeds)."""


class GenerationUsageError(ValueError):
    """The arguments do not describe a run that can start or resume (exit code 2)."""


# ---------------------------------------------------------------------------- seeds
def candidate_seeds(base_seed: int, episode_in_task: int, episodes_per_task: int,
                    max_tries: int = DEFAULT_MAX_TRIES) -> list[int]:
    """The seeds episode `episode_in_task` of a task tries, in order: S + e + j*N, j < max_tries.

    Disjoint between the episodes of a task, so each worker knows its seeds up front.
    """
    if not 0 <= episode_in_task < episodes_per_task:
        raise ValueError(f"episode_in_task {episode_in_task} not in [0, {episodes_per_task})")
    return [int(base_seed) + episode_in_task + j * episodes_per_task for j in range(max_tries)]


def largest_seed(base_seed: int, episodes_per_task: int, max_tries: int = DEFAULT_MAX_TRIES) -> int:
    """The largest seed a run may try: S + max_tries * N - 1."""
    return int(base_seed) + int(max_tries) * int(episodes_per_task) - 1


def check_seed_range(base_seed: int, episodes_per_task: int, max_tries: int = DEFAULT_MAX_TRIES) -> None:
    """Raise GenerationUsageError unless every seed the run may try is in [0, EVALUATION_SEED_START)."""
    if base_seed < 0:
        raise GenerationUsageError(f"--seed must be >= 0, got {base_seed}")
    top = largest_seed(base_seed, episodes_per_task, max_tries)
    if top >= EVALUATION_SEED_START:
        limit = EVALUATION_SEED_START - max_tries * episodes_per_task
        raise GenerationUsageError(
            f"--seed {base_seed} with {episodes_per_task} episodes per task and {max_tries} tries "
            f"reaches seed {top}, but seeds >= {EVALUATION_SEED_START} are evaluation seeds; "
            f"use --seed <= {limit}")


# ---------------------------------------------------------------------------- conversion
def force_history_from_log(
    times: np.ndarray,
    wrench: np.ndarray,
    frame_times: np.ndarray,
    frame_wrench: np.ndarray,
    samples: int = RATES.force_samples_per_frame,
    rate_hz: float = RATES.ft_sensor_hz,
) -> np.ndarray:
    """`observation.force_history` [T, samples, 6]: per frame, the `samples` sensor samples at
    or before the frame time, oldest first, padded at the start with the first sample.

    The log comes from Drake's `LogVectorOutput` at the sensor rate. Periodic publishes run
    before the discrete updates of the same instant, so the column logged at k / rate holds the
    sample the F/T sensor took at (k - 1) / rate, and column 0 is the sensor's state before its
    first sample. The lag (one period, or none for a logger without it) is detected by the rule
    that each frame's own contact wrench is the newest sample at the frame time.

    Args:
        times: [N] log times, s. wrench: [6, N] logged contact wrench.
        frame_times: [T] frame times, s. frame_wrench: [T, 6] the frames' contact wrench.
        samples: history length (30 = 0.1 s at 300 Hz). rate_hz: the sensor rate.

    Raises:
        ValueError: the log does not hold the frames' samples.
    """
    times = np.asarray(times, np.float64).reshape(-1)
    values = np.asarray(wrench, np.float64)
    if values.ndim != 2 or values.shape[0] != 6 or values.shape[1] != times.shape[0]:
        raise ValueError(f"force log: expected times [N] and wrench [6, N], got {times.shape} and "
                         f"{values.shape}")
    frame_times = np.asarray(frame_times, np.float64).reshape(-1)
    frame_wrench = np.asarray(frame_wrench, np.float64)
    period = 1.0 / rate_hz
    worst = math.inf
    for lag in (1, 0):
        sample_t = times[lag:] - lag * period
        vals = values[:, lag:].T
        count = np.searchsorted(sample_t, frame_times + 1e-3 * period, side="right")
        if vals.shape[0] == 0 or np.any(count == 0):
            continue
        idx = np.maximum(count[:, None] - samples + np.arange(samples)[None, :], 0)
        hist = vals[idx]
        err = float(np.max(np.abs(hist[:, -1] - frame_wrench))) if len(frame_times) else 0.0
        if err <= _FORCE_MATCH_TOL:
            return hist
        worst = min(worst, err)
    raise ValueError(f"force log: the frames' contact wrench is not among the logged sensor "
                     f"samples at the frame times (closest match off by {worst:.3g})")


def relative_action(action_abs: np.ndarray, p_WE: np.ndarray, q_WE: np.ndarray) -> np.ndarray:
    """The contract's action [T, 14] from the demonstrator's absolute one.

    `[target p (3), target q (4), target contact wrench (6), gripper target (1)]` becomes
    `[dp = p_target - p, dq = q_target * conj(q) (w >= 0), wrench, gripper]`, relative to the
    state (p_WE, q_WE) at the same frame (docs/conventions.md).
    """
    a = np.asarray(action_abs, np.float64)
    dp = a[:, 0:3] - np.asarray(p_WE, np.float64)
    dq = quat_canonical(quat_normalize(quat_mul(quat_normalize(a[:, 3:7]),
                                                quat_conj(quat_normalize(np.asarray(q_WE, np.float64))))))
    return np.concatenate([dp, dq, a[:, 7:13], a[:, 13:14]], axis=1)


def _stack(frames: list[dict[str, Any]], key: str, width: int) -> np.ndarray:
    try:
        out = np.stack([np.asarray(f[key], np.float64).reshape(-1) for f in frames])
    except KeyError as exc:
        raise ValueError(f"recorded frames lack '{key}'") from exc
    if out.shape[1] != width:
        raise ValueError(f"recorded '{key}' has {out.shape[1]} values per frame, expected {width}")
    return out


def episode_from_recording(task: Any, result: Any, spec: DatasetSpec, seed: int,
                           metadata: dict[str, Any] | None = None) -> Episode:
    """Convert one recorded trial (`run_episode(..., record=True)`) to an `Episode`.

    - state = [p_WE, q_WE (unit, in the reference hemisphere), gripper opening]; force = the frame's contact wrench;
      force_history from the 300 Hz log (`force_history_from_log`); both stored at the sensor's
      resolution (`quantize_wrench`: what a real F/T sensor reports is counts), the labels below
      computed from the unrounded wrench;
    - environment_state = the task's privileged world state (`Task.environment_state_names`) in
      the spec's union layout (`fvla_drake.data.environment_state.scatter`; 0 in other tasks' fields);
    - action = `relative_action` of the demonstrator's absolute command;
    - subtask_index and force_prompt = the supervisor's (checked against the task's prompts);
    - transition = s_hat_t of the frame's subtask (`subtask_transition_label`), its goal the pose
      and contact force at the frame on which the demonstrator completes the subtask
      (`subtask_force_range`, offline labelling as in the paper), the hold fraction from the
      demonstrator (`label_sources`; 1 once finished). So s_hat_t is 1 on the completing frame,
      and stays there on the frames after it that the supervisor still counts to the subtask
      (`label_sources`: it advances one step after the demonstrator, whose next primitive has by
      then moved the arm and changed the contact force). The last subtask of an episode has no
      completing frame in the recording: its goal is its last frame;
    - frames after the supervisor has passed the last subtask (no current subtask) are dropped.

    Args:
        task: the task object (`get_task(name)`): prompt, subtasks, name.
        result: the `EpisodeResult` with `frames` and `force_log`.
        spec: the dataset spec (fps, cameras).
        seed: the seed of the trial.
        metadata: JSON scalars for the episode's metadata.

    Raises:
        ValueError: the recording breaks an assumption of the conversion (names what).
    """
    frames = result.frames
    if not frames:
        raise ValueError("the trial recorded no frames")
    subtasks = tuple(task.subtasks)
    n_sub = len(subtasks)
    sub_all = np.rint(_stack(frames, "subtask_index", 1)[:, 0]).astype(np.int64)
    if np.any(np.diff(sub_all) < 0):
        t = int(np.argmax(np.diff(sub_all) < 0)) + 1
        raise ValueError(f"subtask_index decreases at frame {t}")
    keep = int(np.count_nonzero(sub_all < n_sub))
    if keep == 0:
        raise ValueError("no frame is inside a subtask")
    trimmed = len(frames) - keep
    frames = frames[:keep]
    sub = sub_all[:keep]
    T = keep

    times = np.array([float(f["t"]) for f in frames])
    expected_t = np.arange(T) / spec.fps
    if np.any(np.abs(times - expected_t) > _TIME_TOL_S):
        t = int(np.argmax(np.abs(times - expected_t) > _TIME_TOL_S))
        raise ValueError(f"frame {t} was recorded at {times[t]:.6f} s, expected {expected_t[t]:.6f} s "
                         f"({spec.fps} Hz frames)")

    ee = _stack(frames, "ee_pose", 7)
    p = ee[:, 0:3]
    q = orientation_canonical(quat_normalize(ee[:, 3:7]))
    grip = _stack(frames, "gripper_opening", 1)
    wrench = _stack(frames, "contact_wrench", 6)
    action_abs = _stack(frames, "action", 14)
    label = _stack(frames, "label", 10)
    expert_transition = _stack(frames, "transition", 1)[:, 0]

    log_t, log_w = result.force_log
    history = quantize_wrench(force_history_from_log(log_t, log_w, times, wrench))
    environment_state = None
    if spec.environment_state_names:
        fields = tuple(task.environment_state_names)
        environment_state = scatter(_stack(frames, "environment_state", len(fields)), fields,
                                    spec.environment_state_names)

    prompts = [str(f["force_prompt"]) for f in frames]
    for t, (s, text) in enumerate(zip(sub, prompts)):
        if text != subtasks[s].force_prompt:
            raise ValueError(f"force_prompt: frame {t} reads {text!r}, but subtask {s} of "
                             f"{task.name} is {subtasks[s].force_prompt!r}")

    s_hat = transition_labels(subtasks, sub, expert_transition, label, p, q, wrench)
    images = {}
    for cam in spec.cameras:
        key = f"image_{cam}"
        if key not in frames[0]:
            raise ValueError(f"recorded frames lack camera '{cam}' ({key})")
        images[cam] = np.stack([f[key] for f in frames])

    meta = dict(metadata or {})
    meta["frames_trimmed"] = int(trimmed)
    ends = transition_at_subtask_ends(s_hat.astype(np.float32), sub)  # as stored
    followed = [v for k, v in sorted(ends.items())][:-1]      # the subtasks that another follows
    meta["min_transition_at_subtask_end"] = round(min(followed or [1.0]), 6)
    return Episode.from_raw(
        images=images,
        state=np.concatenate([p, q, grip], axis=1),
        force=quantize_wrench(wrench),       # = the history's newest sample, at the same resolution
        force_history=history,
        action=relative_action(action_abs, p, q),
        transition=s_hat,
        subtask_index=sub,
        timestamp=expected_t,
        force_prompt=prompts,
        task=task.prompt,
        task_name=task.name,
        seed=seed,
        success=bool(result.summary["success"]),
        metadata=meta,
        environment_state=environment_state,
    )


def transition_labels(subtasks, sub: np.ndarray, expert_transition: np.ndarray, label: np.ndarray,
                      p: np.ndarray, q: np.ndarray, wrench: np.ndarray) -> np.ndarray:
    """s_hat_t [T] of a recorded episode's frames (see `episode_from_recording`).

    Args:
        subtasks: the task's `Subtask`s; sub: [T] the supervisor's subtask index of each frame;
        expert_transition: [T] the demonstrator's indicator; label: [T, 10] its label output
            (index 9: the hold fraction); p, q: [T, 3], [T, 4] p_WE (m), q_WE (wxyz);
        wrench: [T, 6] the contact wrench in S (N, Nm), unrounded.
    """
    source, completed = label_sources(expert_transition, sub)
    s_hat = np.empty(len(sub))
    for s in np.unique(sub):
        rows = np.flatnonzero(sub == s)
        st = subtasks[int(s)]
        done = rows[completed[rows]]
        end = int(done[0]) if done.size else int(rows[-1])    # the completing frame
        goal_p = np.repeat(p[end:end + 1], len(rows), axis=0)
        goal_q = np.repeat(q[end:end + 1], len(rows), axis=0)
        force_range = subtask_force_range(st, wrench[end])
        dwell = np.where(completed[rows], 1.0, label[source[rows], 9]) if st.dwell_s > 0 else None
        s_hat[rows] = subtask_transition_label(
            p[rows], q[rows], wrench[rows], goal_p, goal_q,
            contact=st.contact, force_range_N=force_range, dwell_fraction=dwell)
        s_hat[rows[rows > end]] = s_hat[end]           # completed: the label holds
    return s_hat


def transition_at_subtask_ends(transition: np.ndarray, subtask_index: np.ndarray) -> dict[int, float]:
    """s_hat_t at the last frame of each subtask of an episode: {subtask: value}."""
    sub = np.asarray(subtask_index).reshape(-1)
    s_hat = np.asarray(transition, np.float64).reshape(-1)
    return {int(s): float(s_hat[np.flatnonzero(sub == s)[-1]]) for s in np.unique(sub)}


# ---------------------------------------------------------------------------- JSON helpers
def _json_safe(obj: Any) -> Any:
    """A JSON-serialisable copy: non-finite floats become None, tuples lists, numpy scalars Python."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _json_line(obj: Any) -> str:
    return json.dumps(_json_safe(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _trial_summary(summary: dict[str, Any]) -> dict[str, Any]:
    """The trial summary without wall-clock figures (the log must be deterministic)."""
    return {k: v for k, v in summary.items() if k != "wall_time_s"}


def _scalar_metadata(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary's deterministic JSON scalars, flattened (`details/<key>` for task figures)."""
    out: dict[str, Any] = {}
    for key in ("sim_time_s", "max_force_N", "subtasks_completed", "subtasks_total"):
        if key in summary:
            out[key] = summary[key]
    for key, value in (summary.get("details") or {}).items():
        out[f"details/{key}"] = value
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in out.items()
            if isinstance(v, (bool, int, float, str, np.generic))
            and not (isinstance(v, float) and not math.isfinite(v))}


# ---------------------------------------------------------------------------- the worker
@dataclass(frozen=True)
class EpisodeJob:
    """One episode to record: everything a worker needs, picklable."""

    out_dir: str
    task_name: str
    task_position: int
    episode_in_task: int
    episodes_per_task: int
    base_seed: int
    max_tries: int
    action_noise_m: float = 0.0
    """DART-style noise on the executed motion (ActionNoiseConfig.sigma_m, m; 0: off)."""
    corrective_share: float | None = None
    """With noise on: the share of perturbed episodes, each trial's seed deciding (None: all,
    and the metadata as before the option existed)."""

    def noise_for(self, seed: int) -> ActionNoiseConfig | None:
        """The noise of the trial on `seed` (None: a clean trial)."""
        if self.action_noise_m <= 0:
            return None
        if self.corrective_share is not None and not is_corrective(seed, self.corrective_share):
            return None
        return ActionNoiseConfig(sigma_m=self.action_noise_m, seed=seed)

    @property
    def episode_index(self) -> int:
        return episode_index_for(self.task_position, self.episode_in_task, self.episodes_per_task)

    @property
    def seeds(self) -> list[int]:
        return candidate_seeds(self.base_seed, self.episode_in_task, self.episodes_per_task, self.max_tries)


CORRECTIVE_STREAM = 0x5EED_C0DE
"""Mixed into a seed for the corrective-or-clean choice (a stream of its own: no task draws it)."""


def is_corrective(seed: int, share: float) -> bool:
    """Whether the trial on `seed` is perturbed when a `share` of the episodes is: a uniform
    number drawn from (seed, CORRECTIVE_STREAM) below `share`."""
    return bool(np.random.default_rng([int(seed), CORRECTIVE_STREAM]).random() < share)


def entry_path(root: Path, episode_index: int) -> Path:
    """The journal file holding an episode's generation-log entry."""
    return Path(root) / GENERATION_ENTRIES_DIR / f"episode_{episode_index:06d}.json"


def generate_episode(job: EpisodeJob) -> dict[str, Any]:
    """Simulate, convert and stage one episode (runs in a worker process); the parent commits it.

    Tries the job's seeds in order until the demonstrator succeeds, then builds the episode's
    files in the dataset's staging folder (`LeRobotV3Writer.stage_episode`). Nothing in the dataset
    itself is written here: `commit_episode` (the parent, the dataset's one writer) writes the
    generation-log entry and commits the staged files.

    Returns:
        identity and timing of the episode, its staged files (`"staged"`) and its generation-log
        entry (`"entry"`); `{"episode_index", "skipped": True}` for an already committed one.

    Raises:
        GenerationError: the demonstrator failed on every seed, or the recording could not be
            converted; names the task, the episode and the seeds.
    """
    wall0 = time.perf_counter()
    writer = LeRobotV3Writer(Path(job.out_dir))
    if writer.is_complete(job.episode_index):
        return {"episode_index": job.episode_index, "skipped": True}
    episode, out = _record_episode(job, writer.spec)
    out["staged"] = writer.stage_episode(episode, job.episode_index)
    out["wall_s"] = time.perf_counter() - wall0
    return out


def build_episode(job: EpisodeJob, spec_json: dict[str, Any]) -> dict[str, Any]:
    """`generate_episode` for a worker that cannot see the dataset's disk (the Ray backend): the
    episode's files are built in memory (`build_episode_files`) and returned (`"built"`); the
    driver stages and commits them. Writes nothing anywhere, so a worker that dies (and the task
    Ray retries) leaves nothing behind."""
    wall0 = time.perf_counter()
    spec = DatasetSpec.from_json(spec_json)
    episode, out = _record_episode(job, spec)
    out["built"] = build_episode_files(spec, episode, job.episode_index)
    out["wall_s"] = time.perf_counter() - wall0
    return out


def _record_episode(job: EpisodeJob, spec: DatasetSpec) -> tuple[Episode, dict[str, Any]]:
    """Record one episode (the demonstrator on the job's seeds until one succeeds) and convert
    it: (the Episode, its result without files or total wall time)."""
    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.runner import run_episode

    index = job.episode_index
    task = get_task(job.task_name)
    where = f"task {job.task_name}, episode {job.episode_in_task} (dataset episode {index})"
    attempts: list[dict[str, Any]] = []
    sim_wall = 0.0
    result = None
    for seed in job.seeds:
        noise = job.noise_for(seed)
        r = run_episode(job.task_name, seed, policy=POLICY, record=True, action_noise=noise)
        sim_wall += float(r.summary.get("wall_time_s", 0.0))
        attempts.append(_trial_summary(r.summary))
        if r.summary.get("success"):
            result = r
            break
    if result is None:
        tried = ", ".join(f"seed {a['seed']}: {a.get('failure')}" for a in attempts)
        raise GenerationError(f"{where}: the demonstrator failed on all {len(attempts)} tried "
                              f"seeds ({tried}); raise --max-tries or fix the demonstrator")
    seed = int(attempts[-1]["seed"])
    tried_seeds = [int(a["seed"]) for a in attempts]
    metadata = {
        "policy": POLICY,
        "base_seed": int(job.base_seed),
        "episode_in_task": int(job.episode_in_task),
        "tried_seeds": ",".join(map(str, tried_seeds)),
        "tries": len(tried_seeds),
        **_noise_metadata(job, seed),
        **_scalar_metadata(attempts[-1]),
    }
    try:
        episode = episode_from_recording(task, result, spec, seed, metadata)
    except ValueError as exc:
        raise GenerationError(f"{where}, seed {seed}: {exc}") from exc
    entry = {
        "episode_index": index,
        "task": job.task_name,
        "episode_in_task": job.episode_in_task,
        "seed": seed,
        "tried_seeds": tried_seeds,
        "frames": episode.length,
        "frames_trimmed": int(episode.metadata["frames_trimmed"]),
        "transition_at_subtask_end": [
            round(v, 6) for _, v in sorted(transition_at_subtask_ends(episode.transition,
                                                                      episode.subtask_index).items())],
        "attempts": attempts,
    }
    return episode, {"episode_index": index, "skipped": False, "task": job.task_name, "seed": seed,
                     "tries": len(tried_seeds), "frames": episode.length, "sim_wall_s": sim_wall,
                     "entry": entry}


def _noise_metadata(job: EpisodeJob, seed: int) -> dict[str, Any]:
    """The episode's noise keys: none for a clean dataset; `action_noise_m` for one perturbed
    throughout; with a corrective share, `corrective` (1/0) and `action_noise_m` (0 when clean)
    on every episode."""
    if job.action_noise_m <= 0:
        return {}
    if job.corrective_share is None:
        return {"action_noise_m": float(job.action_noise_m)}
    noise = job.noise_for(seed)
    return {"corrective": int(noise is not None), "action_noise_m": float(noise.sigma_m) if noise else 0.0}


def commit_episode(writer: LeRobotV3Writer, result: dict[str, Any]) -> None:
    """Commit what `generate_episode` staged (the parent's side): the generation-log entry first
    (atomically), then the episode's files and record (`LeRobotV3Writer.commit`, the commit point).
    A result without staged files (a skipped episode) commits nothing."""
    built = result.pop("built", None)
    staged = writer.stage_files(built) if built is not None else result.pop("staged", None)
    entry = result.pop("entry", None)
    if staged is None:
        return
    path = entry_path(writer.root, staged.episode_index)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (_json_line(entry) + "\n").encode())
    writer.commit(staged, overwrite=False)


# ---------------------------------------------------------------------------- the run
@dataclass(frozen=True)
class GenerationConfig:
    """What defines a dataset's content (recorded in `.fvla/generate.json` for `--resume`)."""

    tasks: tuple[str, ...]
    episodes_per_task: int
    seed: int
    action_noise_m: float = 0.0
    """DART-style noise on the demonstrator's executed free-space motion, m (0: the reference
    dataset's clean demonstrations; fvla_drake.config.ActionNoiseConfig)."""
    corrective_share: float | None = None
    """With noise on, the share of perturbed episodes (EpisodeJob.corrective_share; None: all)."""

    def to_json(self) -> dict[str, Any]:
        # the noise keys only when on: the reference dataset's generate.json stays as it was
        noise = ({"action_noise_m": self.action_noise_m, "action_noise_mode": ActionNoiseConfig().mode}
                 if self.action_noise_m > 0 else {})
        if self.corrective_share is not None:
            noise["corrective_share"] = self.corrective_share
        return {"format": CONFIG_FORMAT, "tasks": list(self.tasks),
                "episodes_per_task": self.episodes_per_task, "seed": self.seed, "policy": POLICY, **noise}

    @property
    def total_episodes(self) -> int:
        return len(self.tasks) * self.episodes_per_task


def default_spec() -> DatasetSpec:
    """The dataset spec of the station's default cameras (all at the policy's resolution)."""
    shapes = {(c.height, c.width) for c in default_cameras()}
    if len(shapes) != 1:
        raise GenerationError(f"the default cameras have different resolutions {sorted(shapes)}; "
                              "the dataset needs one image shape")
    from fvla_drake.data.environment_state import environment_state_layout
    names, per_task = environment_state_layout()   # every task's fields, whatever tasks a run records
    return DatasetSpec(image_shape=shapes.pop(), environment_state_names=names, environment_state_tasks=per_task)


def _prepare_output(root: Path, config: GenerationConfig, resume: bool) -> LeRobotV3Writer:
    """Create DIR (or check it for --resume) and return the parent's writer."""
    config_path = root / GENERATION_CONFIG_PATH
    if root.exists() and not root.is_dir():
        raise GenerationUsageError(f"--out {root} exists and is not a directory")
    non_empty = root.is_dir() and any(p.name != LOCK_NAME for p in root.iterdir())
    if non_empty and not resume:
        raise GenerationUsageError(f"output directory {root} exists and is not empty; pass --resume "
                                   "to continue that run, or choose another --out")
    if non_empty:
        if not config_path.exists():
            raise GenerationUsageError(f"cannot resume {root}: it holds no {GENERATION_CONFIG_PATH} "
                                       "(not made by fvla_drake.data.generate)")
        try:
            recorded = json.loads(config_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise GenerationUsageError(f"cannot resume {root}: unreadable {config_path} ({exc})") from exc
        wanted = config.to_json()
        diffs = [f"{k} {recorded.get(k)!r} (given {wanted.get(k)!r})" for k in sorted(set(wanted) | set(recorded))
                 if recorded.get(k) != wanted.get(k)]
        if diffs:
            raise GenerationUsageError(f"cannot resume {root} with other arguments: it was made with "
                                       + ", ".join(diffs))
    else:
        root.mkdir(parents=True, exist_ok=True)
        config_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(config_path, (json.dumps(config.to_json(), indent=2) + "\n").encode())
    try:
        return LeRobotV3Writer(root, default_spec())
    except DatasetError as exc:
        raise GenerationUsageError(f"cannot resume {root}: {exc}") from exc


def _write_generation_log(root: Path, n_episodes: int) -> list[dict[str, Any]]:
    """Assemble meta/generation_log.jsonl from the journal entries, in episode order; return them."""
    entries, lines = [], []
    for i in range(n_episodes):
        path = entry_path(root, i)
        try:
            entry = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"generation log entry missing or unreadable ({exc}); delete the "
                               f"episode's record and rerun with --resume", i, path) from exc
        entries.append(entry)
        lines.append(_json_line(entry))
    atomic_write_bytes(root / GENERATION_LOG_PATH, ("\n".join(lines) + "\n").encode())
    return entries


def run_generation(config: GenerationConfig, out_dir: str | Path, *, workers: int = 1,
                   resume: bool = False, max_tries: int = DEFAULT_MAX_TRIES,
                   progress: bool = True, backend: str = "processes",
                   ray_address: str | None = None) -> dict[str, Any]:
    """Record every missing episode with `workers` processes (or as Ray tasks: `backend="ray"`,
    on the cluster at `ray_address`, else on a local Ray with `workers` CPUs), then finalize the
    dataset.

    Returns:
        a summary: episodes, frames, how many were generated / already there, wall time,
        episodes per hour, and the per-episode timings of this run.

    Raises:
        GenerationUsageError: DIR cannot be used (non-empty without `resume`, other arguments).
        GenerationError: an episode could not be generated (or a worker died); the committed
            episodes are kept for `--resume`.
    """
    if workers < 1:
        raise GenerationUsageError(f"--workers must be >= 1, got {workers}")
    problem = backend_problem(backend, ray_address)
    if problem is not None:
        raise GenerationUsageError(problem)
    if max_tries < 1:
        raise GenerationUsageError(f"--max-tries must be >= 1, got {max_tries}")
    check_seed_range(config.seed, config.episodes_per_task, max_tries)
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise GenerationUsageError(f"--out {root} exists and is not a directory")
    try:
        lock = FolderLock(root, LOCK_WHAT).acquire()
    except FolderLockedError as exc:
        raise GenerationUsageError(f"--out {exc}") from None
    try:
        return _run_generation_locked(config, root, workers, resume, max_tries, progress, backend, ray_address)
    finally:
        lock.release()


def _run_generation_locked(config: GenerationConfig, root: Path, workers: int, resume: bool,
                           max_tries: int, progress: bool, backend: str = "processes",
                           ray_address: str | None = None) -> dict[str, Any]:
    wall0 = time.perf_counter()
    writer = _prepare_output(root, config, resume)
    done = set(writer.completed())
    for index in sorted(done):
        problem = writer.damage(index)
        if problem is not None:
            print(f"warning: episode {index}: {problem}; generating it again", file=sys.stderr)
            writer.uncommit(index)
            done.discard(index)
    jobs = [EpisodeJob(str(root), name, pos, k, config.episodes_per_task, config.seed, max_tries, config.action_noise_m,
                       config.corrective_share)
            for pos, name in enumerate(config.tasks) for k in range(config.episodes_per_task)]
    pending = [j for j in jobs if j.episode_index not in done]
    results: list[dict[str, Any]] = []
    if pending and backend == "ray":
        results = _run_ray(pending, writer, workers, ray_address, total=len(jobs), progress=progress)
    elif pending:
        results = _run_pool(pending, workers, total=len(jobs), progress=progress,
                            on_result=lambda r: commit_episode(writer, r))
    entries = _write_generation_log(root, config.total_episodes)
    info = writer.finalize(expected_episodes=config.total_episodes)
    wall = time.perf_counter() - wall0
    generated = [r for r in results if not r.get("skipped")]
    low = sorted({e["task"] for e in entries if low_end_transition(e.get("transition_at_subtask_end") or [])})
    return {
        "out": str(root),
        "episodes": info["total_episodes"],
        "frames": info["total_frames"],
        "generated": len(generated),
        "already_done": len(jobs) - len(pending),
        "workers": min(workers, max(1, len(pending))) if ray_address is None else None,
        "backend": backend,
        "wall_s": round(wall, 3),
        "episodes_per_hour": round(len(generated) / wall * 3600.0, 1) if generated else None,
        "mean_trial_wall_s": (round(sum(r["sim_wall_s"] for r in generated) / len(generated), 3)
                              if generated else None),
        "mean_episode_wall_s": (round(sum(r["wall_s"] for r in generated) / len(generated), 3)
                                if generated else None),
        "low_end_transition_episodes": sum(
            low_end_transition(e.get("transition_at_subtask_end") or []) for e in entries),
        "low_end_transition_tasks": low,
        "episode_timings": [{k: r[k] for k in ("episode_index", "task", "seed", "tries", "frames",
                                                "sim_wall_s", "wall_s")} for r in generated],
    }


WORKER_MAX_EPISODES = 25
"""A pool of workers runs at most `workers * WORKER_MAX_EPISODES` episodes, then a fresh pool takes
the next ones: each episode builds a new station (plant, VTK renderer, cameras) and some of it
outlives the episode (~28 MB, docs/performance.md "Worker memory"). Episodes are pure functions of
their seeds (tests/test_determinism.py, tests/test_data_generate.py), so recycling changes no byte.
Recycling is by waves (`_run_pool`), not `ProcessPoolExecutor(max_tasks_per_child=...)`, which on
Python 3.11-3.13 stops scheduling once a worker reaches its limit while tasks are queued (CPython
gh-115634)."""


def _run_pool(jobs: list[EpisodeJob], workers: int, total: int, progress: bool,
              fn: Callable[[EpisodeJob], dict[str, Any]] | None = None,
              on_result: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run the jobs (`fn`, default `generate_episode`) in spawn process pools under a progress bar;
    `on_result` (in this process: the commit) takes each result as it arrives. The first failure
    stops the rest (episodes already running still finish and are committed). Each pool runs at
    most `workers * WORKER_MAX_EPISODES` jobs, then a fresh one takes the next (the memory bound
    of long runs, WORKER_MAX_EPISODES).

    The workers ignore SIGINT and die with this process (`_worker_init`); on KeyboardInterrupt
    they are killed before it propagates, so nothing is left running or waited for at exit."""
    from tqdm import tqdm

    fn = generate_episode if fn is None else fn
    ctx = multiprocessing.get_context("spawn")
    n_workers = max(1, min(workers, len(jobs)))
    wave = n_workers * max(1, WORKER_MAX_EPISODES)
    results: list[dict[str, Any]] = []
    error: GenerationError | None = None
    bar = tqdm(total=total, initial=total - len(jobs), desc="episodes", unit="ep",
               disable=not progress, file=sys.stderr, dynamic_ncols=True)
    try:
        for first in range(0, len(jobs), wave):
            executor = ProcessPoolExecutor(max_workers=min(n_workers, len(jobs) - first), mp_context=ctx,
                                           initializer=_worker_init, initargs=(os.getpid(),))
            try:
                error = _run_wave(executor, fn, jobs[first:first + wave], results, bar, on_result)
            except BaseException:
                _stop_workers(executor)
                raise
            executor.shutdown(wait=True, cancel_futures=True)
            if error is not None:
                break
    finally:
        bar.close()
    if error is not None:
        raise error
    return results


def _run_ray(jobs: list[EpisodeJob], writer: LeRobotV3Writer, workers: int, address: str | None,
             total: int, progress: bool) -> list[dict[str, Any]]:
    """The Ray backend of `_run_pool`: each job a Ray task running `build_episode` (its files come
    back in memory), committed here by `commit_episode` as it arrives; the first failure stops
    the rest. A Ray worker runs at most WORKER_MAX_EPISODES episodes, as a pool's worker does."""
    from tqdm import tqdm

    from fvla_drake.utils.ray_backend import RayUnavailableError, run_on_ray

    def as_error(job: EpisodeJob, exc: BaseException) -> GenerationError:
        if isinstance(exc, GenerationError):
            return exc
        err = GenerationError(f"task {job.task_name}, episode {job.episode_in_task}: {type(exc).__name__}: {exc}; "
                              "the committed episodes are kept, rerun with --resume")
        err.__cause__ = exc
        return err

    bar = tqdm(total=total, initial=total - len(jobs), desc="episodes", unit="ep",
               disable=not progress, file=sys.stderr, dynamic_ncols=True)
    try:
        results, error = run_on_ray(build_episode, jobs, args=(writer.spec.to_json(),), workers=workers,
                                    address=address, max_calls=WORKER_MAX_EPISODES,
                                    on_result=lambda r: commit_episode(writer, r), on_error=as_error, bar=bar)
    except RayUnavailableError as exc:
        raise GenerationUsageError(str(exc)) from None
    finally:
        bar.close()
    if error is not None:
        raise error
    return results


def _run_wave(executor: ProcessPoolExecutor, fn: Callable[[EpisodeJob], dict[str, Any]], jobs: list[EpisodeJob],
              results: list[dict[str, Any]], bar,
              on_result: Callable[[dict[str, Any]], None] | None = None) -> GenerationError | None:
    """One pool's jobs: results committed (`on_result`) and appended as they finish; the first
    failure cancels the jobs not yet started and is returned (None: all done)."""
    error: GenerationError | None = None
    with _children_ignore_sigint():
        futures = {executor.submit(fn, job): job for job in jobs}
    for fut in as_completed(futures):
        job = futures[fut]
        try:
            r = fut.result()
            if on_result is not None:
                on_result(r)
        except CancelledError:
            continue
        except BrokenProcessPool as exc:
            if error is None:
                error = GenerationError(
                    f"a worker process died while episodes were running (killed, or out of "
                    f"memory?): {str(exc).rstrip('.')}; the committed episodes are kept, rerun with --resume")
            continue
        except Exception as exc:  # noqa: BLE001 - reported once, the rest cancelled
            if error is None:
                if isinstance(exc, GenerationError):
                    error = exc
                else:
                    error = GenerationError(f"task {job.task_name}, episode {job.episode_in_task}: "
                                            f"{type(exc).__name__}: {exc}")
                    error.__cause__ = exc
                for other in futures:
                    other.cancel()
            continue
        results.append(r)
        bar.update(1)
        if not r.get("skipped"):
            bar.set_postfix_str(f"{r['task']} seed {r['seed']}", refresh=False)
    return error


# ---------------------------------------------------------------------------- CLI
def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def parse_tasks(text: str) -> tuple[str, ...]:
    """`all` or a comma-separated list of task names -> the names, in registry order, once each."""
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise GenerationUsageError("--tasks is empty; give 'all' or task names separated by commas")
    if names == ["all"]:
        return TASK_NAMES
    unknown = [n for n in names if n not in TASK_NAMES]
    if unknown:
        raise GenerationUsageError(f"unknown task {', '.join(repr(u) for u in unknown)}; known tasks: "
                                   f"{', '.join(TASK_NAMES)} (or 'all')")
    return tuple(n for n in TASK_NAMES if n in names)


def _check_tasks_available(names: Sequence[str]) -> None:
    """Import each task now, so that a task whose module is missing fails before any work."""
    from fvla_drake.tasks import get_task

    for name in names:
        try:
            get_task(name)
        except ImportError as exc:
            raise GenerationUsageError(f"task '{name}' is not available yet ({exc})") from exc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m fvla_drake.data.generate",
        description="Record demonstrations of the scripted demonstrators into a LeRobot v3 dataset.",
        epilog="example: fvla-generate --tasks all --episodes-per-task 200 --out data/forcevla2_sim --seed 0 "
               "--workers 2   (the training set; add --resume to continue an interrupted run)")
    p.add_argument("--tasks", required=True,
                   help=f"'all' or comma-separated task names ({', '.join(TASK_NAMES)})")
    p.add_argument("--episodes-per-task", type=_positive_int, required=True, metavar="N",
                   help="successful episodes per task (the full dataset: 200)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="dataset directory")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="base seed: episode e tries S+e, S+e+N, ... (default 0)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="K",
                   help="worker processes (default 1)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in DIR (same --tasks, -N, --seed)")
    p.add_argument("--max-tries", type=_positive_int, default=DEFAULT_MAX_TRIES, metavar="T",
                   help=f"seeds tried per episode before failing (default {DEFAULT_MAX_TRIES})")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA_M",
                   help="DART-style noise on the executed free-space motion, m (ActionNoiseConfig.sigma_m; "
                        "default 0: clean demonstrations)")
    p.add_argument("--corrective-share", type=float, default=None, metavar="F",
                   help="with --action-noise: perturb only this share of the episodes (0..1), each trial's seed "
                        "deciding; every episode's metadata says whether it was (default: all)")
    add_backend_arguments(p, "episodes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI. Prints a JSON summary on its last stdout line; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        tasks = parse_tasks(args.tasks)
        if not (args.action_noise >= 0 and math.isfinite(args.action_noise)):
            raise GenerationUsageError(f"--action-noise must be a finite number >= 0 (m), got {args.action_noise}")
        share = args.corrective_share
        if share is not None and not (0.0 <= share <= 1.0):
            raise GenerationUsageError(f"--corrective-share must be a number in [0, 1], got {share}")
        if share is not None and args.action_noise <= 0:
            raise GenerationUsageError("--corrective-share needs --action-noise SIGMA_M > 0 (the noise of the "
                                       "perturbed episodes)")
        config = GenerationConfig(tasks=tasks, episodes_per_task=args.episodes_per_task, seed=args.seed,
                                  action_noise_m=args.action_noise, corrective_share=share)
        check_seed_range(config.seed, config.episodes_per_task, args.max_tries)
        _check_tasks_available(tasks)
        summary = run_generation(config, args.out, workers=args.workers, resume=args.resume,
                                 max_tries=args.max_tries, progress=not args.no_progress,
                                 backend=args.backend, ray_address=args.ray_address)
    except GenerationUsageError as exc:
        parser.error(str(exc))  # exit code 2
    except (GenerationError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a further Ctrl-C must not cut the exit short
        print(f"interrupted: the committed episodes in {args.out} are kept; rerun with --resume",
              file=sys.stderr)
        return 130
    summary.pop("episode_timings")
    if summary["low_end_transition_episodes"]:
        print(f"warning: {summary['low_end_transition_episodes']} episodes "
              f"({', '.join(summary['low_end_transition_tasks'])}) end a subtask with s_hat_t < "
              f"{END_TRANSITION_WARN_BELOW} (see 'transition_at_subtask_end' in "
              f"{GENERATION_LOG_PATH}): a policy trained on them may not advance that subtask",
              file=sys.stderr)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
