"""The scripted hybrid force-position demonstrator: motion primitives and the expert system.

The paper's demonstrations come from a human teleoperating with force feedback. Ours come from
a privileged state machine per task: each task writes its plan as a list of steps, each step a
motion primitive bound to one of the task's subtasks. Primitives read what an operator with
force feedback would use (the TCP pose, the sensed contact wrench, the gripper opening) and,
where the task says so, privileged object poses (an operator sees the scene). Hidden physical
parameters (a stiffness, a buried plate's place, a key's angle) are never read: they are found
through force, as the paper's operators find them.

Every primitive moves the pose target at bounded speed each action step (10 Hz), so that the
recorded actions are ones a policy at the same rate can reproduce.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import pinocchio as pin
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from fvla_drake.assets.make_rizon4s_urdf import FINGER_SIZE, GRIPPER_BASE_SIZE, TCP_Z
from fvla_drake.config import RATES, ControllerConfig
from fvla_drake.robot_model import matrix_to_quat_wxyz, quat_wxyz_to_matrix

FORCE_AXIS_THRESHOLD_N = ControllerConfig().force_axis_threshold_N
EXPERT_OFFSET_S = 1e-3
"""The expert and the policy run 1 ms after each camera sample, so they see that frame."""
COMMAND_OFFSET_S = 2e-3
"""The interpolator and the supervisor read the action 1 ms after it is computed."""

PAD_BELOW_TCP = GRIPPER_BASE_SIZE[2] + FINGER_SIZE[2] - TCP_Z
"""m: the finger pads' lower ends lie this far below the TCP (the URDF's gripper base and finger
lengths less the TCP offset: 1 cm, 0.010000000000000009 in floating point)."""
PAD_BELOW_TCP_ROUNDED = 0.01
"""The same 1 cm as the literal that press_bottle and assemble_gears plan with. It differs from
PAD_BELOW_TCP in the last bits, so those tasks keep it: the same seed gives the same episodes,
byte for byte, as before the constant was shared."""
TOOL_DOWN_R = np.diag([-1.0, 1.0, -1.0])
"""R_WE of a tool pointing straight down, fingers closing along W y (the home pose's rotation)."""


def rz(theta: float) -> np.ndarray:
    """The rotation by `theta` rad about z, as a 3 x 3 array (RotationMatrix.MakeZRotation's)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tool_down_pose(p, yaw: float) -> np.ndarray:
    """[p, q_WE]: the tool pointing down at p, turned by `yaw` about W z (yaw 0: TOOL_DOWN)."""
    return np.concatenate([np.asarray(p, dtype=float), matrix_to_quat_wxyz(rz(yaw) @ TOOL_DOWN_R)])


def arm_stiffness(station) -> float:
    """The arm's pose stiffness along the tool axis, N/m (the controller's kp_pose z)."""
    return station.config.controller.kp_pose[2]


def position_press_depth(force_N: float, arm_stiffness_N_per_m: float, surface_stiffness_N_per_m: float | None = None) -> float:
    """How far beyond the surface a position-only press sets its target to press with `force_N`:
    the arm's impedance (and, when given, the surface's assumed stiffness) in series. This is
    what the position-only demonstrators do with nominal values in place of the hidden ones."""
    depth = force_N / arm_stiffness_N_per_m
    if surface_stiffness_N_per_m is not None:
        depth = force_N / surface_stiffness_N_per_m + depth
    return depth


def raised(pose: np.ndarray, dz: float) -> np.ndarray:
    """A copy of `pose` raised by dz along W z."""
    out = np.array(pose, dtype=float)
    out[2] += dz
    return out


@dataclass
class Obs:
    """What the expert sees at one action step."""

    t: float
    ee_pose: np.ndarray
    wrench: np.ndarray
    """Contact wrench in S (F/T sensor, tool weight removed)."""
    gripper: float
    poses: dict[str, RigidTransform]
    """Privileged object poses by body name (what an operator sees)."""

    @property
    def p(self) -> np.ndarray:
        return self.ee_pose[:3]

    @property
    def R(self) -> np.ndarray:
        return quat_wxyz_to_matrix(self.ee_pose[3:])

    def force_along_tool(self) -> float:
        """The pressing force along the tool axis, N (positive when pressing: -fz in S)."""
        return float(-self.wrench[2])


@dataclass
class Command:
    pose: np.ndarray
    wrench: np.ndarray = field(default_factory=lambda: np.zeros(6))
    gripper: float | None = None


class Primitive:
    """One motion primitive. `step` returns the command of this action step and whether done."""

    goal: np.ndarray | None = None
    """The pose this primitive ends at, when known (for the transition label)."""

    def start(self, obs: Obs, target: np.ndarray) -> None:
        """Called once, with the current pose target, before the first step."""

    def step(self, obs: Obs, target: np.ndarray, dt: float) -> tuple[Command, bool]:
        raise NotImplementedError


def _advance_pose(current: np.ndarray, goal: np.ndarray, max_lin: float, max_ang: float) -> tuple[np.ndarray, bool]:
    """Moves `current` towards `goal` by at most max_lin m and max_ang rad; returns (pose, reached)."""
    dp = goal[:3] - current[:3]
    dist = float(np.linalg.norm(dp))
    R0, R1 = quat_wxyz_to_matrix(current[3:]), quat_wxyz_to_matrix(goal[3:])
    w = pin.log3(R1 @ R0.T)
    ang = float(np.linalg.norm(w))
    s = 1.0
    if dist > max_lin:
        s = min(s, max_lin / dist)
    if ang > max_ang:
        s = min(s, max_ang / ang)
    p = current[:3] + s * dp
    R = pin.exp3(s * w) @ R0
    return np.concatenate([p, matrix_to_quat_wxyz(R)]), s >= 1.0


class MoveTo(Primitive):
    """Free-space motion to a pose at bounded speed (m/s, rad/s), position control on all axes."""

    def __init__(self, goal, speed: float = 0.15, ang_speed: float = 0.8, tol: float = 0.004,
                 gripper: float | None = None, settle_s: float = 0.0):
        self.goal = np.asarray(goal, dtype=float)
        self.speed, self.ang_speed, self.tol, self.gripper, self.settle_s = speed, ang_speed, tol, gripper, settle_s
        self._reached_at = None

    def step(self, obs, target, dt):
        pose, reached = _advance_pose(target, self.goal, self.speed * dt, self.ang_speed * dt)
        close = np.linalg.norm(obs.p - self.goal[:3]) < self.tol
        if reached and close and self._reached_at is None:
            self._reached_at = obs.t
        done = self._reached_at is not None and obs.t - self._reached_at >= self.settle_s
        return Command(pose, gripper=self.gripper), done


class Gripper(Primitive):
    """Open or close the gripper and wait for it (holding the pose and wrench target)."""

    def __init__(self, opening: float, wait_s: float = 0.8, wrench=None):
        self.opening, self.wait_s = opening, wait_s
        self.wrench = np.zeros(6) if wrench is None else np.asarray(wrench, dtype=float)
        self._t0 = None

    def step(self, obs, target, dt):
        if self._t0 is None:
            self._t0 = obs.t
        return Command(target.copy(), self.wrench.copy(), self.opening), obs.t - self._t0 >= self.wait_s


class GuardedMove(Primitive):
    """Move along a world direction at low speed until the sensed pressing force exceeds
    `threshold` N (contact found), under position control. Fails (never done) past `max_travel`:
    then `exhausted` is True and the plan may react."""

    def __init__(self, direction, speed: float = 0.02, threshold: float = 2.0, max_travel: float = 0.15,
                 axis_force: Callable[[Obs], float] | None = None):
        d = np.asarray(direction, dtype=float)
        self.direction = d / np.linalg.norm(d)
        self.speed, self.threshold, self.max_travel = speed, threshold, max_travel
        self.axis_force = axis_force or (lambda o: o.force_along_tool())
        self._start = None
        self.exhausted = False
        self.contact_pose: np.ndarray | None = None

    def start(self, obs, target):
        self._start = target[:3].copy()

    def step(self, obs, target, dt):
        if self.axis_force(obs) > self.threshold:
            self.contact_pose = obs.ee_pose.copy()
            hold = obs.ee_pose.copy()
            hold[3:] = target[3:]
            return Command(hold), True
        pose = target.copy()
        travelled = float(np.dot(pose[:3] - self._start, self.direction))
        if travelled < self.max_travel:
            pose[:3] = pose[:3] + self.direction * self.speed * dt
        else:
            self.exhausted = True
        return Command(pose), False


class PressHold(Primitive):
    """Force control along the tool axis with `force` N, position control on the other axes,
    until the force has been inside +-`tolerance` for `hold_s` seconds."""

    def __init__(self, force: float, hold_s: float = 1.5, tolerance: float = 2.0, ramp_s: float = 0.6,
                 timeout_s: float = 8.0):
        self.force, self.hold_s, self.tol, self.ramp_s, self.timeout_s = force, hold_s, tolerance, ramp_s, timeout_s
        self._t0 = None
        self._inside_since = None

    def step(self, obs, target, dt):
        if self._t0 is None:
            self._t0 = obs.t
        elapsed = obs.t - self._t0
        f = self.force * min(1.0, (elapsed + dt) / self.ramp_s) if self.ramp_s > 0 else self.force
        wrench = np.array([0, 0, -f, 0, 0, 0])
        err = abs(obs.force_along_tool() - self.force)
        if elapsed >= self.ramp_s and err < self.tol:
            if self._inside_since is None:
                self._inside_since = obs.t
        else:
            self._inside_since = None
        pose = target.copy()
        done = self._inside_since is not None and obs.t - self._inside_since >= self.hold_s
        return Command(pose, wrench), done or elapsed > self.timeout_s

    def dwell_fraction(self, t: float) -> float:
        if self._inside_since is None:
            return 0.0
        return min(1.0, (t - self._inside_since) / self.hold_s)


class ForcePath(Primitive):
    """Slide through waypoints (positions in W) pressing with `force` N along the tool axis
    (force-controlled), position-controlled along the path; the tool orientation of each
    waypoint is followed. Done at the last waypoint."""

    def __init__(self, waypoints: Sequence[np.ndarray], force: float, speed: float = 0.05, ang_speed: float = 0.5):
        self.waypoints = [np.asarray(w, dtype=float) for w in waypoints]
        self.goal = self.waypoints[-1]
        self.force, self.speed, self.ang_speed = force, speed, ang_speed
        self._i = 0

    def step(self, obs, target, dt):
        last = self._i == len(self.waypoints) - 1
        goal = self.waypoints[self._i]
        pose, reached = _advance_pose(target, goal, self.speed * dt, self.ang_speed * dt)
        if reached and not last:
            self._i += 1
        return Command(pose, np.array([0, 0, -self.force, 0, 0, 0])), reached and last


@dataclass
class Step:
    """One step of a plan: a primitive bound to a subtask. `make(obs, memory)` builds the
    primitive when the step starts, so it can use what earlier steps found."""

    subtask: int
    make: Callable[[Obs, "ExpertMemory"], Primitive]
    label: str = ""
    perturbable: bool = True
    """Whether data generation's action noise (`systems.action_noise`) may perturb this step's
    motion: False for motions whose outcome depends on the exact path through a medium (the
    sand search of retrieve_plate), where an offset changes what the demonstration finds."""


@dataclass
class Phase:
    """One state of a demonstrator's state machine: `steps`, run in order, then (unless the
    phase is final) `decide(obs, memory)` picks the next phase from what they found. A plan
    given as a list of steps is one final phase.

    The decision takes no time of its own beyond one zero-length step of the phase's subtask:
    it runs in the action step the phase's last step finished in (or, when that step opened a
    new subtask, in the next one), holding the pose target, and the next phase's first step
    starts at once if it continues the same subtask."""

    name: str
    steps: list[Step]
    decide: Callable[[Obs, "ExpertMemory"], "Phase"] | None = None


@dataclass
class ExpertMemory:
    """The demonstrator's state (the ScriptedExpert's abstract state)."""

    phase: Phase
    index: int = 0
    """The step of `phase` to run next; len(phase.steps) is its decision."""
    primitive: Primitive | None = None
    target: np.ndarray | None = None
    subtask: int = 0
    done: bool = False
    gripper: float = 0.0
    """The gripper opening last commanded, m."""
    subtask_goal: np.ndarray | None = None
    found: Any = None
    """What a task's demonstrator has found so far (its own typed record; None for a fixed plan)."""
    perturbable: bool = True
    """The running step's `Step.perturbable`."""


