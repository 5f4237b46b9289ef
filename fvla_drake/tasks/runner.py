"""One trial: station + task + policy, simulated, judged, optionally recorded and replayed.

`make_episode_sim` builds a trial's diagram and simulator, `simulate_episode` runs it to its end
and returns the `EpisodeResult`; `run_episode` is the two in one call.

    cameras, F/T, EE pose --> policy (ScriptedExpert or PolicySystem) --action--> SetpointInterpolator
            ^                        |  transition                                  |
            |                        v                                              v
         station  <------------------+-- ForcePromptSupervisor (subtask, force prompt)
         (plant, controller) <-- target_pose / target_wrench / gripper_command -----+
    TaskMonitor (privileged) judges success and failure.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from fvla_drake.config import (CONTACT_FORCE_N, HOME_Q, RATES, TASK_FRAMING, ActionNoiseConfig, ControllerConfig,
                               StationConfig, task_cameras)
from fvla_drake.policy.configuration import COND_GROUPS, TOKEN_GROUPS
from fvla_drake.robot_model import RizonModel, inverse_kinematics
from fvla_drake.station import Station, build_station
from fvla_drake.systems.action_noise import ActionNoise
from fvla_drake.systems.cameras import image_to_rgb
from fvla_drake.systems.force_prompt_supervisor import ForcePromptSupervisor
from fvla_drake.systems.setpoint_interpolator import SetpointInterpolator
from fvla_drake.tasks import get_task
from fvla_drake.tasks.base import FAILURE_TIMEOUT, POLICY_EXPERTS, Task, TaskInstance
from fvla_drake.tasks.expert import COMMAND_OFFSET_S, EXPERT_OFFSET_S

RECORD_OFFSET_S = 1.5e-3
"""Frames are read between the policy's step (1 ms) and the command's sampling (2 ms)."""
SUCCESS_GRACE_S = 1.0
"""A learned policy's trial ends this long after its success is decided."""


@dataclass
class EpisodeResult:
    summary: dict[str, Any]
    frames: list[dict[str, Any]] | None = None
    force_log: tuple[np.ndarray, np.ndarray] | None = None
    html: Path | None = None
    instance: TaskInstance | None = None
    gates_trace: np.ndarray | None = None
    """Learned policies, at 10 Hz: rows (t, |contact force| N, w_visual, w_state, w_force, then the
    12 group gates: for the visual, text, state and force tokens in turn, the weights of the
    visual, state and force experts; NaN where the model has no such group)."""


_OPTIONAL_RECORDER_INPUTS = ("label",)
"""Recorder inputs an agent may lack (a learned policy's PolicySystem: no `label`); the frame
then has no such key."""


class FrameRecorder(LeafSystem):
    """Collects one dataset frame per action step (10 Hz, offset RECORD_OFFSET_S).

    @system
    name: FrameRecorder
    input_ports:
    - camera_<name>   (ImageRgba8U, one per camera)
    - ee_pose (7), gripper_opening (1), contact_wrench (6)
    - action (14), label (10), transition (1), subtask_index (1), force_prompt (abstract str)
    - environment_state (environment_state_size; only when that is > 0: the task's privileged
      world state, `fvla_drake.systems.environment_state.EnvironmentState`)
    @endsystem

    A publish event: it changes no state; frames accumulate in `frames` (Python list).
    """

    def __init__(self, camera_names, rate_hz: float = RATES.frame_hz, environment_state_size: int = 0):
        super().__init__()
        from pydrake.systems.sensors import ImageRgba8U
        self.camera_names = tuple(camera_names)
        for name in self.camera_names:
            self.DeclareAbstractInputPort(f"camera_{name}", AbstractValue.Make(ImageRgba8U()))
        for name, size in (("ee_pose", 7), ("gripper_opening", 1), ("contact_wrench", 6), ("action", 14),
                           ("label", 10), ("transition", 1), ("subtask_index", 1)):
            self.DeclareVectorInputPort(name, size)
        self.DeclareAbstractInputPort("force_prompt", AbstractValue.Make(""))
        self._vector_inputs = ["ee_pose", "gripper_opening", "contact_wrench", "action", "label", "transition",
                               "subtask_index"]
        if environment_state_size > 0:
            self.DeclareVectorInputPort("environment_state", int(environment_state_size))
            self._vector_inputs.append("environment_state")
        self.frames: list[dict[str, Any]] = []
        self.DeclarePeriodicPublishEvent(1.0 / rate_hz, RECORD_OFFSET_S, self._record)

    def _record(self, context) -> None:
        frame = {"t": context.get_time() - RECORD_OFFSET_S}
        for name in self.camera_names:
            frame[f"image_{name}"] = image_to_rgb(self.GetInputPort(f"camera_{name}").Eval(context))
        for name in self._vector_inputs:
            port = self.GetInputPort(name)
            if name in _OPTIONAL_RECORDER_INPUTS and not port.HasValue(context):
                continue                      # a learned policy has no demonstrator labels
            frame[name] = np.array(port.Eval(context), dtype=np.float64)
        frame["force_prompt"] = self.GetInputPort("force_prompt").Eval(context)
        self.frames.append(frame)


