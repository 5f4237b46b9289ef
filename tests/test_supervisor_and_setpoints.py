"""ForcePromptSupervisor and SetpointInterpolator, each alone in a tiny diagram."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from fvla_drake.robot_model import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from fvla_drake.systems.force_prompt_supervisor import ForcePromptSupervisor
from fvla_drake.systems.setpoint_interpolator import SetpointInterpolator
import pinocchio as pin

PROMPTS = ["move above the cap", "touch the cap", "press with about 20 N"]


def _supervisor(threshold=0.9):
    b = DiagramBuilder()
    sup = b.AddSystem(ForcePromptSupervisor(PROMPTS, threshold=threshold))
    src = b.AddSystem(ConstantVectorSource([0.0]))
    b.Connect(src.get_output_port(), sup.get_input_port())
    sim = Simulator(b.Build())
    return sim, sup, src


def _set(sim, src, value):
    src.get_mutable_source_value(src.GetMyContextFromRoot(sim.get_mutable_context())).set_value([value])


def _read(sim, sup):
    ctx = sup.GetMyContextFromRoot(sim.get_context())
    return int(sup.GetOutputPort("subtask_index").Eval(ctx)[0]), sup.GetOutputPort("force_prompt").Eval(ctx)


def test_supervisor_starts_at_the_first_subtask_and_advances_on_the_indicator():
    sim, sup, src = _supervisor()
    sim.AdvanceTo(0.35)
    assert _read(sim, sup) == (0, PROMPTS[0])
    _set(sim, src, 0.95)
    sim.AdvanceTo(0.45)
    assert _read(sim, sup) == (1, PROMPTS[1])


def test_a_held_high_indicator_advances_only_once_until_it_falls():
    sim, sup, src = _supervisor()
    _set(sim, src, 1.0)
    sim.AdvanceTo(1.0)                     # ten updates with s_t held at 1
    assert _read(sim, sup)[0] == 1
    _set(sim, src, 0.2)
    sim.AdvanceTo(1.15)
    _set(sim, src, 0.99)
    sim.AdvanceTo(1.25)
    assert _read(sim, sup)[0] == 2


def test_below_threshold_values_and_nan_do_not_advance():
    sim, sup, src = _supervisor(threshold=0.9)
    for v in (0.5, 0.89, float("nan")):
        _set(sim, src, v)
        sim.AdvanceTo(sim.get_context().get_time() + 0.2)
    assert _read(sim, sup)[0] == 0


def test_after_the_last_subtask_the_last_prompt_is_held():
    """Issue 25 item 7: after the last transition the policy is given the last subtask's prompt
    (a prompt the dataset holds), never "" (a prompt training never saw); the index says done."""
    sim, sup, src = _supervisor()
    seen = []
    for _ in range(4):
        _set(sim, src, 1.0)
        sim.AdvanceTo(sim.get_context().get_time() + 0.1)
        seen.append(_read(sim, sup)[1])
        _set(sim, src, 0.0)
        sim.AdvanceTo(sim.get_context().get_time() + 0.1)
        seen.append(_read(sim, sup)[1])
    assert _read(sim, sup) == (3, PROMPTS[-1])
    assert set(seen) <= set(PROMPTS)


@pytest.mark.parametrize("prompts,threshold,message", [
    ([], 0.9, "needs at least one subtask"),
    (["a"], 0.0, r"threshold must be in \(0, 1\], got 0.0"),
    (["a"], 1.5, r"threshold must be in \(0, 1\], got 1.5"),
])
def test_supervisor_rejects_bad_configuration(prompts, threshold, message):
    with pytest.raises(ValueError, match=message):
        ForcePromptSupervisor(prompts, threshold=threshold)


def test_interpolator_moves_smoothly_between_action_steps():
    start = np.array([0.5, 0.0, 0.3, 0.0, 0.0, 1.0, 0.0])
    R1 = quat_wxyz_to_matrix(start[3:]) @ pin.rpy.rpyToMatrix(0, 0, 0.2)
    goal = np.concatenate([[0.52, 0.01, 0.28], matrix_to_quat_wxyz(R1)])
    action = np.concatenate([goal, [0, 0, -5.0, 0, 0, 0], [0.04]])
    b = DiagramBuilder()
    interp = b.AddSystem(SetpointInterpolator(start, initial_gripper=0.06))
    src = b.AddSystem(ConstantVectorSource(action))
    b.Connect(src.get_output_port(), interp.get_input_port())
    log = LogVectorOutput(interp.GetOutputPort("target_pose"), b, 1e-3)
    wlog = LogVectorOutput(interp.GetOutputPort("target_wrench"), b, 1e-3)
    sim = Simulator(b.Build())
    sim.AdvanceTo(0.35)
    data = log.FindLog(sim.get_context()).data()
    steps = np.linalg.norm(np.diff(data[:3], axis=1), axis=0)
    # 2 cm (xy+z ~ 3 cm) over one 0.1 s action period: <= 0.35 mm per 1 kHz step, no jump.
    assert steps.max() < 4e-4
    np.testing.assert_allclose(data[:3, -1], goal[:3], atol=1e-9)
    assert abs(abs(data[3:, -1] @ goal[3:]) - 1.0) < 1e-9
    np.testing.assert_allclose(np.linalg.norm(data[3:], axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(wlog.FindLog(sim.get_context()).data()[:, -1], action[7:13])
    assert interp.GetOutputPort("gripper_command").Eval(interp.GetMyContextFromRoot(sim.get_context()))[0] == 0.04


def test_interpolator_rejects_a_bad_initial_pose():
    with pytest.raises(ValueError, match="7 values"):
        SetpointInterpolator(np.zeros(6))
