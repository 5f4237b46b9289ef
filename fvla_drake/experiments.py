"""The paper's experiments on our benchmark, as one resumable sweep: train, evaluate, tabulate.

    python -m fvla_drake.experiments plan   [--only main_table,...]      # what would run
    python -m fvla_drake.experiments run    --data data/forcevla2_sim --dev-data data/forcevla2_dev [--only ...]
        [--main-steps 30000] [--ablation-steps 30000] [--trials 20] [--workers 2] [--threads 2]
        [--parallel-trainings 2]                                        # the pending trainings first, 2 at once
        [--front-end DIR [--front-end-set KEY=VALUE ...]]              # one pretrained front end for every row
        [--generate-data]                                               # make missing datasets first
        [--choose-execution main|all|none] [--execution-trials 10]      # execution chosen on dev seeds
    python -m fvla_drake.experiments report [--only ...]                 # tables and plots

Experiments (the paper's tables; `configuration.VARIANTS` holds each variant):

| name        | paper        | rows                                                     | budget   |
|-------------|--------------|----------------------------------------------------------|----------|
| main_table  | Tab. 1       | pi0, pi05, acp, pi0_f, forcevla, forcevla2               | main     |
| main_table_short | Tab. 1  | the same methods at the ablation budget                  | ablation |
| fp_me_cm    | Tab. 2       | pi0, fp, fp_me, fp_me_cm (= forcevla2)                   | ablation |
| moe_input   | Tab. 3       | moe_state, moe_vm, moe_vm_fm (= forcevla2)               | ablation |
| injection   | App. C       | inject_vlm, inject_me, inject_state_fusion (= forcevla2) | ablation |
| robustness  | Sec. 5.3     | forcevla2, pi0 on press_bottle/base_drop, clean_vase/vase_rotate | main |
| corrective_data | ours     | forcevla2, pi0 trained on corrective (DART) demonstrations | main    |

Where the paper's 30k steps per method do not fit the CPU time at hand, `--variants forcevla2,pi0`
restricts the main table to the issue's minimum and `main_table_short` compares every method at
the (smaller, common) ablation budget, which the ablations share: every comparison in one table
is between runs of one budget.

Every method of one budget trains on the same data with the same steps, batch, schedule and
seed (`fvla_drake.train`'s defaults): only `--config` differs. Rows marked "= forcevla2" are the
same model as ForceVLA2 (the variant table says so), so they reuse its run of that budget.

Variants with a transition head get their supervisor threshold from `fvla_drake.calibrate` on
the held-out development demonstrations of `--dev-data` (RUN/final/execution.json) between
their training and their evaluation; evaluation seeds are never used to choose it.

Before a run's evaluation, its chunk execution is chosen on development seeds
(`--choose-execution main`, the default: the runs of main-budget experiments; `all`, `none`):
each candidate of `execution_choice.EXECUTION_CANDIDATES` (a chunk every 5 steps; ACT's temporal
ensemble) is evaluated with `--execution-trials` trials per task (default 10) from
`seeds.DEV_SEED_START` into `RESULTS/execution_dev/<run>/<candidate>/`, and `fvla_drake.execution_choice
--write` merges the best into RUN/final/execution.json, which every later evaluation of the run (the
table, the robustness tests, the traces), the kept float16 copy and `fvla_drake.ship` read. Every
method gets the same candidates, seeds and trials.

Resumable at every level: a run is `RUNS/<variant>-<steps>/` (`fvla_drake.train --resume`
continues it exactly), an evaluation `RESULTS/<experiment>/eval/<row>/` (`fvla_drake.eval
--resume` skips finished trials). A finished piece (a `final/` checkpoint; a `summary.json`
with the asked trials) is skipped. Every command that ran is appended to
`RESULTS/<experiment>/commands.sh` with its wall time. With `--generate-data` the sweep first
generates `--data` and `--dev-data` (the README's commands: `REFERENCE_GENERATION`,
`DEV_GENERATION`) where they are missing or interrupted, so a fresh clone needs one command.

One front end for every row: `--front-end DIR` (a front end pretrained with
`fvla_drake.policy.pretrain`) starts every row's encoder from it, `--front-end-set KEY=VALUE`
(repeatable) sets PolicyConfig fields for every row with it (the read-out, `vision_frozen`; a frozen
one trains on its maps cached once per dataset, `fvla_drake.train --vision-cache`); the runs are
then `RUNS/<variant>-fe<hash>-<steps>/` (the hash of the front end's weights and those settings).
Give such a sweep its own `--results`.

`corrective_data` trains on another dataset, `--corrective-data` (default
data/forcevla2_sim_dart): the reference dataset's command (same tasks, episodes and seeds) with
`--action-noise CORRECTIVE_NOISE_M` (`fvla_drake.data.generate`: DART-style noise on the
demonstrator's executed free-space motion, the clean command recorded). The sweep generates it
first (resumably) when it is not complete; its runs are `RUNS/<variant>-dart-<steps>/`. It asks
whether demonstrations that show the way back from a wrong place close the visual-grounding gap
of results/diagnostics.

After pi0's evaluation the main table also runs `fvla_drake.traces` (force tracking of ForceVLA2
and pi0 on the same evaluation seed per task, ForceVLA2's routing weights over each episode) into
`RESULTS/main_table/traces/`.

`report` writes `RESULTS/<experiment>/table.md` (the paper's layout, our numbers beside the
paper's real-robot ones where it has them), `summary.json`, `success.png` (success per task and
method) and, for the main table, the MoE routing weights (free space vs contact) from the logged
gates of ForceVLA2's evaluation episodes. It also copies each evaluated run's training config,
model config, calibrated execution settings and loss curve into
`RESULTS/<experiment>/configs/<run>/` (runs/ is not committed), and keeps each evaluated run's
weights, as float16 (`benchmarks/float16_weights.py` measures what that changes), with their
execution settings and model card in `RESULTS/checkpoints/v<benchmark version>/<run>/`: commit
them, and a machine without runs/ re-evaluates a row from them instead of retraining it. Every
rate carries its 95 % Wilson interval, and each row is paired against ForceVLA2 on the same seeds
with the exact sign test (`fvla_drake.utils.significance`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from fvla_drake.benchmark import BENCHMARK_VERSION
from fvla_drake.data.generate import GENERATION_CONFIG_PATH, GENERATION_LOG_PATH
from fvla_drake.eval import TASK_COLUMNS, rate_cell
from fvla_drake.execution_choice import EXECUTION_CANDIDATES, candidate_flags, is_chosen
from fvla_drake.utils.ray_backend import add_backend_arguments, backend_problem
from fvla_drake.policy.configuration import (COND_GROUPS, TOKEN_GROUPS, VARIANTS, make_config, parse_override,
                                             same_network_as)
from fvla_drake.policy.pretrain import FRONT_END_WEIGHTS
from fvla_drake.policy_runtime import EXECUTION_FILE
from fvla_drake.seeds import DEV_SEED_START, EVAL_SEED_START
from fvla_drake.traces import TASKS as TRACE_TASKS
from fvla_drake.utils.significance import p_text, paired_comparison, rate_intervals

PAPER_MAIN_TABLE_PER_TASK = {
    # ForceVLA2 paper, Table 1 (real robot, 20 trials per task), success rate in %:
    # press bottle, clean vase, clean board, retrieve plate, assemble gears.
    "pi0": (35.0, 20.0, 35.0, 0.0, 0.0), "pi05": (45.0, 30.0, 45.0, 15.0, 20.0),
    "acp": (25.0, 30.0, 25.0, 0.0, 0.0), "pi0_f": (30.0, 25.0, 20.0, 10.0, 0.0),
    "forcevla": (70.0, 25.0, 55.0, 15.0, 10.0), "forcevla2": (80.0, 75.0, 70.0, 35.0, 70.0),
}
"""Per task, in `TASK_COLUMNS` order (the tasks are the paper's; the robot and the world are not)."""
PAPER_MAIN_TABLE = {v: round(sum(r) / len(r), 1) for v, r in PAPER_MAIN_TABLE_PER_TASK.items()}
"""The paper's real-robot averages (its Avg. column: 66.0, 18.0, 31.0, 16.0, 17.0, 35.0), shown
beside ours and never mixed with them."""
KEPT_SOURCE = "kept_from.json"
"""In a kept checkpoint: the run it was copied from and the hashes of its weights and execution
settings (a changed run is copied again; an unchanged one is not rewritten)."""
README_TABLES = ("main_table", "main_table_short")
"""The experiments whose table `report` writes into the README (the paper's Tab. 1 layout)."""


def readme_markers(name: str, version: int | None = None) -> tuple[str, str]:
    """`report` rewrites a README between these two lines (and nothing else) with the table of
    experiment `name`. With `version`, the block of that benchmark version's table (the project's
    README keeps one block per version, side by side); without, the block of a README that
    belongs to one results folder, whatever its version."""
    tag = name if version is None else f"{name} v{version}"
    return f"<!-- experiments:{tag} -->", f"<!-- /experiments:{tag} -->"


README_BEGIN, README_END = readme_markers("main_table")
"""The version-less main-table block (a results folder's own README)."""
ROW_NAMES = {
    "pi0": "π0", "pi05": "π0.5", "acp": "ACP", "pi0_f": "π0 w/ F", "forcevla": "ForceVLA",
    "forcevla2": "ForceVLA2", "fp": "FP", "fp_me": "FP + ME", "fp_me_cm": "FP + ME + CM",
    "moe_state": "MoE in: state", "moe_vm": "MoE in: VM", "moe_vm_fm": "MoE in: VM + FM",
    "inject_vlm": "inject: VLM", "inject_me": "inject: ME", "inject_state_fusion": "inject: ME + state",
}
PRIORITY = ("forcevla2", "pi0")
"""Trained and evaluated first: the issue's minimum at the paper's budget."""
SAME_AS_FORCEVLA2 = same_network_as("forcevla2")
"""Variants whose config equals forcevla2's (from the variant table: fp_me_cm, moe_vm_fm,
inject_state_fusion): they reuse its run."""


@dataclass(frozen=True)
class Evaluation:
    row: str                  # table row (a variant name, or variant@perturbation)
    variant: str
    tasks: tuple[str, ...] | None = None  # None: all five
    perturb: str | None = None


@dataclass(frozen=True)
class Experiment:
    name: str
    paper: str
    budget: str               # "main" or "ablation"
    evaluations: tuple[Evaluation, ...]
    data: str = "reference"   # "reference" (--data) or "corrective" (--corrective-data)


def _rows(*variants: str) -> tuple[Evaluation, ...]:
    return tuple(Evaluation(v, v) for v in variants)


EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment("main_table", "Tab. 1", "main",
               _rows("pi0", "pi05", "acp", "pi0_f", "forcevla", "forcevla2")),
    Experiment("main_table_short", "Tab. 1", "ablation",
               _rows("pi0", "pi05", "acp", "pi0_f", "forcevla", "forcevla2")),
    Experiment("fp_me_cm", "Tab. 2", "ablation", _rows("pi0", "fp", "fp_me", "fp_me_cm")),
    Experiment("moe_input", "Tab. 3", "ablation", _rows("moe_state", "moe_vm", "moe_vm_fm")),
    Experiment("injection", "App. C", "ablation",
               _rows("inject_vlm", "inject_me", "inject_state_fusion")),
    Experiment("robustness", "Sec. 5.3", "main", tuple(
        Evaluation(f"{v}@{p}", v, (t,), p)
        for v in ("forcevla2", "pi0")
        for t, p in (("press_bottle", "base_drop"), ("clean_vase", "vase_rotate")))),
    Experiment("corrective_data", "ours", "main", _rows("forcevla2", "pi0"), data="corrective"),
)}

