"""Does a checkpoint find its target in the images? An image-swap probe on recorded demonstrations.

    python benchmarks/visual_grounding.py [CHECKPOINT] [--task assemble_gears] [--data data/forcevla2_dev]
        [--leads 25,20,10] [--threads 1] [--probe-data DIR [--probe-test DIR]]
    python benchmarks/visual_grounding.py --front-end DIR --probe-data DIR [--probe-test DIR] [--task ...]

Each task's first target is a place drawn per seed and seen by the three cameras: assemble_gears
grasps the gear (the event: the gripper closes, the TCP over the gear's centre; the gear drawn in
8 x 6 cm); press_bottle, clean_board and clean_vase first touch the cap, the board or the dirt
band on the vase (the event: the first frame whose measured contact force exceeds
`runner.CONTACT_FORCE_N`). (retrieve_plate's plate is buried in sand, found by touch: no visual
target.) For each episode of the task and each lead L (action steps before the event, 10 Hz),
the probe takes the frame L steps before the event and predicts an action chunk from it; the
chunk's step L is the policy's target (state + delta, m, in 3-D). Figures per lead:

- `error_mm`: median distance of that target from where the demonstrator was at the event (the
  TCP), with the frame's own images: how well the checkpoint fits;
- `swap_slope`: the frame's images are replaced by those of the next episode of the task
  (another scene; state, force, prompt kept) and the target's shift is regressed on the shift
  of the demonstrator's event position: 1 = the target follows the images, 0 = they are ignored;
- `swap_error_mm`: median distance of the swapped target from the other episode's event position;
- `state_swap_slope`: the complement, the frame's own images with the next episode's state (its
  TCP at the same lead) and the target taken from that state: 1 = the target follows the state
  (the policy goes where its proprioception says the approach leads, whatever it sees), 0 = the
  images place it.

A policy that uses the images for where, and the state for how, has slopes near 1 at every
lead. The frames are the dataset's: use development demonstrations (`--data`), not training
ones. Flow-sampler noise is seeded (`--seed`).

With `--probe-data DIR` (e.g. the training set, 200 episodes per task) it also asks whether the
target's position is in the visual features at all: a ridge regression, 5-fold cross-validated
over episodes, from the first frame's features (the arm at its start pose) to the event position, for the CNN's tokens of all views, of the static views, of the wrist view,
and for the VLM's visual outputs; `predict_the_mean_mm` is the error of guessing the average
position. With `--probe-test DIR` (other scenes, e.g. the development set) the ridge fit on all of
`--probe-data` is also tested there (`*_test_mm`): the figure that says whether the features
generalise to scenes the encoder and the probe never saw. With `--front-end DIR` the probe reads a
pretrained front end alone (`fvla_drake.policy.pretrain`), loaded into a fresh ForceVLA2, and the
image swap (which needs a trained policy) is skipped. Prints one line per lead (and per feature
set), then one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", nargs="?", default="forcevla2", help="checkpoint dir or shipped name")
    p.add_argument("--task", default="assemble_gears", choices=sorted(EVENTS))
    p.add_argument("--data", type=Path, default=Path("data/forcevla2_dev"))
    p.add_argument("--leads", default="25,20,10", help="action steps before the gripper closes")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--probe-data", type=Path, default=None, help="dataset for the linear feature probe")
    p.add_argument("--probe-test", type=Path, default=None,
                   help="held-out scenes: the probe fit on all of --probe-data is also tested on these (`*_test_mm`)")
    p.add_argument("--front-end", type=Path, default=None, metavar="DIR",
                   help="probe a pretrained front end alone (python -m fvla_drake.policy.pretrain's --out) in place of a "
                        "checkpoint: the feature probe only (needs --probe-data), no image swap")
    args = p.parse_args(argv)
    if args.front_end is not None and args.probe_data is None:
        p.error("--front-end probes the features only: give --probe-data (and --probe-test for held-out scenes)")
    try:
        leads = [int(x) for x in args.leads.split(",")]
    except ValueError:
        p.error(f"--leads {args.leads!r}: expected comma-separated integers")
    if not leads or min(leads) < 1:
        p.error("--leads must be positive")

    import torch

    from fvla_drake.data.reader import LeRobotV3Dataset, collate_samples
    from fvla_drake.policy import load_pretrained
    from fvla_drake.policy_runtime import resolve_checkpoint

    torch.set_num_threads(args.threads)
    if args.front_end is not None:
        policy = front_end_policy(args.front_end, args.probe_data, p)
    else:
        try:
            policy = load_pretrained(resolve_checkpoint(args.checkpoint)).eval()
        except ValueError as e:
            p.error(f"checkpoint {args.checkpoint!r}: {e}")
    horizon = policy.config.chunk_size
    if max(leads) >= horizon:
        p.error(f"--leads must be below the chunk size {horizon}")
    ds = LeRobotV3Dataset(args.data, chunk_size=horizon, verify=False)
    d = ds.data
    episodes = target_events(ds, args.task)
    if len(episodes) < 2:
        p.error(f"{args.data}: needs at least two {args.task} episodes with a {EVENTS[args.task]}, found {len(episodes)}")
    image_keys = [k for k in ds[episodes[0][0]] if k.startswith("observation.images.")]
    goal = np.array([g for *_, g in episodes])
    nxt = [(j + 1) % len(episodes) for j in range(len(episodes))]

    def targets(samples, starts, steps) -> np.ndarray:
        with torch.no_grad():
            out = policy.predict_action_chunk(collate_samples(samples), generator=torch.Generator().manual_seed(args.seed))
        a = out["action"].numpy()
        return starts + np.array([a[j, steps[j], :3] for j in range(len(samples))])

    per_lead = {}
    for lead in ([] if args.front_end is not None else leads):
        frames = [lo + max(0, close - lead) for lo, close, _ in episodes]
        steps = [close - max(0, close - lead) for _, close, _ in episodes]
        starts = np.array([np.asarray(d["observation.state"][i])[:3] for i in frames])
        samples = [ds[i] for i in frames]
        own = targets(samples, starts, steps)
        swapped = []
        for j, s in enumerate(samples):
            s = dict(s)
            for k in image_keys:
                s[k] = samples[nxt[j]][k]
            swapped.append(s)
        sw = targets(swapped, starts, steps)
        # the complement: this scene's images with the other scene's state (its TCP at the same
        # lead); the target is where the policy means to go from the state it was given
        state_swapped = [dict(s, **{STATE_KEY: samples[nxt[j]][STATE_KEY]}) for j, s in enumerate(samples)]
        st = targets(state_swapped, starts[nxt], steps)
        dg, dp, ds_ = goal[nxt] - goal, sw - own, st - own
        row = {
            "episodes": len(episodes),
            "travel_mm": round(float(np.median(np.linalg.norm(goal - starts, axis=1))) * 1e3, 1),
            "error_mm": round(float(np.median(np.linalg.norm(own - goal, axis=1))) * 1e3, 1),
            "swap_slope": round(float((dp * dg).sum() / (dg * dg).sum()), 3),
            "swap_error_mm": round(float(np.median(np.linalg.norm(sw - goal[nxt], axis=1))) * 1e3, 1),
            "state_swap_slope": round(float((ds_ * dg).sum() / (dg * dg).sum()), 3),
        }
        per_lead[str(lead)] = row
        print(f"lead {lead:2d} steps ({lead / 10:.1f} s, TCP {row['travel_mm']} mm from the {EVENTS[args.task]}): target error "
              f"{row['error_mm']} mm, image-swap slope {row['swap_slope']}, error vs the swapped scene's target "
              f"{row['swap_error_mm']} mm; state-swap slope {row['state_swap_slope']}", flush=True)
    result = {"checkpoint": str(args.front_end) if args.front_end is not None else args.checkpoint, "task": args.task, "event": EVENTS[args.task], "data": str(args.data),
              "per_lead": per_lead}
    if args.probe_data is not None:
        probe_ds = LeRobotV3Dataset(args.probe_data, chunk_size=horizon, verify=False)
        grasps = target_events(probe_ds, args.task)
        if len(grasps) < 10:
            p.error(f"{args.probe_data}: the feature probe needs at least 10 {args.task} episodes, found {len(grasps)}")
        test = None
        if args.probe_test is not None:
            test_ds = LeRobotV3Dataset(args.probe_test, chunk_size=horizon, verify=False)
            test = (test_ds, target_events(test_ds, args.task))
            if not test[1]:
                p.error(f"{args.probe_test}: no {args.task} episode with a {EVENTS[args.task]} to test the probe on")
        result["feature_probe"] = feature_probe(policy, probe_ds, grasps, test=test)
        for name, mm in result["feature_probe"].items():
            print(f"feature probe {name}: {mm} mm", flush=True)
    print(json.dumps(result))
    return 0


def front_end_policy(front_end: Path, data: Path, parser: argparse.ArgumentParser):
    """A fresh ForceVLA2 (seed 42) whose encoder is the pretrained front end: what its features are."""
    import torch

    from fvla_drake.data.reader import LeRobotV3Dataset
    from fvla_drake.policy.configuration import make_config
    from fvla_drake.policy.modeling import build_policy
    from fvla_drake.policy.pretrain import PretrainError, load_front_end
    from fvla_drake.policy.pretrain import FRONT_END_DOC
    ds = LeRobotV3Dataset(data, verify=False, load_frames=False)
    try:
        doc = json.loads((front_end / FRONT_END_DOC).read_text())
    except (OSError, json.JSONDecodeError) as e:
        parser.error(f"--front-end {front_end}: no readable {FRONT_END_DOC} ({e}); make one with "
                     "python -m fvla_drake.policy.pretrain")
    readout = {}
    if doc.get("vision_readout") == "keypoints":           # the read-out the front end was pretrained with
        readout = {"vision_readout": "keypoints", "vision_keypoints": doc["vision_keypoints"]}
    torch.manual_seed(42)
    policy = build_policy(make_config("forcevla2", **readout), sorted({e.task for e in ds.episodes} | set(ds.force_prompts)))
    try:
        load_front_end(policy, front_end)
    except PretrainError as e:
        parser.error(f"--front-end {front_end}: {e}")
    return policy.eval()


STATE_KEY = "observation.state"
"""The proprioceptive input the state swap replaces (the TCP pose and the gripper, processor.py)."""

EVENTS = {"assemble_gears": "grasp", "press_bottle": "contact", "clean_board": "contact", "clean_vase": "contact"}
"""The event whose TCP position is each task's first visual target."""


