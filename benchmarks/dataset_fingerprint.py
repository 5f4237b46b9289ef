"""A generated dataset's fingerprint, and the comparison of a regeneration with it (issue 25 item 10).

    python benchmarks/dataset_fingerprint.py DATA --out FILE.json        # write DATA's fingerprint
    python benchmarks/dataset_fingerprint.py DATA --compare FILE.json    # compare DATA with one

The fingerprint of a dataset made by `python -m fvla_drake.data.generate` (finished, or an
interrupted generation: the episodes committed so far) holds, per episode, what the generator's
journal (`DATA/.fvla/episodes/episode_*.json`) records: the task, the seed the demonstration used,
its length, the SHA-256 of its numeric content (every frame's state, wrench, force history,
actions, labels, environment state: `data_content_sha256`) and of each camera's video file, with
the generation's settings (`.fvla/generate.json`), the benchmark version and the CPU's name. It is a
few kB a task, so it can be committed where the dataset (136 MB) cannot.

`--compare` regenerates nothing: make DATA with the fingerprint's own generation command on the
machine under test (the `command` field), then compare. It reports, per task, the episodes whose
numeric content is the same to the bit, whose seeds or lengths differ (another demonstration
altogether), and whose videos are the same bytes. Prints a summary, then JSON on its last line.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

from common import cpu_name

JOURNAL = Path(".fvla") / "episodes"
FORMAT = 1


def fingerprint(data: Path) -> dict:
    """The fingerprint of the dataset (or interrupted generation) in `data`."""
    records = sorted((data / JOURNAL).glob("episode_*.json"))
    if not records:
        raise SystemExit(f"{data}: no {JOURNAL}/episode_*.json: not a dataset made by fvla_drake.data.generate")
    config_path = data / ".fvla" / "generate.json"
    config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    info_path = data / "meta" / "info.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    episodes = {}
    for path in records:
        r = json.loads(path.read_text())
        episodes[str(r["episode_index"])] = {
            "task": r["task_name"], "seed": int(r["seed"]), "frames": int(r["length"]),
            "data_content_sha256": r["data_content_sha256"],
            "videos": {cam: v["sha256"] for cam, v in sorted(r.get("videos", {}).items())}}
    command = None
    if config:
        command = (f"python -m fvla_drake.data.generate --tasks {','.join(config['tasks'])} "
                   f"--episodes-per-task {config['episodes_per_task']} --seed {config['seed']} --workers 2 "
                   f"--out DIR")
        if config.get("action_noise_m"):
            command += f" --action-noise {config['action_noise_m']}"
            if config.get("corrective_share") is not None:
                command += f" --corrective-share {config['corrective_share']}"
    return {"format": FORMAT, "cpu": cpu_name(), "benchmark_version": info.get("fvla_benchmark_version"),
            "complete": (data / "meta" / "generation_log.jsonl").is_file(), "generation": config,
            "command": command, "episodes": episodes}


def compare(ref: dict, new: dict) -> dict:
    """Episode-by-episode comparison of two fingerprints (the episodes both hold)."""
    if ref.get("generation") != new.get("generation"):
        raise SystemExit("the two datasets were generated with different settings "
                         f"({ref.get('generation')} vs {new.get('generation')}): make DATA with {ref.get('command')}")
    per_task: dict[str, dict] = defaultdict(lambda: {"compared": 0, "content_identical": 0,
                                                      "other_demonstration": 0, "videos_identical": 0})
    differing = []
    shared = sorted(set(ref["episodes"]) & set(new["episodes"]), key=int)
    for k in shared:
        a, b = ref["episodes"][k], new["episodes"][k]
        row = per_task[a["task"]]
        row["compared"] += 1
        same = a["data_content_sha256"] == b["data_content_sha256"]
        row["content_identical"] += same
        row["videos_identical"] += a["videos"] == b["videos"]
        other = (a["seed"], a["frames"]) != (b["seed"], b["frames"])
        row["other_demonstration"] += other
        if not same:
            differing.append({"episode": int(k), "task": a["task"], "seed": [a["seed"], b["seed"]],
                              "frames": [a["frames"], b["frames"]]})
    return {"reference_cpu": ref.get("cpu"), "cpu": new.get("cpu"), "compared": len(shared),
            "content_identical": sum(r["content_identical"] for r in per_task.values()),
            "videos_identical": sum(r["videos_identical"] for r in per_task.values()),
            "per_task": dict(per_task), "differing": differing}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="a dataset made by fvla_drake.data.generate (or an interrupted one)")
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--out", type=Path, help="write DATA's fingerprint here")
    mode.add_argument("--compare", type=Path, metavar="FILE", help="compare DATA with this fingerprint")
    args = ap.parse_args(argv)
    fp = fingerprint(args.data)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(fp, indent=1) + "\n")
        result = {"cpu": fp["cpu"], "episodes": len(fp["episodes"]), "complete": fp["complete"], "out": str(args.out)}
        print(f"{len(fp['episodes'])} episodes fingerprinted ({'complete' if fp['complete'] else 'partial'}) -> {args.out}")
    else:
        if not args.compare.is_file():
            ap.error(f"--compare {args.compare}: no such file (write one with --out)")
        result = compare(json.loads(args.compare.read_text()), fp)
        print(f"{result['compared']} episodes compared ({result['reference_cpu']} -> {result['cpu']}): "
              f"numeric content identical in {result['content_identical']}, videos in {result['videos_identical']}")
        for task, row in result["per_task"].items():
            print(f"  {task}: {row['content_identical']} / {row['compared']} identical, "
                  f"{row['other_demonstration']} another demonstration (seed or length)")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
