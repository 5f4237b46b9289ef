"""Fault injection: kill `generate`, `train` and `eval` at seeded random points, resume, and compare with an
uninterrupted run; feed the readers corrupt files. Nothing may be lost, mixed or half-written.

Faults (`GEN_FAULTS`, `TRAIN_FAULTS`, `EVAL_FAULTS`): SIGKILL, SIGINT (once and, for generate, twice), SIGTERM,
to the main process and to a worker, at a point drawn from `random.Random(FAULT_SEED)` (after the k-th
committed episode / logged row, plus a delay). After each: the process ends (no hang), the exit
code and message are the documented ones, no worker outlives the main process or commits after it,
every visible file is whole; then `--resume` (or a rerun) gives the uninterrupted run's dataset
byte for byte, or its loss.csv (every deterministic column) and final weights exactly.
Bad inputs (`BAD_FILES` and the tests below them): corrupt or missing data and meta files are
refused by the reader, `train` and `data.stats` with the file's name and no traceback, and
`generate --resume` redoes a damaged episode.

Cost: generation runs `tests/fault_generate.py`, the real CLI with the physics replaced by a
synthetic recorder (0.3 s a trial), so a faulted run and its resume take a few seconds; training
uses the tiny config on 3 synthetic episodes of 32 x 32 views; evaluation runs the real
`fvla_drake.eval` with the scripted demonstrator, 1 s of simulated time a trial.
"""

from __future__ import annotations

import csv
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from safetensors.torch import load_file

from fvla_drake import train as T
from fvla_drake.data import generate as gen
from fvla_drake.data.lerobot_v3 import CHECKSUMS_PATH, DatasetError, DatasetSpec, LeRobotV3Writer
from fvla_drake.data.reader import LeRobotV3Dataset
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.utils.atomic import is_temporary
from fvla_drake.utils.lock import FolderLock

REPO = Path(__file__).resolve().parents[1]
FAULT_SEED = 20261217
"""Seed of the fault points: the same faults land at the same places on every run."""
GEN_TASKS = "press_bottle,clean_board"
GEN_EPISODES = 2
GEN_TOTAL = 2 * GEN_EPISODES

GEN_FAULTS = [  # (signal, whom)
    ("SIGKILL", "main"),
    ("SIGKILL", "worker"),
    ("SIGINT", "main"),
    ("SIGINT twice", "main"),
    ("SIGTERM", "main"),
    ("SIGINT", "worker"),
]
TRAIN_FAULTS = [
    ("SIGINT", "main"),
    ("SIGKILL", "main"),
    ("SIGKILL", "worker"),
]
BAD_FILES = [  # (file, damage)
    ("data/chunk-000/file-001.parquet", "zero 2000 bytes"),
    ("data/chunk-000/file-002.parquet", "delete"),
    ("videos/observation.images.left/chunk-000/file-000.mp4", "flip a byte"),
    ("meta/info.json", "flip a byte"),
    ("meta/stats.json", "flip a byte"),
    ("meta/tasks.parquet", "truncate"),
    ("meta/episodes/chunk-000/file-000.parquet", "zero 2000 bytes"),
    (CHECKSUMS_PATH, "truncate"),
]
OTHER_BAD_INPUTS = 6
"""The bad-input tests besides BAD_FILES: data.stats on a corrupt and on a missing dataset, train on a
corrupt dataset, generate --resume over a damaged episode, a second generate and a second train on a
locked output folder."""
EVAL_FAULTS = [
    ("SIGKILL", "worker"),
    ("SIGINT", "main"),
    ("SIGKILL", "main"),
]
FAULTS_TRIED = len(GEN_FAULTS) + len(TRAIN_FAULTS) + len(EVAL_FAULTS)
BAD_INPUTS_TRIED = len(BAD_FILES) + OTHER_BAD_INPUTS

_rng = random.Random(FAULT_SEED)
GEN_POINTS = [(_rng.randrange(0, GEN_TOTAL - 1), _rng.uniform(0.0, 0.4)) for _ in GEN_FAULTS]
"""Per generation fault: (committed episodes to wait for, then seconds to wait)."""
TRAIN_POINTS = [(1, _rng.uniform(0.0, 0.6)) for _ in TRAIN_FAULTS]
"""Per training fault: (loss.csv rows to wait for, then seconds to wait)."""
EVAL_POINTS = [(_rng.randrange(1, 3), _rng.uniform(0.0, 1.0)) for _ in EVAL_FAULTS]
"""Per evaluation fault: (logged trials to wait for, then seconds to wait)."""


