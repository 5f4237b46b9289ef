"""Dataset statistics of the paper's appendix B: force/torque histograms and skill segmentation.

    python -m fvla_drake.data.stats DIR --out OUT [--window-s 2.0] [--bins 100]

writes OUT/dataset_stats.json and the figures OUT/force_histograms.png,
OUT/torque_histograms.png, OUT/skill_distribution.png and OUT/skill_segmentation.png.

Histograms: `observation.force` per task and per axis, in S, normalised by the paper's
100 N / 15 Nm (`config.FORCE_SCALE`) to [-1, 1]; values outside are counted in the edge bins
and reported as `clipped_fraction`.

Skills (appendix B, thresholds verbatim; the paper leaves the "period" and the precedence
between overlapping definitions unspecified, our choices are marked *):

| skill | the frame's window shows | source |
|---|---|---|
| Grasp | z range > 0.1 m and force amplitude ||f_xyz|| > 5 N | paper |
| Push | z range > 0.05 m and z force amplitude |f_z| > 5 N | paper |
| Wipe | position range > 0.05 m and ||f_xyz|| > 10 N | paper |
| Rotate | the range of each of f_x, f_y, f_z > 1 N | paper |
| Explore | none of the above | paper |

* the period: a window of `window_s` seconds (default 2 s, i.e. 21 frames at 10 Hz: one press
  or one wipe stroke) centred on the frame and cut at the episode's ends. "Change" is the
  range over the window (for the position: the largest distance between two positions in it);
  the force amplitudes are the frame's own values.
* precedence: the most specific definition wins, Grasp > Push > Wipe > Rotate > Explore (a
  press moves along z and so also meets the looser Wipe definition; a lift moves more than
  0.1 m along z and so also meets Push's).
Positions are p_WE (z = world up); forces are the contact wrench in the sensor frame S.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fvla_drake.config import FORCE_SCALE
from fvla_drake.utils.atomic import atomic_write_text

SKILLS = ("Wipe", "Push", "Grasp", "Rotate", "Explore")
"""The paper's five skills (appendix B), in its order of presentation."""
SKILL_PRECEDENCE = ("Grasp", "Push", "Wipe", "Rotate")
"""Order in which overlapping definitions are tested (first match wins); else Explore."""
AXES_FORCE = ("fx", "fy", "fz")
AXES_TORQUE = ("tx", "ty", "tz")
ACTIVE_LEVEL = 0.02
"""A normalised axis value counts as 'active' above this magnitude (2 N, 0.3 Nm): the histograms'
sign summary (`active_fraction`, `negative_share_of_active`) ignores sensor noise around 0."""
PAPER_EXPLORE_FRACTION = 0.4562
"""Appendix B: "the Foca-Dataset is dominated by Explore (45.62 %)"."""


@dataclass(frozen=True)
class SkillThresholds:
    """Appendix B's thresholds (m, N) and our window (s)."""

    wipe_displacement_m: float = 0.05
    wipe_force_N: float = 10.0
    push_z_displacement_m: float = 0.05
    push_z_force_N: float = 5.0
    grasp_z_displacement_m: float = 0.1
    grasp_force_N: float = 5.0
    rotate_force_change_N: float = 1.0
    window_s: float = 2.0
    """Our choice: the paper's "period", a centred window (see the module docstring)."""


def _windows(x: np.ndarray, half: int) -> np.ndarray:
    """[T, 2*half+1, ...] centred windows of x [T, ...], edge-padded (= cut at the ends)."""
    pad = [(half, half)] + [(0, 0)] * (x.ndim - 1)
    xp = np.pad(x, pad, mode="edge")
    w = np.lib.stride_tricks.sliding_window_view(xp, 2 * half + 1, axis=0)  # [T, ..., W]
    return np.moveaxis(w, -1, 1)


def segment_skills(
    position: np.ndarray, force: np.ndarray, fps: float, th: SkillThresholds = SkillThresholds()
) -> np.ndarray:
    """Skill index (into SKILLS) of every frame of one episode.

    Args:
        position: [T, 3] EE position p_WE, m.
        force: [T, 6] contact wrench in S, N and Nm.
        fps: frame rate, Hz.
        th: thresholds and window.

    Returns:
        [T] int64 indices into SKILLS.
    """
    T = position.shape[0]
    half = max(0, int(round(th.window_s * fps / 2)))
    pw = _windows(np.asarray(position, np.float64), half)  # [T, W, 3]
    fw = _windows(np.asarray(force[:, :3], np.float64), half)  # [T, W, 3]
    diff = pw[:, :, None, :] - pw[:, None, :, :]
    disp = np.sqrt((diff ** 2).sum(-1)).max(axis=(1, 2))
    z_range = pw[..., 2].max(1) - pw[..., 2].min(1)
    f_range = fw.max(1) - fw.min(1)  # [T, 3]
    f_amp = np.linalg.norm(force[:, :3], axis=1)
    fz_amp = np.abs(force[:, 2])
    rules = {
        "Grasp": (z_range > th.grasp_z_displacement_m) & (f_amp > th.grasp_force_N),
        "Push": (z_range > th.push_z_displacement_m) & (fz_amp > th.push_z_force_N),
        "Wipe": (disp > th.wipe_displacement_m) & (f_amp > th.wipe_force_N),
        "Rotate": np.all(f_range > th.rotate_force_change_N, axis=1),
    }
    out = np.full(T, SKILLS.index("Explore"), dtype=np.int64)
    assigned = np.zeros(T, dtype=bool)
    for name in SKILL_PRECEDENCE:
        m = rules[name] & ~assigned
        out[m] = SKILLS.index(name)
        assigned |= m
    return out


