"""PolicySystem's chunk execution against its arithmetic, with a stub policy of known chunks.

The stub returns a different, known chunk at every inference and records the state it was
given; the expected targets are computed here from `chunk_to_absolute` / `acp_command` and the
rules in PolicyExecutionConfig's docstrings: chunk execution takes step k - start of the newest
chunk; the temporal ensemble takes the exp(-ensemble_decay * age)-weighted mean over the stored
chunks (the newest weighs 1); ACP runs x_cmd <- x_cmd + beta (x_virtual + f_env / k - x_cmd).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageRgba8U

from fvla_drake.config import CHUNK_SIZE
from fvla_drake.policy.labels import acp_command, chunk_to_absolute
from fvla_drake.robot_model import quat_wxyz_to_matrix
from fvla_drake.systems.policy_system import PolicyExecutionConfig, PolicySystem, acp_compliance_offset

PROMPT = "press the bottle down and hold it"
POSE0 = np.array([0.55, 0.0, 0.25, 0.0, 0.0, 1.0, 0.0])
WRENCH_S = np.array([0.0, 0.0, -3.0, 0.0, 0.0, 0.0])
H = CHUNK_SIZE
STEPS = 12


def _zquat(angle):
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


class StubPolicy:
    """Inference n returns a chunk that depends on n and on the step i within it."""

    def __init__(self, variant="forcevla2"):
        self.config = SimpleNamespace(variant=variant, predict_transition=variant != "acp", cross_moe=False, acp_k_max=5000.0,
                                      uses_force_history=False)
        self.calls: list[np.ndarray] = []       # the state each inference saw

    def chunk(self, n):
        i = np.arange(H, dtype=np.float64)
        if self.config.variant == "acp":
            c = np.zeros((H, 12))
            c[:, 0] = 0.01 * (n + 1) + 0.001 * i
            c[:, 1] = -0.002 * i
            c[:, 3:7] = np.stack([_zquat(0.01 * n + 0.002 * k) for k in i])
            c[:, 7:10] = [0.0, 0.0, 0.004 * (n + 1)]                # virtual offset in S
            c[:, 10] = 300.0 + 50.0 * n + 10.0 * i                    # stiffness, N/m
            c[:, 11] = 0.002 * n + 0.001 * i
            return c
        c = np.zeros((H, 14))
        c[:, 0] = 0.01 * (n + 1) + 0.001 * i
        c[:, 1] = -0.002 * i * (n + 1)
        c[:, 2] = 0.003 * n
        c[:, 3:7] = np.stack([_zquat(0.02 * (n + 1) + 0.001 * k) for k in i])
        c[:, 9] = -(n + 0.1 * i)
        c[:, 13] = 0.001 * n + 0.0005 * i
        return c

    def predict_action_chunk(self, batch, generator=None):
        n = len(self.calls)
        self.calls.append(batch["observation.state"][0].numpy().astype(np.float64))
        out = {"transition": torch.tensor([0.05 * n]), "gates": {}}
        c = torch.from_numpy(self.chunk(n)).float()[None]
        if self.config.variant == "acp":
            out["acp"], out["action"] = c, torch.zeros(1, H, 14)
        else:
            out["action"] = c
        return out

    def predict_transition(self, batch):
        return {"transition": torch.tensor([0.5]), "gates": {}}


def _pose(k):
    """The EE pose seen at action step k (it moves, so each chunk is relative to another state)."""
    p = POSE0.copy()
    p[0] += 0.002 * k
    p[2] -= 0.001 * k
    return p


def _execute(policy, **execution):
    """The action output after each of STEPS action steps."""
    sys_ = PolicySystem(policy, PROMPT, POSE0, 0.0, PolicyExecutionConfig(**execution))
    ctx = sys_.CreateDefaultContext()
    for cam in ("left", "right", "wrist"):
        sys_.GetInputPort(f"camera_{cam}").FixValue(ctx, ImageRgba8U(96, 96))
    sys_.GetInputPort("contact_wrench").FixValue(ctx, WRENCH_S)
    sys_.GetInputPort("gripper_opening").FixValue(ctx, [0.0])
    sys_.GetInputPort("force_prompt").FixValue(ctx, "move above the bottle cap")
    sim = Simulator(sys_, ctx)
    outputs, starts = [], []
    for k in range(STEPS):
        sys_.GetInputPort("ee_pose").FixValue(sim.get_mutable_context(), _pose(k))
        before = len(policy.calls)
        sim.AdvanceTo(1e-3 + 0.1 * k + 0.05)                      # the update at 1 ms + 0.1 k s
        starts += [k] * (len(policy.calls) - before)
        outputs.append(sys_.GetOutputPort("action").Eval(sim.get_context()).copy())
    return np.array(outputs), starts


def _weighted_quat(quats, w):
    ref = quats[-1]
    acc = sum(wi * (q if q @ ref >= 0 else -q) for q, wi in zip(quats, w))
    acc = acc / np.linalg.norm(acc)
    return -acc if acc[0] < 0 else acc


def _expected_hybrid(policy, starts, ensemble, decay=0.1):
    absolute = [chunk_to_absolute(policy.chunk(n), policy.calls[n]) for n in range(len(starts))]
    keep = math.ceil(3.0 / max(decay, 1e-3)) if ensemble else 1
    rows = []
    for k in range(STEPS):
        stored = [n for n in range(len(starts)) if starts[n] <= k][-keep:]
        live = [n for n in stored if k - starts[n] < H]
        if not ensemble:
            live = live[-1:]
        w = np.array([math.exp(-decay * (len(live) - 1 - j)) for j in range(len(live))])
        w /= w.sum()
        at = [(absolute[n], k - starts[n]) for n in live]
        rows.append(np.concatenate([
            sum(wi * a["p_WE"][i] for wi, (a, i) in zip(w, at)),
            _weighted_quat([a["q_WE"][i] for a, i in at], w),
            sum(wi * a["wrench_S"][i] for wi, (a, i) in zip(w, at)),
            [np.clip(sum(wi * a["gripper"][i] for wi, (a, i) in zip(w, at)), 0.0, 0.095)]]))
    return np.array(rows)


def test_chunk_execution_takes_the_newest_chunks_step():
    policy = StubPolicy()
    out, starts = _execute(policy, replan_every=5)
    assert starts == [0, 5, 10]
    np.testing.assert_allclose(out, _expected_hybrid(policy, starts, ensemble=False), atol=1e-6, rtol=0)
    # the chunk is relative to the state of its own inference, not to the current one
    np.testing.assert_allclose(policy.calls[1][:3], _pose(5)[:3], atol=1e-6)


@pytest.mark.parametrize("decay", [0.1, 0.5])       # 0.1: the shipped default; 0.5 keeps 6 chunks
def test_temporal_ensemble_is_the_weighted_mean_of_the_stored_predictions(decay):
    policy = StubPolicy()
    out, starts = _execute(policy, temporal_ensemble=True, ensemble_decay=decay)
    assert starts == list(range(STEPS))                       # a chunk every step
    expected = _expected_hybrid(policy, starts, ensemble=True, decay=decay)
    np.testing.assert_allclose(out, expected, atol=1e-6, rtol=0)
    # not merely the newest chunk: the ensemble differs from chunk execution by millimetres
    newest = _expected_hybrid(policy, starts, ensemble=True, decay=1e3)
    assert np.abs(out[5:, :3] - newest[5:, :3]).max() > 5e-3


def test_acp_runs_the_admittance_outer_loop_over_the_predicted_virtual_target():
    policy = StubPolicy("acp")
    execution = PolicyExecutionConfig(replan_every=5)
    out, starts = _execute(policy, replan_every=5)
    assert starts == [0, 5, 10]
    commands = [acp_command(policy.chunk(n), policy.calls[n]) for n in range(len(starts))]
    cmd = None
    for k in range(STEPS):
        n = max(j for j in range(len(starts)) if starts[j] <= k)
        c, i = commands[n], k - starts[n]
        stiff = max(1.0, float(c["stiffness"][i]))
        f_env_W = quat_wxyz_to_matrix(_pose(k)[3:]) @ WRENCH_S[:3]
        k_max = policy.config.acp_k_max
        goal = c["p_WE_virtual"][i] + acp_compliance_offset(f_env_W, c["p_WE_virtual"][i] - c["p_WE_ref"][i], stiff, k_max)
        beta = 0.5 * min(1.0, stiff / execution.acp_inner_stiffness)
        cmd = goal if cmd is None else cmd + beta * (goal - cmd)
        np.testing.assert_allclose(out[k, :3], cmd, atol=1e-6, rtol=0, err_msg=f"step {k}")
        q = c["q_WE_ref"][i] / np.linalg.norm(c["q_WE_ref"][i])
        np.testing.assert_allclose(out[k, 3:7], q if q[0] >= 0 else -q, atol=1e-6, rtol=0)
        np.testing.assert_array_equal(out[k, 7:13], 0.0)          # no force target: ACP is compliant
        assert out[k, 13] == pytest.approx(np.clip(c["gripper"][i], 0.0, 0.095), abs=1e-6)
    # the outer loop lags the goal: x_cmd is not the virtual target plus f/k at once
    assert np.abs(out[6, :3] - (commands[1]["p_WE_virtual"][1]
                                + quat_wxyz_to_matrix(_pose(6)[3:]) @ WRENCH_S[:3]
                                / commands[1]["stiffness"][1])).max() > 1e-4


def test_acp_is_compliant_along_the_offset_direction_only():
    k, k_max = 200.0, 5000.0
    f = np.array([3.0, -4.0, -20.0])
    down = np.array([0.0, 0.0, -0.02])                       # pressing: offset into the surface
    np.testing.assert_allclose(acp_compliance_offset(f, down, k, k_max),
                               [3.0 / k_max, -4.0 / k_max, -20.0 / k], rtol=1e-12)
    tilted = np.array([1.0, 0.0, -1.0])                      # any direction: K = k dd^T + k_max (I - dd^T)
    d = tilted / np.linalg.norm(tilted)
    K = k * np.outer(d, d) + k_max * (np.eye(3) - np.outer(d, d))
    np.testing.assert_allclose(acp_compliance_offset(f, tilted, k, k_max), np.linalg.solve(K, f), rtol=1e-12)
    # free space (no offset): stiff in every direction
    np.testing.assert_allclose(acp_compliance_offset(f, np.zeros(3), k, k_max), f / k_max, rtol=1e-12)
