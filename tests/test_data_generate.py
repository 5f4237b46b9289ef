"""The generation CLI (fvla_drake.data.generate): a real press_bottle dataset read back field by
field against an independent recording, resume after a kill is byte-identical, argument errors
exit 2, and the pieces (seeds, s_hat_t, label sources, force history, relative actions) on
hand-computed values.

Cost: three short generation runs of 2 press_bottle episodes (workers 2, then a killed run with
workers 1 and its --resume) plus one recording; about 40-60 s on 2 cores.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from fvla_drake.config import ORIENTATION_HEMISPHERE_REF
import pytest

from fvla_drake.data.generate import (
    EVALUATION_SEED_START,
    GENERATION_LOG_PATH,
    TRANSITION_DISTANCE_UNIT_M,
    GenerationUsageError,
    candidate_seeds,
    check_seed_range,
    force_history_from_log,
    label_sources,
    transition_labels,
    largest_seed,
    main,
    parse_tasks,
    relative_action,
    subtask_transition_label,
)
from fvla_drake.data.quaternion import quat_mul
from fvla_drake.data.episode import WRENCH_RESOLUTION, quantize_wrench
from fvla_drake.data.lerobot_v3 import LeRobotV3Writer
from fvla_drake.data.reader import LeRobotV3Dataset

REPO = Path(__file__).resolve().parents[1]
TASK = "press_bottle"
EPISODES = 2
SEED = 0
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
ROT_Z_90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])


def cli(out: Path, *extra: str, workers: int = 1, **popen) -> list[str]:
    return [sys.executable, "-m", "fvla_drake.data.generate", "--tasks", TASK,
            "--episodes-per-task", str(EPISODES), "--out", str(out), "--seed", str(SEED),
            "--workers", str(workers), "--no-progress", *extra]


def env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")


def assert_same_rotations(a: np.ndarray, b: np.ndarray, atol: float) -> None:
    """Rows of a and b are the same unit quaternions up to sign (q and -q: one rotation; the sign
    of a quaternion with w = 0, the tool pointing down, is arbitrary)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    err = np.minimum(np.abs(a - b).max(axis=1), np.abs(a + b).max(axis=1))
    assert err.max() <= atol, (int(err.argmax()), a[err.argmax()], b[err.argmax()])


