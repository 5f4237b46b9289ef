"""Check the real LeRobot 0.4.4's dataset editing tools (delete_episodes, split_dataset,
merge_datasets) on a dataset written by fvla_drake, from a SEPARATE environment with `lerobot`
installed (not collected by pytest; docs/dataset.md, "LeRobot's own tools", says how it was run):

    HF_HUB_OFFLINE=1 /work/lerobot-venv/bin/python tests/lerobot_tools_check.py DATASET_DIR WORKDIR

Prints each tool's result and, last, a JSON line {tool: "ok" | "FAILED ..."}."""
import json, shutil, sys, traceback
from pathlib import Path
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.datasets.dataset_tools import delete_episodes, split_dataset, merge_datasets

src, work = Path(sys.argv[1]), Path(sys.argv[2])
shutil.rmtree(work, ignore_errors=True); work.mkdir(parents=True)
root = work / "src"; shutil.copytree(src, root, ignore=shutil.ignore_patterns(".fvla", ".cache"))
ds = LeRobotDataset("local/src", root=root, download_videos=False)
n = ds.meta.total_episodes
print("opened", n, "episodes", ds.meta.total_frames, "frames; features", {k: v["shape"] for k, v in ds.meta.features.items()})
results = {}
def run(name, fn):
    try:
        out = fn()
        results[name] = "ok"
        print(name, "ok", out)
    except Exception as exc:
        results[name] = f"FAILED {type(exc).__name__}: {exc}"
        print(name, "FAILED"); traceback.print_exc()
def check(d):
    m = LeRobotDatasetMetadata(d.repo_id, root=d.root)
    hf = d.hf_dataset
    fh = np.asarray(hf[0]["observation.force_history"]) if "observation.force_history" in hf.column_names else None
    return {"episodes": m.total_episodes, "frames": m.total_frames, "force_history": None if fh is None else list(fh.shape),
            "stats_fh_mean": np.asarray(m.stats["observation.force_history"]["mean"]).shape}
run("delete_episodes", lambda: check(delete_episodes(ds, [0], output_dir=work / "deleted", repo_id="local/deleted")))
def split():
    parts = split_dataset(ds, {"train": list(range(n - 2)), "val": [n - 2, n - 1]}, output_dir=work / "split")
    return {k: check(v) for k, v in parts.items()}
run("split_dataset", split)
def merge():
    a = LeRobotDataset("local/a", root=work / "split" / "train") if (work / "split" / "train").exists() else ds
    b = LeRobotDataset("local/b", root=work / "split" / "val") if (work / "split" / "val").exists() else ds
    return check(merge_datasets([a, b], "local/merged", output_dir=work / "merged"))
run("merge_datasets", merge)
print(json.dumps(results))
