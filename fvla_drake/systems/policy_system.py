"""A learned policy (any variant of fvla_drake.policy) as a discrete-time Drake system."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from fvla_drake.config import CAMERA_NAMES, GRIPPER_MAX_OPENING_M, RATES
from fvla_drake.policy.configuration import COND_GROUPS, TOKEN_GROUPS
from fvla_drake.policy.labels import acp_command, chunk_to_absolute
from fvla_drake.robot_model import quat_wxyz_to_matrix
from fvla_drake.systems.force_prompt_supervisor import DEFAULT_TRANSITION_THRESHOLD


@dataclass
class PolicyExecutionConfig:
    """How a predicted chunk is executed."""

    replan_every: int = 5
    """Receding horizon: a new chunk every K action steps (openpi's LIBERO example replans
    every 5); the first K actions of each chunk are executed."""
    temporal_ensemble: bool = False
    """ACT-style temporal ensembling: average, for the current step, the predictions of every
    stored chunk, weighted exp(-ensemble_decay * age in steps)."""
    ensemble_decay: float = 0.1
    transition_every_step: bool = True
    """Between chunks, run the transition head (the conditioning, no flow steps:
    `predict_transition`) on every action step's observation, so the supervisor sees s_t at the
    10 Hz of the dataset's labels. False: s_t only with each new chunk (every `replan_every`
    steps), which can step over the few frames where s_t peaks at a subtask's end."""
    transition_threshold: float = DEFAULT_TRANSITION_THRESHOLD
    """The ForcePromptSupervisor advances the subtask when s_t reaches this (paper section 3.2.2:
    "when it exceeds a threshold", no value given). A checkpoint's own value is chosen on
    held-out development demonstrations, never on evaluation seeds."""
    replan_on_prompt_change: bool = True
    """Start a new chunk on the step the force prompt changes (the supervisor advanced the
    subtask), instead of finishing a chunk predicted for the previous subtask."""
    seed: int = 0
    """Seeds the flow sampler's noise: inference k uses Generator(seed * 1_000_003 + k)."""
    acp_inner_stiffness: float = 1200.0
    """N/m: the position loop's stiffness, for the relaxation of ACP's admittance outer loop."""

    def validate(self) -> None:
        if self.replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {self.replan_every}")
        if not (self.ensemble_decay >= 0 and math.isfinite(self.ensemble_decay)):
            raise ValueError(f"ensemble_decay must be >= 0, got {self.ensemble_decay}")
        if not (0.0 < self.transition_threshold <= 1.0):
            raise ValueError(f"transition_threshold must be in (0, 1], got {self.transition_threshold}")


def acp_compliance_offset(f_env_W: np.ndarray, offset_W: np.ndarray, k: float, k_max: float,
                          min_offset_m: float = 1e-6) -> np.ndarray:
    """ACP's compliant displacement C f_env, m, in W: compliant (stiffness k, N/m) along the
    direction of the virtual-target offset `offset_W` only, stiff (k_max) across it, as ACP's
    stiffness matrix K = k d d^T + k_max (I - d d^T). Without an offset (free space) the
    direction is undefined and the compliance is 1 / k_max in every direction."""
    f = np.asarray(f_env_W, dtype=float)
    n = float(np.linalg.norm(offset_W))
    if n < min_offset_m:
        return f / k_max
    d = np.asarray(offset_W, dtype=float) / n
    f_along = d * float(d @ f)
    return f_along / k + (f - f_along) / k_max


def declare_observation_ports(system: LeafSystem, camera_names) -> tuple:
    """Declares a policy slot's observation inputs on `system`, in this order: `camera_<name>`
    (ImageRgba8U) per camera, `ee_pose` (7), `contact_wrench` (6), `gripper_opening` (1),
    `force_prompt` (abstract str). Returns the last four ports."""
    for name in camera_names:
        system.DeclareAbstractInputPort(f"camera_{name}", AbstractValue.Make(ImageRgba8U()))
    return (system.DeclareVectorInputPort("ee_pose", 7), system.DeclareVectorInputPort("contact_wrench", 6),
            system.DeclareVectorInputPort("gripper_opening", 1),
            system.DeclareAbstractInputPort("force_prompt", AbstractValue.Make("")))


def padded_history(samples: list, length: int) -> np.ndarray:
    """The newest `length` F/T samples [length, 6] float32, oldest first, padded at the start with
    the oldest (zeros before the first sample)."""
    history = np.array(samples[-length:], dtype=np.float32).reshape(-1, 6)
    if len(history) < length:
        pad = np.repeat(history[:1] if len(history) else np.zeros((1, 6), np.float32), length - len(history), 0)
        history = np.concatenate([pad, history])
    return history


