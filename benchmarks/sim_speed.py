"""Real-time factor of the station holding a press on the table for 10 simulated seconds.

    python benchmarks/sim_speed.py [--sim-time 10]

Two runs: without cameras, and with the three default cameras (96 x 96 at 10 Hz, VTK). Each
first moves the closed gripper onto the table and switches the tool axis to force control
(10 N), untimed, then times `--sim-time` seconds of holding the press. Prints one line per run
and, last, JSON: {"rtf_no_cameras": ..., "rtf_cameras": ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np


def measure(cameras: bool, sim_time: float) -> dict:
    from fvla_drake.config import StationConfig
    from fvla_drake.harness import StationHarness
    from fvla_drake.station import build_station

    station = build_station(StationConfig(cameras=None if cameras else [], initial_gripper_opening=0.0))
    h = StationHarness(station)
    down = h.home_pose.copy()
    down[2] = 0.03
    h.move_to(down, 0.5)
    h.command(target_wrench=[0, 0, -10.0, 0, 0, 0])
    h.advance(1.5)                                   # contact made and settled, untimed
    t0 = time.perf_counter()
    h.advance(sim_time)
    wall = time.perf_counter() - t0
    t, w = h.log("contact_wrench")
    held = t > t[-1] - sim_time
    return {"cameras": cameras, "sim_time_s": sim_time, "wall_time_s": round(wall, 3),
            "rtf": round(sim_time / wall, 3), "mean_force_N": round(float(-w[2, held].mean()), 3),
            "fault": int(h.output("controller_fault")[0])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sim-time", type=float, default=10.0)
    args = parser.parse_args()
    runs = [measure(False, args.sim_time), measure(True, args.sim_time)]
    for r in runs:
        print(f"cameras={r['cameras']!s:5}  rtf={r['rtf']:.2f}  wall={r['wall_time_s']:.2f} s  "
              f"mean force={r['mean_force_N']:.2f} N  fault={r['fault']}")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cpus")
    print(json.dumps({"rtf_no_cameras": runs[0]["rtf"], "rtf_cameras": runs[1]["rtf"]}))


if __name__ == "__main__":
    main()