def target_events(ds, task: str) -> list[tuple[int, int, np.ndarray]]:
    """(first index, event frame, TCP position p_WE at the event, m) of each episode of `task` with its event."""
    from fvla_drake.tasks.runner import CONTACT_FORCE_N
    d = ds.data
    out = []
    for ep in ds.episodes:
        if ep.task_name != task:
            continue
        lo = ep.from_index
        if EVENTS[task] == "grasp":
            grip = np.asarray(d["action"][lo:lo + ep.length])[:, 13]
            hits = np.flatnonzero(grip < 0.5 * grip[0]) if grip[0] > 0 else np.array([], int)
        else:
            force = np.asarray(d["observation.force"][lo:lo + ep.length])[:, :3]
            hits = np.flatnonzero(np.linalg.norm(force, axis=1) > CONTACT_FORCE_N)
        if not hits.size:
            continue
        event = int(hits[0])
        out.append((lo, event, np.asarray(d["observation.state"][lo + event])[:3]))
    return out


RIDGE_LAMBDAS = (1e1, 1e2, 1e3, 1e4, 1e5)
"""Ridge penalties tried (on standardised features); the best cross-validated one is reported."""


def first_frame_features(policy, ds, grasps, batch: int = 25) -> dict[str, np.ndarray]:
    """The first frame's features of each episode in `grasps`: the CNN's tokens of all views, of
    the static views, of the wrist view, and the VLM's visual outputs, [episodes, features] each."""
    import torch

    from fvla_drake.data.reader import collate_samples
    feats: dict[str, list] = {"cnn_all_views": [], "cnn_static_views": [], "cnn_wrist_view": [], "vlm_visual": []}
    names = list(policy.config.camera_names)
    wrist = [i for i, n in enumerate(names) if n == "wrist"]
    static = [i for i, n in enumerate(names) if n != "wrist"]
    for k in range(0, len(grasps), batch):
        samples = [ds[lo] for lo, _, _ in grasps[k:k + batch]]
        with torch.no_grad():
            inputs = policy.processor.prepare_inputs(collate_samples(samples))
            b, v = inputs.images.shape[:2]
            z = policy.model.vision(inputs.images.flatten(0, 1)).view(b, v, -1, policy.config.vlm_width)
            e, _ = policy.model.run_vlm(inputs)
        feats["cnn_all_views"].append(z.flatten(1).numpy())
        feats["cnn_static_views"].append(z[:, static].flatten(1).numpy())
        feats["cnn_wrist_view"].append(z[:, wrist].flatten(1).numpy())
        feats["vlm_visual"].append(e[:, : v * z.shape[2]].flatten(1).numpy())
    return {name: np.concatenate(parts) for name, parts in feats.items()}