def initial_configuration(task: Task, instance: TaskInstance) -> np.ndarray:
    """Joint angles that put the TCP at the task's start pose (IK from the home posture)."""
    return inverse_kinematics(RizonModel(), task.initial_tcp_pose(instance), np.asarray(HOME_Q))


@dataclass
class EpisodeSim:
    """One trial's diagram and simulator, built and set to its initial state, not yet run.

    `make_episode_sim` builds it (as `make_sim` in Drake's gym examples); `simulate_episode` runs
    it to its end once and judges it. The fields are the trial's parts, for callers that watch a
    trial (`on_step`) or inspect it before it runs.
    """

    task: Task
    instance: TaskInstance
    seed: int
    policy: str | Any
    """A scripted demonstrator's name (POLICY_EXPERTS) or a loaded policy object."""
    perturb: str | None
    config: StationConfig
    """The trial's station scenario (its start posture, gripper opening, sensor seed filled in)."""
    station: Station
    diagram: Diagram
    """The trial: the station, the agent, set-points, supervisor, monitor and loggers."""
    simulator: Simulator
    station_system: Diagram
    """The station's diagram as a subsystem of `diagram`."""
    agent: LeafSystem
    supervisor: ForcePromptSupervisor
    monitor: LeafSystem
    force_log: Any
    """VectorLogSink of the station's contact_wrench at the F/T sensor's rate."""
    time_limit_s: float
    recorder: FrameRecorder | None = None
    """With `record`: the dataset frames."""
    action_noise: ActionNoise | None = None
    replay: Any = None
    """With `html`: the Meshcat recorder (fvla_drake.replay.Recorder)."""
    html: Path | None = None
    """Where `write_html` writes the replay."""

    @property
    def context(self):
        return self.simulator.get_mutable_context()

    @property
    def is_expert(self) -> bool:
        return isinstance(self.policy, str)

    def write_html(self) -> Path | None:
        """Writes the replay of the trial so far to `html` (atomically); None without `html`."""
        return self.replay.write_html(self.html) if self.replay is not None else None