def _hist(values: np.ndarray, bins: int) -> tuple[list[int], float]:
    """Counts over [-1, 1] of normalised values (outside -> edge bins) and the clipped fraction."""
    clipped = float(np.mean(np.abs(values) > 1.0)) if values.size else 0.0
    counts, _ = np.histogram(np.clip(values, -1.0, 1.0), bins=bins, range=(-1.0, 1.0))
    return counts.tolist(), clipped


def compute_statistics(root: str | Path, bins: int = 100, th: SkillThresholds = SkillThresholds()) -> dict:
    """Per-task histograms and skill distributions of a finalized dataset (see module doc)."""
    from fvla_drake.data.reader import LeRobotV3Dataset

    ds = LeRobotV3Dataset(root, load_frames=False, verify=False)
    pos_all = ds.data["observation.state"][:, 0:3]
    force_all = ds.data["observation.force"]
    scale = np.asarray(FORCE_SCALE, dtype=np.float64)
    by_task: dict[str, list[int]] = {}
    for ep in ds.episodes:
        by_task.setdefault(ep.task_name, []).append(ep.episode_index)
    edges = np.linspace(-1.0, 1.0, bins + 1).tolist()
    result: dict = {
        "dataset": str(Path(root).resolve()),
        "total_episodes": len(ds.episodes),
        "total_frames": ds.num_frames,
        "fps": ds.fps,
        "force_scale": list(FORCE_SCALE),
        "bin_edges_normalised": edges,
        "skills": list(SKILLS),
        "skill_precedence": list(SKILL_PRECEDENCE),
        "thresholds": asdict(th),
        "tasks": {},
    }
    overall = np.zeros(len(SKILLS), dtype=np.int64)
    examples: dict[str, dict] = {}
    for task, eps in by_task.items():
        rows = np.concatenate([np.arange(ds.episodes[i].from_index,
                                         ds.episodes[i].from_index + ds.episodes[i].length) for i in eps])
        f = force_all[rows].astype(np.float64) / scale
        counts = np.zeros(len(SKILLS), dtype=np.int64)
        for n, i in enumerate(eps):
            e = ds.episodes[i]
            sl = slice(e.from_index, e.from_index + e.length)
            seg = segment_skills(pos_all[sl], force_all[sl], ds.fps, th)
            counts += np.bincount(seg, minlength=len(SKILLS))
            if n == 0:
                examples[task] = {"episode_index": i, "skills": seg,
                                  "force": force_all[sl], "z": pos_all[sl, 2]}
        overall += counts
        entry: dict = {"episodes": len(eps), "frames": int(rows.size),
                       "success_rate": float(np.mean([ds.episodes[i].success for i in eps])),
                       "force_histograms": {}, "torque_histograms": {}}
        for j, ax in enumerate(AXES_FORCE + AXES_TORQUE):
            c, clipped = _hist(f[:, j], bins)
            group = "force_histograms" if j < 3 else "torque_histograms"
            active = np.abs(f[:, j]) > ACTIVE_LEVEL
            entry[group][ax] = {"counts": c, "clipped_fraction": clipped,
                                "mean": float(f[:, j].mean()), "std": float(f[:, j].std()),
                                "active_fraction": float(active.mean()) if f.size else 0.0,
                                "negative_share_of_active": float((f[active, j] < 0).mean())
                                if active.any() else None}
        entry["skills"] = {s: {"frames": int(counts[k]),
                               "fraction": float(counts[k] / max(1, counts.sum()))}
                           for k, s in enumerate(SKILLS)}
        result["tasks"][task] = entry
    result["overall_skills"] = {s: {"frames": int(overall[k]),
                                    "fraction": float(overall[k] / max(1, overall.sum()))}
                                for k, s in enumerate(SKILLS)}
    result["paper_explore_fraction"] = PAPER_EXPLORE_FRACTION
    result["_examples"] = examples
    return result


SKILL_COLOURS = {"Wipe": "#1f77b4", "Push": "#d62728", "Grasp": "#2ca02c",
                 "Rotate": "#9467bd", "Explore": "#bbbbbb"}