CORRECTIVE_NOISE_M = 0.01
"""sigma of the corrective dataset's action noise, m (ActionNoiseConfig.sigma_m): the size of
the learned policy's own grasp errors (median 14 mm at the gear, results/diagnostics), under the
gear's ~10 mm finger clearance; the demonstrator succeeded in 10 of 10 trials (two per task)
and grasped the gear within 0.5 mm in 4 of 4 under it (benchmarks/grasp_check.py expert
--action-noise 0.01)."""
REFERENCE_GENERATION = {"tasks": "all", "episodes_per_task": 200, "seed": 0,
                        "action_noise": 0.012, "corrective_share": 0.5}
"""The reference dataset's generation arguments (README; benchmark v2): half the episodes
corrective, under the held 6-18 mm offsets (`--action-noise 0.012 --corrective-share 0.5`, the
choice and its pilot in results/corrective_pilot/README.md). The corrective experiment repeats
the tasks, episodes and seed."""
DEV_GENERATION = {"tasks": "all", "episodes_per_task": 10, "seed": 500_000}
"""The development dataset's (`--dev-data`, for `fvla_drake.calibrate`; README): seeds 500,000+,
apart from the training seeds and the evaluation seeds (1,000,000+)."""


class ExperimentError(RuntimeError):
    """A sweep cannot go on (a command failed, an argument is wrong); the message says which."""


def is_complete_dataset(path: Path) -> bool:
    """Whether `fvla_drake.data.generate` finished writing the dataset at `path`: the generation
    log is written after its last episode."""
    return (path / GENERATION_LOG_PATH).is_file()


CORES = 2
"""The project's machines' cores: what parallel trainings share out when no thread count is given."""