def make_episode_sim(task_name: str, seed: int, policy: str | Any = "expert", perturb: str | None = None,
                     cameras: bool = False, html: str | Path | None = None, record: bool = False,
                     station_config: StationConfig | None = None, time_limit_s: float | None = None,
                     action_noise: ActionNoiseConfig | None = None,
                     export_agent_inputs: tuple[str, ...] = (), export_agent_outputs: tuple[str, ...] = ()) -> EpisodeSim:
    """Builds one trial: the task's instance for `seed`, its station, the agent and the judges.

    Args:
        task_name: a registered task (fvla_drake.tasks.TASK_NAMES).
        seed: the trial seed (object poses, hidden parameters, sensor noise).
        policy: a scripted demonstrator's name (POLICY_EXPERTS) or a loaded policy (an object with
            `make_system(task, station)`, e.g. fvla_drake.policy_runtime.LoadedPolicy).
        perturb: one of the task's opt-in perturbations, or None.
        cameras: render the cameras for a scripted demonstrator too (a learned policy and
            `record` always do).
        html: record a Meshcat replay, written by `simulate_episode` (or `EpisodeSim.write_html`).
        record: keep one dataset frame per action step (`EpisodeResult.frames`).
        station_config: the station scenario to start from (default `StationConfig()` with the
            task's cameras, `task_cameras`, or a learned policy's own, `policy.cameras(task)`).
        time_limit_s: the trial's limit of simulated time (default: the task's).
        action_noise: with sigma > 0, an `ActionNoise` between the agent and the set-point
            interpolator (DART-style demonstrations): the arm executes the perturbed command, the
            recorder keeps the agent's own.
        export_agent_inputs, export_agent_outputs: agent ports exported from the trial's diagram
            under their own names (an environment's action and observation, `fvla_drake.gym`).

    Returns:
        The `EpisodeSim`, its context at t = 0 with the task's initial state set.

    Raises:
        ValueError: an unknown task, policy name or perturbation, or an invalid station config.
    """
    if isinstance(policy, str) and policy not in POLICY_EXPERTS:
        raise ValueError(f"unknown policy '{policy}'; the scripted ones are {', '.join(POLICY_EXPERTS)} "
                         "(a checkpoint is passed as a loaded policy object)")
    task = get_task(task_name)
    instance = task.sample(seed, perturb)
    q0 = initial_configuration(task, instance)
    learned = not isinstance(policy, str)
    if station_config is not None:
        base = station_config
    elif learned and hasattr(policy, "cameras"):
        base = StationConfig(cameras=policy.cameras(task_name))      # what the policy was trained with
    else:
        base = StationConfig(cameras=task_cameras(task_name))
    config = dataclasses.replace(
        base, cameras=(base.cameras if (cameras or record or learned) else []), initial_q=tuple(q0),
        initial_gripper_opening=task.gripper_opening, meshcat=html is not None,
        ft_sensor=dataclasses.replace(base.ft_sensor, seed=int(seed)),     # each trial its own noise
        controller=dataclasses.replace(base.controller, nominal_posture=tuple(q0)))
    station = build_station(config, add_objects=lambda plant, parser: task.add_objects(plant, parser, instance),
                            add_systems=lambda builder, station: task.add_systems(builder, station, instance))

    builder = DiagramBuilder()
    st = builder.AddNamedSystem("station", station.diagram)
    start_pose = station.model.ee_pose(q0)
    if isinstance(policy, str):
        agent = builder.AddNamedSystem("expert", task.make_expert(station, instance, mode=POLICY_EXPERTS[policy]))
        builder.Connect(st.GetOutputPort("body_poses"), agent.GetInputPort("body_poses"))
    else:
        agent = builder.AddNamedSystem("policy", policy.make_system(task, station))
        for name in station.camera_names:
            if agent.HasInputPort(f"camera_{name}"):
                builder.Connect(st.GetOutputPort(f"camera_{name}"), agent.GetInputPort(f"camera_{name}"))
    for name in ("ee_pose", "contact_wrench", "gripper_opening"):
        builder.Connect(st.GetOutputPort(name), agent.GetInputPort(name))
    interp = builder.AddNamedSystem("setpoints", SetpointInterpolator(start_pose, offset=COMMAND_OFFSET_S,
                                                                      initial_gripper=task.gripper_opening))
    noise = None
    if action_noise is not None and action_noise.sigma_m > 0:
        noise = builder.AddNamedSystem("action_noise", ActionNoise(action_noise))
        builder.Connect(agent.GetOutputPort("action"), noise.GetInputPort("action"))
        builder.Connect(st.GetOutputPort("contact_wrench"), noise.GetInputPort("contact_wrench"))
        if agent.HasOutputPort("perturbable"):
            builder.Connect(agent.GetOutputPort("perturbable"), noise.GetInputPort("perturbable"))
        builder.Connect(noise.GetOutputPort("action"), interp.get_input_port())
    else:
        builder.Connect(agent.GetOutputPort("action"), interp.get_input_port())
    for name in ("target_pose", "target_wrench", "gripper_command"):
        builder.Connect(interp.GetOutputPort(name), st.GetInputPort(name))
    execution = getattr(policy, "execution", None)     # a learned policy's: its supervisor threshold
    threshold = {"threshold": float(execution.transition_threshold)} if execution is not None else {}
    supervisor = builder.AddNamedSystem("supervisor", ForcePromptSupervisor(task.force_prompts(), offset=COMMAND_OFFSET_S,
                                                                            **threshold))
    builder.Connect(agent.GetOutputPort("transition"), supervisor.get_input_port())
    if agent.HasInputPort("force_prompt"):
        builder.Connect(supervisor.GetOutputPort("force_prompt"), agent.GetInputPort("force_prompt"))
    monitor = builder.AddNamedSystem("monitor", task.make_monitor(station, instance))
    for i in range(monitor.num_input_ports()):
        port = monitor.get_input_port(i)
        builder.Connect(st.GetOutputPort(port.get_name()), port)
    force_log = LogVectorOutput(st.GetOutputPort("contact_wrench"), builder, 1.0 / config.ft_sensor.rate_hz)
    recorder = None
    if record:
        env = None
        if task.environment_state_names:    # privileged labels: read by the recorder only
            env = builder.AddNamedSystem("environment_state", task.make_environment_state(station, instance))
            for i in range(env.num_input_ports()):
                builder.Connect(st.GetOutputPort(env.get_input_port(i).get_name()), env.get_input_port(i))
        recorder = builder.AddNamedSystem("recorder", FrameRecorder(
            station.camera_names, environment_state_size=len(task.environment_state_names)))
        if env is not None:
            builder.Connect(env.get_output_port(), recorder.GetInputPort("environment_state"))
        for name in station.camera_names:
            builder.Connect(st.GetOutputPort(f"camera_{name}"), recorder.GetInputPort(f"camera_{name}"))
        for name in ("ee_pose", "gripper_opening", "contact_wrench"):
            builder.Connect(st.GetOutputPort(name), recorder.GetInputPort(name))
        for name in ("action", "label", "transition"):
            if name in _OPTIONAL_RECORDER_INPUTS and not agent.HasOutputPort(name):
                continue
            builder.Connect(agent.GetOutputPort(name), recorder.GetInputPort(name))
        builder.Connect(supervisor.GetOutputPort("subtask_index"), recorder.GetInputPort("subtask_index"))
        builder.Connect(supervisor.GetOutputPort("force_prompt"), recorder.GetInputPort("force_prompt"))
    for name in export_agent_inputs:
        builder.ExportInput(agent.GetInputPort(name), name)
    for name in export_agent_outputs:
        builder.ExportOutput(agent.GetOutputPort(name), name)
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    task.set_initial_state(station.plant, station.plant.GetMyMutableContextFromRoot(context), instance)
    replay = None
    if html is not None:
        from fvla_drake.replay import Recorder
        replay = Recorder(station.meshcat, station.visualizer, task=task_name if task_name in TASK_FRAMING else None)
    return EpisodeSim(task=task, instance=instance, seed=int(seed), policy=policy, perturb=perturb, config=config,
                      station=station, diagram=diagram, simulator=simulator, station_system=st, agent=agent,
                      supervisor=supervisor, monitor=monitor, force_log=force_log,
                      time_limit_s=time_limit_s or task.time_limit_s, recorder=recorder, action_noise=noise,
                      replay=replay, html=Path(html) if html is not None else None)