def observation_batch(images: dict, state: np.ndarray, force: np.ndarray, history: np.ndarray | None,
                      task: str, force_prompt: str, prompt_time_s: float) -> dict:
    """A batch of one observation in the model's layout, from its values: images {name: H x W x 3
    uint8}, state [8] and force [6] float32, history [samples, 6] float32 or None (variants
    without a force history), the task and force prompts, the prompt's clock in s."""
    torch = _torch()
    batch = {}
    for name, rgb in images.items():
        batch[f"observation.images.{name}"] = torch.from_numpy(np.ascontiguousarray(np.asarray(rgb).transpose(2, 0, 1)))[None]
    batch["observation.state"] = torch.from_numpy(np.asarray(state, dtype=np.float32))[None]
    batch["observation.force"] = torch.from_numpy(np.asarray(force, dtype=np.float32))[None]
    if history is not None:
        batch["observation.force_history"] = torch.from_numpy(np.asarray(history, dtype=np.float32))[None]
    batch["task"] = [task]
    batch["force_prompt"] = [force_prompt]
    batch["observation.prompt_time"] = torch.tensor([prompt_time_s], dtype=torch.float32)
    return batch


def _torch():
    import torch
    return torch


class PolicySystem(LeafSystem):
    """Runs a ForceVLA2-family checkpoint at the action rate and outputs the hybrid action.

    @system
    name: PolicySystem
    input_ports:
    - camera_left, camera_right, camera_wrist (ImageRgba8U: the station's sampled cameras)
    - ee_pose         (7: p_WE m, q_WE wxyz)
    - contact_wrench  (6: N, Nm in S; also sampled at 300 Hz for variants with a force history)
    - gripper_opening (1: m)
    - force_prompt    (abstract str: from the ForcePromptSupervisor; the time since it last
                       changed is the policy's observation.prompt_time)
    output_ports:
    - action          (14: absolute [target pose (7), target contact wrench in S (6), gripper (1)])
    - transition      (1: the predicted s_t, to the supervisor)
    - gates           (3: mean routing weight of the visual, state and force experts; NaN if none)
    - group_gates     (12: the same per token group, [visual, text, state, force tokens] x
                       [visual, state, force experts] row-major; NaN for a group the model lacks)
    - done            (1: always 0: a learned policy has no "plan finished")
    @endsystem

    Rate: an unrestricted periodic update at the action rate (10 Hz) with offset 1 ms (after
    the camera sample of that instant). Every `replan_every` steps, and on the step the force
    prompt changes, it runs one inference (conditioning once, 10 flow steps) on the observation
    and turns the chunk, relative to the current state, into absolute targets; in between it
    executes the stored chunk and, for variants with a transition head or the cross-scale MoE,
    evaluates s_t and the routing weights on each step's observation (conditioning only), so
    the supervisor sees s_t at the action rate. The
    SetpointInterpolator downstream removes the steps between action steps. The selection of
    force axes is the controller's: by the paper's rule, from the target wrench. Position-only
    variants predict no force, so every axis stays position-controlled. ACP's prediction
    (reference pose, virtual target, stiffness) is executed through an admittance outer loop,
    x_cmd <- x_cmd + beta (x_virtual + C f_env - x_cmd), over the position loop, with ACP's
    compliance C: 1 / k along the predicted virtual-target offset (the sensed force's direction in
    its labels), 1 / k_max across it (`acp_compliance_offset`).
    """

    def __init__(self, policy, task_prompt: str, initial_pose: np.ndarray, initial_gripper: float,
                 execution: PolicyExecutionConfig | None = None, rate_hz: float = RATES.frame_hz,
                 offset_s: float = 1e-3, camera_names=CAMERA_NAMES):
        super().__init__()
        import torch                  # (here: PolicyExecutionConfig's importers need no torch)
        self._torch = torch
        execution = execution or PolicyExecutionConfig()
        execution.validate()
        self._exec = execution
        self._rate_hz = float(rate_hz)
        self._policy = policy
        self._prompt = str(task_prompt)
        self._variant = policy.config.variant
        self._acp = self._variant == "acp"
        self._acp_k_max = float(policy.config.acp_k_max) if self._acp else 0.0
        self._heads_per_step = bool(policy.config.predict_transition or policy.config.cross_moe)
        """Whether the per-step head evaluation has anything to report (s_t or the gates)."""
        self._history = bool(getattr(policy.config, "uses_force_history", False)) or self._acp
        self._cams = tuple(camera_names)
        self._ee, self._wrench, self._grip, self._prompt_port = declare_observation_ports(self, self._cams)
        pose0 = np.asarray(initial_pose, dtype=float)
        # [action (14), transition, gates (3), group gates (12)]
        self._out = self.DeclareDiscreteState(np.concatenate([pose0, np.zeros(6), [initial_gripper], [0.0],
                                                              [np.nan] * 15]))
        self._mem = self.DeclareAbstractState(AbstractValue.Make(_Memory(pose0.copy())))
        self.DeclareVectorOutputPort("action", 14, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[:14]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("transition", 1, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[14:15]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("gates", 3, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[15:18]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("group_gates", 12, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[18:30]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("done", 1, lambda c, o: o.SetFromVector([0.0]))
        self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / rate_hz, offset_s, self._update)
        if self._history:
            n = int(round(RATES.ft_sensor_hz / rate_hz))
            self._hist_len = n
            self.DeclarePeriodicUnrestrictedUpdateEvent(1.0 / RATES.ft_sensor_hz, 0.0, self._sample_force)

    # --- observation ------------------------------------------------------------------------
    def _batch(self, context, mem) -> dict:
        images = {name: np.asarray(self.GetInputPort(f"camera_{name}").Eval(context).data)[:, :, :3] for name in self._cams}
        pose = np.asarray(self._ee.Eval(context), dtype=np.float64)
        state = np.concatenate([pose, self._grip.Eval(context)]).astype(np.float32)
        history = padded_history(mem.history, self._hist_len) if self._history else None
        # the supervisor's clock: s since the force prompt last changed, in action steps
        # (the dataset's observation.prompt_time is frame-quantised the same way)
        batch = observation_batch(images, state, np.asarray(self._wrench.Eval(context), dtype=np.float32),
                                  history, self._prompt, self._prompt_port.Eval(context),
                                  (mem.step - mem.prompt_since_step) / self._rate_hz)
        return batch, state

    def _sample_force(self, context, state) -> None:
        mem = state.get_mutable_abstract_state(self._mem).get_value()
        mem.history.append(np.array(self._wrench.Eval(context), dtype=np.float32))
        del mem.history[:-2 * self._hist_len]

    # --- the policy step ----------------------------------------------------------------------
    def _update(self, context, state) -> None:
        torch = self._torch
        mem: _Memory = state.get_mutable_abstract_state(self._mem).get_value()
        out = state.get_mutable_discrete_state(self._out).get_mutable_value()
        k = mem.step
        prompt = self._prompt_port.Eval(context)
        if prompt != mem.prompt:
            mem.prompt, mem.prompt_since_step = prompt, k
        replan = (self._exec.temporal_ensemble or mem.since_replan >= self._exec.replan_every
                  or not mem.chunks
                  or (self._exec.replan_on_prompt_change and prompt != mem.chunk_prompt))
        if replan:
            mem.since_replan = 0
            mem.chunk_prompt = prompt
            batch, st = self._batch(context, mem)
            gen = torch.Generator().manual_seed(self._exec.seed * 1_000_003 + mem.inferences)
            with torch.no_grad():
                pred = self._policy.predict_action_chunk(batch, generator=gen)
            mem.inferences += 1
            if self._acp:
                cmd = acp_command(pred["acp"][0].numpy(), st)
                chunk = {"p_ref": cmd["p_WE_ref"], "q": cmd["q_WE_ref"], "p_virtual": cmd["p_WE_virtual"],
                         "k": cmd["stiffness"], "gripper": cmd["gripper"]}
            else:
                chunk = chunk_to_absolute(pred["action"][0].numpy(), st)
            mem.chunks.append((k, chunk))
            keep = 1 if not self._exec.temporal_ensemble else int(np.ceil(3.0 / max(self._exec.ensemble_decay, 1e-3)))
            mem.chunks = [c for c in mem.chunks if k - c[0] < len(c[1]["gripper"])][-keep:]
            _store_heads(mem, pred)
        elif self._exec.transition_every_step and self._heads_per_step:
            batch, _ = self._batch(context, mem)
            _store_heads(mem, self._policy.predict_transition(batch))
            mem.head_evaluations += 1
        mem.since_replan += 1
        # The targets for this step: from the newest chunk, or the ensemble of stored chunks.
        entries, w = chunk_entries(mem.chunks, k, self._exec.temporal_ensemble, self._exec.ensemble_decay)
        if self._acp:
            p_v = sum(wi * c["p_virtual"][i] for wi, (i, c) in zip(w, entries))
            q = _mean_quat([c["q"][i] for i, c in entries], w)
            stiff = max(1.0, float(sum(wi * c["k"][i] for wi, (i, c) in zip(w, entries))))
            grip = float(sum(wi * c["gripper"][i] for wi, (i, c) in zip(w, entries)))
            pose = np.asarray(self._ee.Eval(context), dtype=float)
            f_env_S = np.asarray(self._wrench.Eval(context), dtype=float)[:3]
            f_env_W = quat_wxyz_to_matrix(pose[3:]) @ f_env_S
            p_ref = sum(wi * c["p_ref"][i] for wi, (i, c) in zip(w, entries))
            beta = 0.5 * min(1.0, stiff / self._exec.acp_inner_stiffness)
            goal = p_v + acp_compliance_offset(f_env_W, p_v - p_ref, stiff, self._acp_k_max)
            mem.acp_cmd = goal if mem.acp_cmd is None else mem.acp_cmd + beta * (goal - mem.acp_cmd)
            out[:3] = mem.acp_cmd
            out[3:7] = q
            out[7:13] = 0.0
            out[13] = grip
        else:
            out[:14] = hybrid_targets(entries, w)
        out[13] = float(np.clip(out[13], 0.0, GRIPPER_MAX_OPENING_M))
        out[14] = mem.transition
        out[15:18] = mem.gates
        out[18:30] = mem.group_gates
        if not np.all(np.isfinite(out[:14])):
            out[:14] = np.concatenate([mem.last_pose, np.zeros(6), [out[13] if math.isfinite(out[13]) else 0.0]])
        mem.last_pose = out[:7].copy()
        mem.step += 1


@dataclass
class _Memory:
    last_pose: np.ndarray
    step: int = 0
    inferences: int = 0
    """Chunks predicted (full inference: conditioning and flow steps)."""
    head_evaluations: int = 0
    """Per-step transition/gate evaluations between chunks (conditioning only)."""
    since_replan: int = 0
    chunk_prompt: str | None = None
    """The force prompt the newest chunk was predicted with."""
    prompt: str | None = None
    prompt_since_step: int = 0
    """The current force prompt and the action step on which it started."""
    transition: float = 0.0
    gates: list = None
    group_gates: list = None
    chunks: list = None
    history: list = None
    acp_cmd: np.ndarray | None = None

    def __post_init__(self):
        self.gates = [float("nan")] * 3 if self.gates is None else self.gates
        self.group_gates = [float("nan")] * 12 if self.group_gates is None else self.group_gates
        self.chunks = [] if self.chunks is None else self.chunks
        self.history = [] if self.history is None else self.history


def _store_heads(mem: _Memory, pred: dict) -> None:
    """s_t and the mean routing weights (NaN where the variant has none) of a prediction."""
    mem.transition = float(pred["transition"][0])
    g = pred.get("gates") or {}
    mem.gates = [float(g[n][0]) if n in g else float("nan") for n in COND_GROUPS]
    gg = pred.get("group_gates") or {}
    mem.group_gates = [float(gg[n][0][e]) if n in gg else float("nan")
                       for n in TOKEN_GROUPS for e in range(len(COND_GROUPS))]


def chunk_entries(chunks: list, k: int, temporal_ensemble: bool, decay: float) -> tuple[list, np.ndarray]:
    """The stored chunks' entries for action step k and their weights: [(index in the chunk,
    chunk)] of every chunk (start step, absolute chunk) that covers k (the newest alone without
    the temporal ensemble; the newest chunk's last entry when none covers k), weighted
    exp(-decay * age in chunks), normalised."""
    entries = [(k - start, c) for start, c in chunks if 0 <= k - start < len(c["gripper"])]
    if not entries:
        entries = [(len(chunks[-1][1]["gripper"]) - 1, chunks[-1][1])]
    if not temporal_ensemble:
        entries = entries[-1:]
    w = np.array([math.exp(-decay * (len(entries) - 1 - j)) for j in range(len(entries))])
    w /= w.sum()
    return entries, w


def hybrid_targets(entries: list, w: np.ndarray) -> np.ndarray:
    """The weighted absolute hybrid action [p_WE (3), q_WE (4), wrench_S (6), gripper (1)] of
    `chunk_entries`' entries (quaternions averaged in one hemisphere; the gripper not clipped)."""
    out = np.empty(14)
    out[:3] = sum(wi * c["p_WE"][i] for wi, (i, c) in zip(w, entries))
    out[3:7] = _mean_quat([c["q_WE"][i] for i, c in entries], w)
    out[7:13] = sum(wi * c["wrench_S"][i] for wi, (i, c) in zip(w, entries))
    out[13] = float(sum(wi * c["gripper"][i] for wi, (i, c) in zip(w, entries)))
    return out


def _mean_quat(quats, weights) -> np.ndarray:
    ref = np.asarray(quats[-1], dtype=float)
    acc = np.zeros(4)
    for q, w in zip(quats, weights):
        q = np.asarray(q, dtype=float)
        acc += w * (q if q @ ref >= 0 else -q)
    acc /= np.linalg.norm(acc)
    return -acc if acc[0] < 0 else acc
