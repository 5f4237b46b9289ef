"""The parts the five tasks share: the monitor's named memory and hold timer, the demonstrator's
state machine, the failure constants, and every monitor's port block."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from fvla_drake.tasks import get_task, TASK_NAMES
from fvla_drake.tasks.base import COMMON_FAILURES, TOOL_DOWN
from fvla_drake.tasks.expert import Gripper, Phase, ScriptedExpert, Step, position_press_depth, tool_down_pose
from fvla_drake.tasks.monitor import HoldTimer, TaskMonitor


class _Flag(TaskMonitor):
    """A monitor on one input: success once the flag has been up for 0.2 s without a break."""

    memory_fields = {"up_since": -1.0, "longest": 0.0, "ticks": 0.0}

    def __init__(self):
        super().__init__(rate_hz=50.0)
        self._flag = self.DeclareVectorInputPort("flag", 1)
        self._timer = HoldTimer("up_since", "longest")

    def track(self, context, mem, t):
        self._timer.update(mem, t, self._flag.Eval(context)[0] > 0.5)
        mem.ticks += 1.0

    def check(self, context, mem):
        return self._timer.held(mem, context.get_time(), 0.2), None


def _run_flag(phases):
    """Runs _Flag through phases of (duration s, flag value); returns it and its context."""
    monitor = _Flag()
    ctx = monitor.CreateDefaultContext()
    monitor.GetInputPort("controller_fault").FixValue(ctx, [0.0])
    sim = Simulator(monitor, ctx)
    t = 0.0
    for duration, value in phases:
        monitor.GetInputPort("flag").FixValue(sim.get_mutable_context(), [value])
        t += duration
        sim.AdvanceTo(t)
    return monitor, sim.get_context()


def test_the_memory_is_named_and_starts_at_its_initial_values():
    monitor = _Flag()
    mem = monitor.memory(monitor.CreateDefaultContext())
    assert (mem.up_since, mem.longest, mem.ticks) == (-1.0, 0.0, 0.0)
    assert monitor.Memory.get_fields() == ("up_since", "longest", "ticks")


def test_the_hold_timer_resets_on_a_break_and_keeps_the_longest_hold():
    monitor, ctx = _run_flag([(0.15, 1.0), (0.1, 0.0), (0.1, 1.0)])
    mem = monitor.memory(ctx)
    assert not monitor.decided(ctx)                       # two holds of 0.14 s and 0.08 s: neither 0.2 s
    assert mem.longest == pytest.approx(0.14)
    assert mem.up_since == pytest.approx(0.26)
    assert mem.ticks == 18                                # 50 Hz from t = 0 to 0.34
    monitor, ctx = _run_flag([(0.15, 1.0), (0.2, 1.0)])
    assert monitor.outcome(ctx).success


def test_a_controller_fault_fails_before_the_memory_is_judged():
    monitor = _Flag()
    ctx = monitor.CreateDefaultContext()
    monitor.GetInputPort("controller_fault").FixValue(ctx, [1.0])
    monitor.GetInputPort("flag").FixValue(ctx, [1.0])
    sim = Simulator(monitor, ctx)
    sim.AdvanceTo(0.5)
    out = monitor.outcome(sim.get_context())
    assert not out.success and out.failure == "overload"


def test_every_task_uses_the_common_failures_and_every_monitor_has_a_port_block():
    for name in TASK_NAMES:
        task = get_task(name)
        assert task.failure_classes[:3] == COMMON_FAILURES
        assert len(set(task.failure_classes)) == len(task.failure_classes)
    from fvla_drake.tasks.assemble_gears import AssembleGearsMonitor
    from fvla_drake.tasks.clean_board import WipeMonitor
    from fvla_drake.tasks.press_bottle import PressBottleMonitor
    from fvla_drake.tasks.retrieve_plate import RetrievePlateMonitor
    for cls in (TaskMonitor, AssembleGearsMonitor, WipeMonitor, PressBottleMonitor, RetrievePlateMonitor):
        doc = cls.__doc__
        assert "@system" in doc and "input_ports:" in doc and "controller_fault" in doc and "@endsystem" in doc, cls


def _drive(expert, duration):
    ctx = expert.CreateDefaultContext()
    expert.GetInputPort("ee_pose").FixValue(ctx, np.concatenate([[0.5, 0.0, 0.3], TOOL_DOWN]))
    expert.GetInputPort("contact_wrench").FixValue(ctx, np.zeros(6))
    expert.GetInputPort("gripper_opening").FixValue(ctx, [0.0])
    expert.GetInputPort("body_poses").FixValue(ctx, [])
    sim = Simulator(expert, ctx)
    sim.AdvanceTo(duration)
    return sim.get_context()


def test_a_state_machine_plan_runs_each_decision_once_and_follows_the_phase_it_picks():
    from fvla_drake.tasks.base import Subtask

    subtasks = (Subtask("a", "a"), Subtask("b", "b"))

    def after_first(obs, mem):
        mem.found.append(round(obs.t, 3))
        if len(mem.found) == 1:
            return Phase("again", [Step(0, lambda o, m: Gripper(0.02, wait_s=0.15))], after_first)
        return Phase("last", [Step(1, lambda o, m: Gripper(0.03, wait_s=0.15))])

    first = Phase("first", [Step(0, lambda o, m: Gripper(0.01, wait_s=0.15))], after_first)
    pose0 = np.concatenate([[0.5, 0.0, 0.3], TOOL_DOWN])
    expert = ScriptedExpert(first, subtasks, {}, pose0, 0.0, found=[])
    ctx = _drive(expert, 1.5)
    mem = expert.memory(ctx)
    # Each Gripper step finishes in the second action step after it starts (action steps at 1 ms + k 0.1 s); a
    # decision runs in the action step its phase's last step finished in, and a next step of the
    # same subtask starts in that action step too.
    assert mem.found == [0.201, 0.401]
    assert mem.phase.name == "last" and mem.done
    assert expert.GetOutputPort("done").Eval(ctx)[0] == 1.0
    assert expert.GetOutputPort("action").Eval(ctx)[13] == 0.03
    # a fixed list of steps is one final phase
    listed = ScriptedExpert([Step(0, lambda o, m: Gripper(0.01, wait_s=0.15))], subtasks, {}, pose0, 0.0)
    assert listed.memory(_drive(listed, 0.5)).done


def test_shared_geometry():
    np.testing.assert_array_equal(tool_down_pose([0.1, 0.2, 0.3], 0.0), np.concatenate([[0.1, 0.2, 0.3], TOOL_DOWN]))
    assert position_press_depth(12.0, 1200.0) == pytest.approx(0.01)
    assert position_press_depth(20.0, 1200.0, 1000.0) == pytest.approx(20.0 / 1200.0 + 0.02)


def test_press_bottle_draws_from_its_own_config():
    from dataclasses import replace

    from fvla_drake.tasks.press_bottle import CFG, PressBottle

    c = replace(CFG, approach_clearance_range=(0.2, 0.21), descend_speed_range=(0.5, 0.51),
                start_x_range=(0.3, 0.31), start_y_range=(0.2, 0.21), target_force_N=40.0)
    p = PressBottle(c).sample(3).params
    assert 0.2 <= p["approach_clearance"] <= 0.21 and 0.5 <= p["descend_speed"] <= 0.51
    assert 0.3 <= p["start_xy"][0] <= 0.31 and 0.2 <= p["start_xy"][1] <= 0.21
    assert abs(p["press_force"] - 40.0) <= c.target_jitter_N
    assert PressBottle(c).initial_tcp_pose(PressBottle(c).sample(3))[2] == c.start_z