def simulate_episode(sim: EpisodeSim, progress: Callable[[float, int, str], None] | None = None,
                     on_step: Callable[[float, dict], None] | None = None, write_html: bool = True) -> EpisodeResult:
    """Runs a trial built by `make_episode_sim` to its end and judges it.

    The trial advances one action step (1 / RATES.frame_hz) at a time until the monitor decides a
    failure, a demonstrator finishes its plan, a learned policy's success has lasted
    SUCCESS_GRACE_S, or the time limit; an undecided trial is a timeout.

    Args:
        sim: a trial not yet run (each `EpisodeSim` runs once).
        progress: called after each step as `progress(t, subtask_index, "")`.
        on_step: called after each step as `on_step(t, parts)`, parts naming the context, the
            station, its subsystem, the agent, monitor, supervisor, action noise and the trial's
            `TaskInstance` (privileged: for measurements, never a policy input).
        write_html: write the replay to `sim.html` at the end (when the trial records one);
            False leaves that to the caller (`sim.write_html()`).

    Returns:
        The `EpisodeResult`: the summary (the scenario command's JSON), the frames with `record`,
        the contact-force log, the replay's path, the task instance, the routing trace.
    """
    context = sim.context
    if context.get_time() != 0.0:
        raise ValueError("this trial has already run; build a new one with make_episode_sim")
    task, policy, agent, monitor, supervisor, st = sim.task, sim.policy, sim.agent, sim.monitor, sim.supervisor, sim.station_system
    station, simulator, is_expert = sim.station, sim.simulator, sim.is_expert
    station_ctx = st.GetMyContextFromRoot(context)
    if sim.replay is not None:
        sim.replay.start()
    limit = sim.time_limit_s
    monitor_ctx = monitor.GetMyContextFromRoot(context)
    agent_ctx = agent.GetMyContextFromRoot(context)
    gates_trace = []          # learned policies' routing: see EpisodeResult.gates_trace
    has_gates = agent.HasOutputPort("gates")
    has_groups = agent.HasOutputPort("group_gates")
    wall0 = time.perf_counter()
    t = 0.0
    step = 1.0 / RATES.frame_hz
    decided_at = None
    while t < limit - 1e-9:
        t = min(limit, t + step)
        simulator.AdvanceTo(t)
        done = bool(agent.GetOutputPort("done").Eval(agent_ctx)[0]) if agent.HasOutputPort("done") else False
        if progress is not None:
            progress(t, int(supervisor.GetOutputPort("subtask_index").Eval(supervisor.GetMyContextFromRoot(context))[0]),
                     "")
        if has_gates:
            g = agent.GetOutputPort("gates").Eval(agent_ctx)
            f = float(np.linalg.norm(st.GetOutputPort("contact_wrench").Eval(station_ctx)[:3]))
            gg = agent.GetOutputPort("group_gates").Eval(agent_ctx) if has_groups else np.full(12, np.nan)
            gates_trace.append((t, f, *map(float, g), *map(float, gg)))
        if on_step is not None:
            on_step(t, {"context": context, "station": station, "station_system": st, "agent": agent,
                        "monitor": monitor, "supervisor": supervisor, "action_noise": sim.action_noise,
                        "instance": sim.instance})
        if monitor.decided(monitor_ctx):
            out = monitor.outcome(monitor_ctx)
            if not out.success:
                break
            decided_at = decided_at if decided_at is not None else t
            if (is_expert and done) or (not is_expert and t - decided_at >= SUCCESS_GRACE_S):
                break
        elif is_expert and done:
            # plan finished without success: let the monitor look once more, then stop
            simulator.AdvanceTo(t + 0.1)
            t += 0.1
            break
    wall = time.perf_counter() - wall0
    summary = episode_summary(sim, wall, gates_trace)
    log = sim.force_log.FindLog(context)
    times, wrench = log.sample_times(), log.data()
    html_path = sim.write_html() if write_html else None
    return EpisodeResult(summary=summary, frames=sim.recorder.frames if sim.recorder else None,
                         force_log=(times, wrench), html=html_path, instance=sim.instance,
                         gates_trace=np.array(gates_trace) if gates_trace else None)


