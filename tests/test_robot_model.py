"""The Rizon 4s model: generated file, valid dynamics, Drake and Pinocchio agree."""

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex, JacobianWrtVariable

from fvla_drake.assets import make_rizon4s_urdf as gen
from fvla_drake.config import GRIPPER_MAX_OPENING_M
from fvla_drake.robot_model import ARM_JOINTS, RizonModel


def _drake_plant():
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(gen.URDF_PATH))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link"))
    plant.Finalize()
    return plant


def test_committed_urdf_is_what_the_generator_writes():
    assert gen.URDF_PATH.read_text() == gen.build_urdf()


def test_link_masses_and_limits_match_the_vendor_table():
    plant = _drake_plant()
    for link, (mass, _, _) in gen.ARM_DYNAMICS.items():
        assert plant.GetBodyByName(link).default_mass() == pytest.approx(mass)
    for name, *_, lo, hi, effort, vel in gen.ARM_JOINTS:
        joint = plant.GetJointByName(name)
        assert joint.position_lower_limits()[0] == pytest.approx(lo)
        assert joint.position_upper_limits()[0] == pytest.approx(hi)
        assert plant.GetJointActuatorByName(f"{name}_motor").effort_limit() == pytest.approx(effort)
    left = plant.GetJointByName("left_finger_joint")
    assert left.position_upper_limits()[0] * 2 == pytest.approx(GRIPPER_MAX_OPENING_M)   # AG-95 stroke


def test_every_inertia_is_physically_valid():
    plant = _drake_plant()
    ctx = plant.CreateDefaultContext()
    for i in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(i))
        if body.name() in ("world", "flange", "tcp"):
            continue
        M = body.CalcSpatialInertiaInBodyFrame(ctx)
        assert M.IsPhysicallyValid(), body.name()
        assert min(np.linalg.eigvalsh(M.CalcRotationalInertia().CopyToFullMatrix3())) > 0, body.name()


@pytest.mark.parametrize("frame", ["flange", "tcp", "gripper_base"])
def test_drake_and_pinocchio_agree_on_pose_and_jacobian(frame):
    plant = _drake_plant()
    ctx = plant.CreateDefaultContext()
    model = RizonModel()
    rng = np.random.default_rng(7)
    arm_idx = [plant.GetJointByName(j).position_start() for j in ARM_JOINTS]
    F = plant.GetFrameByName(frame)
    for _ in range(25):
        q = rng.uniform(model.lower, model.upper)
        q_full = plant.GetPositions(ctx)
        q_full[arm_idx] = q
        plant.SetPositions(ctx, q_full)
        X_WF = plant.CalcRelativeTransform(ctx, plant.world_frame(), F)
        J_drake = plant.CalcJacobianSpatialVelocity(ctx, JacobianWrtVariable.kV, F, np.zeros(3),
                                                    plant.world_frame(), plant.world_frame())[:, arm_idx]
        X_pin = model.frame_pose(q, frame)
        np.testing.assert_allclose(X_pin.translation, X_WF.translation(), atol=1e-9)
        np.testing.assert_allclose(X_pin.rotation, X_WF.rotation().matrix(), atol=1e-9)
        np.testing.assert_allclose(model.frame_jacobian(q, frame), J_drake, atol=1e-9)


def test_pinocchio_dynamics_match_drake_gravity_and_mass_matrix():
    """With the fingers locked at mid stroke, the controller's model is the plant's arm."""
    plant = _drake_plant()
    ctx = plant.CreateDefaultContext()
    model = RizonModel()
    q = np.array([0.3, -0.5, 0.2, 1.4, -0.3, 0.8, 0.1])
    full = np.concatenate([q, [gen.FINGER_STROKE / 2] * 2])
    plant.SetPositions(ctx, full)
    g_drake = -plant.CalcGravityGeneralizedForces(ctx)[:7]
    M_drake = plant.CalcMassMatrix(ctx)[:7, :7]
    kin = model.evaluate(q, np.zeros(7))
    np.testing.assert_allclose(kin.h, g_drake, atol=1e-9)
    np.testing.assert_allclose(kin.M, M_drake, atol=1e-9)
    np.testing.assert_allclose(kin.M @ kin.Minv, np.eye(7), atol=1e-9)


def test_missing_model_file_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="robot model file not found"):
        RizonModel(tmp_path / "nope.urdf")
