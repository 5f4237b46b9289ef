"""Pilot of the corrective demonstrations (issue 25, item 1): clean data against partly perturbed data.

    python benchmarks/corrective_pilot.py --out results/corrective_pilot/run [--resume]
        [--episodes-per-task 20] [--sigma 0.012] [--share 0.5] [--train-steps 3000]
        [--noise-seeds 10] [--clean-seeds 3] [--grasp-trials 10] [--probe-episodes 6] [--workers 2] [--tiny]
        [--stages noise,data,frames,train,eval,correction]

Development seeds only (fvla_drake/seeds.py): demonstrations from DEV_DATA_SEED_START, the closed
loop from DEV_SEED_START. Stages, each resumable (`--resume` skips what OUT already holds):

1. `noise`: the hybrid demonstrator with the held noise (ActionNoiseConfig(sigma_m=--sigma,
   seed=seed), the generator's noise) on `--noise-seeds` development data seeds per task, without
   cameras. Per trial: success, failure, and from the 10 Hz steps the noise's largest offset and
   the largest horizontal |commanded (clean) position - measured TCP position| while an offset was
   held, and while the command stood still horizontally (descents, settles: a clean trial's
   tracking lag is ~0 there), mm: the correction the recorded frames hold. The first `--clean-seeds` of them without
   noise give the tracking lag alone. OUT/noise_check.jsonl.
2. `data`: `fvla_drake.data.generate` twice on the same seeds and budget (`--episodes-per-task`
   per task from DEV_DATA_SEED_START): OUT/data_clean (no noise) and OUT/data_corrective
   (`--action-noise SIGMA --corrective-share SHARE`). A third, OUT/data_probe, from the seeds
   after both (`--probe-episodes` per task, clean), is the probe set of the image-swap check;
   OUT/data_probe_corrective, the same probe seeds with every episode perturbed, that of the
   correction check.
   `frames`: from both datasets' recorded frames, per episode, the largest horizontal |action
   dp| (clean target minus measured TCP) over the approach and the frames more than 5 mm off,
   by the episode's `corrective` flag (OUT/frames.json).
3. `train`: `fvla_drake.train --config forcevla2` on each dataset, the same steps, batch and
   seed (OUT/train_clean, OUT/train_corrective).
4. `eval`: for each checkpoint, `benchmarks/grasp_check.py` (`--grasp-trials` trials from
   DEV_SEED_START: lifts, grasp xy error) and `benchmarks/visual_grounding.py` on OUT/data_probe
   (assemble_gears: swap slope and error per lead). OUT/eval_{clean,corrective}_{grasp,grounding}.json.
5. `correction` (offline, no simulation): on OUT/data_probe_corrective's approach frames where the
   arm is > 5 mm off a still clean target, each checkpoint's first predicted action against the
   clean label: the gain of the correction (1: back by the whole offset, 0: ignored) and the
   error, mm (`correction_check`). OUT/correction_{clean,corrective}.json.

Logs of every command in OUT/logs/. Progress on stderr; the last stdout line is one JSON object
(the two arms side by side, and the noise check's totals).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TASK_ORDER = ("assemble_gears", "clean_board", "press_bottle", "clean_vase", "retrieve_plate")
NOISE_SEED_OFFSET = 400_000
"""The noise check's seeds: DEV_DATA_SEED_START + this + k, apart from the pilot's datasets."""


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# --- stage 1: the noise on the demonstrator -------------------------------------------------
def noise_trial(task: str, seed: int, sigma: float) -> dict:
    """One demonstrator trial with (sigma > 0) or without the held noise, measured per 10 Hz step."""
    from fvla_drake.config import ActionNoiseConfig
    from fvla_drake.tasks.runner import run_episode

    rows = []

    def on_step(t, parts):
        ctx, st, agent, noise = parts["context"], parts["station_system"], parts["agent"], parts["action_noise"]
        action = np.asarray(agent.GetOutputPort("action").Eval(agent.GetMyContextFromRoot(ctx)))
        p = np.asarray(st.GetOutputPort("ee_pose").Eval(st.GetMyContextFromRoot(ctx)))[:3]
        off = (np.asarray(noise.GetOutputPort("offset").Eval(noise.GetMyContextFromRoot(ctx)))
               if noise is not None else np.zeros(2))
        rows.append((float(np.linalg.norm(action[:2] - p[:2])), float(np.linalg.norm(off)), action[:2].copy()))

    noise = ActionNoiseConfig(sigma_m=sigma, seed=seed) if sigma > 0 else None
    r = run_episode(task, seed, policy="expert", on_step=on_step, action_noise=noise)
    err = np.array([e for e, _, _ in rows])
    off = np.array([o for _, o, _ in rows])
    cmd = np.array([c for _, _, c in rows]).reshape(-1, 2)
    held = off > 0
    # the commanded position (nearly) still horizontally: descents, settles, holds, where a
    # clean trial's tracking lag is ~0 and an error is the arm being off its target
    speed = np.r_[np.inf, np.linalg.norm(np.diff(cmd, axis=0), axis=1) / 0.1]
    still = speed < 0.01
    return {"task": task, "seed": seed, "sigma_m": sigma, "success": bool(r.summary["success"]),
            "failure": r.summary["failure"], "steps": len(rows), "steps_held": int(held.sum()),
            "max_offset_mm": round(float(off.max()) * 1e3, 2) if len(off) else 0.0,
            "max_error_held_mm": round(float(err[held].max()) * 1e3, 2) if held.any() else None,
            "max_error_mm": round(float(err.max()) * 1e3, 2) if len(err) else 0.0,
            "max_error_still_mm": round(float(err[still].max()) * 1e3, 2) if still.any() else None,
            "steps_still_off_5mm": int((err[still] > 0.005).sum()),
            "wall_s": r.summary["wall_time_s"]}


def stage_noise(args, out: Path) -> dict:
    from fvla_drake.seeds import DEV_DATA_SEED_START
    path = out / "noise_check.jsonl"
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            row = json.loads(line)
            done[(row["task"], row["seed"], row["sigma_m"])] = row
    tasks = [t for t in TASK_ORDER if t in args.tasks]
    seeds = [DEV_DATA_SEED_START + NOISE_SEED_OFFSET + k for k in range(args.noise_seeds)]
    for task in tasks:
        for k, seed in enumerate(seeds):
            for sigma in ((args.sigma, 0.0) if k < args.clean_seeds else (args.sigma,)):
                if (task, seed, sigma) in done:
                    continue
                row = noise_trial(task, seed, sigma)
                done[(task, seed, sigma)] = row
                with path.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                log(f"noise {task} seed {seed} sigma {sigma}: success {row['success']} ({row['failure']}), "
                    f"max offset {row['max_offset_mm']} mm, max |action - state| while held {row['max_error_held_mm']} mm, "
                    f"overall {row['max_error_mm']} mm, with the command still {row['max_error_still_mm']} mm "
                    f"({row['steps_still_off_5mm']} steps > 5 mm), {row['wall_s']} s")
    summary = {}
    for task in tasks:
        noisy = [done[(task, s, args.sigma)] for s in seeds if (task, s, args.sigma) in done]
        clean = [done[(task, s, 0.0)] for s in seeds if (task, s, 0.0) in done]
        held = [r["max_error_held_mm"] for r in noisy if r["max_error_held_mm"] is not None]
        summary[task] = {"trials": len(noisy), "successes": sum(r["success"] for r in noisy),
                         "clean_successes": sum(r["success"] for r in clean),
                         "perturbed_trials": len(held),
                         "median_max_error_held_mm": round(float(np.median(held)), 2) if held else None,
                         "median_max_error_clean_mm": (round(float(np.median([r["max_error_mm"] for r in clean])), 2)
                                                       if clean else None),
                         "median_max_error_still_mm": (round(float(np.median([r["max_error_still_mm"] for r in noisy])), 2)
                                                       if noisy else None),
                         "median_max_error_still_clean_mm": (round(float(np.median([r["max_error_still_mm"] for r in clean])), 2)
                                                             if clean else None),
                         "steps_still_off_5mm": sum(r["steps_still_off_5mm"] for r in noisy),
                         "steps_still_off_5mm_clean": sum(r["steps_still_off_5mm"] for r in clean)}
    return summary


# --- stages 2-4: data, training, evaluation ------------------------------------------------
def run(cmd: list[str], logfile: Path) -> None:
    logfile.parent.mkdir(parents=True, exist_ok=True)
    log(f"run: {' '.join(cmd)}  (log {logfile})")
    with logfile.open("a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
    if rc != 0:
        raise SystemExit(f"error: the command failed (exit {rc}); see {logfile}, fix, rerun with --resume")


def last_json(logfile: Path) -> dict:
    for line in reversed(logfile.read_text().splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    raise SystemExit(f"error: no JSON line in {logfile}")


def stage_data(args, out: Path) -> None:
    from fvla_drake.seeds import DEV_DATA_SEED_START
    n = args.episodes_per_task
    tasks = ",".join(t for t in TASK_ORDER if t in args.tasks)
    base = [sys.executable, "-m", "fvla_drake.data.generate", "--tasks", tasks, "--workers", str(args.workers),
            "--no-progress"]
    probe_seed = DEV_DATA_SEED_START + 5 * n * 2           # past both datasets' seeds (5 tries each)
    arms = {"clean": ["--episodes-per-task", str(n), "--seed", str(DEV_DATA_SEED_START)],
            "corrective": ["--episodes-per-task", str(n), "--seed", str(DEV_DATA_SEED_START),
                           "--action-noise", str(args.sigma), "--corrective-share", str(args.share)],
            "probe": ["--episodes-per-task", str(args.probe_episodes), "--seed", str(probe_seed)],
            # the same probe scenes, every one perturbed: the frames the correction check reads
            "probe_corrective": ["--episodes-per-task", str(args.probe_episodes), "--seed", str(probe_seed),
                                 "--action-noise", str(args.sigma), "--corrective-share", "1.0"]}
    if args.probe_episodes == 0:
        del arms["probe"], arms["probe_corrective"]         # smoke runs: the clean set is probed
    for arm, extra in arms.items():
        folder = out / f"data_{arm}"
        if (folder / "meta" / "fvla_checksums.json").exists():
            log(f"data {arm}: done")
            continue
        resume = ["--resume"] if folder.exists() else []
        run(base + extra + ["--out", str(folder)] + resume, out / "logs" / f"data_{arm}.log")


def checkpoint_of(train_dir: Path) -> Path:
    """The run's final (EMA) policy, else its newest checkpoint."""
    for candidate in (train_dir / "final", train_dir / "checkpoints" / "last"):
        if candidate.exists():
            return candidate.resolve()
    raise SystemExit(f"error: {train_dir} holds no trained policy (final/ or checkpoints/last); rerun the train stage")


