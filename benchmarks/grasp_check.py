"""Closed-loop grasp and place check of a checkpoint on assemble_gears: does the learned policy pick the
gear up, and carry it to the shaft?

    python benchmarks/grasp_check.py [CHECKPOINT] [--trials 10] [--seed-start 2000000]
        [--replan-every K] [--temporal-ensemble] [--time-limit 9]

The gear task's first subtask is a position-controlled grasp of a 57 mm-wide gear between fingers
that open to 78 mm: about 10 mm of clearance on either side of the rim. For each trial (seeds from
`fvla_drake.eval.DEV_SEED_START`: development seeds, never the evaluation's) the closed loop runs
for `--time-limit` s (the demonstrator has lifted the gear by 5 s) and the check records, from the
simulator's privileged state (a measurement, never an input of the policy):

- `xy_error_mm`: the horizontal distance between the TCP and the gear's centre on the first
  action step whose gripper command closes (below half the open width), i.e. where the policy
  chose to grasp;
- `z_tcp_mm`: the TCP's height at that step (the demonstrator grasps at about 10-12 mm);
- `p_WE_xy`, `p_WG_xy`: the TCP's and the gear's horizontal positions then (m);
- `lifted`: whether the gear's centre rose `AssembleGearsConfig.lifted_height_m` above its
  resting height;
- `overload`: whether the controller faulted;
- the place, once the gear has been lifted: `closest_to_shaft_mm`, the smallest horizontal distance
  between the lifted gear's centre and the shaft's axis (did the carry reach the shaft?), and at
  the first step after the grasp whose gripper command opens again (the release, or the trial's end
  when it never opens) `release_t_s`, `release_error_mm` (gear centre to shaft axis) and
  `p_WG_release_xy`, with the shaft's `p_WS_xy` from the trial's draw.

Over the trials whose gear was lifted, `place_slope` regresses the gear's release position on the
shaft's (both axes pooled, each centred on its trial mean): 1 when the policy carries the gear to
wherever the shaft stands, 0 when it carries it to one place whatever the scene (the shaft is drawn
in an 8 x 8 cm square).

Run with `CHECKPOINT` = `expert` for the demonstrator's figures (with `--action-noise SIGMA`:
under the DART-style noise of `fvla_drake.systems.action_noise`). The defaults are the
checkpoint's own execution settings (its execution.json); `--replan-every` and
`--temporal-ensemble` override them. Prints one line per trial, then one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np

from common import add_closed_loop_arguments, load_checked_policy


def check_trial(seed: int, policy, time_limit_s: float, noise_sigma_m: float = 0.0) -> dict:
    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.runner import run_episode

    cfg = get_task("assemble_gears").cfg
    state = {"close": None, "rest_z": None, "closest": None, "release": None, "p_WS": None}

    def on_step(t: float, parts: dict) -> None:
        st, ctx, station = parts["station_system"], parts["context"], parts["station"]
        sc = st.GetMyContextFromRoot(ctx)
        if state["rest_z"] is None:                       # the first step: what stays fixed in the trial
            state["gear"] = int(station.plant.GetBodyByName("gear").index())
            # privileged: a measurement, never a policy input
            state["p_WS"] = np.asarray(parts["instance"].params["shaft_xy"], dtype=float)
        p_WG = st.GetOutputPort("body_poses").Eval(sc)[state["gear"]].translation()
        p_WS = state["p_WS"]
        if state["rest_z"] is None:
            state["rest_z"] = float(p_WG[2])
        closing = float(st.GetInputPort("gripper_command").Eval(sc)[0]) < cfg.grip_open_m / 2
        if state["close"] is None and closing:
            p_WE = np.asarray(st.GetOutputPort("ee_pose").Eval(sc))[:3]
            state["close"] = (float(t), float(np.linalg.norm(p_WE[:2] - p_WG[:2])), float(p_WE[2]),
                              p_WE[:2].round(4).tolist(), p_WG[:2].round(4).tolist())
        d = float(np.linalg.norm(p_WG[:2] - p_WS))
        if p_WG[2] - state["rest_z"] >= cfg.lifted_height_m and state["release"] is None:
            state["closest"] = d if state["closest"] is None else min(state["closest"], d)
        if state["close"] is not None and state["release"] is None and not closing:
            state["release"] = (float(t), d, p_WG[:2].round(4).tolist())
        state["last"] = (float(t), d, p_WG[:2].round(4).tolist())

    from fvla_drake.config import ActionNoiseConfig
    noise = ActionNoiseConfig(sigma_m=noise_sigma_m, seed=seed) if noise_sigma_m > 0 else None
    r = run_episode("assemble_gears", seed, policy=policy, time_limit_s=time_limit_s, on_step=on_step,
                    action_noise=noise)
    close = state["close"]
    lifted = bool(r.summary["details"]["max_lift_mm"] >= cfg.lifted_height_m * 1e3)
    release = state["release"] or state.get("last")
    placed = lifted and release is not None
    return {
        "seed": int(seed),
        "close_t_s": None if close is None else round(close[0], 2),
        "xy_error_mm": None if close is None else round(close[1] * 1e3, 1),
        "z_tcp_mm": None if close is None else round(close[2] * 1e3, 1),
        "p_WE_xy": None if close is None else close[3],          # where the TCP was (m)
        "p_WG_xy": None if close is None else close[4],          # where the gear was (m)
        # the task monitor tracks the gear's highest lift (its `gear_not_lifted` rule)
        "lifted": lifted,
        "overload": r.summary["failure"] == "overload",
        "failure": r.summary["failure"],
        "p_WS_xy": state["p_WS"].round(4).tolist(),               # where the shaft stood (m)
        "closest_to_shaft_mm": None if state["closest"] is None else round(state["closest"] * 1e3, 1),
        "released": state["release"] is not None,
        "release_t_s": round(release[0], 2) if placed else None,
        "release_error_mm": round(release[1] * 1e3, 1) if placed else None,
        "p_WG_release_xy": release[2] if placed else None,
    }


def place_slope(rows: list[dict]) -> float | None:
    """Least-squares slope of the gear's release position on the shaft's over the lifted trials,
    both axes pooled after centring each on its mean (None below 3 such trials)."""
    placed = [r for r in rows if r["p_WG_release_xy"] is not None]
    if len(placed) < 3:
        return None
    g = np.array([r["p_WG_release_xy"] for r in placed])
    s = np.array([r["p_WS_xy"] for r in placed])
    g, s = (g - g.mean(0)).ravel(), (s - s.mean(0)).ravel()
    return round(float(g @ s / (s @ s)), 3)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_closed_loop_arguments(p, trials=10, time_limit_s=9.0, time_help="s of closed loop per trial")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA_M",
                   help="DART-style noise on the executed motion (ActionNoiseConfig.sigma_m, m)")
    args = p.parse_args(argv)
    if args.trials < 1 or args.time_limit <= 0 or args.action_noise < 0:
        p.error("--trials must be >= 1, --time-limit > 0 and --action-noise >= 0")

    policy, settings = load_checked_policy(p, args.checkpoint, args.replan_every, args.temporal_ensemble)

    rows = []
    t0 = time.perf_counter()
    for k in range(args.trials):
        row = check_trial(args.seed_start + k, policy, args.time_limit, args.action_noise)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    errors = [r["xy_error_mm"] for r in rows if r["xy_error_mm"] is not None]
    heights = [r["z_tcp_mm"] for r in rows if r["z_tcp_mm"] is not None]
    closest = [r["closest_to_shaft_mm"] for r in rows if r["closest_to_shaft_mm"] is not None]
    placed = [r["release_error_mm"] for r in rows if r["release_error_mm"] is not None]
    out = {
        "checkpoint": args.checkpoint, "execution": settings, "action_noise_m": args.action_noise, "trials": len(rows), "seed_start": args.seed_start,
        "lifted": sum(r["lifted"] for r in rows) / len(rows),
        "overload": sum(r["overload"] for r in rows) / len(rows),
        "closed": len(errors) / len(rows),
        "xy_error_mm": {"median": round(statistics.median(errors), 1), "max": max(errors)} if errors else None,
        "z_tcp_mm": {"median": round(statistics.median(heights), 1)} if heights else None,
        "closest_to_shaft_mm": {"median": round(statistics.median(closest), 1)} if closest else None,
        "release_error_mm": {"median": round(statistics.median(placed), 1), "max": max(placed)} if placed else None,
        "place_slope": place_slope(rows),
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }
    print(f"lifted {out['lifted']:.0%} of {len(rows)}, overload {out['overload']:.0%}, "
          f"grasp xy error median {out['xy_error_mm'] and out['xy_error_mm']['median']} mm, "
          f"release to shaft median {out['release_error_mm'] and out['release_error_mm']['median']} mm, "
          f"place slope {out['place_slope']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
