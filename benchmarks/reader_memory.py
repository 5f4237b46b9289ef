"""The training reader on a real dataset: open time, random samples/s with augmentation, memory.

    python benchmarks/reader_memory.py DATASET [--samples 500] [--seed 0]

The first open decodes every video into the memmap cache (DATASET/.cache); later opens reuse it.
Memory: VmHWM (peak RSS, file-backed cache pages included), RssAnon (the process's own memory,
what the 8 GB budget is about) and RssFile (cache pages mapped in). JSON on the last line.
"""

from __future__ import annotations

import argparse
import json
import time

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset")
    p.add_argument("--samples", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    from fvla_drake.data.augment import ImageAugmentation
    from fvla_drake.data.reader import LeRobotV3Dataset

    t0 = time.perf_counter()
    ds = LeRobotV3Dataset(args.dataset, frame_cache="memmap", transform=ImageAugmentation(), seed=args.seed)
    t1 = time.perf_counter()
    for i in np.random.default_rng(args.seed).integers(0, len(ds), args.samples):
        ds[int(i)]
    t2 = time.perf_counter()
    status = dict(line.split(":", 1) for line in open("/proc/self/status").read().splitlines()
                  if line.startswith(("VmHWM", "RssAnon", "RssFile")))
    gb = {k: round(int(v.split()[0]) / 1e6, 2) for k, v in status.items()}
    out = {"samples": len(ds), "open_s": round(t1 - t0, 1),
           "samples_per_s": round(args.samples / (t2 - t1), 1),
           "peak_rss_GB": gb.get("VmHWM"), "anon_rss_GB": gb.get("RssAnon"), "file_rss_GB": gb.get("RssFile")}
    print(f"{len(ds)} samples; open {out['open_s']} s; {out['samples_per_s']} samples/s; "
          f"peak RSS {out['peak_rss_GB']} GB (own {out['anon_rss_GB']} GB, cache pages {out['file_rss_GB']} GB)")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
