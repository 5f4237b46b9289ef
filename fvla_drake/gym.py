"""The five tasks as Gymnasium environments, built on Drake's `pydrake.gym.DrakeGymEnv`.

    import gymnasium as gym
    import fvla_drake.gym                       # registers fvla_drake/<Task>-v0

    env = gym.make("fvla_drake/AssembleGears-v0")
    obs, info = env.reset(seed=1_000_000)       # the scene of `--seed 1000000`
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Ids: fvla_drake/PressBottle-v0, CleanVase-v0, CleanBoard-v0, RetrievePlate-v0, AssembleGears-v0.

- **Observation**: a `Dict` keyed by the dataset's feature names, the values a policy trained on
  the dataset reads in the closed loop (`fvla_drake.systems.external_policy.ExternalPolicy`):
  `observation.images.<left|right|wrist>` (H x W x 3 uint8, Gymnasium's image layout; the
  dataset's videos decode to the same pixels as 3 x H x W), `observation.state` (8),
  `observation.force` (6), `observation.force_history` (180: 30 samples x [fx..tz], the v2
  dataset's flat layout), `observation.prompt_time` (1, s), `force_prompt` and `task` (text).
- **Action**: a `Dict` of the dataset's `action` (14: [dp (3, m, in W), dq (4, wxyz),
  target contact wrench (6, N / Nm, in S), gripper target (1, m)], relative to the
  observation's state, as the dataset stores it) and `transition` (1: s_t in [0, 1], which drives
  the ForcePromptSupervisor as in the paper; 0 never advances the force prompt). One step is one
  action step (0.1 s), executed by the same set-point interpolator and hybrid controller as every
  scenario. A bare 14-vector is taken as the action with s_t = 0.
- **Reward**: task progress, in [0, 1] over an episode: half for the subtasks the supervisor has
  passed (Δ subtasks / subtasks), half on the step the task's own success check decides success.
- **Termination**: `terminated` on a failure the task's monitor decides (overload, dropped
  object...) or when success has held for `SUCCESS_GRACE_S`, as a closed-loop trial ends;
  `truncated` at the task's time limit. `info`: `failure` (None while undecided), `success`,
  `subtask_index`, and, on the last step, `summary` (the scenario command's JSON).
- `reset(seed=s)` draws the scene of `--seed s` (a new diagram per reset: the scene's objects are
  part of the plant); `render()` returns the three camera views side by side; with `html=PATH`
  the Meshcat replay of the last episode is written on `close()` (or the next `reset`).

The monitor reads privileged simulator state to judge the episode; no observation does.
"""

from __future__ import annotations

import string
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pydrake.gym import DrakeGymEnv

from fvla_drake.config import (GRIPPER_MAX_OPENING_M, RATES, CameraConfig, ControllerConfig, StationConfig,
                               task_cameras)
from fvla_drake.tasks import get_task

ENV_IDS = {
    "press_bottle": "fvla_drake/PressBottle-v0",
    "clean_vase": "fvla_drake/CleanVase-v0",
    "clean_board": "fvla_drake/CleanBoard-v0",
    "retrieve_plate": "fvla_drake/RetrievePlate-v0",
    "assemble_gears": "fvla_drake/AssembleGears-v0",
}
"""The registered environment of each task."""

STEP_OFFSET_S = 1e-3
"""Each step starts this long after an action-step instant, as the PolicySystem's update does:
the cameras have sampled, the command is latched at the start of the step."""
TEXT_CHARSET = string.printable
TEXT_MAX_LENGTH = 256
MAX_DP_M = 0.5
"""Bound of the action space's position offsets, m (the controller clamps its error at 5 cm)."""


def _action_bounds(config: ControllerConfig) -> tuple[np.ndarray, np.ndarray]:
    high = np.concatenate([[MAX_DP_M] * 3, [1.0] * 4, [config.overload_force_N] * 3,
                           [config.overload_torque_Nm] * 3, [GRIPPER_MAX_OPENING_M]]).astype(np.float32)
    low = -high.copy()
    low[13] = 0.0
    return low, high