class _Decision(Primitive):
    """The zero-length step that ends a phase: runs its `decide` and holds the pose target."""

    def __init__(self, decide: Callable[[Obs, ExpertMemory], Phase], memory: ExpertMemory):
        self.decide, self.memory = decide, memory

    def step(self, obs, target, dt):
        self.memory.phase = self.decide(obs, self.memory)
        self.memory.index = -1                     # the loop's increment: the new phase's first step
        return Command(target.copy()), True


class ScriptedExpert(LeafSystem):
    """Runs a task's plan at the action rate and outputs the hybrid action.

    @system
    name: ScriptedExpert
    input_ports:
    - ee_pose          (7)
    - contact_wrench   (6: N, Nm in S)
    - gripper_opening  (1: m)
    - body_poses       (abstract: privileged object poses, as an operator sees them)
    output_ports:
    - action           (14: absolute [target pose (7), target contact wrench in S (6), gripper (1)])
    - transition       (1: 1.0 at the step a subtask completes, else 0: drives the supervisor)
    - label            (10: [subtask goal p (3), q (4), n, m, dwell fraction]: for s_hat_t)
    - done             (1: 1 once the plan has finished)
    - perturbable      (1: the running step's `Step.perturbable`, for the action noise)
    @endsystem

    Rate: an unrestricted periodic update at the action rate (10 Hz) with offset
    EXPERT_OFFSET_S, so it sees the camera frame of that instant; outputs are held between steps.

    `plan` is a list of steps (a fixed plan) or the first `Phase` of a state machine; `found`
    is the initial value of `ExpertMemory.found` (copied into each context).
    """

    def __init__(self, plan: list[Step] | Phase, subtasks, body_names: dict[str, int], initial_pose: np.ndarray,
                 initial_gripper: float, rate_hz: float = RATES.frame_hz, found: Any = None):
        super().__init__()
        phase = plan if isinstance(plan, Phase) else Phase("plan", list(plan))
        self._subtasks = subtasks
        self._body_names = dict(body_names)
        self._dt = 1.0 / rate_hz
        self._ee = self.DeclareVectorInputPort("ee_pose", 7)
        self._wrench = self.DeclareVectorInputPort("contact_wrench", 6)
        self._grip = self.DeclareVectorInputPort("gripper_opening", 1)
        self._poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        pose0 = np.asarray(initial_pose, dtype=float)
        out0 = np.concatenate([pose0, np.zeros(6), [initial_gripper], [0.0], pose0, [0.0, 1.0, 0.0], [0.0], [1.0]])
        self._out = self.DeclareDiscreteState(out0)
        self._memory = self.DeclareAbstractState(AbstractValue.Make(
            ExpertMemory(phase=phase, target=pose0.copy(), gripper=initial_gripper, found=found)))
        self.DeclareVectorOutputPort("action", 14, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[:14]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("transition", 1, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[14:15]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("label", 10, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[15:25]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("done", 1, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[25:26]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclareVectorOutputPort("perturbable", 1, lambda c, o: o.SetFromVector(c.get_discrete_state(self._out).get_value()[26:27]),
                                     {self.discrete_state_ticket(self._out)})
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._dt, EXPERT_OFFSET_S, self._update)

    def memory(self, context) -> ExpertMemory:
        return context.get_abstract_state(self._memory).get_value()

    @staticmethod
    def _next_step(mem: ExpertMemory) -> Step | None:
        """The step to start next: the phase's, its decision (of the subtask running), or None
        once a final phase is over."""
        steps = mem.phase.steps
        if mem.index < len(steps):
            return steps[mem.index]
        if mem.index == len(steps) and mem.phase.decide is not None:
            decide = mem.phase.decide
            return Step(mem.subtask, lambda o, m: _Decision(decide, m), f"{mem.phase.name}: decide")
        return None

    def _observe(self, context) -> Obs:
        all_poses = self._poses.Eval(context)
        poses = {name: all_poses[i] for name, i in self._body_names.items()}
        return Obs(t=context.get_time(), ee_pose=np.array(self._ee.Eval(context)),
                   wrench=np.array(self._wrench.Eval(context)), gripper=float(self._grip.Eval(context)[0]), poses=poses)

    def _update(self, context, state) -> None:
        mem: ExpertMemory = state.get_mutable_abstract_state(self._memory).get_value()
        out = state.get_mutable_discrete_state(self._out).get_mutable_value()
        obs = self._observe(context)
        transition = 0.0
        command = None
        finished_hold = False
        while not mem.done:
            if mem.primitive is None:
                step = self._next_step(mem)
                if step is None:
                    mem.done = True
                    transition = 1.0 if mem.subtask < len(self._subtasks) else transition
                    mem.subtask = len(self._subtasks)
                    break
                if step.subtask != mem.subtask:
                    transition = 1.0
                    mem.subtask = step.subtask
                    mem.subtask_goal = None
                mem.primitive = step.make(obs, mem)
                mem.primitive.start(obs, mem.target)
                mem.perturbable = step.perturbable
            command, finished = mem.primitive.step(obs, mem.target, self._dt)
            if finished:
                finished_hold = finished_hold or isinstance(mem.primitive, PressHold)
                if mem.primitive.goal is not None:
                    mem.subtask_goal = np.asarray(mem.primitive.goal, dtype=float)
                mem.primitive = None
                mem.index += 1
                if transition:
                    break
                # start the next step in the same action step only if it is the same subtask
                following = self._next_step(mem)
                if following is not None and following.subtask == mem.subtask:
                    mem.target = command.pose
                    if command.gripper is not None:
                        mem.gripper = command.gripper
                    continue
            break
        if command is None:
            command = Command(mem.target.copy(), np.asarray(out[7:13]).copy(), None)
        # Along force-controlled tool axes the position target follows the measured pose, so a
        # later switch back to position control starts where the tool is (bumpless).
        R = quat_wxyz_to_matrix(command.pose[3:])
        for i in range(3):
            if abs(command.wrench[i]) > FORCE_AXIS_THRESHOLD_N:
                axis = R[:, i]
                command.pose[:3] = command.pose[:3] + axis * float(axis @ (obs.p - command.pose[:3]))
        mem.target = command.pose
        if command.gripper is not None:
            mem.gripper = command.gripper
        goal = mem.subtask_goal
        if goal is None and mem.primitive is not None and mem.primitive.goal is not None:
            goal = mem.primitive.goal
        if goal is None:
            goal = obs.ee_pose
        sub = self._subtasks[min(mem.subtask, len(self._subtasks) - 1)]
        if isinstance(mem.primitive, PressHold):
            dwell = mem.primitive.dwell_fraction(obs.t)
        else:
            dwell = 1.0 if (sub.dwell_s == 0 or finished_hold) else 0.0
        out[:7] = command.pose
        out[7:13] = command.wrench
        out[13] = mem.gripper
        out[14] = transition
        out[15:22] = np.asarray(goal, dtype=float)[:7]
        out[22:24] = sub.force_range_N
        out[24] = dwell
        out[25] = 1.0 if mem.done else 0.0
        out[26] = 1.0 if mem.perturbable else 0.0


class SurfacePath(Primitive):
    """Slide through every waypoint (poses [p, q wxyz] in W) at bounded speed, pressing with
    `force` N along the tool axis (force-controlled), position-controlled along the path; the
    tool orientation of each waypoint is followed. `force` = 0 gives pure position control along
    the whole path (a position-only plan). The force target ramps in over `ramp_s` (0: at once,
    the controller's set-point slew bounds the rate anyway), never below the axis threshold.

    Progress along the path is measured in the plane normal to the tool axis when the force axis
    is active: the pose target's component along that axis follows the measured tool (see
    ScriptedExpert), so a waypoint's height on the force axis is never waited for (a surface
    tilted from the plan would otherwise hold the path at a waypoint for ever). Done once the
    last waypoint has been reached: unlike ForcePath, the final segment is travelled too."""

    def __init__(self, waypoints: Sequence[np.ndarray], force: float, speed: float = 0.05, ang_speed: float = 0.5,
                 ramp_s: float = 0.0):
        self.waypoints = [np.asarray(w, dtype=float) for w in waypoints]
        if not self.waypoints:
            raise ValueError("SurfacePath needs at least one waypoint")
        self.goal = self.waypoints[-1]
        self.force, self.speed, self.ang_speed, self.ramp_s = float(force), speed, ang_speed, ramp_s
        self._i = 0
        self._t0 = None

    def step(self, obs, target, dt):
        if self._t0 is None:
            self._t0 = obs.t
        pressing = abs(self.force) > FORCE_AXIS_THRESHOLD_N
        goal = self.waypoints[self._i].copy()
        if pressing:
            axis = quat_wxyz_to_matrix(target[3:])[:, 2]
            goal[:3] = goal[:3] + axis * float(axis @ (target[:3] - goal[:3]))
        pose, reached = _advance_pose(target, goal, self.speed * dt, self.ang_speed * dt)
        done = False
        if reached:
            if self._i < len(self.waypoints) - 1:
                self._i += 1
            else:
                done = True
        if not pressing:
            return Command(pose), done
        elapsed = obs.t - self._t0
        f = self.force * min(1.0, (elapsed + dt) / self.ramp_s) if self.ramp_s > 0 else self.force
        f = math.copysign(max(abs(f), 1.5 * FORCE_AXIS_THRESHOLD_N), self.force)
        return Command(pose, np.array([0.0, 0.0, -f, 0.0, 0.0, 0.0])), done
