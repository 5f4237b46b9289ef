"""Station demo: the Rizon presses its closed gripper on the table with a regulated force.

    python -m fvla_drake.scenarios.station_demo [--force 10] [--html out/station_demo.html]

Phases: move above the table (position control), switch the tool axis to force control with the
target force (the controller's approach is damped, contact is gentle), hold, lift off. Prints
progress, writes a Meshcat HTML replay and ends with one JSON line of measured figures.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


class _Phase:
    def __init__(self, name: str, start: float, z: float, force: float):
        self.name, self.start, self.z, self.force = name, start, z, force


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fvla_drake.scenarios.station_demo", description=__doc__.split("\n")[0])
    parser.add_argument("--force", type=float, default=10.0, help="pressing force, N (default 10)")
    parser.add_argument("--hold", type=float, default=3.0, help="seconds of force regulation (default 3)")
    parser.add_argument("--html", type=Path, default=Path("out/station_demo.html"), help="replay file")
    parser.add_argument("--no-html", action="store_true", help="do not record a replay")
    parser.add_argument("--cameras", action="store_true", help="render the three cameras too")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.force) and 0 < args.force < 60):
        parser.error(f"--force must be in (0, 60) N (60 N is the overload limit), got {args.force}")
    if not (math.isfinite(args.hold) and args.hold > 0):
        parser.error(f"--hold must be positive, got {args.hold}")

    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

    from fvla_drake.config import StationConfig
    from fvla_drake.replay import Recorder
    from fvla_drake.station import build_station

    config = StationConfig(meshcat=not args.no_html) if args.cameras else StationConfig(cameras=[], meshcat=not args.no_html)
    station = build_station(config)
    builder = DiagramBuilder()
    st = builder.AddSystem(station.diagram)
    home = station.model.ee_pose(np.asarray(config.initial_q))
    pose_src = builder.AddSystem(ConstantVectorSource(home))
    wrench_src = builder.AddSystem(ConstantVectorSource(np.zeros(6)))
    grip_src = builder.AddSystem(ConstantVectorSource([0.0]))
    builder.Connect(pose_src.get_output_port(), st.GetInputPort("target_pose"))
    builder.Connect(wrench_src.get_output_port(), st.GetInputPort("target_wrench"))
    builder.Connect(grip_src.get_output_port(), st.GetInputPort("gripper_command"))
    log = LogVectorOutput(st.GetOutputPort("contact_wrench"), builder, 1.0 / config.ft_sensor.rate_hz)
    diagram = builder.Build()

    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    recorder = None if args.no_html else Recorder(station.meshcat, station.visualizer)
    if recorder:
        recorder.start()
    # The tool points down (S's z = -W's z): pressing down reads a negative fz in S.
    phases = [_Phase("approach", 0.0, 0.04, 0.0), _Phase("press", 1.0, 0.04, args.force),
              _Phase("lift", 1.0 + 1.5 + args.hold, 0.12, 0.0)]
    end = phases[-1].start + 1.5
    wall0 = time.perf_counter()
    for i, ph in enumerate(phases):
        target = home.copy()
        target[2] = ph.z
        pose_src.get_mutable_source_value(pose_src.GetMyContextFromRoot(ctx)).set_value(target)
        wrench_src.get_mutable_source_value(wrench_src.GetMyContextFromRoot(ctx)).set_value(
            np.array([0, 0, -ph.force, 0, 0, 0]))
        stop = phases[i + 1].start if i + 1 < len(phases) else end
        print(f"[station_demo] t={sim.get_context().get_time():4.1f} s  {ph.name}", file=sys.stderr, flush=True)
        sim.AdvanceTo(stop)
    wall = time.perf_counter() - wall0

    data = log.FindLog(ctx)
    t, fz = data.sample_times(), -data.data()[2]
    press_start, lift = phases[1].start, phases[2].start
    steady = (t > lift - args.hold + 0.5) & (t < lift)
    fault = int(st.GetOutputPort("controller_fault").Eval(st.GetMyContextFromRoot(ctx))[0])
    summary = {
        "scenario": "station_demo",
        "target_force_N": args.force,
        "mean_force_N": round(float(fz[steady].mean()), 4),
        "force_std_N": round(float(fz[steady].std()), 4),
        "peak_force_N": round(float(fz[(t > press_start)].max()), 3),
        "fault": fault,
        "sim_time_s": end,
        "wall_time_s": round(wall, 3),
        "real_time_factor": round(end / wall, 3),
        "html": None,
    }
    if recorder:
        summary["html"] = str(recorder.write_html(args.html))
        print(f"[station_demo] replay written to {summary['html']}", file=sys.stderr)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
