"""HybridForcePositionController in the station (no cameras): tracking, force, switching, faults."""

import numpy as np
import pinocchio as pin
import pytest

from fvla_drake.config import ControllerConfig, StationConfig
from fvla_drake.harness import StationHarness
from fvla_drake.robot_model import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from fvla_drake.station import build_station
from fvla_drake.systems.hybrid_controller import (FAULT_INVALID_COMMAND, FAULT_NONE, FAULT_OVERLOAD,
                                                  HybridForcePositionController)

PAD_BOTTOM_BELOW_TCP = 0.01   # the finger pads reach 1 cm below the TCP


def _harness(**station_kw) -> StationHarness:
    return StationHarness(build_station(StationConfig(cameras=[], initial_gripper_opening=0.0, **station_kw)))


def _press_down(force):
    """The target contact reading for pressing down with `force` N (S's z points down)."""
    return np.array([0, 0, -force, 0, 0, 0])


def test_free_space_pose_tracking_settles_within_2mm_and_1deg():
    h = _harness()
    target = h.home_pose.copy()
    target[:3] += [0.06, -0.05, 0.12]
    R = quat_wxyz_to_matrix(target[3:]) @ pin.rpy.rpyToMatrix(0.1, -0.08, 0.12)
    target[3:] = matrix_to_quat_wxyz(R)
    h.command(target_pose=target, gripper_command=[0.0])
    h.advance(3.0)
    pose = h.output("ee_pose")
    assert np.linalg.norm(pose[:3] - target[:3]) < 2e-3
    angle = np.degrees(np.linalg.norm(pin.log3(quat_wxyz_to_matrix(pose[3:]).T @ R)))
    assert angle < 1.0
    assert h.output("controller_fault")[0] == FAULT_NONE


def test_pressing_on_the_table_regulates_10N_within_half_a_newton():
    h = _harness()
    above = h.home_pose.copy()
    above[2] = 0.04
    h.command(target_pose=above, gripper_command=[0.0])
    h.advance(1.0)
    h.command(target_wrench=_press_down(10.0))          # switch z to force control in free space
    h.advance(4.0)
    t, w = h.log("contact_wrench")
    fz = -w[2]
    contact = t[np.argmax((t > 1.0) & (fz > 1.0))]
    settled = t > contact + 0.5
    assert settled.sum() > 100
    assert np.all(np.abs(fz[settled] - 10.0) < 0.5), (fz[settled].min(), fz[settled].max())
    assert fz[t > 1.0].max() < 20.0                      # first contact stays below twice the target
    # The tool is on the table, not sinking into it.
    assert h.output("ee_pose")[2] == pytest.approx(PAD_BOTTOM_BELOW_TCP, abs=2e-3)
    assert h.output("controller_fault")[0] == FAULT_NONE


def test_switching_an_axis_from_position_to_force_has_no_transient_above_twice_the_target():
    h = StationHarness(build_station(StationConfig(cameras=[], initial_gripper_opening=0.0)), with_selection=True)
    touch = h.home_pose.copy()
    touch[2] = PAD_BOTTOM_BELOW_TCP - 0.002             # position control, 2 mm into the table
    h.command(gripper_command=[0.0])
    h.move_to(touch, 1.0)
    h.advance(1.0)
    t, w = h.log("contact_wrench")
    before = -w[2, -1]
    assert 0.5 < before < 6.0                            # light contact under position control
    h.command(target_wrench=_press_down(15.0), selection=[0, 0, 1, 0, 0, 0])
    h.advance(2.0)
    t, w = h.log("contact_wrench")
    after = -w[2, t > 2.0]
    assert after.max() < 2 * 15.0
    assert abs(after[-1] - 15.0) < 0.5
    np.testing.assert_array_equal(h.output("active_selection"), [0, 0, 1, 0, 0, 0])


def test_explicit_selection_overrides_the_threshold_rule():
    h = StationHarness(build_station(StationConfig(cameras=[], initial_gripper_opening=0.0)), with_selection=True)
    above = h.home_pose.copy()
    above[2] = 0.05
    # A 10 N target but z kept under position control: no pressing happens.
    h.command(target_pose=above, target_wrench=_press_down(10.0), selection=np.zeros(6), gripper_command=[0.0])
    h.advance(1.5)
    assert h.output("ee_pose")[2] == pytest.approx(0.05, abs=2e-3)
    assert np.all(h.output("active_selection") == 0)


def test_overload_latches_the_fault_and_holds_softly():
    h = _harness()
    above = h.home_pose.copy()
    above[2] = 0.03
    h.command(gripper_command=[0.0])
    h.move_to(above, 0.5)
    assert h.output("controller_fault")[0] == FAULT_NONE
    h.command(target_wrench=_press_down(80.0))          # beyond the 60 N overload limit
    h.advance(3.0)
    assert h.output("controller_fault")[0] == FAULT_OVERLOAD
    h.command(target_wrench=np.zeros(6))                 # a sane command does not clear the latch
    h.advance(0.5)
    assert h.output("controller_fault")[0] == FAULT_OVERLOAD
    t, w = h.log("contact_wrench")
    assert np.linalg.norm(w[:3], axis=0).max() > 60.0     # it did press beyond the limit (76 N measured)
    assert np.linalg.norm(w[:3, -1]) < 1.0               # holding, no longer pressing (0.33 N measured)
    assert np.all(np.isfinite(h.output("joint_torques")))