def episode_summary(sim: EpisodeSim, wall_s: float, gates_trace: list | None = None) -> dict[str, Any]:
    """The summary of a trial as it stands (the scenario command's JSON): the monitor's outcome
    (an undecided trial is a timeout), the largest contact force of the F/T log, the subtasks
    the supervisor passed and, with a learned policy's `gates_trace` rows, the routing summary."""
    context, task, policy, monitor, supervisor = sim.context, sim.task, sim.policy, sim.monitor, sim.supervisor
    monitor_ctx = monitor.GetMyContextFromRoot(context)
    outcome = monitor.outcome(monitor_ctx, timed_out=True)
    if not outcome.success and outcome.failure == "undecided":
        outcome.failure = FAILURE_TIMEOUT
    times, wrench = sim.force_log.FindLog(context).sample_times(), sim.force_log.FindLog(context).data()
    max_force = float(np.max(np.linalg.norm(wrench[:3], axis=0))) if wrench.size else 0.0
    sup_ctx = supervisor.GetMyContextFromRoot(context)
    summary = {
        "task": task.name, "seed": sim.seed, "policy": policy if isinstance(policy, str) else getattr(policy, "name", "policy"),
        "perturb": sim.perturb, "success": bool(outcome.success), "failure": outcome.failure,
        "sim_time_s": round(float(context.get_time()), 3), "wall_time_s": round(wall_s, 3),
        "max_force_N": round(max_force, 3),
        # a policy without a transition head never advances the supervisor: nothing to count
        "subtasks_completed": (int(min(supervisor.GetOutputPort("subtask_index").Eval(sup_ctx)[0], len(task.subtasks)))
                               if _advances_subtasks(policy) else None),
        "subtasks_total": len(task.subtasks),
        "details": outcome.details,
    }
    if gates_trace and np.all(np.isfinite(np.array(gates_trace)[:, 2:5])):
        summary["details"]["routing"] = routing_summary(np.array(gates_trace))
    return summary


