"""Force-tracking and routing traces: the same trial (task, seed) run by several policies.

    python -m fvla_drake.traces --policy ForceVLA2=runs/forcevla2-30000/final \\
        --policy "π0=runs/pi0-30000/final" [--tasks all] [--seed 1000000] --out DIR

For every task, each policy runs the trial of the same seed (same object poses, same hidden
parameters, same sensor noise) in the closed loop. Written to DIR:

- `traces.json`: per task and policy the trial summary and, at the 10 Hz action rate, the time
  (s), the measured contact force |f| (N, the F/T sensor's contact wrench), the commanded force
  |f_cmd| (N, the target wrench that reaches the hybrid controller), the subtask index and,
  for policies with a cross-scale MoE, the routing weights (visual, state, force);
- `force_traces.png`: per task, |f| and |f_cmd| of each policy over time, subtask switches marked;
- `routing_episode.png`: per task, the routing weights of the first policy that logs them, over
  the same time axis, with the frames in contact (|f| > `runner.CONTACT_FORCE_N`) shaded;
- `routing_subtasks.md`: that policy's mean expert weights on each token group in each subtask.

Trial seeds default to the first evaluation seed (`fvla_drake.seeds.EVAL_SEED_START`): a trace
shows an evaluation trial, never a training episode. Rerunning writes the same files (the
closed loop is deterministic for a seed). A task already in DIR/traces.json is kept unless
`--force`; outputs are written atomically.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np

from fvla_drake.policy_runtime import load_policy_for_scenarios
from fvla_drake.seeds import EVAL_SEED_START
from fvla_drake.tasks.runner import CONTACT_FORCE_N, ROUTING_EXPERTS, ROUTING_GROUPS, run_episode
from fvla_drake.utils.atomic import atomic_write_bytes

TASKS = ("press_bottle", "clean_vase", "clean_board", "retrieve_plate", "assemble_gears")


class TracesError(ValueError):
    """Bad arguments (exit code 2): the message names the problem."""


def parse_policy(spec: str) -> tuple[str, str]:
    """'NAME=PATH' (or just PATH: the name is the path's last parts) -> (name, path)."""
    if "=" in spec:
        name, path = spec.split("=", 1)
        if not name.strip() or not path.strip():
            raise TracesError(f"--policy {spec!r}: expected NAME=PATH")
        return name.strip(), path.strip()
    return spec, spec


def trace_trial(task: str, seed: int, policy) -> dict:
    """Runs one closed-loop trial and samples the traces at the action rate (10 Hz)."""
    rows: list[tuple[float, float, float, int]] = []

    def on_step(t: float, parts: dict) -> None:
        st, ctx = parts["station_system"], parts["context"]
        st_ctx = st.GetMyContextFromRoot(ctx)
        f = np.asarray(st.GetOutputPort("contact_wrench").Eval(st_ctx))[:3]
        f_cmd = np.asarray(st.GetInputPort("target_wrench").Eval(st_ctx))[:3]
        sup = parts["supervisor"]
        sub = int(sup.GetOutputPort("subtask_index").Eval(sup.GetMyContextFromRoot(ctx))[0])
        rows.append((float(t), float(np.linalg.norm(f)), float(np.linalg.norm(f_cmd)), sub))

    r = run_episode(task, seed, policy=policy, on_step=on_step)
    arr = np.array(rows, dtype=np.float64).reshape(-1, 4)
    out = {
        "summary": r.summary,
        "t_s": np.round(arr[:, 0], 4).tolist(),
        "force_N": np.round(arr[:, 1], 4).tolist(),
        "force_command_N": np.round(arr[:, 2], 4).tolist(),
        "subtask_index": arr[:, 3].astype(int).tolist(),
    }
    if r.gates_trace is not None and len(r.gates_trace):
        g = np.asarray(r.gates_trace, np.float64)
        out["routing"] = {"t_s": np.round(g[:, 0], 4).tolist(),
                          **{k: np.round(g[:, 2 + j], 5).tolist() for j, k in enumerate(ROUTING_EXPERTS)}}
        if g.shape[1] >= 17:      # per token group: {group: {expert: [w per frame]}} (None: no such token)
            out["routing"]["groups"] = {
                grp: {e: [None if not np.isfinite(x) else round(float(x), 5) for x in g[:, 5 + 3 * i + j]]
                      for j, e in enumerate(ROUTING_EXPERTS)}
                for i, grp in enumerate(ROUTING_GROUPS)}
    return out


def _save_png(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def plot_force_traces(data: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(data["tasks"])
    fig, axes = plt.subplots(len(tasks), 1, figsize=(8, 2.3 * len(tasks)), squeeze=False)
    for ax, task in zip(axes[:, 0], tasks):
        for i, (name, tr) in enumerate(data["tasks"][task].items()):
            c = f"C{i}"
            ok = "success" if tr["summary"]["success"] else tr["summary"]["failure"]
            ax.plot(tr["t_s"], tr["force_N"], color=c, lw=1.2, label=f"{name}: |f| ({ok})")
            ax.plot(tr["t_s"], tr["force_command_N"], color=c, lw=0.9, ls="--", label=f"{name}: |f_cmd|")
            sub = np.asarray(tr["subtask_index"])
            for k in np.flatnonzero(np.diff(sub) != 0) + 1:
                ax.axvline(tr["t_s"][k], color=c, lw=0.5, alpha=0.4)
        ax.set_title(f"{task}, seed {data['seed']}", fontsize=9)
        ax.set_ylabel("force (N)")
        ax.legend(fontsize=6, ncol=2, loc="upper left")
    axes[-1, 0].set_xlabel("time (s); thin lines: subtask switches")
    fig.tight_layout()
    _save_png(fig, path)
    plt.close(fig)


def plot_routing(data: dict, path: Path, contact_force_N: float) -> bool:
    """Routing weights of the first policy that logs them; False when none does."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = []
    for task, per in data["tasks"].items():
        for name, tr in per.items():
            if "routing" in tr:
                picks.append((task, name, tr))
                break
    if not picks:
        return False
    fig, axes = plt.subplots(len(picks), 1, figsize=(8, 2.1 * len(picks)), squeeze=False)
    for ax, (task, name, tr) in zip(axes[:, 0], picks):
        t = np.asarray(tr["t_s"])
        contact = np.asarray(tr["force_N"]) > contact_force_N
        ax.fill_between(t, 0, 1, where=contact, color="0.85", step="mid", label=f"|f| > {contact_force_N:g} N")
        r = tr["routing"]
        groups = r.get("groups")
        if groups:        # the paper's claim, token group by token group
            lines = [("visual", "visual", "C0", "-"), ("force", "force", "C3", "-"), ("state", "force", "C3", "--"),
                     ("state", "state", "C2", "-"), ("text", "visual", "C0", ":")]
            for grp, expert, c, ls in lines:
                w = [np.nan if x is None else x for x in groups[grp][expert]]
                if np.isfinite(w).any():
                    ax.plot(r["t_s"], w, color=c, ls=ls, lw=1.1, label=f"w_{expert} on {grp} tokens")
        else:
            for k, c in (("visual", "C0"), ("state", "C2"), ("force", "C3")):
                ax.plot(r["t_s"], r[k], color=c, lw=1.1, label=f"w_{k}")
        ax.set_ylim(0, 1)
        ax.set_ylabel("routing weight")
        ax.set_title(f"{name}, {task}, seed {data['seed']}", fontsize=9)
        ax.legend(fontsize=6, ncol=3, loc="upper left")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    _save_png(fig, path)
    plt.close(fig)
    return True


def routing_by_subtask(tr: dict) -> dict[int, dict[str, dict[str, float | None]]] | None:
    """{subtask index: {token group: {expert: mean weight over that subtask's frames}}} of one
    trial's trace (each routing frame in the subtask of the last action step at or before it;
    None where the group has no token); None without per-group routing."""
    r = tr.get("routing")
    if not r or "groups" not in r or not tr["t_s"]:
        return None
    t, sub = np.asarray(tr["t_s"]), np.asarray(tr["subtask_index"])
    at = sub[np.clip(np.searchsorted(t, np.asarray(r["t_s"]), side="right") - 1, 0, len(t) - 1)]
    weights = {grp: {e: np.array([np.nan if x is None else x for x in ws], float) for e, ws in per.items()}
               for grp, per in r["groups"].items()}
    out = {}
    for k in sorted(set(at.tolist())):
        m = at == k
        out[int(k)] = {}
        for grp, per in weights.items():
            means = {e: w[m][np.isfinite(w[m])] for e, w in per.items()}
            out[int(k)][grp] = {e: round(float(v.mean()), 4) if v.size else None for e, v in means.items()}
    return out


def routing_subtasks_markdown(data: dict) -> str | None:
    """Markdown: per task, the first routing policy's mean expert weights on each token group in
    each subtask (named by the task's subtask list) of its traced trial; None when none logs them."""
    from fvla_drake.tasks import get_task
    lines = []
    for task, per in data["tasks"].items():
        for name, tr in per.items():
            table = routing_by_subtask(tr)
            if table is None:
                continue
            if not lines:
                lines = [f"# Routing by subtask ({name}, seed {data['seed']})", "",
                         "Mean weight of the visual / state / force expert on each token group over the frames of "
                         "each subtask of the traced trial (`fvla_drake.traces`; `traces.json`).", "",
                         "| task | subtask | " + " | ".join(f"{g} tokens (V / S / F)" for g in ROUTING_GROUPS) + " |",
                         "|---|---|" + "---|" * len(ROUTING_GROUPS)]
            names = [st.name for st in get_task(task).subtasks]
            for k, groups in table.items():
                cells = []
                for g in ROUTING_GROUPS:
                    w = groups.get(g, {})
                    cells.append(" / ".join("-" if w.get(e) is None else f"{w[e]:.2f}" for e in ROUTING_EXPERTS))
                label = names[k] if k < len(names) else "done"
                lines.append(f"| {task} | {label} | " + " | ".join(cells) + " |")
            break
    return "\n".join(lines) + "\n" if lines else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fvla_drake.traces", description=__doc__.split("\n")[0])
    p.add_argument("--policy", action="append", required=True,
                   help="NAME=PATH of a checkpoint directory (or 'expert'); repeat for each policy")
    p.add_argument("--tasks", default="all", help="comma-separated tasks (default: all five)")
    p.add_argument("--seed", type=int, default=EVAL_SEED_START, help=f"trial seed (default {EVAL_SEED_START})")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--force", action="store_true", help="rerun tasks already in OUT/traces.json")
    args = p.parse_args(argv)
    try:
        tasks = list(TASKS) if args.tasks == "all" else [t.strip() for t in args.tasks.split(",") if t.strip()]
        bad = [t for t in tasks if t not in TASKS]
        if bad or not tasks:
            raise TracesError(f"unknown task(s) {', '.join(bad) or '(none)'}; known: {', '.join(TASKS)}")
        specs = [parse_policy(s) for s in args.policy]
        names = [n for n, _ in specs]
        if len(set(names)) != len(names):
            raise TracesError(f"--policy names must differ, got {names}")
        if args.seed < EVAL_SEED_START and any(path not in ("expert", "expert_position_only") for _, path in specs):
            raise TracesError(f"--seed {args.seed}: a learned policy is traced on evaluation seeds "
                              f"(>= {EVAL_SEED_START}), never on a training episode's")
        policies = {}
        for name, path in specs:
            policies[name] = path if path in ("expert", "expert_position_only") else load_policy_for_scenarios(path)
    except (TracesError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    out_json = args.out / "traces.json"
    data = {"seed": args.seed, "policies": dict(specs), "tasks": {}}
    if out_json.is_file() and not args.force:
        old = json.loads(out_json.read_text())
        if old.get("seed") == args.seed and old.get("policies") == data["policies"]:
            data["tasks"] = old.get("tasks", {})
    for task in tasks:
        if task in data["tasks"] and not args.force:
            print(f"{task}: kept from {out_json}", flush=True)
            continue
        data["tasks"][task] = {}
        for name, pol in policies.items():
            tr = trace_trial(task, args.seed, pol)
            data["tasks"][task][name] = tr
            s = tr["summary"]
            print(f"{task} seed {args.seed} {name}: success={s['success']} failure={s['failure']} "
                  f"max_force={s['max_force_N']} N", flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out_json, (json.dumps(data, ensure_ascii=False) + "\n").encode())
    data["tasks"] = {t: data["tasks"][t] for t in TASKS if t in data["tasks"]}
    plot_force_traces(data, args.out / "force_traces.png")
    plot_routing(data, args.out / "routing_episode.png", CONTACT_FORCE_N)
    by_subtask = routing_subtasks_markdown(data)
    if by_subtask is not None:
        atomic_write_bytes(args.out / "routing_subtasks.md", by_subtask.encode())
    print(f"wrote {out_json}, {args.out / 'force_traces.png'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
