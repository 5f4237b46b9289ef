"""Drive a station by hand: command sources on its inputs, loggers on its outputs, a Simulator.

Used by the station demo, the benchmarks and the tests: a few lines set a target and advance.
Scenarios with a policy or a demonstrator wire a LeafSystem to the same ports instead.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from fvla_drake.station import Station

LOGGED = ("contact_wrench", "ee_pose", "controller_fault", "joint_torques", "gripper_opening", "active_selection")


class StationHarness:
    """A station under constant, hand-set commands (changed between `advance` calls)."""

    def __init__(self, station: Station, with_selection: bool = False, log_period: float | None = None):
        self.station = station
        builder = DiagramBuilder()
        self.st = builder.AddSystem(station.diagram)
        home = station.model.ee_pose(np.asarray(station.config.initial_q))
        self._sources = {
            "target_pose": builder.AddSystem(ConstantVectorSource(home)),
            "target_wrench": builder.AddSystem(ConstantVectorSource(np.zeros(6))),
            "gripper_command": builder.AddSystem(ConstantVectorSource([station.config.initial_gripper_opening])),
        }
        if with_selection:
            self._sources["selection"] = builder.AddSystem(ConstantVectorSource(np.zeros(6)))
        for name, src in self._sources.items():
            builder.Connect(src.get_output_port(), self.st.GetInputPort(name))
        period = log_period or 1.0 / station.config.ft_sensor.rate_hz
        self._logs = {name: LogVectorOutput(self.st.GetOutputPort(name), builder, period) for name in LOGGED}
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.home_pose = home

    def command(self, **values) -> None:
        """Set any of target_pose (7), target_wrench (6), selection (6), gripper_command (1)."""
        for name, value in values.items():
            if name not in self._sources:
                raise ValueError(f"unknown command '{name}'; have {sorted(self._sources)}")
            src = self._sources[name]
            value = np.asarray(value, dtype=float).reshape(-1)
            size = src.get_output_port().size()
            if value.size != size:
                raise ValueError(f"{name} must have {size} values, got {value.size}")
            src.get_mutable_source_value(src.GetMyContextFromRoot(self.context)).set_value(value)

    def move_to(self, pose, duration: float, rate_hz: float = 100.0) -> None:
        """Moves the pose target from the current EE pose to `pose` along a straight line (and a
        slerp) with a smooth time law, updating the command at `rate_hz`, then returns."""
        from fvla_drake.robot_model import matrix_to_quat_wxyz, quat_wxyz_to_matrix
        import pinocchio as pin

        start = np.asarray(self.output("ee_pose"), dtype=float)
        goal = np.asarray(pose, dtype=float)
        R0, R1 = quat_wxyz_to_matrix(start[3:]), quat_wxyz_to_matrix(goal[3:])
        w = pin.log3(R0.T @ R1)
        n = max(1, int(round(duration * rate_hz)))
        for k in range(1, n + 1):
            s = k / n
            s = s * s * (3 - 2 * s)                      # smoothstep: zero velocity at both ends
            p = start[:3] + s * (goal[:3] - start[:3])
            q = matrix_to_quat_wxyz(R0 @ pin.exp3(s * w))
            self.command(target_pose=np.concatenate([p, q]))
            self.advance(1.0 / rate_hz)

    def advance(self, duration: float) -> None:
        self.simulator.AdvanceTo(self.context.get_time() + duration)

    @property
    def time(self) -> float:
        return self.context.get_time()

    def output(self, name: str):
        return self.st.GetOutputPort(name).Eval(self.st.GetMyContextFromRoot(self.context))

    def log(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(times, data [n, samples]) of a logged output."""
        data = self._logs[name].FindLog(self.context)
        return data.sample_times(), data.data()