def feature_probe(policy, ds, grasps, folds: int = 5, batch: int = 25, test=None) -> dict:
    """Median cross-validated error (mm) of a ridge regression from first-frame features to the
    event position (`NAME_mm`, folds over `ds`'s episodes). With `test` = (dataset, its events),
    also the error on those held-out scenes of the ridge fit on all of `ds` with the penalty the
    cross-validation chose (`NAME_test_mm`, and `predict_the_mean_test_mm`)."""
    y = np.array([g for *_, g in grasps])
    feats = first_frame_features(policy, ds, grasps, batch)
    test_feats = y_test = None
    if test is not None:
        test_feats = first_frame_features(policy, test[0], test[1], batch)
        y_test = np.array([g for *_, g in test[1]])
    perm = np.random.default_rng(0).permutation(len(y))
    splits = np.array_split(perm, folds)
    out = {"predict_the_mean_mm": round(float(np.median(np.linalg.norm(y - y.mean(0), axis=1))) * 1e3, 1)}
    if y_test is not None:
        out["predict_the_mean_test_mm"] = round(float(np.median(np.linalg.norm(y_test - y.mean(0), axis=1))) * 1e3, 1)
    for name, x in feats.items():
        if x.shape[1] == 0:
            continue
        mean, std = x.mean(0), x.std(0) + 1e-6
        x = (x - mean) / std
        best, best_lam = np.inf, RIDGE_LAMBDAS[0]
        for lam in RIDGE_LAMBDAS:
            err = []
            for held in splits:
                train = np.setdiff1d(perm, held)
                mu = y[train].mean(0)
                alpha = np.linalg.solve(x[train] @ x[train].T + lam * np.eye(len(train)), y[train] - mu)  # dual ridge
                err += list(np.linalg.norm(x[held] @ (x[train].T @ alpha) + mu - y[held], axis=1))
            if float(np.median(err)) < best:
                best, best_lam = float(np.median(err)), lam
        out[name + "_mm"] = round(best * 1e3, 1)
        if test_feats is not None:
            xt = (test_feats[name] - mean) / std
            mu = y.mean(0)
            alpha = np.linalg.solve(x @ x.T + best_lam * np.eye(len(y)), y - mu)
            out[name + "_test_mm"] = round(float(np.median(np.linalg.norm(xt @ (x.T @ alpha) + mu - y_test, axis=1))) * 1e3, 1)
    return out


if __name__ == "__main__":
    sys.exit(main())