class _Agent:
    """What `make_episode_sim` takes as a learned policy: builds the ExternalPolicy slot."""

    name = "gym"

    def __init__(self, transition_threshold: float | None):
        if transition_threshold is not None:
            from fvla_drake.systems.policy_system import PolicyExecutionConfig
            self.execution = PolicyExecutionConfig(transition_threshold=float(transition_threshold))
            self.execution.validate()

    def make_system(self, task, station):
        from fvla_drake.systems.external_policy import ExternalPolicy
        pose0 = station.model.ee_pose(np.asarray(station.config.initial_q))
        return ExternalPolicy(task.prompt, pose0, station.config.initial_gripper_opening,
                              camera_names=station.camera_names)


class FvlaDrakeEnv(DrakeGymEnv):
    """One task of the benchmark as a Gymnasium environment (see the module docstring).

    Args:
        task: a task name (`fvla_drake.tasks.TASK_NAMES`).
        cameras: the station's cameras (default: the task's benchmark cameras, `task_cameras`;
            a checkpoint's own with `LoadedPolicy.cameras(task)`).
        perturb: one of the task's opt-in perturbations, or None.
        time_limit_s: the episode's limit of simulated time (default: the task's).
        transition_threshold: the supervisor's s_t threshold (default: the supervisor's).
        html: write the Meshcat replay of each episode here (on `close()` or the next reset).
        render_mode: "rgb_array" (the only mode) or None.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(RATES.frame_hz)}
    _METADATA = (("render_modes", ("rgb_array",)), ("render_fps", int(RATES.frame_hz)))

    def __init__(self, task: str, cameras: list[CameraConfig] | None = None, perturb: str | None = None,
                 time_limit_s: float | None = None, transition_threshold: float | None = None,
                 html: str | Path | None = None, render_mode: str | None = "rgb_array"):
        if task not in ENV_IDS:
            raise ValueError(f"unknown task '{task}'; the environments are {', '.join(ENV_IDS)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self._task_name = task
        self._task = get_task(task)
        self._cameras = list(cameras) if cameras is not None else task_cameras(task)
        if not self._cameras:
            raise ValueError("the environment needs at least one camera (its observation holds the images)")
        self._perturb = perturb
        self._time_limit = float(time_limit_s or self._task.time_limit_s)
        self._agent = _Agent(transition_threshold)
        self._html = Path(html) if html is not None else None
        self._sim = None
        self._closed = False
        base = StationConfig(cameras=self._cameras)
        low, high = _action_bounds(base.controller)
        action_space = spaces.Dict({
            "action": spaces.Box(low, high, (14,), np.float32),
            "transition": spaces.Box(0.0, 1.0, (1,), np.float32),
        })
        text = spaces.Text(TEXT_MAX_LENGTH, min_length=0, charset=TEXT_CHARSET)
        obs = {}
        for c in self._cameras:
            obs[f"observation.images.{c.name}"] = spaces.Box(0, 255, (c.height, c.width, 3), np.uint8)
        obs["observation.state"] = spaces.Box(-np.inf, np.inf, (8,), np.float32)
        obs["observation.force"] = spaces.Box(-np.inf, np.inf, (6,), np.float32)
        obs["observation.force_history"] = spaces.Box(-np.inf, np.inf, (6 * RATES.force_samples_per_frame,), np.float32)
        obs["observation.prompt_time"] = spaces.Box(0.0, np.inf, (1,), np.float32)
        obs["force_prompt"] = text
        obs["task"] = text
        self.metadata = {}       # DrakeGymEnv rewrites metadata in place: let it write this one
        super().__init__(simulator=self._make_simulator, time_step=1.0 / RATES.frame_hz,
                         action_space=action_space, observation_space=spaces.Dict(obs),
                         reward=lambda system, context: 0.0, action_port_id="command",
                         observation_port_id="observation", render_mode="human")
        self.metadata = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self._METADATA}
        self.render_mode = render_mode
        self._seed_for_build = None

    # --- building one episode -------------------------------------------------------------------
    def _make_simulator(self, generator=None):
        from fvla_drake.tasks.runner import make_episode_sim
        config = StationConfig(cameras=self._cameras)
        self._sim = make_episode_sim(self._task_name, self._seed_for_build, policy=self._agent, perturb=self._perturb,
                                     html=self._html, station_config=config, time_limit_s=self._time_limit,
                                     export_agent_inputs=("command", "command_transition"),
                                     export_agent_outputs=("observation",))
        return self._sim.simulator

    def _setup(self):
        system = self.simulator.get_system()
        self.action_port = system.GetInputPort("command")
        self._transition_port = system.GetInputPort("command_transition")
        self.observation_port = system.GetOutputPort("observation")
        self.render_rgb_port = None

    def _finish_replay(self) -> None:
        if self._sim is not None and self._sim.html is not None and self._sim.replay is not None:
            self._sim.write_html()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Builds the scene of `seed` (drawn from the environment's generator when None) and runs
        the first `STEP_OFFSET_S` of it; returns the first observation and info."""
        if options:
            raise ValueError(f"reset takes no options, got {sorted(options)}")
        if self._closed:
            raise RuntimeError("the environment is closed; make a new one")
        gym.Env.reset(self, seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self._finish_replay()
        self._seed_for_build = int(seed)
        self.simulator = self._make_simulator()
        self._setup()
        context = self.simulator.get_mutable_context()
        self.action_port.FixValue(context, np.zeros(14))
        self._transition_port.FixValue(context, np.zeros(1))
        self.action_port.FixValue(context, self._hold_command())
        if self._sim.replay is not None:
            self._sim.replay.start()
        self._wall0 = time.perf_counter()
        self.simulator.AdvanceTo(STEP_OFFSET_S)
        self._decided_at = None
        self._progress = 0.0
        self._done = False
        self._steps = 0
        return self._observation(), self._info(final=False)

    def _hold_command(self) -> np.ndarray:
        """The relative command that holds the start pose with the start opening (no motion)."""
        hold = np.zeros(14)
        hold[3] = 1.0
        hold[13] = self._sim.config.initial_gripper_opening
        return hold

    def _observation(self) -> dict[str, Any]:
        obs = dict(self.observation_port.Eval(self.simulator.get_context()))
        return obs

    def _subtask_index(self) -> int:
        sup = self._sim.supervisor
        ctx = sup.GetMyContextFromRoot(self.simulator.get_context())
        return int(min(sup.GetOutputPort("subtask_index").Eval(ctx)[0], len(self._task.subtasks)))

    def _info(self, final: bool) -> dict[str, Any]:
        monitor = self._sim.monitor
        mctx = monitor.GetMyContextFromRoot(self.simulator.get_context())
        decided = monitor.decided(mctx)
        out = monitor.outcome(mctx) if decided else None
        info = {"success": bool(out.success) if out is not None else False,
                "failure": (None if out is None or out.success else out.failure),
                "subtask_index": self._subtask_index(), "sim_time_s": float(self.simulator.get_context().get_time())}
        if final:
            from fvla_drake.tasks.runner import episode_summary
            info["summary"] = episode_summary(self._sim, time.perf_counter() - self._wall0)
            info["failure"] = None if info["summary"]["success"] else info["summary"]["failure"]
            info["success"] = bool(info["summary"]["success"])
        return info

    def _parse_action(self, action) -> tuple[np.ndarray, float]:
        if isinstance(action, dict):
            missing = {"action", "transition"} - set(action)
            if missing:
                raise ValueError(f"the action dict lacks {sorted(missing)}; it holds 'action' (14) and 'transition' (1)")
            a, s_t = action["action"], action["transition"]
        else:
            a, s_t = action, 0.0
        a = np.asarray(a, dtype=np.float64).reshape(-1)
        s = np.asarray(s_t, dtype=np.float64).reshape(-1)
        if a.shape != (14,):
            raise ValueError(f"the action must have 14 entries (the dataset's hybrid action), got shape {a.shape}")
        if s.shape != (1,):
            raise ValueError(f"the transition must be one number, got shape {s.shape}")
        if not np.all(np.isfinite(a)) or not np.isfinite(s[0]):
            raise ValueError(f"the action has non-finite entries: {a.tolist()}, transition {s.tolist()}")
        if not 0.0 <= s[0] <= 1.0:
            raise ValueError(f"the transition s_t must be in [0, 1], got {s[0]}")
        return a, float(s[0])

    def step(self, action):
        """Executes one action step (0.1 s); returns (observation, reward, terminated, truncated, info)."""
        if self._sim is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset()")
        a, s_t = self._parse_action(action)
        context = self.simulator.get_mutable_context()
        self.action_port.FixValue(context, a)
        self._transition_port.FixValue(context, np.array([s_t]))
        t = context.get_time() + self.time_step
        self.simulator.AdvanceTo(t)
        self._steps += 1
        monitor = self._sim.monitor
        mctx = monitor.GetMyContextFromRoot(context)
        terminated = False
        if monitor.decided(mctx):
            out = monitor.outcome(mctx)
            if not out.success:
                terminated = True
            else:
                if self._decided_at is None:
                    self._decided_at = t
                terminated = t - self._decided_at >= _success_grace_s() - 1e-9
        truncated = not terminated and t >= self._time_limit + STEP_OFFSET_S - 1e-9
        progress = 0.5 * self._subtask_index() / len(self._task.subtasks) + (0.5 if self._decided_at is not None else 0.0)
        reward = float(progress - self._progress)
        self._progress = progress
        self._done = terminated or truncated
        return self._observation(), reward, bool(terminated), bool(truncated), self._info(final=self._done)

    def render(self):
        """The camera views side by side (H x sum(W) x 3 uint8), or None without a render mode."""
        if self.render_mode is None:
            return None
        if self._sim is None:
            raise RuntimeError("call reset() before render()")
        obs = self._observation()
        views = [obs[f"observation.images.{c.name}"] for c in self._cameras]
        height = max(v.shape[0] for v in views)
        views = [np.pad(v, ((0, height - v.shape[0]), (0, 0), (0, 0))) for v in views]
        return np.concatenate(views, axis=1)

    def close(self):
        """Writes the last episode's replay (with `html`) and releases the simulator."""
        if not self._closed:
            self._finish_replay()
            self._closed = True
        self._sim = None
        self.simulator = None


class EnvPolicy:
    """A loaded checkpoint (`fvla_drake.policy_runtime.load_policy_for_scenarios`) acting on this
    environment's observations as the closed loop's `PolicySystem` acts on its ports: a chunk
    every `replan_every` steps and on a force-prompt change, s_t on every step between chunks
    (variants with the head or the MoE), the chunk's targets held absolute from the state it was
    predicted at and handed to the environment relative to each step's state.

        policy = EnvPolicy(load_policy_for_scenarios("forcevla2"))
        env = gym.make("fvla_drake/PressBottle-v0", cameras=policy.cameras("press_bottle"),
                       transition_threshold=policy.transition_threshold)
        obs, info = env.reset(seed=1_000_000); policy.reset()
        while True:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            if terminated or truncated: break

    The checkpoint's execution settings hold (`replan_every`, the temporal ensemble...). Not
    supported (ValueError): ACP's admittance execution (evaluate ACP with `fvla_drake.eval`).
    """

    def __init__(self, loaded):
        ex = loaded.execution
        ex.validate()
        if loaded.variant == "acp":
            raise ValueError("EnvPolicy does not run ACP's admittance execution; evaluate ACP with fvla_drake.eval")
        self.loaded = loaded
        self._policy = loaded.policy
        self._exec = ex
        config = self._policy.config
        self._history = bool(getattr(config, "uses_force_history", False))
        self._heads_per_step = bool(config.predict_transition or config.cross_moe)
        self.reset()

    @property
    def transition_threshold(self) -> float:
        return float(self._exec.transition_threshold)

    def cameras(self, task: str):
        """The cameras the checkpoint was trained with (pass them to `gym.make`)."""
        return self.loaded.cameras(task)

    def reset(self) -> None:
        """Forget the last episode (call after each `env.reset`)."""
        self._chunks = []
        self._chunk_prompt = None
        self._step = 0
        self._since_replan = 0
        self._inferences = 0
        self._transition = 0.0

    def _batch(self, obs: dict) -> dict:
        from fvla_drake.systems.policy_system import observation_batch
        images = {k.rsplit(".", 1)[1]: v for k, v in obs.items() if k.startswith("observation.images.")}
        history = np.asarray(obs["observation.force_history"], np.float32).reshape(-1, 6) if self._history else None
        return observation_batch(images, obs["observation.state"], obs["observation.force"], history, obs["task"],
                                 obs["force_prompt"], float(obs["observation.prompt_time"][0]))

    def __call__(self, obs: dict) -> dict[str, np.ndarray]:
        import torch
        from fvla_drake.data.generate import relative_action
        from fvla_drake.policy.labels import chunk_to_absolute
        from fvla_drake.systems.policy_system import chunk_entries, hybrid_targets
        prompt = obs["force_prompt"]
        state = np.asarray(obs["observation.state"], np.float32)
        ex, k = self._exec, self._step
        replan = (ex.temporal_ensemble or not self._chunks or self._since_replan >= ex.replan_every
                  or (ex.replan_on_prompt_change and prompt != self._chunk_prompt))
        if replan:
            self._since_replan, self._chunk_prompt = 0, prompt
            gen = torch.Generator().manual_seed(ex.seed * 1_000_003 + self._inferences)
            with torch.no_grad():
                pred = self._policy.predict_action_chunk(self._batch(obs), generator=gen)
            self._inferences += 1
            self._chunks.append((k, chunk_to_absolute(pred["action"][0].numpy(), state)))
            keep = 1 if not ex.temporal_ensemble else int(np.ceil(3.0 / max(ex.ensemble_decay, 1e-3)))
            self._chunks = [c for c in self._chunks if k - c[0] < len(c[1]["gripper"])][-keep:]
            self._transition = float(pred["transition"][0])
        elif self._exec.transition_every_step and self._heads_per_step:
            self._transition = float(self._policy.predict_transition(self._batch(obs))["transition"][0])
        self._since_replan += 1
        self._step += 1
        target = hybrid_targets(*chunk_entries(self._chunks, k, ex.temporal_ensemble, ex.ensemble_decay))
        target[13] = float(np.clip(target[13], 0.0, GRIPPER_MAX_OPENING_M))
        action = relative_action(target[None], state[None, 0:3], state[None, 3:7])[0]
        if not np.all(np.isfinite(action)):           # as the PolicySystem: hold where it is
            action = np.concatenate([np.zeros(3), [1.0, 0.0, 0.0, 0.0], np.zeros(6), [state[7]]])
        # float64, as the closed loop computes the targets (the Box's float32 would round them)
        return {"action": action,
                "transition": np.array([min(max(self._transition, 0.0), 1.0)], np.float32)}


def _success_grace_s() -> float:
    from fvla_drake.tasks.runner import SUCCESS_GRACE_S
    return SUCCESS_GRACE_S


def register_envs() -> None:
    """Registers every task's environment with Gymnasium (done on import; repeat calls are no-ops)."""
    for task, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="fvla_drake.gym:FvlaDrakeEnv", kwargs={"task": task},
                         disable_env_checker=False)


register_envs()