def training_threads(threads: int | None, parallel_trainings: int) -> int | None:
    """A training's torch threads: `threads` if given, else the cores shared out among parallel
    trainings (None, torch's default, for one training at a time)."""
    return threads or (max(1, CORES // parallel_trainings) if parallel_trainings > 1 else None)


def evaluated_run_name(policy: str | Path) -> str:
    """The run an evaluation's `--policy` names: RUN for RUN/final, or the kept copy's folder name
    (results/checkpoints/vV/RUN)."""
    p = Path(policy)
    return p.parent.name if p.name == "final" else p.name


def evaluation_finished(out: Path, trials: int) -> bool:
    """Whether the `fvla_drake.eval` output OUT holds `trials` finished trials of every task."""
    summary = out / "summary.json"
    if not summary.is_file():
        return False
    s = json.loads(summary.read_text())
    return s.get("trials_per_task") == trials and all(v["trials"] == trials for v in s["per_task"].values())


def append_command_log(path: Path, cmd: list[str], rc: int, seconds: float) -> None:
    """Append a command with its time, exit code and wall time to a commands.sh."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(f"# {time.strftime('%Y-%m-%dT%H:%M:%S')}  exit {rc}  {seconds:.0f} s\n{shlex.join(_portable(cmd))}\n")


def keep_float16(run: Path, dest: Path) -> Path | None:
    """Write (or refresh) DEST, the float16 copy of RUN/final (`fvla_drake.ship --dtype float16`),
    with a record of the weights it came from; None when RUN/final is not on this machine.
    Unchanged weights are not rewritten."""
    from fvla_drake.ship import ship
    weights = run / "final" / "model.safetensors"
    if not weights.is_file():
        return None
    execution = run / "final" / EXECUTION_FILE
    source = {"run": run.as_posix(), "final_sha256": hashlib.sha256(weights.read_bytes()).hexdigest(),
              "execution_sha256": hashlib.sha256(execution.read_bytes()).hexdigest() if execution.is_file() else None}
    record = dest / KEPT_SOURCE
    if record.is_file() and json.loads(record.read_text()) == source:
        return dest
    ship(run, dest, dtype="float16", force=True)
    (dest / KEPT_SOURCE).write_text(json.dumps(source, indent=1) + "\n")
    return dest


def run_parallel(jobs: list[tuple[str, list[str]]], n: int,
                 log: Callable[[str, list[str], int, float], None]) -> list[str]:
    """Run the (name, command) jobs as subprocesses, `n` at a time, each logged with
    ``log(name, cmd, exit code, seconds)`` when it ends; returns a line per failed job (every job
    runs, a failure stops none of the others)."""
    queue, running, failed = list(jobs), [], []
    while queue or running:
        while queue and len(running) < n:
            name, cmd = queue.pop(0)
            print(f"[{name}] {shlex.join(cmd)}", flush=True)
            running.append((name, cmd, subprocess.Popen(cmd), time.perf_counter()))
        time.sleep(0.5)
        for job in list(running):
            name, cmd, proc, t0 = job
            if proc.poll() is not None:
                running.remove(job)
                log(name, cmd, proc.returncode, time.perf_counter() - t0)
                if proc.returncode != 0:
                    failed.append(f"[{name}] exit {proc.returncode}: {shlex.join(cmd)}")
    return failed


@dataclass
class Sweep:
    """Where the runs and results live, and the budgets."""

    data: Path | None = None
    dev_data: Path | None = None
    """Held-out development demonstrations for `fvla_drake.calibrate`."""
    runs: Path = Path("runs")
    results: Path = Path("results")
    main_steps: int = 30_000
    ablation_steps: int = 30_000
    trials: int = 20
    workers: int = 2
    threads: int | None = None
    """Torch threads of a training run (None: torch's default, or the cores shared out among
    `parallel_trainings`)."""
    parallel_trainings: int = 1
    """Trainings run at once (`run`): the plan's pending trainings first, this many at a time, each
    with `threads` or ``CORES // parallel_trainings`` threads; then the rest in order."""
    variants: tuple[str, ...] | None = None
    """Only these variants' rows (None: every row)."""
    corrective_data: Path = Path("data/forcevla2_sim_dart")
    """The corrective (DART) dataset, generated by the sweep when incomplete."""
    readme: Path | None = None
    """README whose main-table blocks `run` rewrites after each evaluation (None: left alone)."""
    generate_data: bool = False
    """Generate `data` and `dev_data` first (the README's commands, resumably) when they are not
    complete, so a fresh clone runs the whole sweep with one command; off by default, so a
    mistyped path is an error instead of hours of generation."""
    backend: str = "processes"
    """Where the generation's episodes and the evaluations' trials run: "processes" or "ray"."""
    ray_address: str | None = None
    """With backend "ray": the cluster (None: a local Ray with `workers` CPUs)."""
    front_end: Path | None = None
    """A pretrained front end (`fvla_drake.policy.pretrain`'s OUT) that every row's training starts
    from (`fvla_drake.train --vision-init`), so the tables compare methods, not encoders."""
    front_end_overrides: tuple[tuple[str, Any], ...] = ()
    """PolicyConfig fields set for every row with the front end (e.g. ``vision_readout``,
    ``vision_keypoints``, ``vision_frozen``); with ``vision_frozen`` every run trains on the frozen
    maps cached once per dataset (`--vision-cache`)."""
    choose_execution: str = "main"
    """Which runs get their chunk execution chosen on development seeds before their evaluation
    (`fvla_drake.execution_choice`: each candidate evaluated with `execution_trials` trials per
    task from `seeds.DEV_SEED_START` into RESULTS/execution_dev/<run>/, the best written into
    RUN/final/execution.json): "main" (the runs of main-budget experiments), "all" or "none"."""
    execution_trials: int = 10
    """Trials per task of each execution candidate on the development seeds."""
    python: str = sys.executable

    def front_end_tag(self) -> str:
        """"" without a front end, else "-fe<8 hex>": a hash of its weights and the shared settings,
        part of every run's name, so runs of two front ends never mix."""
        if self.front_end is None:
            return ""
        h = hashlib.sha256((self.front_end / FRONT_END_WEIGHTS).read_bytes())
        h.update(json.dumps(sorted(self.front_end_overrides), sort_keys=True).encode())
        return f"-fe{h.hexdigest()[:8]}"

    def front_end_flags(self) -> list[str]:
        """The training flags that give a run the shared front end ([] without one)."""
        if self.front_end is None:
            return []
        flags = ["--vision-init", str(self.front_end)]
        for key, value in self.front_end_overrides:
            flags += ["--set", f"{key}={json.dumps(value)}"]
        if dict(self.front_end_overrides).get("vision_frozen"):
            flags.append("--vision-cache")
        return flags

    def backend_flags(self) -> list[str]:
        """The `--backend` / `--ray-address` flags of a generation or evaluation command."""
        if self.backend == "processes":
            return []
        return ["--backend", self.backend] + ([] if self.ray_address is None else ["--ray-address", self.ray_address])

    def steps(self, experiment: Experiment) -> int:
        return self.main_steps if experiment.budget == "main" else self.ablation_steps

    @staticmethod
    def trained_variant(variant: str) -> str:
        return "forcevla2" if variant in SAME_AS_FORCEVLA2 else variant

    def run_dir(self, variant: str, steps: int, data: str = "reference") -> Path:
        tag = "-dart" if data == "corrective" else ""
        return self.runs / f"{self.trained_variant(variant)}{tag}{self.front_end_tag()}-{steps}"

    def dataset(self, data: str) -> Path | None:
        return self.corrective_data if data == "corrective" else self.data

    def generate_command(self, which: str = "corrective") -> list[str] | None:
        """A dataset's generation (resumable): "corrective" (`corrective_data`), "reference"
        (`data`) or "dev" (`dev_data`); None when it is complete (its generation log, written
        after the last episode, is there)."""
        out = {"corrective": self.corrective_data, "reference": self.data, "dev": self.dev_data}[which]
        if out is None or is_complete_dataset(out):
            return None
        g = DEV_GENERATION if which == "dev" else REFERENCE_GENERATION
        cmd = [self.python, "-m", "fvla_drake.data.generate", "--tasks", g["tasks"],
               "--episodes-per-task", str(g["episodes_per_task"]), "--out", str(out), "--seed", str(g["seed"]),
               "--workers", str(self.workers)]
        if which == "corrective":
            cmd += ["--action-noise", str(CORRECTIVE_NOISE_M)]
        elif "action_noise" in g:
            cmd += ["--action-noise", str(g["action_noise"]), "--corrective-share", str(g["corrective_share"])]
        cmd += self.backend_flags()
        cmd.append("--no-progress")
        if out.is_dir() and any(out.iterdir()):
            cmd.append("--resume")
        return cmd

    def kept_dir(self, variant: str, steps: int, data: str = "reference") -> Path:
        """RESULTS/checkpoints/v<benchmark version>/<run>/: the float16 copy of an evaluated run's
        final weights (with its execution settings and model card), committed so that a row can
        be re-evaluated or re-executed without retraining when runs/ is gone."""
        return self.results / "checkpoints" / f"v{BENCHMARK_VERSION}" / self.run_dir(variant, steps, data).name

    def policy_dir(self, variant: str, steps: int, data: str = "reference") -> Path:
        """What an evaluation loads: RUN/final when it is on this machine, else the kept copy
        when there is one, else RUN/final (to be trained first)."""
        final = self.run_dir(variant, steps, data) / "final"
        kept = self.kept_dir(variant, steps, data)
        return kept if not final.is_dir() and (kept / "config.json").is_file() else final

    def keep_weights(self, variant: str, steps: int, data: str = "reference") -> Path | None:
        """Write (or refresh) the kept float16 copy of RUN/final (`fvla_drake.ship --dtype
        float16`); None when the run is not on this machine. Unchanged weights are not rewritten."""
        return keep_float16(self.run_dir(variant, steps, data), self.kept_dir(variant, steps, data))

    def eval_dir(self, experiment: Experiment, ev: Evaluation) -> Path:
        return self.results / experiment.name / "eval" / ev.row.replace("@", "-")

    def shared_evaluation(self, experiment: Experiment, ev: Evaluation) -> tuple[str, Path] | None:
        """(experiment, folder) of a finished evaluation of another experiment that is this row's
        evaluation already: the same run (trained variant, budget, data), tasks, perturbation,
        trials and evaluation seeds, executed as the run's `execution.json` now says. Tab. 2's π0
        and FP + ME + CM rows are Tab. 1's π0 and ForceVLA2 when the budgets agree: the evaluation
        seeds are run once, and the tables read the same trials. None when this row has its own
        evaluation folder (one started here is finished here) or no other experiment ran it."""
        if (self.eval_dir(experiment, ev) / "summary.json").is_file():
            return None
        steps, run = self.steps(experiment), self.trained_variant(ev.variant)
        policy = self.policy_dir(ev.variant, steps, experiment.data)
        try:
            execution = json.loads((policy / EXECUTION_FILE).read_text()).get("execution", {})
        except (OSError, json.JSONDecodeError):
            execution = {}
        for other in EXPERIMENTS.values():
            if other.name == experiment.name or other.data != experiment.data or self.steps(other) != steps:
                continue
            for ev2 in other.evaluations:
                if (self.trained_variant(ev2.variant) != run or ev2.tasks != ev.tasks
                        or ev2.perturb != ev.perturb):
                    continue
                folder = self.eval_dir(other, ev2)
                if not evaluation_finished(folder, self.trials):
                    continue
                s = json.loads((folder / "summary.json").read_text())
                same_run = bool(s.get("policy")) and evaluated_run_name(s["policy"]) == evaluated_run_name(policy)
                same_execution = all(s.get("execution", {}).get(k) == v for k, v in execution.items())
                if same_run and same_execution and s.get("seed_start", EVAL_SEED_START) == EVAL_SEED_START:
                    return other.name, folder
        return None

    # ------------------------------------------------------------------ the plan
    def train_command(self, variant: str, steps: int, data: str = "reference") -> list[str] | None:
        """The training command, or None when the run is finished."""
        run = self.run_dir(variant, steps, data)
        if (run / "final").is_dir():
            return None
        dataset = self.dataset(data)
        cmd = [self.python, "-m", "fvla_drake.train", "--config", self.trained_variant(variant),
               "--data", str(dataset) if dataset is not None else "DATA", "--out", str(run), "--steps", str(steps), "--no-progress"]
        cmd += self.front_end_flags()
        threads = training_threads(self.threads, self.parallel_trainings)
        if threads:
            cmd += ["--threads", str(threads)]
        if (run / "checkpoints" / "last").exists():
            cmd.append("--resume")
        return cmd

    def calibrate_command(self, variant: str, steps: int, data: str = "reference") -> list[str] | None:
        """The threshold calibration of a run with a transition head, or None (no head, or
        RUN/final/execution.json written)."""
        final = self.run_dir(variant, steps, data) / "final"
        if not make_config(self.trained_variant(variant)).predict_transition or (final / EXECUTION_FILE).is_file():
            return None
        dev = str(self.dev_data) if self.dev_data is not None else "DEV_DATA"
        return [self.python, "-m", "fvla_drake.calibrate", str(final), "--data", dev, "--write",
                "--out", str(final.parent / "calibration.json"), "--no-progress"]

    def execution_dev_dir(self, variant: str, steps: int, data: str = "reference") -> Path:
        """RESULTS/execution_dev/<run>/: the run's execution candidates on the development seeds."""
        return self.results / "execution_dev" / self.run_dir(variant, steps, data).name

    def execution_commands(self, variant: str, steps: int, data: str = "reference") -> list[list[str]]:
        """The development evaluations of the execution candidates still to run, then the choice
        (`fvla_drake.execution_choice --write`); [] when RUN/final/execution.json records it."""
        final = self.run_dir(variant, steps, data) / "final"
        if is_chosen(final):
            return []
        folder = self.execution_dev_dir(variant, steps, data)
        cmds = []
        for name in EXECUTION_CANDIDATES:
            out = folder / name
            if evaluation_finished(out, self.execution_trials):
                continue
            cmds.append([self.python, "-m", "fvla_drake.eval", "--policy", str(final),
                         "--trials", str(self.execution_trials), "--seed-start", str(DEV_SEED_START),
                         "--workers", str(self.workers), "--name", f"{ROW_NAMES.get(variant, variant)}, {name}",
                         "--out", str(out), "--resume"] + candidate_flags(name) + self.backend_flags())
        cmds.append([self.python, "-m", "fvla_drake.execution_choice", str(final), "--evals", str(folder),
                     "--trials", str(self.execution_trials), "--write"])
        return cmds

    def eval_command(self, experiment: Experiment, ev: Evaluation) -> list[str] | None:
        """The evaluation command, or None when its summary holds the asked trials."""
        out = self.eval_dir(experiment, ev)
        if evaluation_finished(out, self.trials) or self.shared_evaluation(experiment, ev) is not None:
            return None
        cmd = [self.python, "-m", "fvla_drake.eval",
               "--policy", str(self.policy_dir(ev.variant, self.steps(experiment), experiment.data)),
               "--trials", str(self.trials), "--seed-start", str(EVAL_SEED_START),
               "--workers", str(self.workers), "--name", ROW_NAMES.get(ev.variant, ev.variant),
               "--out", str(out), "--resume"] + self.backend_flags()
        if ev.tasks:
            cmd += ["--tasks", ",".join(ev.tasks)]
        if ev.perturb:
            cmd += ["--perturb", ev.perturb]
        return cmd

    def traces_command(self, experiment: Experiment) -> list[str] | None:
        """Force and routing traces of ForceVLA2 and pi0 on one evaluation seed per task
        (`fvla_drake.traces`), or None when OUT/traces.json holds every task."""
        out = self.results / experiment.name / "traces"
        done = out / "traces.json"
        if done.is_file():
            try:
                if set(TRACE_TASKS) <= set(json.loads(done.read_text()).get("tasks", {})):
                    return None
            except json.JSONDecodeError:
                pass
        cmd = [self.python, "-m", "fvla_drake.traces"]
        for v in PRIORITY:
            cmd += ["--policy", f"{ROW_NAMES[v]}={self.policy_dir(v, self.steps(experiment))}"]
        return cmd + ["--seed", str(EVAL_SEED_START), "--out", str(out)]

    def plan(self, names: list[str]) -> list[tuple[str, list[str]]]:
        """(experiment, command) pairs still to run: each training once, each evaluation right
        after the training it needs, and a training only where an evaluation still needs it;
        ForceVLA2 and pi0 first (`PRIORITY`). With `variants`, only the evaluations of those
        variants (and their trainings)."""
        todo, seen = [], set()
        if self.generate_data:
            for which in ("reference", "dev"):
                cmd = self.generate_command(which)
                if cmd:
                    todo.append((names[0] if names else "data", cmd))
        for name in names:
            exp = EXPERIMENTS[name]
            evaluations = [ev for ev in exp.evaluations if self.variants is None or ev.variant in self.variants]
            order = sorted(evaluations, key=lambda ev: (
                PRIORITY.index(ev.variant) if ev.variant in PRIORITY else len(PRIORITY)))
            if exp.data == "corrective" and "generate" not in seen:
                seen.add("generate")
                cmd = self.generate_command()
                if cmd:
                    todo.append((name, cmd))
            for ev in order:
                cmd = self.eval_command(exp, ev)
                if cmd:
                    # a run is trained (and calibrated) only for an evaluation still to do: a
                    # finished row does not retrain on a machine that lost runs/
                    self._need_run(todo, seen, name, ev.variant, self.steps(exp), exp.data)
                    todo.append((name, cmd))
                if name == "main_table" and ev.variant == PRIORITY[-1]:
                    cmd = self.traces_command(exp)
                    if cmd:
                        for v in PRIORITY:
                            # (the traces run each policy as its table row did: no new choice)
                            self._need_run(todo, seen, name, v, self.steps(exp), exp.data, choose=False)
                        todo.append((name, cmd))
        return todo

    def _need_run(self, todo: list, seen: set, name: str, variant: str, steps: int, data: str,
                  choose: bool = True) -> None:
        """Append the training and calibration of a run (once per sweep) that are not done, and
        with `choose` its execution choice on development seeds (`choose_execution` decides whose)."""
        key = (self.trained_variant(variant), steps, data)
        if key in seen:
            return
        seen.add(key)
        if self.policy_dir(variant, steps, data) != self.run_dir(variant, steps, data) / "final":
            return                               # its kept weights stand in for the lost run
        for cmd in (self.train_command(variant, steps, data), self.calibrate_command(variant, steps, data)):
            if cmd:
                todo.append((name, cmd))
        if choose and (self.choose_execution == "all"
                       or (self.choose_execution == "main" and EXPERIMENTS[name].budget == "main")):
            todo += [(name, cmd) for cmd in self.execution_commands(variant, steps, data)]

    # ------------------------------------------------------------------ running
    def log_command(self, name: str, cmd: list[str], rc: int, seconds: float) -> None:
        """Append a command and its exit code and wall time to RESULTS/NAME/commands.sh."""
        append_command_log(self.results / name / "commands.sh", cmd, rc, seconds)

    def run(self, names: list[str]) -> None:
        if self.parallel_trainings > 1:
            trainings = [(name, cmd) for name, cmd in self.plan(names) if "fvla_drake.train" in cmd]
            if any("DATA" in cmd for _, cmd in trainings):
                raise ExperimentError("--data is needed to train")
            failed = run_parallel(trainings, self.parallel_trainings, self.log_command)
            if failed:
                raise ExperimentError("; ".join(failed) + " (rerun the sweep to resume)")
        # the plan is recomputed after every command: a finished training unlocks its evaluations
        while True:
            todo = self.plan(names)
            if not todo:
                return
            name, cmd = todo[0]
            if "fvla_drake.train" in cmd and "DATA" in cmd:
                raise ExperimentError("--data is needed to train")
            if "fvla_drake.calibrate" in cmd and self.dev_data is None:
                raise ExperimentError("--dev-data (held-out development demonstrations) is needed to calibrate "
                                      f"{cmd[3]}'s supervisor threshold")
            print(f"[{name}] {shlex.join(cmd)}", flush=True)
            t0 = time.perf_counter()
            rc = subprocess.call(cmd)
            self.log_command(name, cmd, rc, time.perf_counter() - t0)
            if rc != 0:
                raise ExperimentError(f"[{name}] exit {rc}: {shlex.join(cmd)} (rerun the sweep to resume)")
            if "fvla_drake.eval" in cmd:
                # each finished evaluation updates its experiment's table, so results/ grows with the
                # sweep instead of appearing only when the whole sweep (hours) is done; so does
                # the README's block of a main table
                summary = self.report([name]).get(name)
                if summary is not None and name in README_TABLES and self.readme is not None:
                    self.update_readme(self.readme, summary, name)

    # ------------------------------------------------------------------ report
    def report(self, names: list[str]) -> dict:
        out = {}
        for name in names:
            exp = EXPERIMENTS[name]
            rows, episodes, shared = [], {}, {}
            for ev in exp.evaluations:
                path = self.eval_dir(exp, ev) / "summary.json"
                found = self.shared_evaluation(exp, ev)
                if found is not None:
                    shared[ev.row] = f"{found[0]}/eval/{found[1].name}"
                    path = found[1] / "summary.json"
                if path.is_file():
                    rows.append((ev, json.loads(path.read_text())))
                    self.check_evaluated_run(exp, ev, rows[-1][1], path)
                    log = path.parent / "episodes.jsonl"
                    if log.is_file():
                        episodes[ev.row] = read_trials(log)
            if not rows:
                continue
            out[name] = write_report(self.results / name, exp, rows, self.steps(exp), self.trials, episodes,
                                     shared)
            self.copy_configs(exp, [ev for ev, _ in rows])
            for ev, _ in rows:
                self.keep_weights(ev.variant, self.steps(exp), exp.data)
        return out

    def check_evaluated_run(self, exp: Experiment, ev: Evaluation, summary: dict, path: Path) -> None:
        """ExperimentError unless the evaluation at PATH ran the run these settings name (its
        RUN/final or its kept copy): a report must not label a row with another budget, nor copy
        the configs and keep the weights of a run that row did not evaluate."""
        policy = summary.get("policy")
        if not policy:
            return                                   # (a summary of an older code: nothing to check)
        run = self.run_dir(ev.variant, self.steps(exp), exp.data)
        if evaluated_run_name(policy) == run.name:
            return
        flag = "--main-steps" if exp.budget == "main" else "--ablation-steps"
        raise ExperimentError(
            f"{path} evaluated {policy}, not the run these settings name ({run.name}: "
            f"{flag} {self.steps(exp)}, front end {self.front_end_tag() or 'none'}); report it with the "
            f"settings of the sweep that made it (its commands.sh: e.g. the {flag} of that run)")

    def copy_configs(self, exp: Experiment, evaluations: list[Evaluation]) -> list[Path]:
        """RESULTS/<experiment>/configs/<run>/: each evaluated run's training config (`train.json`:
        command, data, steps, batch, schedule, seed), model config (`policy.json`), execution
        settings with the calibrated threshold (`execution.json`, runs with a transition head) and
        loss curve (`loss.png`), copied from RUNS so that results/ says what made each row (runs/
        is not committed). Runs not on this machine are left out; returns the folders written."""
        copies = {"config.json": "train.json", "final/config.json": "policy.json",
                  "final/execution.json": "execution.json", "loss.png": "loss.png"}
        written = []
        for run in dict.fromkeys(self.run_dir(ev.variant, self.steps(exp), exp.data) for ev in evaluations):
            if not (run / "final").is_dir():
                continue
            dest = self.results / exp.name / "configs" / run.name
            dest.mkdir(parents=True, exist_ok=True)
            for src, name in copies.items():
                if (run / src).is_file():
                    shutil.copyfile(run / src, dest / name)
            written.append(dest)
        return written

    def update_readme(self, readme: Path, summary: dict, name: str = "main_table") -> bool:
        """Rewrites the README's block of experiment `name` from its summary: the block of the
        summary's benchmark version (`readme_markers(name, version)`) when the README has one,
        else its version-less block; False (README untouched) when it has neither, so a table of
        one version never overwrites another version's."""
        if not readme.is_file():
            return False
        text = readme.read_text()
        version = int(summary.get("benchmark_version", BENCHMARK_VERSION))
        for begin, end in (readme_markers(name, version), readme_markers(name)):
            if begin in text and end in text:
                break
        else:
            return False
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        folder = self.results / name
        link = Path(os.path.relpath(folder.resolve(), readme.resolve().parent)).as_posix()
        block = readme_block(summary, folder.as_posix(), name, link)
        readme.write_text(head + begin + "\n" + block + end + tail)
        return True


def _portable(cmd: list[str]) -> list[str]:
    """The command as a reader would type it (python, not this machine's interpreter path)."""
    return ["python", *cmd[1:]] if cmd and cmd[0] == sys.executable else cmd


def read_trials(log: Path) -> list[dict]:
    """The trial summaries of an evaluation's episodes.jsonl (its complete lines)."""
    out = []
    for line in log.read_text().splitlines():
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue                     # a torn last line: that trial is not finished
    return out


def paired_against_reference(rows: list[tuple[Evaluation, dict]],
                             episodes: dict[str, list[dict]]) -> dict[str, dict]:
    """Each row against the experiment's full method (ForceVLA2, or the row that is its model)
    under the same perturbation, paired on the trials both ran: {row: {"reference": row,
    **significance.paired_comparison(reference, row)}}. Rows without logged trials are left out."""
    refs = {ev.perturb: ev for ev, _ in rows
            if Sweep.trained_variant(ev.variant) == "forcevla2" and ev.row in episodes}
    out = {}
    for ev, _ in rows:
        ref = refs.get(ev.perturb)
        if ref is None or ref.row == ev.row or ev.row not in episodes:
            continue
        try:
            out[ev.row] = {"reference": ref.row, **paired_comparison(episodes[ref.row], episodes[ev.row])}
        except ValueError:
            continue                         # no shared trials: nothing to pair
    return out


def paired_lines(rows: list[tuple[Evaluation, dict]], paired: dict[str, dict], tasks: list[str]) -> list[str]:
    """Markdown: per compared row and task, the trials only the reference solved (+), only the
    row solved (−) and the exact sign test's p."""
    if not paired:
        return []
    names = {ev.row: row_name(ev) for ev, _ in rows}

    def cell(c: dict | None) -> str:
        return "-" if c is None else f"+{c['a_only']} −{c['b_only']} (p {p_text(c['p'])})"

    lines = ["", "## Paired on the same seeds", "",
             "Trials the full method solved and the row did not (+), and the reverse (−), on the same task, "
             "seed and perturbation; p is the exact two-sided sign (McNemar) test on those discordant "
             "pairs (`fvla_drake.utils.significance`).", "",
             "| Method | against | " + " | ".join(TASK_COLUMNS.get(t, t) for t in tasks) + " | all |",
             "|---|---|" + "---|" * (len(tasks) + 1)]
    for row, c in paired.items():
        lines.append(f"| {names[row]} | {names[c['reference']]} | "
                     + " | ".join(cell(c["per_task"].get(t)) for t in tasks) + f" | {cell(c['all'])} |")
    return lines


def write_report(folder: Path, exp: Experiment, rows: list[tuple[Evaluation, dict]], steps: int,
                 trials: int, episodes: dict[str, list[dict]] | None = None,
                 shared: dict[str, str] | None = None) -> dict:
    """table.md, summary.json and success.png of one experiment from its evaluations (and, with
    `episodes` {row: trial summaries}, the paired tests between its rows; with `shared` {row:
    "experiment/eval/folder"}, the rows read from another experiment's evaluation, said so)."""
    tasks = [t for t in TASK_COLUMNS if any(t in s["per_task"] for _, s in rows)]
    main = exp.paper == "Tab. 1"          # the paper's real-robot numbers beside ours
    # an average only where the experiment defines rows over several tasks (the robustness rows
    # are one task each); from the definition, so a partial summary cannot drop the column
    with_avg = any(ev.tasks is None or len(ev.tasks) > 1 for ev in exp.evaluations)
    head = "| Method | " + " | ".join(TASK_COLUMNS[t] for t in tasks) + (" | Avg." if with_avg else "") + " | overload |"
    if main:
        head += " paper (real robot) Avg. |"
    lines = [head, "|---|" + "---|" * (len(tasks) + 1 + int(with_avg) + int(main))]
    version = benchmark_version_of(s for _, s in rows)
    summary = {"experiment": exp.name, "paper": exp.paper, "benchmark_version": version, "steps": steps,
               "trials_per_task": trials, "rows": {}}
    for ev, s in rows:
        ci = rate_intervals(s)
        cells = [rate_cell(s["per_task"].get(t, {}).get("success_rate"), ci["per_task"].get(t)) for t in tasks]
        avg = s.get("average_success_rate")
        name = row_name(ev)
        if with_avg:
            cells.append(rate_cell(avg, ci["average"]))
        line = f"| {name} | " + " | ".join(cells) + f" | {s.get('overload_failures', 0)} |"
        if main:
            line += f" {PAPER_MAIN_TABLE.get(ev.variant, '-')} |"
        lines.append(line)
        per_task = {t: {**r, "ci95": ci["per_task"].get(t)} for t, r in s["per_task"].items()}
        summary["rows"][ev.row] = {"variant": ev.variant, "perturb": ev.perturb,
                                   "average_success_rate": avg, "average_ci95": ci["average"],
                                   "per_task": per_task, "overload_failures": s.get("overload_failures", 0)}
    text = [f"# {exp.name} ({exp.paper}), simulation, benchmark v{version}", "",
            f"{steps} training steps per method, {trials} trials per task on held-out seeds from "
            f"{EVAL_SEED_START}. Success rates in %, each with its 95 % Wilson interval in brackets "
            "(18 of 20 is 70–97 %); overload = trials ended by the arm-overload guard.", ""] + lines
    if main:
        text += ["", "The last column is the paper's real-robot average (Tab. 1), for comparison only."]
    if shared:
        summary["shared_evaluations"] = dict(shared)
        named = {ev.row: row_name(ev) for ev, _ in rows}
        text += ["", "Rows evaluated once for another table and read from it (the same run, seeds, trials "
                 "and execution): " + "; ".join(f"{named.get(r, r)}: `{where}`" for r, where in shared.items()) + "."]
    failures = failure_table(rows)
    if failures:
        text += failures + failure_by_task_lines(rows, tasks)
    paired = paired_against_reference(rows, episodes or {})
    if paired:
        summary["paired"] = paired
    margin = margin_over_pi0(summary["rows"])
    if margin:
        summary["margin_over_pi0"] = margin
        text += ["", "ForceVLA2 minus π0 (points, paired sign test's p where both logged their trials): "
                 + margin_text(margin, paired.get("pi0"))]
    text += paired_lines(rows, paired, tasks)
    text += execution_lines(rows)
    if main:
        routing = routing_table(folder / "eval" / "forcevla2" / "episodes.jsonl")
        if routing:
            summary["routing"] = routing
            text += ["", "## MoE routing (ForceVLA2, mean gate weight per expert)", "",
                     "| task | frames free / contact | visual free → contact | state free → contact | force free → contact |",
                     "|---|---|---|---|---|"]
            for t, r in routing.items():
                text.append(f"| {t} | {r['frames_free']} / {r['frames_in_contact']} | "
                            + " | ".join(f"{_f(r[f'{k}_free'])} → {_f(r[f'{k}_contact'])}"
                                         for k in COND_GROUPS) + " |")
            grouped = routing.get("all", {}).get("groups")
            if grouped:
                text += ["", "Per token group, all tasks (the paper's claim: the force expert's weight on the "
                         "force and state tokens rises in contact; the visual expert dominates the visual "
                         "tokens in free space):", "",
                         "| tokens | visual expert free → contact | state expert free → contact | "
                         "force expert free → contact |", "|---|---|---|---|"]
                for grp, r in grouped.items():
                    text.append(f"| {grp} | " + " | ".join(f"{_f(r.get(f'{k}_free'))} → {_f(r.get(f'{k}_contact'))}"
                                                         for k in COND_GROUPS) + " |")
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "table.md").write_text("\n".join(text) + "\n")
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_success(folder / "success.png", exp, rows, tasks, with_avg)
    return summary


def execution_text(execution: dict | None) -> str:
    """How a row's chunks were executed, from its evaluation summary's settings."""
    if not execution:
        return "-"
    how = ("ACT temporal ensemble (a chunk every step)" if execution.get("temporal_ensemble")
           else f"a chunk every {execution.get('replan_every', '?')} steps")
    if "transition_threshold" in execution:
        how += f", s_t threshold {execution['transition_threshold']:g}"
    return how


def execution_lines(rows: list[tuple[Evaluation, dict]]) -> list[str]:
    """Markdown: each row's execution settings (chosen on development seeds where the sweep chose
    them: RESULTS/execution_dev/<run>/choice.json)."""
    if not any(s.get("execution") for _, s in rows):
        return []
    lines = ["", "## Execution", "",
             "Each row's chunk execution as evaluated (where the sweep chose it, on the development seeds: "
             "`execution_dev/<run>/choice.json`).", "", "| Method | execution |", "|---|---|"]
    seen = set()
    for ev, s in rows:
        name = row_name(ev)
        if name not in seen:
            seen.add(name)
            lines.append(f"| {name} | {execution_text(s.get('execution'))} |")
    return lines


def row_name(ev: Evaluation) -> str:
    """A table row's label: the method's name, with its perturbation if any."""
    return ROW_NAMES.get(ev.variant, ev.variant) + (f" ({ev.perturb})" if ev.perturb else "")


def failure_table(rows: list[tuple[Evaluation, dict]]) -> list[str]:
    """Markdown lines: per method, the failed trials by failure class, summed over tasks
    (each task's classes are in fvla_drake/tasks/<task>.py; "overload" is the arm-overload guard)."""
    per_row: list[tuple[str, dict[str, int]]] = []
    classes: list[str] = []
    for ev, s in rows:
        counts: dict[str, int] = {}
        for t in s["per_task"].values():
            for cls, n in (t.get("failures") or {}).items():
                counts[cls] = counts.get(cls, 0) + int(n)
                if cls not in classes:
                    classes.append(cls)
        name = row_name(ev)
        per_row.append((name, counts))
    if not classes:
        return []
    classes.sort(key=lambda c: -sum(c_n.get(c, 0) for _, c_n in per_row))
    lines = ["", "## Failures by class (trials, all tasks)", "",
             "| Method | " + " | ".join(classes) + " | total |", "|---|" + "---|" * (len(classes) + 1)]
    for name, counts in per_row:
        lines.append(f"| {name} | " + " | ".join(str(counts.get(c, 0)) for c in classes)
                     + f" | {sum(counts.values())} |")
    return lines


def failure_by_task_lines(rows: list[tuple[Evaluation, dict]], tasks: list[str]) -> list[str]:
    """Markdown lines: the failed trials of each task by class, one column per method ("-": none
    failed; a task a method did not run is left blank), so a reader sees where each method fails."""
    names = [row_name(ev) for ev, _ in rows]
    lines = ["", "Per task (failed trials by class):", "",
             "| Task | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for t in tasks:
        cells = []
        for _, s in rows:
            r = s["per_task"].get(t)
            if r is None:
                cells.append("")
                continue
            counts = sorted(((int(n), c) for c, n in (r.get("failures") or {}).items() if int(n)),
                            key=lambda nc: (-nc[0], nc[1]))
            cells.append(", ".join(f"{c} {n}" for n, c in counts) or "-")
        lines.append(f"| {TASK_COLUMNS[t]} | " + " | ".join(cells) + " |")
    return lines


def benchmark_version_of(summaries) -> int:
    """The benchmark version of an experiment's evaluations (an evaluation that records none ran
    on v1); ValueError if they ran on different versions, which one table must never mix."""
    versions = sorted({int(s.get("benchmark_version", 1)) for s in summaries})
    if len(versions) > 1:
        raise ValueError(f"the evaluations of one table ran on benchmark versions {versions}; rerun the older "
                         "ones (their run folders must be replaced, not resumed)")
    return versions[0] if versions else BENCHMARK_VERSION


def readme_block(summary: dict, folder: str, name: str = "main_table", link: str | None = None) -> str:
    """The README's main table (of experiment `name`: the paper's budget or the common short
    one): our simulation success per task with the paper's real-robot number in parentheses, the
    averages side by side, and the overload failures. `folder` is named as the repository's path,
    `link` (default: `folder`) is the table's folder relative to the README that shows it."""
    tasks = list(TASK_COLUMNS)
    version = summary.get("benchmark_version", 1)
    lines = [f"Simulation, benchmark v{version}: {summary['trials_per_task']} trials per task on held-out seeds, "
             f"{summary['steps']} training steps per method, written by "
             "`python -m fvla_drake.experiments report` from "
             f"[`{folder}`]({link or folder}/table.md). In brackets: the 95 % Wilson interval of our rate. "
             "In parentheses: the paper's real-robot Table 1 "
             "(another robot, another world: for orientation, not a like-for-like comparison).", "",
             "| Method | " + " | ".join(TASK_COLUMNS[t] for t in tasks)
             + " | Avg. (sim) | Avg. (paper, real) | overload failures (sim) |",
             "|---|" + "---|" * (len(tasks) + 3)]
    order = [ev.variant for ev in EXPERIMENTS[name].evaluations if ev.variant in summary["rows"]]
    for v in order:
        r = summary["rows"][v]
        paper = PAPER_MAIN_TABLE_PER_TASK.get(v)
        ci = rate_intervals(r)
        cells = []
        for i, t in enumerate(tasks):
            ours = rate_cell(r["per_task"].get(t, {}).get("success_rate"), ci["per_task"].get(t))
            cells.append(f"{ours} ({paper[i]:.1f})" if paper else ours)
        avg = rate_cell(r.get("average_success_rate"), ci["average"])
        lines.append(f"| {ROW_NAMES.get(v, v)} | " + " | ".join(cells)
                     + f" | {avg} | {PAPER_MAIN_TABLE.get(v, '-')} | {r.get('overload_failures', 0)} |")
    margin = summary.get("margin_over_pi0")
    if margin:
        lines += ["", "ForceVLA2 minus π0, points (simulation; p: the paired sign test on the same seeds): "
                  + margin_text(margin, (summary.get("paired") or {}).get("pi0")) + "."]
    return "\n".join(lines) + "\n"


def margin_text(margin: dict[str, float], paired: dict | None = None) -> str:
    """"Press bottle +90.0 (p < 0.001), ..." (the p of `paired`, ForceVLA2 against π0, where given)."""
    def p_of(t: str) -> str:
        c = None if paired is None else (paired["all"] if t == "avg" else paired["per_task"].get(t))
        return "" if c is None else f" (p {p_text(c['p'])})"
    return ", ".join(f"{TASK_COLUMNS.get(t, 'Avg.')} {m:+.1f}{p_of(t)}" for t, m in margin.items())


def margin_over_pi0(rows: dict) -> dict[str, float]:
    """ForceVLA2's success minus pi0's per task and on average, in points (tasks both evaluated)."""
    if "forcevla2" not in rows or "pi0" not in rows:
        return {}
    a, b = rows["forcevla2"], rows["pi0"]
    out = {}
    for t in TASK_COLUMNS:
        ra, rb = (r["per_task"].get(t, {}).get("success_rate") for r in (a, b))
        if ra is not None and rb is not None:
            out[t] = round(100 * (ra - rb), 1)
    if a.get("average_success_rate") is not None and b.get("average_success_rate") is not None:
        out["avg"] = round(100 * (a["average_success_rate"] - b["average_success_rate"]), 1)
    return out


def _f(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def routing_table(episodes_jsonl: Path) -> dict:
    """Frame-weighted mean routing weights per task (and 'all') from evaluation episodes; with
    `groups` ({token group: {"<expert>_free", "<expert>_contact"}}) where the episodes logged them."""
    if not episodes_jsonl.is_file():
        return {}
    acc: dict[str, dict[str, float]] = {}
    for e in read_trials(episodes_jsonl):
        r = e.get("details", {}).get("routing")
        if not isinstance(r, dict):
            continue
        for task in (e["task"], "all"):
            a = acc.setdefault(task, {"frames_free": 0, "frames_in_contact": 0})
            for where, n in (("free", r["frames_free"]), ("contact", r["frames_in_contact"])):
                for k in COND_GROUPS:
                    v = r.get(f"{k}_{where}")
                    if v is not None:
                        a[f"{k}_{where}_sum"] = a.get(f"{k}_{where}_sum", 0.0) + v * n
            for grp, gr in (r.get("groups") or {}).items():
                for where, n in (("free", r["frames_free"]), ("contact", r["frames_in_contact"])):
                    for k in COND_GROUPS:
                        v = gr.get(f"{k}_{where}")
                        if v is not None:
                            key = f"{grp}/{k}_{where}"
                            a[key + "_sum"] = a.get(key + "_sum", 0.0) + v * n
                            a[key + "_n"] = a.get(key + "_n", 0) + n
            a["frames_free"] += r["frames_free"]
            a["frames_in_contact"] += r["frames_in_contact"]
    out = {}
    order = [t for t in TASK_COLUMNS if t in acc] + sorted(t for t in acc if t not in TASK_COLUMNS and t != "all")
    for task in order + (["all"] if "all" in acc else []):      # the paper's task order, "all" last
        a = acc[task]
        row = {"frames_free": a["frames_free"], "frames_in_contact": a["frames_in_contact"]}
        for k in COND_GROUPS:
            for where, n in (("free", a["frames_free"]), ("contact", a["frames_in_contact"])):
                s = a.get(f"{k}_{where}_sum")
                row[f"{k}_{where}"] = round(s / n, 4) if s is not None and n else None
        groups = {}
        for key in sorted(k[:-4] for k in a if k.endswith("_sum") and "/" in k):
            grp, name = key.split("/")
            n = a[key + "_n"]
            groups.setdefault(grp, {})[name] = round(a[key + "_sum"] / n, 4) if n else None
        if groups:
            row["groups"] = {g: groups[g] for g in TOKEN_GROUPS if g in groups}
        out[task] = row
    return out


def plot_success(path: Path, exp: Experiment, rows: list[tuple[Evaluation, dict]], tasks: list[str],
                 with_avg: bool = True) -> None:
    """Success bars per task (and the average when `with_avg`); a task a row did not evaluate
    gets no bar (not a zero)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(max(6, 1.4 * (len(tasks) + 1)), 3.2))
    cols = tasks + (["avg"] if with_avg else [])
    width = 0.8 / max(len(rows), 1)
    for i, (ev, s) in enumerate(rows):
        rates = [s["per_task"].get(t, {}).get("success_rate") for t in tasks]
        if with_avg:
            rates.append(s.get("average_success_rate"))
        vals = [np.nan if r is None else 100 * r for r in rates]
        ci = rate_intervals(s)
        cis = [ci["per_task"].get(t) for t in tasks] + ([ci["average"]] if with_avg else [])
        # the 95 % Wilson interval as an error bar (none where a rate or its interval is missing)
        err = np.array([[np.nan, np.nan] if c is None or np.isnan(v) else [v - 100 * c[0], 100 * c[1] - v]
                        for v, c in zip(vals, cis)]).T
        label = row_name(ev)
        bars = ax.bar(np.arange(len(cols)) + i * width - 0.4 + width / 2, vals, width, label=label,
                      yerr=err, error_kw={"elinewidth": 0.7, "capsize": 1.5, "ecolor": "0.3"})
        # the value on each bar, so that a 0 % bar is seen as a measured zero, not a missing one
        ax.bar_label(bars, labels=["" if np.isnan(v) else f"{v:.0f}" for v in vals], fontsize=6)
    ax.set_xticks(np.arange(len(cols)), [TASK_COLUMNS.get(t, t) for t in tasks] + (["Avg."] if with_avg else []))
    ax.set_ylabel("success (%), 95 % interval")
    ax.set_ylim(0, 100)
    ax.set_title(f"{exp.name} ({exp.paper}) in simulation")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _names(only: str | None) -> list[str]:
    if not only:
        return list(EXPERIMENTS)
    names = [n.strip() for n in only.split(",") if n.strip()]
    bad = [n for n in names if n not in EXPERIMENTS]
    if bad:
        raise ExperimentError(f"unknown experiment(s) {', '.join(bad)}; known: {', '.join(EXPERIMENTS)}")
    return names


def _front_end_overrides(front_end: Path | None, sets: list[str]) -> tuple[tuple[str, Any], ...]:
    """--front-end-set KEY=VALUE pairs, checked: a front end given, every key a PolicyConfig field."""
    if front_end is None:
        if sets:
            raise ExperimentError("--front-end-set needs --front-end DIR (the pretrained front end it configures)")
        return ()
    if not (front_end / FRONT_END_WEIGHTS).is_file():
        raise ExperimentError(f"--front-end {front_end}: no {FRONT_END_WEIGHTS} there; make one with "
                              "python -m fvla_drake.policy.pretrain --data DATA --out DIR")
    pairs = []
    for text in sets:
        try:
            pairs.append(parse_override(text))
        except ValueError as exc:
            raise ExperimentError(f"--front-end-set: {exc}") from None
    try:
        make_config("forcevla2", **dict(pairs))
    except (TypeError, ValueError) as exc:
        raise ExperimentError(f"--front-end-set: {exc}") from None
    return tuple(pairs)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fvla_drake.experiments", description=__doc__.split("\n")[0])
    p.add_argument("action", choices=("plan", "run", "report"))
    p.add_argument("--only", default=None, help="comma-separated experiments (default: all)")
    p.add_argument("--data", type=Path, default=None, help="the dataset (needed to train)")
    p.add_argument("--variants", default=None,
                   help="comma-separated variants: only their rows of the chosen experiments (default: all)")
    p.add_argument("--dev-data", type=Path, default=None,
                   help="held-out development demonstrations, for the threshold calibration")
    p.add_argument("--generate-data", action="store_true",
                   help="generate --data and --dev-data first (the README's commands, resumably) when "
                        "they are missing or incomplete")
    p.add_argument("--corrective-data", type=Path, default=Path("data/forcevla2_sim_dart"),
                   help="the corrective (DART) dataset of `corrective_data`, generated when incomplete")
    p.add_argument("--runs", type=Path, default=Path("runs"))
    p.add_argument("--results", type=Path, default=Path("results"))
    p.add_argument("--main-steps", type=int, default=30_000, help="the paper's budget (default 30000)")
    p.add_argument("--ablation-steps", type=int, default=30_000)
    p.add_argument("--trials", type=int, default=20, help="trials per task (the paper's 20)")
    p.add_argument("--workers", type=int, default=2, help="evaluation worker processes")
    add_backend_arguments(p, "the generations' episodes and the evaluations' trials")
    p.add_argument("--threads", type=int, default=None, help="torch threads of a training run")
    p.add_argument("--parallel-trainings", type=int, default=1, metavar="N",
                   help=f"trainings run at once, first (default 1; N > 1 shares the {CORES} cores out unless --threads)")
    p.add_argument("--front-end", type=Path, default=None, metavar="DIR",
                   help="a pretrained front end (python -m fvla_drake.policy.pretrain's --out) every row starts from")
    p.add_argument("--front-end-set", dest="front_end_sets", action="append", default=[], metavar="KEY=VALUE",
                   help="a PolicyConfig field (JSON value) set for every row with --front-end, repeatable, e.g. "
                        "vision_readout='\"keypoints\"' vision_keypoints=8 vision_frozen=true")
    p.add_argument("--choose-execution", choices=("main", "all", "none"), default="main",
                   help="whose chunk execution is chosen on development seeds before the evaluation: the runs of "
                        "main-budget experiments (default), all runs, or none (the defaults)")
    p.add_argument("--execution-trials", type=int, default=10,
                   help="trials per task of each execution candidate on the development seeds (default 10)")
    p.add_argument("--readme", type=Path, default=Path("README.md"),
                   help="README whose main-table blocks the report rewrites (default README.md): "
                        "'<!-- experiments:NAME vV -->' ... '<!-- /experiments:NAME vV -->' for the table "
                        "of benchmark version V, else the version-less '<!-- experiments:NAME -->' pair; "
                        "untouched without them")
    args = p.parse_args(argv)
    try:
        names = _names(args.only)
        for k in ("main_steps", "ablation_steps", "trials", "workers", "parallel_trainings", "execution_trials"):
            if getattr(args, k) < 1:
                raise ExperimentError(f"--{k.replace('_', '-')} must be >= 1")
        for flag, path in (("--data", args.data), ("--dev-data", args.dev_data)):
            if path is None or (path / "meta" / "info.json").is_file():
                continue
            if not args.generate_data:
                raise ExperimentError(f"{flag} {path}: not a dataset (no meta/info.json); make it with "
                                      "fvla_drake.data.generate (README) or pass --generate-data")
            if path.exists() and (not path.is_dir() or (any(path.iterdir())
                                                        and not (path / GENERATION_CONFIG_PATH).is_file())):
                raise ExperimentError(f"{flag} {path}: exists and is neither a dataset nor an interrupted "
                                      "generation; --generate-data will not write into it")
        problem = backend_problem(args.backend, args.ray_address)
        if problem is not None:
            raise ExperimentError(problem)
        variants = None
        if args.variants is not None:
            variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
            bad = [v for v in variants if v not in VARIANTS]
            if bad or not variants:
                raise ExperimentError(f"--variants: unknown variant(s) {', '.join(bad) or '(none given)'}; "
                                      f"known: {', '.join(sorted(VARIANTS))}")
        front_end_overrides = _front_end_overrides(args.front_end, args.front_end_sets)
        sweep = Sweep(data=args.data, dev_data=args.dev_data, variants=variants, runs=args.runs, results=args.results,
                      front_end=args.front_end, front_end_overrides=front_end_overrides,
                      corrective_data=args.corrective_data, main_steps=args.main_steps,
                      ablation_steps=args.ablation_steps, trials=args.trials, workers=args.workers,
                      threads=args.threads, parallel_trainings=args.parallel_trainings, readme=args.readme, generate_data=args.generate_data,
                      backend=args.backend, ray_address=args.ray_address, choose_execution=args.choose_execution,
                      execution_trials=args.execution_trials)
        if args.action == "plan":
            for name, cmd in sweep.plan(names):
                print(f"[{name}] {shlex.join(_portable(cmd))}")
        else:
            if args.action == "run":
                sweep.run(names)
            reports = sweep.report(names)
            for name, s in reports.items():
                print(f"{name}: {len(s['rows'])} rows -> {args.results / name / 'table.md'}")
            for name in README_TABLES:
                if name in reports and args.readme is not None and sweep.update_readme(args.readme, reports[name], name):
                    print(f"{name} (benchmark v{reports[name]['benchmark_version']}) -> {args.readme}")
    except ExperimentError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
