"""Closed-loop grasp check of a checkpoint on retrieve_plate: where do the fingers close, relative
to the buried plate, and is the plate then lifted?

    python benchmarks/plate_check.py [CHECKPOINT] [--trials 12] [--seed-start 2000000]
        [--replan-every K] [--temporal-ensemble] [--time-limit 30]

The plate (12 cm long, 12 mm thick, standing edge-up, its top edge 1.2-2.8 cm under the sand and
invisible to every camera) is grasped by fingers that open 42-50 mm across its faces: the
finger-closing axis (the tool frame's y) must lie along the plate's normal, the TCP within about
15-19 mm of its mid-plane, within its length, with the fingertips below its top edge. For each
trial (development seeds from `fvla_drake.seeds.DEV_SEED_START`, never the evaluation's) the
closed loop runs for `--time-limit` s and the check records, from the simulator's privileged state
(a measurement, never a policy input), at every grasp: each step whose gripper command falls
below half the smallest grasp opening (21 mm) after it was above it, with the TCP below the sand:

- `normal_mm`: the TCP's distance from the plate's mid-plane, along the plate's normal;
- `along_mm`: its offset from the plate's centre along the plate's length;
- `depth_mm`: the TCP's height above the plate's top edge (negative: below it);
- `yaw_error_deg`: the angle between the finger-closing axis and the plate's normal (0-90);
- `opening_mm`, `commanded_opening_mm`, `opening_at_close_mm`: the widest opening the fingers
  reached (measured) and the widest commanded since the last grasp, and the measured opening at the
  closing step itself (the command ramps down over a chunk step, so the fingers are closing by then);
- `straddles`: whether the plate's faces lay between the open fingers (|normal| below half the
  reached opening minus the half thickness, within the length, the TCP below the edge);
- `finger_on_plate`: whether a finger touched the plate then (standing on its edge, say);
- `subtask`: the force-prompt supervisor's subtask index then (the demonstrator grasps in 3);
- `target_depth_mm`, `z_force_controlled`, `target_force_z_N`: what was commanded then: the TCP's
  target height above the edge, and along the tool's axis the controller's selection and force.

and per trial the figures of its grasp (the first close in the task's "grasp" subtask or later, by
the force-prompt supervisor; closes in the search's subtasks are counted apart, as
`closes_before_grasp_subtask`: the demonstrator searches with its fingers closed; for a policy that
does not advance the supervisor, π0, every close counts), the number of
grasps, `lifted` (the plate rose above the sand: the monitor's highest clearance > 0), the task's
success and failure class. Run with
`CHECKPOINT` = `expert` for the demonstrator's figures. The defaults are the checkpoint's own
execution settings (its execution.json); `--replan-every` and `--temporal-ensemble` override them.
Prints one line per trial, then one JSON object.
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

GRASP_SUBTASK = 3
"""retrieve_plate's "grasp" subtask (its index in the task's subtasks, checked by the tests): the
trial's grasp is the first close in it or later; closes before it are the search's."""
CLOSE_BELOW_M = 0.021
"""A grasp: the gripper command falls below this (half of `grasp_opening_range`'s 42 mm low end)."""


def grasp_geometry(p_WE: np.ndarray, R_WE: np.ndarray, p_WP: np.ndarray, R_WP: np.ndarray,
                   size: tuple[float, float, float], opening_m: float) -> dict:
    """Where a grasp closes relative to the plate (length along P x, normal along P y, height
    along P z, centred at p_WP): the TCP's |offset| from the mid-plane along the normal, its
    offset along the length, its height above the top edge (mm), the angle between the
    finger-closing axis (E y) and the normal (deg, 0-90, either sign of each), and whether the
    plate's faces lay between fingers open `opening_m` wide with the TCP below the edge."""
    length, thickness, height = size
    p_PE = R_WP.T @ (np.asarray(p_WE, float) - np.asarray(p_WP, float))
    y_E, n_W = np.asarray(R_WE)[:2, 1], np.asarray(R_WP)[:2, 1]
    cos = abs(float(y_E @ n_W)) / max(float(np.linalg.norm(y_E) * np.linalg.norm(n_W)), 1e-12)
    depth = float(p_PE[2] - height / 2)
    straddles = bool(abs(p_PE[1]) < opening_m / 2 - thickness / 2 and abs(p_PE[0]) < length / 2 and depth < 0.0)
    return {"normal_mm": round(abs(float(p_PE[1])) * 1e3, 1), "along_mm": round(float(p_PE[0]) * 1e3, 1),
            "depth_mm": round(depth * 1e3, 1), "yaw_error_deg": round(float(np.degrees(np.arccos(min(1.0, cos)))), 1),
            "opening_mm": round(opening_m * 1e3, 1), "straddles": straddles}


def check_trial(seed: int, policy, time_limit_s: float) -> dict:
    from pydrake.common.eigen_geometry import Quaternion
    from pydrake.math import RotationMatrix

    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.runner import run_episode

    task = get_task("retrieve_plate")
    surface = task.surface_z()
    state: dict = {"grasps": [], "was_open": False, "opening": 0.0, "reached": 0.0}

    def on_step(t: float, parts: dict) -> None:
        st, ctx, station = parts["station_system"], parts["context"], parts["station"]
        sc = st.GetMyContextFromRoot(ctx)
        if "plate" not in state:
            plant = station.plant
            state["plate"] = int(plant.GetBodyByName("plate").index())
            state["fingers"] = {int(b.index()) for b in (plant.GetBodyByName("left_finger"),
                                                         plant.GetBodyByName("right_finger"))}
            # privileged: a measurement, never a policy input
            state["size"] = task.plate_size(parts["instance"].params)
        command = float(st.GetInputPort("gripper_command").Eval(sc)[0])
        measured = float(st.GetOutputPort("gripper_opening").Eval(sc)[0])
        if command >= CLOSE_BELOW_M:
            # the widest opening commanded, and reached, since the last grasp: what the fingers
            # closed from (the command ramps down over a chunk step, so at the close itself the
            # fingers are already closing)
            state["opening"] = max(state["opening"], command) if state["was_open"] else command
            state["reached"] = max(state["reached"], measured) if state["was_open"] else measured
            state["was_open"] = True
            return
        if not state["was_open"]:
            return
        state["was_open"] = False
        ee = np.asarray(st.GetOutputPort("ee_pose").Eval(sc))
        if ee[2] >= surface:
            return                                    # closing in the air: not a grasp of the plate
        X_WP = st.GetOutputPort("body_poses").Eval(sc)[state["plate"]]
        R_WE = RotationMatrix(Quaternion(ee[3:7] / np.linalg.norm(ee[3:7]))).matrix()
        grasp = grasp_geometry(ee[:3], R_WE, X_WP.translation(), X_WP.rotation().matrix(), state["size"],
                               state["reached"])
        target = np.asarray(st.GetInputPort("target_pose").Eval(sc))
        port = st.GetInputPort("target_wrench")
        wrench = np.asarray(port.Eval(sc)) if port.HasValue(sc) else np.zeros(6)
        selection = np.asarray(st.GetOutputPort("active_selection").Eval(sc))
        contacts = st.GetOutputPort("contact_results").Eval(sc)
        on_plate = False
        for i in range(contacts.num_point_pair_contacts()):
            info = contacts.point_pair_contact_info(i)
            pair = {int(info.bodyA_index()), int(info.bodyB_index())}
            on_plate |= state["plate"] in pair and bool(pair & state["fingers"])
        supervisor = parts["supervisor"]
        subtask = int(supervisor.GetOutputPort("subtask_index").Eval(supervisor.GetMyContextFromRoot(ctx))[0])
        state["grasps"].append({
            "t_s": round(float(t), 2), "subtask": subtask, **grasp,
            "commanded_opening_mm": round(state["opening"] * 1e3, 1),
            "opening_at_close_mm": round(measured * 1e3, 1),
            "finger_on_plate": bool(on_plate),         # a finger touching the plate (on its edge?)
            # what the policy commanded then: the TCP's target height above the edge, and along the
            # sensor's z (the tool's axis, down) the controller's selection (1: force-controlled)
            # and the target force (N, what the F/T sensor should read)
            "target_depth_mm": round(float(target[2] - (X_WP.translation()[2] + state["size"][2] / 2)) * 1e3, 1),
            "z_force_controlled": bool(selection[2] > 0.5), "target_force_z_N": round(float(wrench[2]), 2)})
        state["opening"] = state["reached"] = 0.0

    r = run_episode("retrieve_plate", seed, policy=policy, time_limit_s=time_limit_s, on_step=on_step)
    details = r.summary["details"]
    # a policy that never advances the supervisor (no transition head: pi0) has no subtasks to tell
    # the search from the grasp by: every close of its counts
    staged = r.summary["subtasks_completed"] is not None
    in_grasp = [g for g in state["grasps"] if g["subtask"] >= GRASP_SUBTASK or not staged]
    first = in_grasp[0] if in_grasp else {}
    return {
        "seed": int(seed),
        "grasps": len(in_grasp),
        # closes of the fingers in the search's subtasks, which the demonstrator makes with them closed
        "closes_before_grasp_subtask": len(state["grasps"]) - len(in_grasp),
        **{k: first.get(k) for k in ("t_s", "subtask", "normal_mm", "along_mm", "depth_mm", "yaw_error_deg", "opening_mm",
                                     "straddles", "commanded_opening_mm", "opening_at_close_mm", "finger_on_plate", "target_depth_mm",
                                     "z_force_controlled", "target_force_z_N")},
        "any_straddles": any(g["straddles"] for g in state["grasps"]),
        "lifted": bool(details["highest_clearance_m"] > 0.0),
        "touched": bool(details["plate_touched"]),
        "success": bool(r.summary["success"]),
        "failure": r.summary["failure"],
        "all_grasps": state["grasps"],
    }


def _median(rows: list[dict], key: str) -> float | None:
    """The median of a first-grasp figure over the trials that grasped (offsets along the plate by
    their size; the depth signed, negative below the top edge)."""
    values = [abs(r[key]) if key == "along_mm" else r[key] for r in rows if r.get(key) is not None]
    return round(statistics.median(values), 1) if values else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_closed_loop_arguments(p, trials=12, time_limit_s=30.0, time_help="s of closed loop per trial (the task's 30)")
    args = p.parse_args(argv)
    if args.trials < 1 or args.time_limit <= 0:
        p.error("--trials must be >= 1 and --time-limit > 0")
    policy, settings = load_checked_policy(p, args.checkpoint, args.replan_every, args.temporal_ensemble)

    rows = []
    t0 = time.perf_counter()
    for k in range(args.trials):
        row = check_trial(args.seed_start + k, policy, args.time_limit)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    grasped = [r for r in rows if r["grasps"]]
    n = len(rows)
    out = {
        "checkpoint": args.checkpoint, "execution": settings, "trials": n, "seed_start": args.seed_start,
        "success": sum(r["success"] for r in rows) / n,
        "lifted": sum(r["lifted"] for r in rows) / n,
        "touched": sum(r["touched"] for r in rows) / n,
        "grasped": len(grasped) / n,
        "first_grasp_straddles": sum(bool(r["straddles"]) for r in grasped) / n,
        "any_grasp_straddles": sum(r["any_straddles"] for r in rows) / n,
        "grasps_per_trial": round(sum(r["grasps"] for r in rows) / n, 2),
        "trials_closing_before_grasp_subtask": sum(r["closes_before_grasp_subtask"] > 0 for r in rows) / n,
        "first_grasp_finger_on_plate": sum(bool(r["finger_on_plate"]) for r in grasped) / n,
        "first_grasp_median": {k: _median(grasped, k) for k in ("normal_mm", "along_mm", "depth_mm", "yaw_error_deg",
                                                                 "target_depth_mm", "opening_mm")},
        "failures": {f: sum(r["failure"] == f for r in rows) for f in sorted({r["failure"] for r in rows})},
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }
    m = out["first_grasp_median"]
    print(f"success {out['success']:.0%}, lifted {out['lifted']:.0%}, grasped {out['grasped']:.0%} of {n}; "
          f"first grasp straddles the plate in {out['first_grasp_straddles']:.0%}; medians: normal {m['normal_mm']} mm, "
          f"|along| {m['along_mm']} mm, depth {m['depth_mm']} mm, yaw error {m['yaw_error_deg']} deg")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