def env(**extra: str) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", **extra)


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.relative_to(root).parts[0] != ".cache"}


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def children(parent: int, marker: bytes) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmd = (stat.parent / "cmdline").read_bytes()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == parent and marker in cmd and b"resource_tracker" not in cmd:
            out.append(int(stat.parent.name))
    return out


def send(proc: subprocess.Popen, sig_name: str, whom: str, workers: list[int]) -> None:
    if whom == "worker":
        os.kill(workers[0], getattr(signal, sig_name))
    elif sig_name == "SIGINT twice":
        os.kill(proc.pid, signal.SIGINT)
        time.sleep(0.15)
        os.kill(proc.pid, signal.SIGINT)
    else:
        os.kill(proc.pid, getattr(signal, sig_name))


def finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"the process did not end within {timeout} s of the fault (hung)")
    return proc.returncode, err


def fault_run(cmd: list[str], environ: dict[str, str], reached, delay: float, sig_name: str, whom: str,
              reach_s: float, end_s: float) -> tuple[int, str, set[int]]:
    """Start `cmd`, wait until `reached()` holds and a worker runs, wait `delay` s more, send the fault
    (`send`) and wait for the end (`finish`). Returns the exit code, stderr and every worker pid seen."""
    proc = subprocess.Popen(cmd, env=environ, cwd=REPO, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: set[int] = set()
    try:
        deadline = time.monotonic() + reach_s
        while True:
            workers = children(proc.pid, b"spawn_main")
            seen.update(workers)
            if reached() and workers:
                break
            assert proc.poll() is None, "the run ended before the fault point"
            assert time.monotonic() < deadline, "the fault point was never reached"
            time.sleep(0.02)
        time.sleep(delay)
        seen.update(children(proc.pid, b"spawn_main"))
        send(proc, sig_name, whom, workers)
        rc, err = finish(proc, timeout=end_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return rc, err, seen


# ====================================================================== generation
def gen_cmd(out: Path, *extra: str, workers: int = 2) -> list[str]:
    return [sys.executable, str(REPO / "tests" / "fault_generate.py"), "--tasks", GEN_TASKS,
            "--episodes-per-task", str(GEN_EPISODES), "--seed", "0", "--out", str(out),
            "--workers", str(workers), "--no-progress", *extra]


def records(out: Path) -> list[str]:
    return sorted(p.name for p in (out / ".fvla" / "episodes").glob("*.json"))


def assert_whole(out: Path) -> None:
    """Every visible file of a (possibly interrupted) dataset is whole: JSON parses, parquet
    opens, and every committed episode's files match its record."""
    for p in out.rglob("*"):
        rel = p.relative_to(out)
        if not p.is_file() or is_temporary(p) or rel.parts[:2] == (".fvla", "staging"):
            continue
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".jsonl":
            [json.loads(line) for line in p.read_text().splitlines() if line]
        elif p.suffix == ".parquet":
            pq.read_metadata(p)
    writer = LeRobotV3Writer(out)
    for i in writer.completed():
        assert writer.damage(i) is None, (i, writer.damage(i))


@pytest.fixture(scope="module")
def gen_reference(tmp_path_factory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("fault_gen") / "ref"
    proc = subprocess.run(gen_cmd(out), env=env(), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1])["generated"] == GEN_TOTAL
    return tree(out)


@pytest.mark.parametrize("n", range(len(GEN_FAULTS)), ids=[f"{s}-{w}" for s, w in GEN_FAULTS])
def test_generate_survives_a_fault_and_resumes_byte_identical(n, gen_reference, tmp_path):
    sig_name, whom = GEN_FAULTS[n]
    after, delay = GEN_POINTS[n]
    out = tmp_path / "ds"
    rc, err, seen = fault_run(gen_cmd(out), env(FAULT_SIM_S="1.0"), lambda: len(records(out)) >= after,
                              delay, sig_name, whom, reach_s=180, end_s=60)

    expected = {("SIGKILL", "main"): -signal.SIGKILL, ("SIGTERM", "main"): -signal.SIGTERM,
                ("SIGKILL", "worker"): 1, ("SIGINT", "worker"): 0}.get((sig_name, whom), 130)
    assert rc == expected, err[-2000:]
    if expected == 130:
        assert "--resume" in err and "Traceback" not in err, err[-2000:]
    if expected == 1:
        assert "worker process died" in err and "--resume" in err, err[-2000:]
    # no worker outlives the main process, and none commits after it
    committed = records(out)
    t0 = time.monotonic()
    while any(alive(p) for p in seen) and time.monotonic() - t0 < 5:
        time.sleep(0.05)
    assert not any(alive(p) for p in seen), "a worker outlived the generation"
    time.sleep(0.5)
    assert records(out) == committed, "an episode was committed after the main process ended"
    assert_whole(out)

    if rc != 0:
        again = subprocess.run(gen_cmd(out, "--resume", workers=1), env=env(), cwd=REPO,
                               capture_output=True, text=True, timeout=300)
        assert again.returncode == 0, again.stderr[-3000:]
    assert tree(out) == gen_reference


def test_generate_resume_redoes_a_damaged_episode(gen_reference, tmp_path):
    out = tmp_path / "ds"
    for rel, data in gen_reference.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(data)
    path = out / "data/chunk-000/file-001.parquet"
    damage(path, "zero 2000 bytes")
    proc = subprocess.run(gen_cmd(out, "--resume", workers=1), env=env(), cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "episode 1" in proc.stderr and "generating it again" in proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["generated"] == 1
    assert tree(out) == gen_reference


def test_a_second_generate_on_a_locked_folder_exits_2(tmp_path, capsys):
    out = tmp_path / "busy"
    with FolderLock(out, "fvla_drake.data.generate"):
        with pytest.raises(SystemExit) as exc:
            gen.main(["--tasks", "press_bottle", "--episodes-per-task", "1", "--out", str(out), "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "in use by pid" in err and str(os.getpid()) in err


# ====================================================================== training
IMAGE = (32, 32)
TRAIN_STEPS = 40
"""Long enough that a fault sent up to 0.6 s after the first logged row lands in a running step on
a fast machine (8 steps once finished first), and short enough for one epoch of `train_data`, so a
data-loader worker the fault kills is the one serving the rest of the run."""
TRAIN_EPISODE_LENGTH = 220
"""Frames per synthetic episode: 3 of them hold more than TRAIN_STEPS batches of 16 (one epoch)."""


@pytest.fixture(scope="module")
def train_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fault_train") / "ds"
    writer = LeRobotV3Writer(root, DatasetSpec(image_shape=IMAGE))
    for i, task in enumerate(("press_bottle", "clean_board", "assemble_gears")):
        writer.write_episode(make_synthetic_episode(task, seed=i, length=TRAIN_EPISODE_LENGTH + i,
                                                    image_shape=IMAGE), i)
    writer.finalize(expected_episodes=3)
    return root


def train_cmd(data: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "fvla_drake.train", "--config", "forcevla2", "--tiny", "--data", str(data),
            "--out", str(out), "--steps", str(TRAIN_STEPS), "--batch-size", "16", "--warmup", "2",
            "--save-every", "8", "--log-every", "5", "--num-workers", "1", "--device", "cpu", "--threads", "1",
            "--frame-cache", "lru", "--no-progress", *extra]


DETERMINISTIC = ("step", "loss", "flow_loss", "transition_loss", "moe_aux_loss", "lr", "grad_norm", "epoch")


def loss_rows(out: Path) -> list[tuple[str, ...]]:
    with open(out / T.LOSS_CSV, newline="") as f:
        return [tuple(r[k] for k in DETERMINISTIC) for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def train_reference(train_data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fault_train_ref") / "run"
    proc = subprocess.run(train_cmd(train_data, out), env=env(), cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.mark.parametrize("n", range(len(TRAIN_FAULTS)), ids=[f"{s}-{w}" for s, w in TRAIN_FAULTS])
def test_train_survives_a_fault_and_resumes_exactly(n, train_data, train_reference, tmp_path):
    sig_name, whom = TRAIN_FAULTS[n]
    rows_before, delay = TRAIN_POINTS[n]
    out = tmp_path / "run"
    proc = subprocess.Popen(train_cmd(train_data, out), env=env(), cwd=REPO, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while True:
            workers = children(proc.pid, b"python")
            n_rows = len(loss_rows(out)) if (out / T.LOSS_CSV).exists() else 0
            if n_rows >= rows_before and (workers or whom != "worker"):
                break
            assert proc.poll() is None, "the run ended before the fault point"
            assert time.monotonic() < deadline, "the fault point was never reached"
            time.sleep(0.01)
        fault_point = time.monotonic()
        time.sleep(delay)
        # a live worker: one may just have exited at an epoch's end
        workers = [w for w in children(proc.pid, b"python") if alive(w)] or workers
        if proc.poll() is not None:
            pytest.fail(f"the run ended within {time.monotonic() - fault_point:.2f} s of the fault point, "
                        "before the fault was sent: raise TRAIN_STEPS")
        send(proc, sig_name, whom, workers)
        rc, err = finish(proc, timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()

    if whom == "main" and sig_name == "SIGKILL":
        assert rc == -signal.SIGKILL
    elif whom == "main":
        assert rc == T.EXIT_INTERRUPTED, err[-2000:]
        assert "--resume" in err and "Traceback" not in err, err[-2000:]
    else:
        assert rc != 0
    # nothing half-written: every visible checkpoint loads, `last` points at one
    ck = out / T.CHECKPOINTS_DIR
    visible = sorted(p.name for p in ck.iterdir() if not p.name.startswith(".")) if ck.is_dir() else []
    assert all(name == T.LAST_LINK or name.startswith("step_") for name in visible), visible
    for name in visible:
        if name.startswith("step_"):
            T.load_training_state(ck / name)
    last = T.last_checkpoint(out)
    if whom == "main" and sig_name != "SIGKILL" and last is not None:
        # a signal checkpoints the step it stopped at: its loss.csv holds no row past it
        assert all(int(r[0]) <= int(last.name.split("_")[1]) for r in loss_rows(out))

    resume = ("--resume",) if last is not None else ()
    again = subprocess.run(train_cmd(train_data, out, *resume), env=env(), cwd=REPO, capture_output=True,
                           text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert loss_rows(out) == loss_rows(train_reference)
    got = load_file(out / T.FINAL_DIR / "model.safetensors")
    want = load_file(train_reference / T.FINAL_DIR / "model.safetensors")
    assert sorted(got) == sorted(want) and all(torch.equal(got[k], want[k]) for k in want)


def test_a_second_train_on_a_locked_folder_exits_2(train_data, tmp_path, caplog):
    out = tmp_path / "busy"
    with FolderLock(out, "fvla_drake.train"):
        rc = T.main(["--config", "forcevla2", "--tiny", "--data", str(train_data), "--out", str(out),
                     "--steps", "1", "--batch-size", "16", "--device", "cpu", "--no-progress"])
    assert rc == 2
    assert "in use by pid" in caplog.text and str(os.getpid()) in caplog.text


# ====================================================================== corrupt files
def damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "delete":
        path.unlink()
        return
    if how == "zero 2000 bytes":
        start = min(len(data) // 3, max(0, len(data) - 2000))
        data[start:start + 2000] = bytes(len(data[start:start + 2000]))
    elif how == "flip a byte":
        i = len(data) // 2
        # a digit for a digit keeps a JSON file parseable: only the checksum can tell
        data[i] = (data[i] - 48 + 1) % 10 + 48 if 48 <= data[i] <= 57 else data[i] ^ 0x01
    elif how == "truncate":
        data = data[: len(data) // 2]
    path.write_bytes(bytes(data))


@pytest.fixture()
def corrupt_copy(train_data, tmp_path) -> Path:
    root = tmp_path / "copy"
    shutil.copytree(train_data, root, ignore=shutil.ignore_patterns(".cache"))
    return root


@pytest.mark.parametrize("rel,how", BAD_FILES, ids=[f"{r.split('/')[-1]}-{h}" for r, h in BAD_FILES])
def test_a_damaged_file_is_refused_by_name(rel, how, corrupt_copy):
    path = corrupt_copy / rel
    damage(path, how)
    with pytest.raises(DatasetError) as err:
        LeRobotV3Dataset(corrupt_copy, frame_cache="lru", verify=True)
    assert str(path) in str(err.value), str(err.value)
    assert "--resume" in str(err.value) or "missing" in str(err.value) or "unreadable" in str(err.value)


def test_data_stats_on_a_corrupt_or_missing_dataset_is_one_clear_line(corrupt_copy, tmp_path):
    damage(corrupt_copy / "data/chunk-000/file-000.parquet", "zero 2000 bytes")
    for root in (corrupt_copy, tmp_path / "nowhere"):
        proc = subprocess.run([sys.executable, "-m", "fvla_drake.data.stats", str(root), "--out", str(tmp_path / "s")],
                              env=env(), cwd=REPO, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and str(root) in lines[0], proc.stderr


def test_train_refuses_a_corrupt_dataset(corrupt_copy, tmp_path, caplog):
    path = corrupt_copy / "data/chunk-000/file-000.parquet"
    damage(path, "zero 2000 bytes")
    rc = T.main(["--config", "forcevla2", "--tiny", "--data", str(corrupt_copy), "--out", str(tmp_path / "run"),
                 "--steps", "1", "--batch-size", "16", "--device", "cpu", "--no-progress"])
    assert rc == 2 and str(path) in caplog.text and "SHA-256" in caplog.text


# ====================================================================== evaluation
EVAL_TRIALS = 5


def eval_cmd(out: Path, *extra: str, workers: int = 2) -> list[str]:
    """The scripted demonstrator on press_bottle, 1 s of simulated time a trial (real physics)."""
    return [sys.executable, "-m", "fvla_drake.eval", "--policy", "expert", "--tasks", "press_bottle",
            "--trials", str(EVAL_TRIALS), "--time-limit", "1.0", "--workers", str(workers), "--out", str(out),
            *extra]


def eval_trials(out: Path) -> list[str]:
    """episodes.jsonl without wall-clock figures, in seed order."""
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines() if line.strip()]
    return sorted(json.dumps({k: v for k, v in r.items() if k != "wall_time_s"}, sort_keys=True) for r in rows)


def eval_rates(out: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    return {k: s[k] for k in ("per_task", "average_success_rate", "overload_failures", "trials_per_task", "seed_start")}


@pytest.fixture(scope="module")
def eval_reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fault_eval") / "ref"
    proc = subprocess.run(eval_cmd(out, workers=1), env=env(), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.mark.parametrize("n", range(len(EVAL_FAULTS)), ids=[f"{s}-{w}" for s, w in EVAL_FAULTS])
def test_eval_survives_a_fault_and_resumes_to_the_same_trials(n, eval_reference, tmp_path):
    """A killed worker used to leave `multiprocessing.Pool` waiting forever for its trial."""
    sig_name, whom = EVAL_FAULTS[n]
    after, delay = EVAL_POINTS[n]
    out = tmp_path / "eval"
    log = out / "episodes.jsonl"
    rc, err, seen = fault_run(eval_cmd(out), env(), lambda: log.is_file() and len(log.read_text().splitlines()) >= after,
                              delay, sig_name, whom, reach_s=300, end_s=90)
    if rc != 0:       # the fault may land after the last trial, then the run simply ends
        expected = {("SIGKILL", "main"): -signal.SIGKILL, ("SIGKILL", "worker"): 1, ("SIGINT", "main"): 130}
        assert rc == expected[(sig_name, whom)], err[-2000:]
        if rc > 0:
            assert "--resume" in err and "Traceback" not in err, err[-2000:]
    t0 = time.monotonic()
    while any(alive(p) for p in seen) and time.monotonic() - t0 < 5:
        time.sleep(0.05)
    assert not any(alive(p) for p in seen), "a worker outlived the evaluation"
    if rc != 0:
        again = subprocess.run(eval_cmd(out, "--resume", workers=1), env=env(), cwd=REPO,
                               capture_output=True, text=True, timeout=600)
        assert again.returncode == 0, again.stderr[-3000:]
    assert eval_trials(out) == eval_trials(eval_reference)
    assert eval_rates(out) == eval_rates(eval_reference)


def test_the_counts_the_readme_quotes():
    assert (FAULTS_TRIED, BAD_INPUTS_TRIED) == (12, 14)
    assert np.unique([p for p, _ in GEN_POINTS]).size > 1  # the faults land at different points