def write_figures(stats: dict, out: Path) -> list[Path]:
    """Write the PNG figures of `compute_statistics` output into `out`; return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(stats["tasks"])
    edges = np.asarray(stats["bin_edges_normalised"])
    centres = 0.5 * (edges[:-1] + edges[1:])
    width = edges[1] - edges[0]
    paths = []
    for group, axes, unit in (("force_histograms", AXES_FORCE, "force / 100 N"),
                              ("torque_histograms", AXES_TORQUE, "torque / 15 Nm")):
        fig, axs = plt.subplots(len(tasks), 3, figsize=(10, 1.9 * len(tasks) + 0.6),
                                squeeze=False, sharex=True)
        for r, task in enumerate(tasks):
            for c, ax_name in enumerate(axes):
                h = np.asarray(stats["tasks"][task][group][ax_name]["counts"], dtype=float)
                freq = h / max(1.0, h.sum())
                ax = axs[r, c]
                ax.bar(centres, freq, width=width, color="#1f77b4")
                ax.set_xlim(-1, 1)
                if r == 0:
                    ax.set_title(ax_name)
                if c == 0:
                    ax.set_ylabel(f"{task}\nfrequency", fontsize=8)
                if r == len(tasks) - 1:
                    ax.set_xlabel(unit)
        fig.suptitle(f"{group.replace('_', ' ')} per task (normalised)")
        fig.tight_layout()
        p = out / f"{group}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    labels = tasks + ["overall"]
    fractions = [[stats["tasks"][t]["skills"][s]["fraction"] for s in SKILLS] for t in tasks]
    fractions.append([stats["overall_skills"][s]["fraction"] for s in SKILLS])
    fig, ax = plt.subplots(figsize=(9, 0.5 * len(labels) + 1.5))
    left = np.zeros(len(labels))
    for k, s in enumerate(SKILLS):
        vals = np.array([f[k] for f in fractions])
        ax.barh(labels, vals, left=left, color=SKILL_COLOURS[s], label=s)
        left += vals
    ax.axvline(1 - PAPER_EXPLORE_FRACTION, color="k", ls="--", lw=0.8)
    ax.text(1 - PAPER_EXPLORE_FRACTION, len(labels) - 0.4, " paper: Explore 45.6 %", fontsize=7)
    ax.set_xlim(0, 1)
    ax.invert_yaxis()
    ax.set_xlabel("fraction of frames")
    ax.legend(ncol=5, fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout()
    p = out / "skill_distribution.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    ex = stats["_examples"]
    fig, axs = plt.subplots(len(ex), 1, figsize=(10, 1.8 * len(ex) + 0.6), squeeze=False)
    for r, (task, e) in enumerate(ex.items()):
        ax = axs[r, 0]
        t = np.arange(len(e["skills"])) / stats["fps"]
        for k, s in enumerate(SKILLS):
            m = e["skills"] == k
            ax.fill_between(t, 0, 1, where=m, color=SKILL_COLOURS[s], alpha=0.35,
                            transform=ax.get_xaxis_transform(), step="mid", lw=0)
        ax.plot(t, np.linalg.norm(e["force"][:, :3], axis=1), "k", lw=1, label="|f| (N)")
        ax.plot(t, e["force"][:, 2], "r", lw=0.8, label="f_z (N)")
        ax2 = ax.twinx()
        ax2.plot(t, e["z"], "b--", lw=0.8)
        ax2.set_ylabel("z (m)", color="b", fontsize=8)
        ax.set_ylabel(f"{task}\nep {e['episode_index']}", fontsize=8)
        if r == 0:
            ax.legend(fontsize=7, loc="upper right")
    axs[-1, 0].set_xlabel("time (s)")
    handles = [matplotlib.patches.Patch(color=SKILL_COLOURS[s], alpha=0.5, label=s) for s in SKILLS]
    fig.legend(handles=handles, ncol=5, loc="upper center", fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    p = out / "skill_segmentation.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fvla_drake.data.stats", description=__doc__.split("\n")[0])
    parser.add_argument("dataset", type=Path, help="finalized dataset directory")
    parser.add_argument("--out", type=Path, required=True, help="output directory (JSON + PNGs)")
    parser.add_argument("--bins", type=int, default=100, help="histogram bins over [-1, 1]")
    parser.add_argument("--window-s", type=float, default=SkillThresholds.window_s,
                        help="skill-segmentation window, s (the paper's unspecified 'period')")
    args = parser.parse_args(argv)
    th = SkillThresholds(window_s=args.window_s)
    from fvla_drake.data.lerobot_v3 import DatasetError

    if not args.dataset.is_dir():
        print(f"error: {args.dataset}: no such dataset directory", file=sys.stderr)
        return 2
    try:
        stats = compute_statistics(args.dataset, bins=args.bins, th=th)
    except DatasetError as exc:
        print(f"error: {args.dataset}: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    figures = write_figures(stats, args.out)
    stats.pop("_examples")
    stats["figures"] = [p.name for p in figures]
    stats["command"] = "python -m fvla_drake.data.stats " + " ".join(
        sys.argv[1:] if argv is None else argv)
    atomic_write_text(args.out / "dataset_stats.json", json.dumps(stats, indent=1) + "\n")
    summary = {s: round(v["fraction"], 4) for s, v in stats["overall_skills"].items()}
    print(json.dumps({"frames": stats["total_frames"], "episodes": stats["total_episodes"],
                      "overall_skills": summary, "out": str(args.out)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