def run_episode(task_name: str, seed: int, policy: str | Any = "expert", perturb: str | None = None,
                cameras: bool = False, html: str | Path | None = None, record: bool = False,
                station_config: StationConfig | None = None, progress: Callable[[float, int, str], None] | None = None,
                time_limit_s: float | None = None,
                on_step: Callable[[float, dict], None] | None = None,
                action_noise: ActionNoiseConfig | None = None) -> EpisodeResult:
    """Runs one trial: `simulate_episode(make_episode_sim(...), progress, on_step)`.

    Returns its `EpisodeResult`: the summary (the scenario command's JSON) and, with `record`, its
    frames (for the dataset). The arguments are those of `make_episode_sim` and
    `simulate_episode`."""
    sim = make_episode_sim(task_name, seed, policy=policy, perturb=perturb, cameras=cameras, html=html,
                           record=record, station_config=station_config, time_limit_s=time_limit_s,
                           action_noise=action_noise)
    return simulate_episode(sim, progress=progress, on_step=on_step)


def _advances_subtasks(policy) -> bool:
    """Whether the agent drives the force-prompt supervisor: the demonstrators and the learned
    variants that predict s_t (pi0 and the other baselines without the head do not)."""
    if isinstance(policy, str):
        return True
    config = getattr(getattr(policy, "policy", None), "config", None)
    return bool(getattr(config, "predict_transition", True))




ROUTING_EXPERTS = COND_GROUPS
ROUTING_GROUPS = TOKEN_GROUPS
"""The rows of `EpisodeResult.gates_trace`' group gates (token groups) and their columns (experts)."""


def routing_summary(trace: np.ndarray) -> dict:
    """Mean routing weight of each expert in free space and in contact (the paper's claim: routing
    shifts from vision in free space to force in contact), over all tokens and, under `groups`,
    per token group ({group: {"<expert>_free", "<expert>_contact"}}; None where the group has no
    token or no frame). trace: `EpisodeResult.gates_trace` (older 5-column rows: no groups)."""
    contact = trace[:, 1] > CONTACT_FORCE_N
    out = {"frames_in_contact": int(contact.sum()), "frames_free": int((~contact).sum())}

    def mean(col, rows):
        vals = col[rows]
        vals = vals[np.isfinite(vals)]
        return round(float(vals.mean()), 4) if vals.size else None

    for j, name in enumerate(ROUTING_EXPERTS):
        out[f"{name}_free"] = mean(trace[:, 2 + j], ~contact)
        out[f"{name}_contact"] = mean(trace[:, 2 + j], contact)
    if trace.shape[1] >= 5 + 12:
        out["groups"] = {g: {f"{e}_{where}": mean(trace[:, 5 + 3 * i + j], rows)
                             for j, e in enumerate(ROUTING_EXPERTS)
                             for where, rows in (("free", ~contact), ("contact", contact))}
                         for i, g in enumerate(ROUTING_GROUPS)}
    return out