@pytest.mark.parametrize("bad", ["nan_pose", "zero_quaternion", "inf_wrench"])
def test_a_non_finite_or_malformed_command_latches_a_fault(bad):
    h = _harness()
    h.advance(0.2)
    pose = h.home_pose.copy()
    wrench = np.zeros(6)
    if bad == "nan_pose":
        pose[0] = np.nan
    elif bad == "zero_quaternion":
        pose[3:] = 0.0
    else:
        wrench[2] = np.inf
    h.command(target_pose=pose, target_wrench=wrench)
    h.advance(0.3)
    assert h.output("controller_fault")[0] == FAULT_INVALID_COMMAND
    assert np.all(np.isfinite(h.output("joint_torques")))
    assert np.linalg.norm(h.output("ee_pose")[:3] - h.home_pose[:3]) < 0.01


def test_torques_saturate_at_the_effort_limits():
    """Pressed into the table with a target 0.5 m below it (the error clamp and the overload latch
    opened up), the controller asks for more torque than joints 2 and 4 have: the commanded
    torques reach the limits, stay there, and never exceed them."""
    config = ControllerConfig(max_position_error_m=0.5, overload_force_N=1e4, overload_torque_Nm=1e4)
    station = build_station(StationConfig(cameras=[], initial_gripper_opening=0.0, controller=config))
    h = StationHarness(station)
    above = h.home_pose.copy()
    above[2] = 0.03
    h.command(gripper_command=[0.0])
    h.move_to(above, 0.5)
    deep = above.copy()
    deep[2] = -0.5
    h.command(target_pose=deep)
    h.advance(1.0)
    t, tau = h.log("joint_torques")
    limit = station.model.effort_limit[:, None]
    assert np.all(np.abs(tau) <= limit + 1e-9)                       # never beyond a limit
    held = t > t[-1] - 0.5
    at_limit = np.abs(tau[:, held]) >= limit - 1e-9
    assert held.sum() > 100
    assert at_limit[1].all() and at_limit[3].all(), at_limit.sum(1)   # joints 2 and 4: reached and held
    assert h.output("controller_fault")[0] == FAULT_NONE


@pytest.mark.parametrize("field,value", [
    ("kp_pose", (-1.0, 1, 1, 1, 1, 1)),
    ("kd_force", (1.0, 1.0)),
    ("ki_force", (1, 1, float("nan"), 1, 1, 1)),
    ("overload_force_N", -5.0),
    ("rate_hz", 0.0),
])
def test_bad_gains_are_rejected_when_the_diagram_is_built(field, value):
    with pytest.raises(ValueError, match=field):
        build_station(StationConfig(cameras=[], controller=ControllerConfig(**{field: value})))


def test_threshold_rule_selects_axes():
    from fvla_drake.robot_model import RizonModel
    c = HybridForcePositionController(RizonModel(), ControllerConfig())
    np.testing.assert_array_equal(c.selection_from_wrench([0.5, -3.0, 10.0, 0.1, 0.5, -0.31]), [0, 1, 1, 0, 1, 1])


def test_the_controllers_step_is_the_computeAllTerms_step_bit_for_bit():
    """The step's Pinocchio calls (rnea on its own Data, joint Jacobians, Minverse) and the compiled
    mirroring of Minv give exactly the torques and memory of the reference computation
    (computeAllTerms on a separate Data, Minv mirrored with numpy, then `hybrid_step`)."""
    from fvla_drake.robot_model import RizonModel
    from fvla_drake.systems import hybrid_kernel as kernel
    ref_model = RizonModel()
    controller = HybridForcePositionController(RizonModel())
    iu = np.triu_indices(7, 1)
    rng = np.random.default_rng(3)
    for _ in range(50):
        x = np.concatenate([rng.uniform(-2, 2, 7), rng.uniform(-1, 1, 7)])
        reading = rng.normal(0, 5, 6)
        quat = rng.normal(size=4)
        target = np.concatenate([rng.uniform(0.3, 0.7, 3), quat / np.linalg.norm(quat)])
        wrench_cmd = rng.normal(0, 5, 6) * (rng.random(6) < 0.5)
        selection = (rng.random(6) < 0.3).astype(float)
        use_threshold = bool(rng.random() < 0.5)
        mem = rng.normal(size=kernel.MEM_SIZE)
        mem[kernel.MEM_FAULT] = 0.0
        mem[kernel.MEM_SEL:kernel.MEM_SEL + 6] = rng.random(6) < 0.5

        model, data = ref_model.model, ref_model.data
        pin.computeAllTerms(model, data, x[:7], x[7:])
        pin.updateFramePlacements(model, data)
        Minv = pin.computeMinverse(model, data, x[:7])
        Minv[(iu[1], iu[0])] = Minv[iu]
        J = pin.getFrameJacobian(model, data, ref_model.ee_id, pin.LOCAL_WORLD_ALIGNED)
        X_WE = data.oMf[ref_model.ee_id]
        mem_ref = mem.copy()
        tau_ref = kernel.hybrid_step(x[:7], x[7:], J, Minv, data.nle, X_WE.rotation, X_WE.translation,
                                     data.oMf[ref_model.sensor_id].rotation, reading, target, wrench_cmd,
                                     selection, use_threshold, mem_ref, controller._gains)
        mem_new, tau_new = mem.copy(), np.zeros(7)
        controller._step(x, reading, target, wrench_cmd, selection, use_threshold, mem_new, tau_new)
        assert np.array_equal(tau_new, tau_ref)
        assert np.array_equal(mem_new, mem_ref)
