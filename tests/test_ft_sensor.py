"""ForceTorqueSensor alone: a sensor body welded to the world, a tool welded to it."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import AddMultibodyPlant, ExternallyAppliedSpatialForce, MultibodyPlantConfig
from pydrake.multibody.tree import SpatialInertia, UnitInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, LogVectorOutput
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from fvla_drake.config import GRAVITY, FTSensorConfig
from fvla_drake.systems.ft_sensor import ForceTorqueSensor

TOOL_MASS = 1.3
p_SC = np.array([0.01, -0.02, 0.06])      # tool centre of mass in S
R_WS = RollPitchYaw(0.4, -2.5, 0.9)        # an arbitrary sensor orientation


def _build(config, F_ext_W=None, p_SAp=np.array([0.02, 0.01, 0.1]), make_push=None):
    """The sensor between a welded sensor body and a tool; an optional constant external force
    on the tool (or a `make_push(tool_body_index)` system that supplies the applied forces)."""
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=1e-3), builder)
    sensor = plant.AddRigidBody("sensor", SpatialInertia(0.3, np.zeros(3), UnitInertia.SolidSphere(0.03)))
    tool = plant.AddRigidBody("tool", SpatialInertia(TOOL_MASS, p_SC, UnitInertia.SolidSphere(0.05).ShiftFromCenterOfMass(-p_SC)))
    plant.WeldFrames(plant.world_frame(), sensor.body_frame(), RigidTransform(R_WS, [0.3, 0.1, 0.5]))
    weld = plant.WeldFrames(sensor.body_frame(), tool.body_frame(), RigidTransform())
    plant.Finalize()
    ft = builder.AddSystem(ForceTorqueSensor(plant, weld, config))
    builder.Connect(plant.get_reaction_forces_output_port(), ft.get_input_port(0))
    builder.Connect(plant.get_body_poses_output_port(), ft.get_input_port(1))
    if make_push is not None:
        src = builder.AddSystem(make_push(tool.index()))
        builder.Connect(src.get_output_port(), plant.get_applied_spatial_force_input_port())
    elif F_ext_W is not None:
        push = ExternallyAppliedSpatialForce()
        push.body_index = tool.index()
        push.p_BoBq_B = p_SAp
        push.F_Bq_W = SpatialForce(F_ext_W[3:], F_ext_W[:3])
        src = builder.AddSystem(ConstantValueSource(AbstractValue.Make([push])))
        builder.Connect(src.get_output_port(), plant.get_applied_spatial_force_input_port())
    raw = LogVectorOutput(ft.GetOutputPort("wrench"), builder, 1 / config.rate_hz)
    contact = LogVectorOutput(ft.GetOutputPort("contact_wrench"), builder, 1 / config.rate_hz)
    diagram = builder.Build()
    return diagram, ft, raw, contact


def _quiet():
    return FTSensorConfig(noise_std=(0,) * 6, cutoff_hz=0.0)


def test_tool_mass_and_centre_of_mass_are_taken_from_the_plant():
    _, ft, _, _ = _build(_quiet())
    assert ft.tool_mass == pytest.approx(TOOL_MASS)
    np.testing.assert_allclose(ft.p_SC, p_SC, atol=1e-12)


def test_static_load_reads_back_within_a_millinewton():
    F_W = np.array([3.0, -2.0, 15.0, 0.1, -0.3, 0.2])   # [f; tau] on the tool, in W
    p_SAp = np.array([0.02, 0.01, 0.1])
    diagram, ft, raw, contact = _build(_quiet(), F_W, p_SAp)
    sim = Simulator(diagram)
    sim.AdvanceTo(0.2)
    ctx = sim.get_context()
    R = R_WS.ToRotationMatrix().matrix()
    f_S = R.T @ F_W[:3]
    tau_S = R.T @ F_W[3:] + np.cross(p_SAp, f_S)          # moment about S's origin
    truth = np.concatenate([f_S, tau_S])
    c = contact.FindLog(ctx).data()[:, -1]
    np.testing.assert_allclose(c, truth, atol=1e-3)
    # The raw reading also carries the tool's weight, pulling along gravity, in S.
    w_S = R.T @ np.array([0, 0, -GRAVITY * TOOL_MASS])
    np.testing.assert_allclose(raw.FindLog(ctx).data()[:, -1], truth + np.concatenate([w_S, np.cross(p_SC, w_S)]), atol=1e-3)


def test_sign_is_the_force_the_tool_exerts_on_the_sensor():
    """Pushing the tool towards the sensor (along -z of S) compresses it: fz < 0."""
    R = R_WS.ToRotationMatrix().matrix()
    F_W = np.concatenate([R @ np.array([0, 0, -20.0]), np.zeros(3)])
    diagram, _, _, contact = _build(_quiet(), F_W, np.zeros(3))
    sim = Simulator(diagram)
    sim.AdvanceTo(0.05)
    assert contact.FindLog(sim.get_context()).data()[2, -1] == pytest.approx(-20.0, abs=1e-3)


def test_noise_and_bias_have_the_configured_statistics():
    std = np.array([0.5, 0.4, 0.3, 0.02, 0.03, 0.01])
    bias = np.array([1.0, -0.5, 0.2, 0.01, 0.0, -0.02])
    config = FTSensorConfig(noise_std=tuple(std), bias=tuple(bias), cutoff_hz=0.0, seed=3)
    diagram, ft, _, contact = _build(config)
    sim = Simulator(diagram)
    sim.AdvanceTo(10.0)
    data = contact.FindLog(sim.get_context()).data()[:, 1:]
    n = data.shape[1]
    assert n >= 2990
    np.testing.assert_allclose(data.mean(axis=1), bias, atol=float(5 * std.max() / np.sqrt(n)))
    np.testing.assert_allclose(data.std(axis=1), std, rtol=0.05)
    # Independent axes: the correlation between axes is small.
    corr = np.corrcoef(data)
    assert np.max(np.abs(corr - np.diag(np.diag(corr)))) < 0.1


def test_noise_is_reproducible_from_the_seed():
    def run(seed):
        diagram, _, _, contact = _build(FTSensorConfig(seed=seed))
        sim = Simulator(diagram)
        sim.AdvanceTo(0.5)
        return contact.FindLog(sim.get_context()).data()
    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


class _StepPush(LeafSystem):
    """An external force on the tool that steps from 0 to F at t_step."""

    def __init__(self, body_index, F_W, t_step):
        super().__init__()
        self._body, self._F, self._t = body_index, F_W, t_step
        self.DeclareAbstractOutputPort("push", lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]), self._calc)

    def _calc(self, context, output):
        push = ExternallyAppliedSpatialForce()
        push.body_index = self._body
        F = self._F if context.get_time() >= self._t else np.zeros(6)
        push.F_Bq_W = SpatialForce(F[3:], F[:3])
        output.set_value([push])


def test_low_pass_filter_step_response():
    fc, rate, t_step = 30.0, 300.0, 0.1
    config = FTSensorConfig(noise_std=(0,) * 6, cutoff_hz=fc, rate_hz=rate)
    diagram, ft, _, log = _build(config, make_push=lambda body: _StepPush(body, np.array([0, 0, 10.0, 0, 0, 0]), t_step))
    sim = Simulator(diagram)
    sim.AdvanceTo(0.4)
    data, t = log.FindLog(sim.get_context()).data(), log.FindLog(sim.get_context()).sample_times()
    R = R_WS.ToRotationMatrix().matrix()
    target = R.T @ np.array([0, 0, 10.0])
    before = (t > 0.01) & (t < t_step - 0.01)
    np.testing.assert_allclose(data[:3, before], 0.0, atol=1e-6)      # no start-up transient
    np.testing.assert_allclose(data[:3, -1], target, atol=1e-4)
    # After the step reaches the sensor, the error shrinks by (1 - alpha) every sample.
    alpha = 1 - np.exp(-2 * np.pi * fc / rate)
    err = np.linalg.norm(data[:3] - target[:, None], axis=0)
    k = np.argmax((t > t_step) & (err < np.linalg.norm(target) - 1e-6))
    ratios = err[k + 1:k + 6] / err[k:k + 5]
    np.testing.assert_allclose(ratios, 1 - alpha, rtol=1e-6)


@pytest.mark.parametrize("field,value,message", [
    ("noise_std", (-1, 0, 0, 0, 0, 0), "noise_std"),
    ("noise_std", (0.1, 0.1), "noise_std"),
    ("bias", (0, 0, float("nan"), 0, 0, 0), "bias"),
    ("rate_hz", 0.0, "rate_hz"),
])
def test_bad_config_is_rejected_when_built(field, value, message):
    config = FTSensorConfig(**{field: value})
    with pytest.raises(ValueError, match=message):
        _build(config)


def test_the_compiled_sample_is_the_numpy_definition_bit_for_bit():
    """`_sample_kernel` computes exactly what the numpy expressions of the sensor's contract do:
    -F reordered [f; tau] + bias + noise, low-passed, minus the tool's weight at R_WS."""
    from fvla_drake.robot_model import cross3
    from fvla_drake.systems.ft_sensor import _sample_kernel
    rng = np.random.default_rng(5)
    mass, p = 1.7, np.array([0.012, -0.021, 0.064])
    weight_W = np.array([0.0, 0.0, -GRAVITY * mass])
    for k in range(200):
        coeffs = rng.normal(0, 10, 6)                   # SpatialForce coefficients [tau; f]
        bias, noise = rng.normal(0, 0.1, 6), rng.normal(0, 0.05, 6)
        R = RollPitchYaw(*rng.uniform(-3, 3, 3)).ToRotationMatrix().matrix()
        previous = rng.normal(0, 10, 6)
        first, alpha = k % 7 == 0, 0.53
        measured = -np.concatenate([coeffs[3:], coeffs[:3]]) + bias + noise
        filtered = measured if first else previous + alpha * (measured - previous)
        f_S = R.T @ weight_W
        contact = filtered - np.concatenate([f_S, cross3(p, f_S)])
        raw, out = previous.copy(), np.empty(6)
        _sample_kernel(coeffs, bias, noise, first, alpha, R, weight_W, p, raw, out)
        assert np.array_equal(raw, filtered)
        assert np.array_equal(out, contact)