def tree(root: Path) -> dict[str, bytes]:
    """relpath -> bytes of every file of a generated dataset (the reader's .cache aside)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.relative_to(root).parts[0] != ".cache"}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, dict[str, bytes]]:
    """An uninterrupted run with two workers, and its files before anyone reads them."""
    out = tmp_path_factory.mktemp("gen") / "ref"
    proc = subprocess.run(cli(out, workers=2), env=env(), cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == EPISODES and summary["generated"] == EPISODES
    return out, tree(out)


# ------------------------------------------------------------------ the dataset, field by field
def test_dataset_matches_an_independent_recording(reference):
    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.runner import run_episode

    root, _ = reference
    task = get_task(TASK)
    log = [json.loads(line) for line in (root / GENERATION_LOG_PATH).read_text().splitlines()]
    assert [e["episode_index"] for e in log] == list(range(EPISODES))
    for k, entry in enumerate(log):
        assert entry["tried_seeds"] == candidate_seeds(SEED, k, EPISODES)[:len(entry["tried_seeds"])]
        assert entry["seed"] == entry["tried_seeds"][-1] and entry["attempts"][-1]["success"]
        assert all("wall_time_s" not in a for a in entry["attempts"])
        assert min(entry["transition_at_subtask_end"]) >= 0.9  # press_bottle's labels reach 0.9

    ds = LeRobotV3Dataset(root, frame_cache="lru")
    assert len(ds.episodes) == EPISODES and ds.tasks == [task.prompt]
    ep = ds.read_episode(0)
    assert ep.task == task.prompt and ep.task_name == TASK and ep.success
    assert ep.seed == log[0]["seed"]
    assert ep.metadata["tried_seeds"] == ",".join(map(str, log[0]["tried_seeds"]))
    assert ep.metadata["episode_in_task"] == 0 and ep.metadata["base_seed"] == SEED

    raw = run_episode(TASK, ep.seed, policy="expert", record=True)  # independent recording
    frames = raw.frames
    assert ep.length == len(frames)
    ee = np.stack([f["ee_pose"] for f in frames])

    # state = [p, q (reference hemisphere: q . q_ref >= 0, docs/conventions.md), gripper]
    np.testing.assert_allclose(ep.state[:, 0:3], ee[:, 0:3], atol=1e-6)
    assert_same_rotations(ep.state[:, 3:7], ee[:, 3:7], atol=1e-6)
    assert np.all(ep.state[:, 3:7] @ np.asarray(ORIENTATION_HEMISPHERE_REF) >= 0.0)
    assert np.all(np.abs(np.diff(ep.state[:, 3:7], axis=0)).max(axis=1) < 0.1)    # no sign flips
    np.testing.assert_allclose(ep.state[:, 7], [f["gripper_opening"][0] for f in frames], atol=1e-7)

    # force = the frame's contact wrench; history = the 30 sensor samples up to the frame; both
    # at the sensor's resolution (issue 25 item 9)
    wrench = np.stack([f["contact_wrench"] for f in frames])
    np.testing.assert_array_equal(ep.force, quantize_wrench(wrench))
    np.testing.assert_array_equal(ep.force_history[:, -1], ep.force)
    half = np.asarray(WRENCH_RESOLUTION) / 2 + 1e-6
    _, log_w = raw.force_log  # column j holds the sample taken at (j - 1) / 300 s
    for t in (0, 1, ep.length // 2, ep.length - 1):
        cols = np.maximum(30 * t + 1 - np.arange(29, -1, -1), 1)
        assert np.all(np.abs(ep.force_history[t] - log_w[:, cols].T) <= half)
        np.testing.assert_array_equal(ep.force_history[t], quantize_wrench(log_w[:, cols].T))

    # environment_state: the task's privileged fields in their union columns, 0 in the others
    names = ds.environment_state_names
    assert ds.environment_state_tasks[TASK] == list(task.environment_state_names)
    mine = [names.index(n) for n in task.environment_state_names]
    np.testing.assert_allclose(ep.environment_state[:, mine], np.stack([f["environment_state"] for f in frames]),
                               rtol=1e-6, atol=1e-7)
    others = np.ones(len(names), bool)
    others[mine] = False
    assert others.any() and np.all(ep.environment_state[:, others] == 0.0)
    assert "observation.environment_state" not in ds[0]       # a label, never a sample's input

    # actions relative to the state at their frame: re-derive the absolute targets
    target = np.stack([f["action"] for f in frames])
    np.testing.assert_allclose(ep.action[:, 0:3] + ep.state[:, 0:3], target[:, 0:3], atol=2e-6)
    assert np.all(ep.action[:, 3] >= 0.0)
    q_target = quat_mul(ep.action[:, 3:7].astype(np.float64), ep.state[:, 3:7].astype(np.float64))
    assert_same_rotations(q_target, target[:, 3:7], atol=2e-6)
    np.testing.assert_allclose(ep.action[:, 7:14], target[:, 7:14], atol=1e-5)

    # prompts and subtasks
    assert ep.force_prompt == [f["force_prompt"] for f in frames]
    sub = ep.subtask_index
    np.testing.assert_array_equal(sub, [int(f["subtask_index"][0]) for f in frames])
    assert np.all(np.diff(sub) >= 0) and sub[0] == 0 and sub[-1] == len(task.subtasks) - 1
    assert all(ep.force_prompt[t] == task.subtasks[s].force_prompt for t, s in enumerate(sub))

    # s_hat_t: in [0, 1], low where a subtask starts, high where it ends
    s_hat = ep.transition
    assert np.all((s_hat >= 0.0) & (s_hat <= 1.0))
    for s in range(len(task.subtasks)):
        rows = np.flatnonzero(sub == s)
        assert s_hat[rows[-1]] >= 0.5, (s, s_hat[rows])
        assert s_hat[rows[0]] < s_hat[rows[-1]], (s, s_hat[rows])
        if s < len(task.subtasks) - 1:   # a completed subtask ends at 1: the label holds after completion
            assert s_hat[rows[-1]] == pytest.approx(1.0), (s, s_hat[rows])
    press = [i for i, st in enumerate(task.subtasks) if st.dwell_s > 0]
    for s in press:  # the hold: s_hat rises with the dwell fraction, no dip before the end
        rows = np.flatnonzero(sub == s)
        assert np.all(s_hat[rows[-2:]] > 0.95)

    # images: the decoded videos against the renders (v2: 4:2:0, CRF 26; 32.4-36.6 dB measured
    # against v1's near-lossless frames, benchmarks/video_encoding_check.py)
    for cam in ds.cameras:
        recorded = np.stack([f[f"image_{cam}"] for f in frames]).astype(np.float64)
        mse = np.mean((ep.images[cam].astype(np.float64) - recorded) ** 2)
        assert 10 * math.log10(255.0**2 / max(mse, 1e-12)) > 30.0, cam

    sample = ds[int(ds.episodes[1].from_index) + 3]
    assert sample["action"].shape == (30, 14) and sample["task"] == task.prompt


# ------------------------------------------------------------------ resume after a kill
def worker_pids(parent: int) -> list[int]:
    """The generation workers among the children of `parent` (not multiprocessing's tracker)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmd = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ")
        except (OSError, IndexError):
            continue
        if int(fields[1]) == parent and b"spawn_main" in cmd and b"resource_tracker" not in cmd:
            out.append(int(stat.parent.name))
    return out


def test_resume_after_kill_is_byte_identical(reference, tmp_path):
    _, ref_tree = reference
    out = tmp_path / "killed"
    proc = subprocess.Popen(cli(out, workers=1), env=env(), cwd=REPO, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = out / ".fvla/episodes/episode_000000.json"
    try:
        deadline = time.monotonic() + 240
        while not first.exists():
            assert proc.poll() is None, "the run ended before its first episode was committed"
            assert time.monotonic() < deadline, "the first episode was never committed"
            time.sleep(0.05)
        workers = worker_pids(proc.pid)
        assert len(workers) == 1
        os.kill(workers[0], signal.SIGKILL)  # the worker, now simulating episode 1
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
    assert proc.returncode == 1 and "worker process died" in err and "--resume" in err
    assert sorted(p.name for p in (out / ".fvla/episodes").glob("*.json")) == ["episode_000000.json"]
    assert not (out / "meta/info.json").exists()

    again = subprocess.run(cli(out, workers=1), env=env(), cwd=REPO, capture_output=True, text=True,
                           timeout=120)
    assert again.returncode == 2 and str(out) in again.stderr and "--resume" in again.stderr

    resumed = subprocess.run(cli(out, "--resume", workers=1), env=env(), cwd=REPO,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    summary = json.loads(resumed.stdout.strip().splitlines()[-1])
    assert summary["generated"] == 1 and summary["already_done"] == 1
    assert tree(out) == ref_tree

    # resuming a finished dataset changes nothing
    assert main(["--tasks", TASK, "--episodes-per-task", str(EPISODES), "--out", str(out),
                 "--seed", str(SEED), "--resume", "--no-progress"]) == 0
    assert tree(out) == ref_tree


def test_recycled_workers_write_the_same_dataset(reference, tmp_path, monkeypatch):
    """A worker replaced after every episode (WORKER_MAX_EPISODES = 1: the memory bound of long
    runs) writes byte for byte the dataset of long-lived workers."""
    import fvla_drake.data.generate as gen

    _, ref_tree = reference
    monkeypatch.setattr(gen, "WORKER_MAX_EPISODES", 1)
    out = tmp_path / "recycled"
    assert main(["--tasks", TASK, "--episodes-per-task", str(EPISODES), "--out", str(out),
                 "--seed", str(SEED), "--workers", "1", "--no-progress"]) == 0
    assert tree(out) == ref_tree


def test_ray_backend_writes_the_same_dataset_and_resumes_to_it(reference, tmp_path):
    """`--backend ray` (a local Ray with 2 CPUs: each episode a Ray task whose files come back in
    memory, committed by the driver) writes byte for byte the process pool's dataset; a dataset
    with one episode forgotten resumes on Ray to the same bytes."""
    pytest.importorskip("ray")
    ref_root, ref_tree = reference
    out = tmp_path / "ray"
    proc = subprocess.run(cli(out, "--backend", "ray", workers=2), env=env(), cwd=REPO, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["backend"] == "ray" and summary["generated"] == EPISODES
    assert tree(out) == ref_tree

    LeRobotV3Writer(out).uncommit(1)
    proc = subprocess.run(cli(out, "--resume", "--backend", "ray", workers=1), env=env(), cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["generated"] == 1 and summary["already_done"] == 1
    assert tree(out) == ref_tree


def _worker_pid(job):
    """A job for `_run_pool`'s own test: which worker process ran it."""
    return {"job": job, "pid": os.getpid(), "skipped": True}


def test_pool_replaces_its_workers_by_waves_and_does_not_hang(monkeypatch):
    """Five jobs on one worker, at most two per worker: three fresh workers, every job run once.
    `ProcessPoolExecutor(max_tasks_per_child=2)` hangs here on Python 3.11 (CPython gh-115634),
    which is how the full generation stopped after 50 episodes; a hang fails the test, not CI."""
    import threading

    import fvla_drake.data.generate as gen

    monkeypatch.setattr(gen, "WORKER_MAX_EPISODES", 2)
    out: dict = {}
    t = threading.Thread(target=lambda: out.setdefault("r", gen._run_pool(
        list(range(5)), workers=1, total=5, progress=False, fn=_worker_pid)), daemon=True)
    t.start()
    t.join(timeout=240)
    assert not t.is_alive(), "the worker pool hung"
    r = out["r"]
    assert sorted(x["job"] for x in r) == [0, 1, 2, 3, 4]
    per_pid: dict = {}
    for x in r:
        per_pid.setdefault(x["pid"], []).append(x["job"])
    assert len(per_pid) == 3 and all(len(v) <= 2 for v in per_pid.values()) and os.getpid() not in per_pid


def test_demonstrator_failing_every_seed_names_task_and_seeds(tmp_path, monkeypatch):
    import fvla_drake.tasks.runner as runner
    from fvla_drake.data.generate import EpisodeJob, GenerationError, default_spec, generate_episode
    from fvla_drake.data.lerobot_v3 import LeRobotV3Writer

    class Failed:
        def __init__(self, seed):
            self.summary = {"seed": seed, "success": False, "failure": "overload", "wall_time_s": 0.1}

    tried = []
    monkeypatch.setattr(runner, "run_episode", lambda name, seed, **kw: tried.append(seed) or Failed(seed))
    LeRobotV3Writer(tmp_path, default_spec())
    job = EpisodeJob(str(tmp_path), TASK, task_position=0, episode_in_task=1, episodes_per_task=4,
                     base_seed=10, max_tries=3)
    with pytest.raises(GenerationError, match=r"task press_bottle, episode 1 .*seed 11: overload, "
                                              r"seed 15: overload, seed 19: overload"):
        generate_episode(job)
    assert tried == [11, 15, 19]
    assert not LeRobotV3Writer(tmp_path).completed()


# ------------------------------------------------------------------ argument errors
def test_unknown_task_exits_2():
    proc = subprocess.run([sys.executable, "-m", "fvla_drake.data.generate", "--tasks", "press_bottle,nope",
                           "--episodes-per-task", "1", "--out", "/nonexistent/x"],
                          env=env(), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "unknown task 'nope'" in proc.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize("argv, message", [
    (["--episodes-per-task", "0"], "expected an integer >= 1"),
    (["--workers", "0"], "expected an integer >= 1"),
    (["--workers", "two"], "expected an integer >= 1"),
    (["--seed", "-1"], "--seed must be >= 0"),
    (["--seed", str(EVALUATION_SEED_START - 5 * 2 + 1)], "evaluation seeds"),
    (["--action-noise", "-0.01"], "--action-noise must be"),
    (["--action-noise", "nan"], "--action-noise must be"),
    (["--ray-address", "auto"], "--ray-address needs --backend ray"),
    (["--backend", "spark"], "invalid choice: 'spark'"),
])
def test_bad_arguments_exit_2(argv, message, tmp_path, capsys):
    base = {"--tasks": TASK, "--episodes-per-task": "2", "--out": str(tmp_path / "o")}
    for i in range(0, len(argv), 2):
        base[argv[i]] = argv[i + 1]
    with pytest.raises(SystemExit) as exc:
        main([x for kv in base.items() for x in kv] + ["--no-progress"])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_non_empty_dir_and_other_arguments_exit_2(reference, tmp_path, capsys):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("x")
    with pytest.raises(SystemExit) as exc:
        main(["--tasks", TASK, "--episodes-per-task", "1", "--out", str(busy), "--no-progress"])
    assert exc.value.code == 2 and str(busy) in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["--tasks", TASK, "--episodes-per-task", "1", "--out", str(busy), "--resume"])
    assert exc.value.code == 2 and "not made by" in capsys.readouterr().err
    ref_root, _ = reference
    with pytest.raises(SystemExit) as exc:
        main(["--tasks", TASK, "--episodes-per-task", str(EPISODES), "--out", str(ref_root),
              "--seed", "7", "--resume"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "seed 0 (given 7)" in err
    with pytest.raises(SystemExit) as exc:                     # the clean dataset is not resumed noisy
        main(["--tasks", TASK, "--episodes-per-task", str(EPISODES), "--out", str(ref_root),
              "--action-noise", "0.01", "--resume"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "action_noise_m None (given 0.01)" in err


def test_corrective_demonstrations_record_the_clean_command(tmp_path):
    """--action-noise: the setting is recorded, the episode succeeds, its states leave the clean
    command's path (the offset) while its actions are the demonstrator's own."""
    out = tmp_path / "dart"
    proc = subprocess.run([sys.executable, "-m", "fvla_drake.data.generate", "--tasks", TASK, "--episodes-per-task", "1",
                           "--out", str(out), "--no-progress", "--action-noise", "0.01"],
                          env=env(), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads((out / ".fvla" / "generate.json").read_text())["action_noise_m"] == 0.01
    ds = LeRobotV3Dataset(out, chunk_size=1)
    ep = ds.episodes[0]
    assert ep.metadata["action_noise_m"] == 0.01
    from fvla_drake.tasks.runner import run_episode
    clean = run_episode(TASK, int(ep.seed), record=True)
    state = np.asarray(ds.data["observation.state"])[:, :2]
    clean_state = np.array([f["ee_pose"][:2] for f in clean.frames])[: len(state)]
    assert np.max(np.linalg.norm(state[: len(clean_state)] - clean_state[: len(state)], axis=1)) > 0.003


def test_parse_tasks():
    from fvla_drake.tasks import TASK_NAMES
    assert parse_tasks("all") == TASK_NAMES
    assert parse_tasks(f"{TASK_NAMES[2]}, {TASK_NAMES[0]},{TASK_NAMES[2]}") == (TASK_NAMES[0], TASK_NAMES[2])
    with pytest.raises(GenerationUsageError, match="unknown task 'x'"):
        parse_tasks("x")


# ------------------------------------------------------------------ seeds
def test_seeds_are_deterministic_disjoint_and_below_evaluation():
    assert candidate_seeds(10, 1, 4, max_tries=3) == [11, 15, 19]
    seeds = [s for e in range(7) for s in candidate_seeds(100, e, 7)]
    assert len(set(seeds)) == len(seeds) == 35 and max(seeds) == largest_seed(100, 7) == 134
    check_seed_range(EVALUATION_SEED_START - 5 * 200, 200)  # largest seed 999_999: fine
    with pytest.raises(GenerationUsageError, match="evaluation seeds"):
        check_seed_range(EVALUATION_SEED_START - 5 * 200 + 1, 200)


# ------------------------------------------------------------------ s_hat_t by hand
def test_transition_distance_unit():
    assert TRANSITION_DISTANCE_UNIT_M == 0.1


@pytest.mark.parametrize("p, q, force, contact, force_range, dwell, expected", [
    # contact, aligned, 2 cm away (l = 0.2 units), 10 N of [0, 20]: exp(-0.4) * 0.5
    ((0, 0, 0.02), IDENTITY, (0, 0, -10), True, (0.0, 20.0), None, math.exp(-0.4) * 0.5),
    # contact, force beyond m: clipped to 1; 1 mm away: exp(-0.02)
    ((0.001, 0, 0), IDENTITY, (30, 0, 0), True, (0.0, 20.0), None, math.exp(-0.02)),
    # contact, below n: 0
    ((0, 0, 0), IDENTITY, (0, 0, -1), True, (2.0, 4.0), None, 0.0),
    # free space, no force: force factor 1; 5 cm away (l = 0.5): exp(-1)
    ((0, 0.05, 0), IDENTITY, (0, 0, 0), False, (0.0, 1.0), None, math.exp(-1.0)),
    # free space, 90 deg about z: Theta = (cos 45 + 1) / 2, squared
    ((0, 0, 0), ROT_Z_90, (0, 0, 0), False, (0.0, 1.0), None, ((math.sqrt(0.5) + 1) / 2) ** 2),
    # q = -goal is the same rotation: Theta = 1
    ((0, 0, 0), -IDENTITY, (0, 0, 0), False, (0.0, 1.0), None, 1.0),
    # hold: full force, arrived, a quarter of the dwell done
    ((0, 0, 0), IDENTITY, (0, 0, -20), True, (0.0, 20.0), 0.25, 0.25),
    # hold in free space: dwell only
    ((0, 0, 0.01), IDENTITY, (0, 0, 0), False, (0.0, 1.0), 0.5, 0.5 * math.exp(-0.2)),
])
def test_subtask_transition_label_hand_computed(p, q, force, contact, force_range, dwell, expected):
    got = subtask_transition_label(
        np.array([p], float), np.array([q], float), np.array([[*force, 0, 0, 0]], float),
        np.zeros((1, 3)), IDENTITY[None], contact=contact, force_range_N=force_range,
        dwell_fraction=None if dwell is None else np.array([dwell]))
    assert got.shape == (1,)
    assert got[0] == pytest.approx(expected, abs=1e-12)


def test_label_sources_follow_the_demonstrator():
    # the demonstrator raises its indicator one frame before the supervisor advances
    indicator = np.array([0, 0, 1, 0, 0, 1, 0, 1], float)
    subtask = np.array([0, 0, 0, 1, 1, 1, 2, 2])
    source, completed = label_sources(indicator, subtask)
    assert source.tolist() == [0, 1, 1, 3, 4, 4, 6, 6]
    assert completed.tolist() == [False, True, True, False, True, True, True, True]
    with pytest.raises(ValueError, match="frame 1 is in subtask 1"):
        label_sources(np.zeros(3), np.array([0, 1, 1]))


def test_a_subtask_is_labelled_to_its_completing_frame_and_holds_there():
    """The goal (pose, contact force) is the demonstrator's completing frame, not the supervisor's
    last frame of the subtask, on which the demonstrator's next primitive has already unloaded the
    contact (assemble_gears' touch: 2.4 N there, 0.15 N one step later: s_hat was 0.31)."""
    from fvla_drake.tasks.base import Subtask
    subtasks = (Subtask("touch", "lower it", contact=True, force_range_N=(0.0, 3.0)),
                Subtask("lift", "lift it", contact=False))
    indicator = np.array([0, 0, 0, 1, 0, 0], float)          # the demonstrator starts "lift" at frame 3
    sub = np.array([0, 0, 0, 0, 1, 1])                          # the supervisor one step later
    p = np.array([[0, 0, 0.05], [0, 0, 0.02], [0, 0, 0.0], [0, 0, 0.003], [0, 0, 0.02], [0, 0, 0.05]])
    q = np.tile(IDENTITY, (6, 1))
    wrench = np.zeros((6, 6))
    wrench[:, 2] = [0.0, 1.2, 2.4, 0.15, 0.0, 0.0]
    s_hat = transition_labels(subtasks, sub, indicator, np.zeros((6, 10)), p, q, wrench)
    assert s_hat[2] == pytest.approx(1.0) and s_hat[3] == pytest.approx(1.0)   # completed, held
    assert s_hat[0] == 0.0 and s_hat[1] == pytest.approx(math.exp(-2 * 0.2) * 0.5)   # no force yet, then half
    # the last subtask has no completing frame: its goal is its last frame
    assert s_hat[5] == pytest.approx(1.0) and s_hat[4] == pytest.approx(math.exp(-2 * 0.3))


# ------------------------------------------------------------------ force history, actions
@pytest.mark.parametrize("lag", [1, 0])
def test_force_history_from_log(lag):
    rate, n = 300.0, 30
    times = np.arange(200) / rate
    wrench = np.tile(np.arange(200, dtype=float), (6, 1)) + np.arange(6)[:, None] * 1000
    frame_t = np.array([0.0, 0.1, 0.2, 0.3])
    cols = (frame_t * rate).round().astype(int) + lag  # the column that holds each frame's sample
    hist = force_history_from_log(times, wrench, frame_t, wrench[:, cols].T, samples=n, rate_hz=rate)
    assert hist.shape == (4, n, 6)
    for i, c in enumerate(cols):
        want = np.maximum(np.arange(c - n + 1, c + 1), lag)  # padded with the first real sample
        np.testing.assert_array_equal(hist[i], wrench[:, want].T)
    with pytest.raises(ValueError, match="not among the logged sensor samples"):
        force_history_from_log(times, wrench, frame_t, wrench[:, cols].T + 0.5, samples=n, rate_hz=rate)


def test_relative_action_hand_computed():
    p = np.array([[0.5, 0.0, 0.2], [0.5, 0.0, 0.2]])
    q = np.array([IDENTITY, ROT_Z_90])
    target = np.array([[0.6, 0.1, 0.1, *ROT_Z_90, 0, 0, -5, 0, 0, 0, 0.04],
                       [0.5, 0.0, 0.2, *(-ROT_Z_90), 0, 0, 0, 0, 0, 0, 0.0]])
    a = relative_action(target, p, q)
    np.testing.assert_allclose(a[0, 0:3], [0.1, 0.1, -0.1], atol=1e-12)
    np.testing.assert_allclose(a[0, 3:7], ROT_Z_90, atol=1e-12)      # target * conj(identity)
    np.testing.assert_allclose(a[1, 3:7], IDENTITY, atol=1e-12)      # same rotation, w >= 0
    np.testing.assert_allclose(a[:, 7:14], target[:, 7:14])


def test_the_low_end_warning_skips_the_last_subtask():
    from fvla_drake.data.generate import low_end_transition
    assert not low_end_transition([1.0, 0.99, 0.57])          # the last subtask: nothing follows it
    assert low_end_transition([1.0, 0.31, 1.0])
    assert not low_end_transition([0.2]) and not low_end_transition([])