TRAIN_SAVE_EVERY = 250
"""Steps between the train stage's checkpoints: a session that ends without warning (a kill, no
SIGTERM checkpoint) loses at most this much of a 10,000-step arm; the weights do not depend on it
(`--save-every` is not a trajectory setting of fvla_drake.train)."""


def stage_train(args, out: Path) -> None:
    for arm in ("clean", "corrective"):
        folder = out / f"train_{arm}"
        if (folder / "DONE").exists():
            log(f"train {arm}: done")
            continue
        cmd = [sys.executable, "-m", "fvla_drake.train", "--config", "forcevla2", "--data", str(out / f"data_{arm}"),
               "--out", str(folder), "--steps", str(args.train_steps), "--batch-size", str(args.batch_size),
               "--seed", str(args.train_seed), "--save-every", str(min(args.train_steps, TRAIN_SAVE_EVERY)), "--device", "cpu",
               "--threads", str(args.threads), "--no-progress", "--log-every", str(max(1, args.train_steps // 20))]
        if args.tiny:
            cmd.append("--tiny")
        if (folder / "checkpoints" / "last").exists():
            cmd.append("--resume")
        run(cmd, out / "logs" / f"train_{arm}.log")
        (folder / "DONE").write_text("done\n")


def stage_eval(args, out: Path) -> dict:
    from fvla_drake.seeds import DEV_SEED_START
    results = {}
    for arm in ("clean", "corrective"):
        ckpt = str(checkpoint_of(out / f"train_{arm}"))
        res = {}
        grasp = out / f"eval_{arm}_grasp.json"
        if not grasp.exists():
            logf = out / "logs" / f"eval_{arm}_grasp.log"
            run([sys.executable, "benchmarks/grasp_check.py", ckpt, "--trials", str(args.grasp_trials),
                 "--seed-start", str(DEV_SEED_START), "--time-limit", str(args.grasp_time_limit)], logf)
            grasp.write_text(json.dumps(last_json(logf), indent=1) + "\n")
        res["grasp"] = json.loads(grasp.read_text())
        grounding = out / f"eval_{arm}_grounding.json"
        if not grounding.exists():
            logf = out / "logs" / f"eval_{arm}_grounding.log"
            run([sys.executable, "benchmarks/visual_grounding.py", ckpt, "--task", "assemble_gears",
                 "--data", str(out / ("data_probe" if args.probe_episodes > 0 else "data_clean")), "--threads", str(args.threads), "--leads", args.leads], logf)
            grounding.write_text(json.dumps(last_json(logf), indent=1) + "\n")
        res["grounding"] = json.loads(grounding.read_text())
        results[arm] = res
    return results


def approach_end(ep, d) -> int:
    """The episode's approach: its frames before the task's first target event (the gear's
    grasp: the gripper closing; a contact task's first touch), as an index within the episode
    (its length when the task has no such event or it never comes)."""
    if str(ROOT / "benchmarks") not in sys.path:
        sys.path.insert(0, str(ROOT / "benchmarks"))
    from visual_grounding import EVENTS

    from fvla_drake.tasks.runner import CONTACT_FORCE_N
    lo, n = ep.from_index, ep.length
    if ep.task_name not in EVENTS:
        return n
    if EVENTS[ep.task_name] == "grasp":
        grip = np.asarray(d["action"][lo:lo + n])[:, 13]
        hits = np.flatnonzero(grip < 0.5 * grip[0]) if grip[0] > 0 else np.array([], int)
    else:
        force = np.asarray(d["observation.force"][lo:lo + n])[:, :3]
        hits = np.flatnonzero(np.linalg.norm(force, axis=1) > CONTACT_FORCE_N)
    return int(hits[0]) if hits.size else n


def target_still(d, lo: int, action: np.ndarray) -> np.ndarray:
    """[frames] bool: the clean commanded target (state + action dp, horizontally) of the frames
    from dataset index `lo` standing still (under 1 cm/s at 10 Hz): descents and settles, where a
    clean demonstration's tracking lag is ~0 and dp is the arm being off its target."""
    state = np.asarray(d["observation.state"][lo:lo + len(action)])[:, :2]
    target = state + action[:, :2]
    return np.r_[False, np.linalg.norm(np.diff(target, axis=0), axis=1) / 0.1 < 0.01]


CORRECTION_OFF_MM = 5.0
"""A probe frame is 'off' when the clean target stands still and the TCP is more than this far
from it horizontally (mm): the states only perturbed demonstrations visit."""


def correction_check(checkpoint: Path, folder: Path, threads: int, seed: int = 0) -> dict:
    """Does a policy move back to where the demonstrator would be? On the perturbed probe
    episodes' approach frames that are off a still target (`frame_mask`), one chunk per frame
    (seeded flow noise); the first action's horizontal dp against the clean label's:
    `gain` = (dp_pred . dp_label) / |dp_label|^2 (1: back by the whole offset, 0: ignores it),
    `error_mm` = |dp_pred - dp_label|. Medians over the frames, with the frames' count."""
    import torch

    from fvla_drake.data.reader import LeRobotV3Dataset, collate_samples
    from fvla_drake.policy import load_pretrained
    torch.set_num_threads(threads)
    policy = load_pretrained(checkpoint).eval()
    ds = LeRobotV3Dataset(folder, chunk_size=policy.config.chunk_size, verify=False)
    frames = [i for ep in frame_masks(ds) for i in ep]
    obs_keys = None
    gains, errors, labels = [], [], []
    gen = torch.Generator().manual_seed(seed)
    for k in range(0, len(frames), 16):
        samples = [ds[i] for i in frames[k:k + 16]]
        batch = collate_samples(samples)
        obs_keys = obs_keys or [key for key in batch if key not in ("action", "action_is_pad", "transition")]
        with torch.no_grad():
            pred = policy.predict_action_chunk({key: batch[key] for key in obs_keys}, generator=gen)["action"]
        dp_pred = pred[:, 0, :2].double().numpy()
        dp_label = batch["action"][:, 0, :2].double().numpy()
        norm2 = (dp_label ** 2).sum(1)
        gains += list((dp_pred * dp_label).sum(1) / norm2)
        errors += list(np.linalg.norm(dp_pred - dp_label, axis=1) * 1e3)
        labels += list(np.sqrt(norm2) * 1e3)
    if not frames:
        return {"frames": 0}
    return {"checkpoint": str(checkpoint), "data": str(folder), "frames": len(frames),
            "label_mm_median": round(float(np.median(labels)), 2),
            "gain_median": round(float(np.median(gains)), 3), "gain_p25": round(float(np.percentile(gains, 25)), 3),
            "gain_p75": round(float(np.percentile(gains, 75)), 3),
            "error_mm_median": round(float(np.median(errors)), 2)}


def frame_masks(ds) -> list[list[int]]:
    """Per episode, its approach frames (before the first target event) whose clean target stands
    still horizontally while the TCP is more than CORRECTION_OFF_MM from it."""
    d = ds.data
    out = []
    for ep in ds.episodes:
        lo, n = ep.from_index, ep.length
        action = np.asarray(d["action"][lo:lo + n])
        event = approach_end(ep, d)
        still = target_still(d, lo, action[:event])
        off = np.linalg.norm(action[:event, :2], axis=1) * 1e3 > CORRECTION_OFF_MM
        out.append([lo + int(i) for i in np.flatnonzero(still & off)])
    return out


def stage_correction(args, out: Path) -> dict:
    results = {}
    folder = out / "data_probe_corrective"
    if not (folder / "meta" / "fvla_checksums.json").exists():
        raise SystemExit(f"error: {folder} is missing: run the data stage first (--stages data)")
    for arm in ("clean", "corrective"):
        path = out / f"correction_{arm}.json"
        if not path.exists():
            res = correction_check(checkpoint_of(out / f"train_{arm}"), folder, args.threads)
            path.write_text(json.dumps(res, indent=1) + "\n")
            log(f"correction {arm}: {res}")
        results[arm] = json.loads(path.read_text())
    return results


def frame_corrections(folder: Path) -> dict:
    """From a dataset's recorded frames: per episode, the largest horizontal |action dp| (the
    clean target minus the measured TCP, mm) over the approach (the frames before the task's first
    target event: the gear's grasp, the first contact), and how many approach frames are more than
    5 mm off, split by the episode's `corrective` flag."""
    from fvla_drake.data.reader import LeRobotV3Dataset
    ds = LeRobotV3Dataset(folder, chunk_size=30, verify=False)
    d = ds.data
    rows = []
    for ep in ds.episodes:
        lo, n = ep.from_index, ep.length
        action = np.asarray(d["action"][lo:lo + n])
        event = approach_end(ep, d)
        dp = np.linalg.norm(action[:event, :2], axis=1) * 1e3
        still = target_still(d, lo, action[:event])
        rows.append({"task": ep.task_name, "episode": ep.episode_index,
                     "corrective": ep.metadata.get("corrective", int(ep.metadata.get("action_noise_m", 0) > 0)),
                     "approach_frames": int(event), "max_dp_xy_mm": round(float(dp.max()), 2) if dp.size else None,
                     "frames_off_5mm": int((dp > 5).sum()), "still_frames": int(still.sum()),
                     "max_dp_xy_still_mm": round(float(dp[still].max()), 2) if still.any() else None,
                     "still_frames_off_5mm": int((dp[still] > 5).sum())})
    return {"episodes": rows}


def stage_frames(out: Path) -> dict:
    res = {}
    for arm in ("clean", "corrective"):
        folder = out / f"data_{arm}"
        if (folder / "meta" / "fvla_checksums.json").exists():
            res[arm] = frame_corrections(folder)
            for row in res[arm]["episodes"]:
                log(f"frames {arm} {row['task']} corrective={row['corrective']}: max |dp_xy| over the approach "
                    f"{row['max_dp_xy_mm']} mm, {row['frames_off_5mm']} of {row['approach_frames']} frames > 5 mm; with the "
                    f"target still {row['max_dp_xy_still_mm']} mm, {row['still_frames_off_5mm']} of {row['still_frames']} "
                    "frames > 5 mm")
    (out / "frames.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


def arm_figures(res: dict) -> dict:
    """The figures compared: lifts, grasp error, the swap slope and error per lead."""
    g, v = res["grasp"], res["grounding"]
    per_lead = v.get("per_lead", {})
    return {"lifted": g.get("lifted"), "trials": g.get("trials"), "closed": g.get("closed"),
            "median_xy_error_mm": (g.get("xy_error_mm") or {}).get("median"),
            "swap_slope": {k: row["swap_slope"] for k, row in per_lead.items()},
            "error_mm": {k: row["error_mm"] for k, row in per_lead.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--resume", action="store_true", help="continue the run in OUT")
    p.add_argument("--stages", default="noise,data,frames,train,eval")
    p.add_argument("--tasks", default=",".join(TASK_ORDER))
    p.add_argument("--episodes-per-task", type=int, default=20)
    p.add_argument("--probe-episodes", type=int, default=6,
                   help="clean probe episodes per task for the image-swap check (0: probe data_clean, smoke runs only)")
    p.add_argument("--sigma", type=float, default=0.012, help="held offset scale, m (ActionNoiseConfig.sigma_m)")
    p.add_argument("--share", type=float, default=0.5, help="share of corrective episodes")
    p.add_argument("--noise-seeds", type=int, default=10)
    p.add_argument("--clean-seeds", type=int, default=3, help="of those, run without noise too (the tracking lag)")
    p.add_argument("--train-steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--train-seed", type=int, default=42)
    p.add_argument("--grasp-trials", type=int, default=10)
    p.add_argument("--grasp-time-limit", type=float, default=9.0, help="s of closed loop per grasp trial")
    p.add_argument("--leads", default="25,20,10", help="visual_grounding's leads (below the chunk size)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--tiny", action="store_true", help="the tiny model (smoke runs)")
    args = p.parse_args(argv)
    args.tasks = tuple(t for t in args.tasks.split(","))
    stages = args.stages.split(",")
    bad = [s for s in stages if s not in ("noise", "data", "frames", "train", "eval", "correction")] + [t for t in args.tasks if t not in TASK_ORDER]
    if bad or not (args.sigma > 0 and 0 <= args.share <= 1 and args.episodes_per_task >= 1):
        p.error(f"unknown stage/task {bad}" if bad else "--sigma must be > 0, --share in [0, 1], --episodes-per-task >= 1")
    out = args.out
    if out.exists() and any(out.iterdir()) and not args.resume:
        p.error(f"{out} exists and is not empty: pass --resume to continue that run, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    settings = {k: (list(v) if isinstance(v, tuple) else (str(v) if isinstance(v, Path) else v))
                for k, v in vars(args).items() if k not in ("resume", "stages")}
    settings_path = out / "pilot.json"
    if settings_path.exists() and json.loads(settings_path.read_text()) != settings:
        p.error(f"{out} was made with other settings ({settings_path}); choose another --out")
    settings_path.write_text(json.dumps(settings, indent=1) + "\n")
    summary = {"benchmark": "corrective_pilot", "settings": settings}
    t0 = time.perf_counter()
    if "noise" in stages:
        summary["noise_check"] = stage_noise(args, out)
    if "data" in stages:
        stage_data(args, out)
    if "frames" in stages:
        summary["frames"] = stage_frames(out)
    if "train" in stages:
        stage_train(args, out)
    if "eval" in stages:
        results = stage_eval(args, out)
        summary["arms"] = {arm: arm_figures(res) for arm, res in results.items()}
    if "correction" in stages:
        summary["correction"] = stage_correction(args, out)
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
