"""retrieve_plate's demonstrators: the sand probe, and the two plans.

The hybrid demonstrator (`PlateSearchPlan`) is an explicit state machine of `Phase`s (see
fvla_drake/tasks/expert.py): each phase is a short list of motion steps that ends in a decision,
which reads what the phase's probe found and picks the next phase. What the search has learned
lives in a typed `SearchRecord` (the expert memory's `found`), in the expert's context state:

    sweep lane k --plate felt--> second touch 0 --felt (or twice nothing)--> top touch
    sweep lane k --nothing--> sweep lane k+1, after the last lane: give up
    second touch 0 --nothing--> second touch 1
    top touch --edge felt--> grasp;  --nothing--> relocate
    grasp --a finger on the edge--> grasp (corrected from the torque), past the retries: give up
    grasp --fingers around the edge--> close --closed on nothing--> relocate
    close --holding--> pull --does not come--> relocate;  --carries the plate--> lift (final)
    relocate (past the retries: give up) --edge under the descending fingers--> grasp
    relocate --clear below--> find the face --found--> top touch (or grasp); --nothing--> give up
    give up (final): out of the sand

The position-only demonstrator (`NominalGraspPlan`) is one fixed phase at the nominal values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fvla_drake.assets.make_rizon4s_urdf import FINGER_SIZE, TCP_Z
from fvla_drake.tasks.expert import (PAD_BELOW_TCP, TOOL_DOWN_R, Command, ExpertMemory, Gripper, MoveTo, Obs, Phase,
                                     Primitive, Step, raised, rz, tool_down_pose)

if TYPE_CHECKING:
    from fvla_drake.tasks.retrieve_plate.scene import RetrievePlate

CLOSED_BLOCK_HALF = (FINGER_SIZE[0] / 2, FINGER_SIZE[1])
"""Half extents (m) along S x and S y of the closed finger pair's footprint (two pads side by side)."""

tool_pose = tool_down_pose
"""[p, q_WE]: the tool pointing down, turned by `yaw` about W z (see tasks.expert.tool_down_pose)."""


def grasp_yaw_for_normal(m: np.ndarray) -> float:
    """The tool yaw (rad, in (-pi/2, pi/2]) whose finger-closing axis (S y) is along the
    horizontal direction m (either sign: the gripper is symmetric)."""
    theta = math.atan2(-m[0], m[1])
    while theta > math.pi / 2:
        theta -= math.pi
    while theta <= -math.pi / 2:
        theta += math.pi
    return theta


@dataclass
class ProbeResult:
    """How a SandProbe ended."""

    found: bool
    """Contact (else the travel was exhausted)."""
    pose: np.ndarray
    """The measured TCP pose at the end, [p, q]."""
    wrench: np.ndarray
    """The sensed contact wrench there, in S."""
    along: float
    """The resistance along the probe's direction, N."""
    excess: float
    """The contact's share of `along`, N."""
    t: float


@dataclass
class PlateEstimate:
    """Where the search believes the plate is."""

    g: np.ndarray
    """A point of the plate's mid-plane, horizontal (W): the grasp's centre, m."""
    m: np.ndarray
    """The plate face's horizontal normal, pointing from the plate to the fingers that touched it."""
    yaw: float
    """The tool yaw that closes the fingers across the plate, rad."""


@dataclass
class SearchRecord:
    """What the hybrid search has found so far (the expert memory's `found`)."""

    probe: ProbeResult | None = None
    """The last probe's result (each phase's decision reads its own phase's probe)."""
    c1: np.ndarray | None = None
    """The TCP position at the first touch of the plate's face."""
    u: np.ndarray | None = None
    """The direction of the sweep that made it (W)."""
    plane: PlateEstimate | None = None
    z_top: float | None = None
    """The plate's top edge height, once felt, m."""
    z_grasp: float | None = None
    """The TCP height of the grasp, m."""
    retries: int = 0
    """Grasp attempts corrected or relocated so far."""


class SandProbe(Primitive):
    """A guarded move through a resisting medium: moves the pose target along the world direction
    `direction` at `speed` and stops at a contact (a resistance the medium alone does not give) or
    when `max_travel` m is covered.

    The resistance is the contact force that opposes the motion, `along` = -f_W . u, plus the force
    across it, with f_W the F/T contact force (the environment's force on the tool) in W. Contact is
    declared by whichever of these criteria are enabled:
    - `margin` (N, lateral sweeps at constant depth): after `skip_s` of motion (acceleration
      transients), for `learn_s` the probe fits `along` as a linear function of the travel (the
      sand's drag) and averages the cross force; afterwards contact is `along` above the fit by
      `margin`, or (with `across`) the cross force off its mean by `margin`.
    - `rise` (N, vertical probes, whose drag grows with depth): `along` rose by more than this
      since the previous action step. The sand's drag grows by a fraction of that per step; a
      rigid plate loads the tool at the arm's stiffness times the speed.
    - `moment` (Nm, the open fingers straddling an edge): the sensed moment about the fingers'
      centre line at their lower ends, |tau_x + z_c f_y| in S, exceeds this: one finger is loaded
      and not the other (the sand's drag on the two is symmetric).
    - `limit` (N): `along` above this (while still learning, for `margin`; always otherwise).

    Once the target has covered `max_travel`, it finishes when the measured travel is within
    `settle_tol` of it or `settle_s` later (the medium's drag makes the tool lag its target).
    Finishes (done) either way; `found` tells which, `contact_pose` is the measured TCP pose at the
    contact and `contact_wrench` the sensed wrench (S) there; `result` holds them as a
    ProbeResult, with `excess`, the part of `along` due to the contact, and with `record` (a
    SearchRecord) the probe also leaves it there as `record.probe`. On contact the target is set
    to the measured pose, which unloads the contact."""

    def __init__(self, direction, speed: float, max_travel: float, limit: float, skip_s: float = 0.0,
                 learn_s: float = 0.0, margin: float | None = None, rise: float | None = None,
                 moment: float | None = None, moment_arm: float = 0.0, across: bool = True,
                 pose: np.ndarray | None = None, record: "SearchRecord | None" = None,
                 settle_tol: float = 0.008, settle_s: float = 0.5):
        d = np.asarray(direction, dtype=float)
        self.u = d / np.linalg.norm(d)
        self.speed, self.max_travel, self.limit = speed, max_travel, limit
        self.skip_s, self.learn_s, self.margin, self.use_across = skip_s, learn_s, margin, across
        self.rise, self.moment, self.moment_arm = rise, moment, moment_arm
        self.settle_tol, self.settle_s = settle_tol, settle_s
        self.orientation = None if pose is None else np.asarray(pose, dtype=float)[3:]
        self.record = record
        self.found = False
        self.result: ProbeResult | None = None
        self.contact_pose: np.ndarray | None = None
        self.contact_wrench: np.ndarray | None = None
        self._start = None
        self._t0 = None
        self._samples: list[tuple[float, float, np.ndarray]] = []
        self._fit = None
        self._previous = None
        self._reached_at = None

    def start(self, obs, target):
        self._start = obs.p.copy()
        self._target0 = target[:3].copy()
        self.goal = np.concatenate([self._target0 + self.u * self.max_travel,
                                    target[3:] if self.orientation is None else self.orientation])

    def _record(self, found: bool, obs: Obs, along: float, excess: float) -> None:
        self.found = found
        self.contact_pose = obs.ee_pose.copy()
        self.contact_wrench = obs.wrench.copy()
        self.result = ProbeResult(found, obs.ee_pose.copy(), obs.wrench.copy(), along, excess, obs.t)
        if self.record is not None:
            self.record.probe = self.result

    def _learn(self, elapsed: float, travel: float, along: float, across: np.ndarray) -> None:
        if self._fit is not None or elapsed < self.skip_s:
            return
        self._samples.append((travel, along, across))
        if elapsed >= self.skip_s + self.learn_s and len(self._samples) >= 2:
            s = np.array([x for x, _, _ in self._samples])
            f = np.array([y for _, y, _ in self._samples])
            ds = s - s.mean()
            slope = float(ds @ (f - f.mean()) / (ds @ ds)) if ds @ ds > 1e-12 else 0.0
            self._fit = (float(f.mean() - slope * s.mean()), slope, np.mean([c for _, _, c in self._samples], axis=0))

    def _contact(self, obs: Obs, travel: float, along: float, across: np.ndarray) -> tuple[bool, float]:
        """(contact?, the contact's share of `along`)."""
        contact, excess = along > self.limit, along
        if self.margin is not None:
            if self._fit is None:
                contact |= self.use_across and float(np.linalg.norm(across)) > self.limit
            else:
                a0, slope, across0 = self._fit
                excess = along - (a0 + slope * travel)
                contact = excess > self.margin or (self.use_across
                                                   and float(np.linalg.norm(across - across0)) > self.margin)
        if self.rise is not None and self._previous is not None:
            excess = along - self._previous
            contact |= excess > self.rise
        if self.moment is not None:
            contact |= abs(float(obs.wrench[3] + self.moment_arm * obs.wrench[1])) > self.moment
        return contact, excess

    def step(self, obs, target, dt):
        if self._t0 is None:
            self._t0 = obs.t
        elapsed = obs.t - self._t0
        f_W = obs.R @ obs.wrench[:3]
        along = -float(f_W @ self.u)
        across = f_W + along * self.u
        travel = float((obs.p - self._start) @ self.u)
        if self.margin is not None:
            self._learn(elapsed, travel, along, across)
        contact, excess = self._contact(obs, travel, along, across)
        self._previous = along
        orientation = target[3:] if self.orientation is None else self.orientation
        if contact:
            self._record(True, obs, along, excess)
            return Command(np.concatenate([obs.p, orientation])), True
        pose = np.concatenate([target[:3], orientation])
        commanded = float((pose[:3] - self._target0) @ self.u)
        if commanded < self.max_travel - 1e-9:
            pose[:3] = pose[:3] + self.u * min(self.speed * dt, self.max_travel - commanded)
            return Command(pose), False
        if self._reached_at is None:
            self._reached_at = obs.t
        if travel >= self.max_travel - self.settle_tol or obs.t - self._reached_at >= self.settle_s:
            self._record(False, obs, along, excess)
            return Command(pose), True
        return Command(pose), False


class TimedMove(MoveTo):
    """MoveTo that also finishes `timeout_s` after its target has arrived, wherever the tool is:
    an operator moving by position alone proceeds when the motion is over, and a move blocked by
    something unseen (a buried plate, dense sand) must not stall the plan."""

    def __init__(self, goal, timeout_s: float, **kwargs):
        super().__init__(goal, **kwargs)
        self.timeout_s = timeout_s
        self._arrived_at = None

    def step(self, obs, target, dt):
        command, done = super().step(obs, target, dt)
        if self._arrived_at is None and np.linalg.norm(command.pose[:3] - self.goal[:3]) < 1e-9:
            self._arrived_at = obs.t
        late = self._arrived_at is not None and obs.t - self._arrived_at >= self.timeout_s
        return command, done or late


class _PlanBase:
    """Shared geometry and step builders of both demonstrators."""

    def __init__(self, task: "RetrievePlate", params: dict[str, Any]):
        self.task, self.cfg, self.params = task, task.cfg, params
        self.surface = task.surface_z()
        self.box = np.array([params["box_x"], params["box_y"]])
        self.fp = task.footprint(params)

    def move(self, subtask: int, pose: np.ndarray, label: str, speed: float, tol: float, timeout_s: float,
             gripper: float | None = None, settle_s: float = 0.0) -> Step:
        """A TimedMove step (see TimedMove). Not perturbable: every move after the approach starts
        in or at the sand, where a held offset shifts a lane and the search finds another plate."""
        return Step(subtask, lambda o, m: TimedMove(pose, timeout_s, speed=speed, tol=tol, gripper=gripper,
                                                    settle_s=settle_s), label, perturbable=False)

    def approach(self, xy: np.ndarray, label: str) -> Step:
        c = self.cfg
        above = tool_pose([xy[0], xy[1], self.surface + self.params["approach_clearance"]], 0.0)
        return Step(0, lambda o, m: MoveTo(above, speed=c.approach_speed, tol=c.air_tol_m, gripper=0.0,
                                           settle_s=c.settle_s), label)

    def clamp_inside(self, xy: np.ndarray) -> np.ndarray:
        """Keeps the closed fingers' footprint inside the walls."""
        m = self.cfg.wall_margin_m + CLOSED_BLOCK_HALF[1]
        x0, x1, y0, y1 = self.fp
        return np.array([min(max(xy[0], x0 + m), x1 - m), min(max(xy[1], y0 + m), y1 - m)])

    def lift_pose(self, g: np.ndarray, yaw: float, tcp_grasp_z: float, z_top: float) -> np.ndarray:
        """Where to hold the plate: high enough that the tallest possible plate, grasped at
        tcp_grasp_z with its top edge at z_top, has its lowest point `lift_clearance +
        lift_margin` above the sand."""
        c = self.cfg
        below_tcp = c.plate_height_range[1] - (z_top - tcp_grasp_z)      # plate bottom below the TCP
        return tool_pose([g[0], g[1], self.surface + c.lift_clearance_m + c.lift_margin_m + below_tcp], yaw)

    def lift(self, pose: np.ndarray, timeout_s: float) -> Step:
        c = self.cfg
        hold = c.hold_s + c.lift_settle_extra_s
        return self.move(4, pose, "lift and hold", self.params["lift_speed"], c.lift_tol_m, hold + timeout_s,
                         settle_s=hold)

    def above_edge(self, g: np.ndarray, yaw: float, z_top: float) -> np.ndarray:
        """The grasp's start: over the edge at g, fingers across the plate, pads just above it."""
        return tool_pose([g[0], g[1], z_top + self.cfg.grasp_clearance_m + PAD_BELOW_TCP], yaw)

    def grasp_height(self, z_top: float) -> float:
        """TCP height of the grasp: the pads' lower ends `grasp_overlap` below the top edge."""
        return z_top - self.params["grasp_overlap"] + PAD_BELOW_TCP

    def open_over_edge(self, g: np.ndarray, yaw: float, z_top: float, timeout_s: float) -> list[Step]:
        """Move over the edge and open: the common start of both grasps."""
        c, w = self.cfg, self.params["grasp_opening"]
        return [self.move(3, self.above_edge(g, yaw, z_top), "over the edge, open", c.transfer_speed, c.fine_tol_m,
                          timeout_s, gripper=w),
                Step(3, lambda o, m: Gripper(w, wait_s=c.open_wait_s), "open")]


class NominalGraspPlan(_PlanBase):
    """Position-only: the same plan with the hidden quantities at their nominal values (plate at
    the box centre, yaw 0, nominal height), every step a position move, no force used, each move
    followed by the next once its motion is over (an operator without force feedback)."""

    def first_phase(self) -> Phase:
        return Phase("nominal grasp", self.steps())

    def steps(self) -> list[Step]:
        c = self.cfg
        g, yaw = self.box.copy(), 0.0
        z_top = c.floor_thickness + c.plate_floor_gap + c.plate_height_nominal
        z_grasp = self.grasp_height(z_top)
        over = self.above_edge(g, yaw, z_top)
        down = tool_pose([g[0], g[1], z_grasp], yaw)
        pull = raised(down, c.pull_height_m)
        t_out = c.open_loop_timeout_s
        return [
            self.approach(g, "above the box"),
            self.move(1, over, "to the nominal plate", c.entry_speed, c.sand_tol_m, t_out),
            self.move(2, over, "at the nominal edge", c.entry_speed, c.sand_tol_m, t_out, settle_s=c.pause_s),
            *self.open_over_edge(g, yaw, z_top, t_out),
            self.move(3, down, "straddle the edge", c.grasp_descend_speed, c.fine_tol_m, t_out),
            Step(3, lambda o, m: Gripper(0.0, wait_s=c.close_wait_s), "close"),
            self.move(3, pull, "pull", c.pull_speed, c.pull_tol_m, t_out, settle_s=c.pause_s),
            self.lift(self.lift_pose(g, yaw, z_grasp, z_top), t_out),
        ]


class PlateSearchPlan(_PlanBase):
    """The hybrid demonstrator, a state machine (see the module docstring): sweep lanes, two
    touches on the plate's face, a touch on its top edge, a force-checked grasp with retries, a
    lift. Each phase's decision is an `after_*` method returning the next phase; what the search
    learns is in the SearchRecord `mem.found`."""

    def __init__(self, task, params):
        super().__init__(task, params)
        c, p = self.cfg, params
        self.depth_z = self.surface - c.sweep_pad_depth + PAD_BELOW_TCP      # TCP height of a sweep
        lanes = [self.box[0] - c.lane_x + p["lane_jitter"][0], self.box[0] + c.lane_x + p["lane_jitter"][1]]
        if p["first_lane"]:
            lanes.reverse()
        sign = 1.0 if p["first_direction"] else -1.0
        self.lanes = [(lanes[0], sign), (lanes[1], -sign)]       # boustrophedon
        self.t_out = c.blocked_timeout_s

    # --- building blocks ---------------------------------------------------------------------
    def probe(self, subtask: int, direction, speed: float, max_travel: float, label: str,
              pose: np.ndarray | None = None, **criteria) -> Step:
        """A SandProbe step that leaves its result in the search record."""
        c = self.cfg
        return Step(subtask, lambda o, m: SandProbe(direction, speed, max_travel, pose=pose, record=m.found,
                                                    settle_tol=c.probe_settle_tol_m, settle_s=c.probe_settle_s,
                                                    **criteria), label, perturbable=False)

    def lateral_probe(self, subtask: int, direction, speed: float, max_travel: float, label: str) -> Step:
        """Closed fingers swept at constant depth: contact beyond the learned sand drag."""
        c = self.cfg
        return self.probe(subtask, direction, speed, max_travel, label, limit=c.probe_limit_N,
                          skip_s=c.probe_skip_s, learn_s=c.probe_learn_s, margin=self.params["probe_margin"])

    def vertical_probe(self, subtask: int, speed: float, max_travel: float, rise: float, label: str,
                       pose: np.ndarray, moment: float | None = None) -> Step:
        """Downwards: contact when the resistance jumps (the sand's drag grows smoothly with depth)."""
        return self.probe(subtask, [0.0, 0.0, -1.0], speed, max_travel, label, pose=pose,
                          limit=self.cfg.vertical_probe_limit_N, rise=rise, moment=moment,
                          moment_arm=TCP_Z + PAD_BELOW_TCP, across=False)

    def in_sand(self, xy: np.ndarray) -> np.ndarray:
        """Closed fingers at sweep depth over xy, tool yaw 0."""
        return tool_pose([xy[0], xy[1], self.depth_z], 0.0)

    def lane_start(self, lane: int) -> np.ndarray:
        x, sign = self.lanes[lane]
        return np.array([x, self.box[1] - sign * self.cfg.lane_y_extent])

    def mid_plane_point(self, tcp: np.ndarray, m_dir: np.ndarray) -> np.ndarray:
        """A point of the plate's mid-plane from a lateral touch of the closed fingers (tool yaw 0)
        at TCP position `tcp`, the face's normal `m_dir` pointing from the plate to the fingers:
        the fingers' corner that met the face, moved half a thickness into the plate."""
        R = TOOL_DOWN_R
        hx, hy = CLOSED_BLOCK_HALF
        corners = [R[:2, 0] * sx * hx + R[:2, 1] * sy * hy for sx in (-1, 1) for sy in (-1, 1)]
        support = np.asarray(tcp, dtype=float)[:2] + min(corners, key=lambda k: float(m_dir @ k))
        return support - m_dir * self.cfg.plate_thickness / 2

    def edge_offset(self, result: ProbeResult, yaw: float) -> np.ndarray:
        """Where (in W, horizontal) the open fingers met the top edge, relative to the TCP, from
        the sensed wrench: a vertical contact force F at y_c across the fingers (S y), at the pads'
        lower ends (z_c in S), reads tau_x = y_c f_z - z_c f_y; the sand's own drag is symmetric
        across the fingers and is removed with the probe's learned baseline."""
        w = result.wrench
        z_c = TCP_Z + PAD_BELOW_TCP
        excess = max(result.excess, 1e-3)                    # the contact's share of the vertical force
        y_c = -(w[3] + z_c * w[1]) / excess
        limit = self.params["grasp_opening"] / 2 + CLOSED_BLOCK_HALF[1]
        y_c = float(np.clip(y_c, -limit, limit))
        R_WS = rz(yaw) @ TOOL_DOWN_R
        return R_WS[:2, 1] * y_c

    # --- the phases and their decisions --------------------------------------------------------
    def first_phase(self) -> Phase:
        c = self.cfg
        xy = self.lane_start(0)
        return self.sweep(0, [self.approach(xy, "above the first lane"),
                              self.move(1, self.in_sand(xy), "into the sand", c.entry_speed, c.sand_tol_m, self.t_out,
                                        settle_s=c.settle_s)])

    def sweep(self, lane: int, lead_in: list[Step]) -> Phase:
        """Sweep lane `lane` (after the `lead_in` moves) until the plate is felt."""
        c, sign = self.cfg, self.lanes[lane][1]
        return Phase(f"sweep lane {lane}",
                     [*lead_in, self.lateral_probe(1, [0.0, sign, 0.0], self.params["sweep_speed"], 2 * c.lane_y_extent,
                                                   f"sweep lane {lane}")],
                     lambda o, m: self.after_sweep(o, m, lane))

    def after_sweep(self, obs: Obs, mem: ExpertMemory, lane: int) -> Phase:
        c, found = self.cfg, mem.found
        if found.probe.found:
            found.c1 = found.probe.pose[:3].copy()
            found.u = np.array([0.0, self.lanes[lane][1], 0.0])
            return self.second_touch(mem, side=0)
        if lane + 1 < len(self.lanes):
            nxt = self.in_sand(self.lane_start(lane + 1))
            return self.sweep(lane + 1, [self.move(1, nxt, "next lane", c.transfer_speed, c.sand_tol_m, self.t_out,
                                                   settle_s=c.settle_s)])
        return self.give_up(mem)

    def give_up(self, mem: ExpertMemory) -> Phase:
        """Nothing more to try: leave the sand (the plan then ends)."""
        c = self.cfg
        out = tool_pose([mem.target[0], mem.target[1], self.surface + self.params["approach_clearance"]], 0.0)
        return Phase("give up", [self.move(mem.subtask, out, "give up", c.entry_speed, c.air_tol_m, self.t_out,
                                           gripper=0.0)])

    def second_touch(self, mem: ExpertMemory, side: int) -> Phase:
        """Back off, shift along the lane line (towards the box centre first), touch again."""
        c = self.cfg
        c1, u = mem.found.c1, mem.found.u
        toward_centre = 1.0 if self.box[0] >= c1[0] else -1.0
        shift = toward_centre * c.second_touch_shift_m * (1.0 if side == 0 else -1.0)
        back = c1 - u * c.backoff_m
        shifted = self.clamp_inside(np.array([back[0] + shift, back[1]]))
        travel = (c.backoff_m + c.second_touch_shift_m * math.tan(math.radians(c.plate_yaw_range_deg))
                  + c.second_touch_extra_m)
        return Phase(f"second touch {side}",
                     [self.move(2, self.in_sand(back), "back off", c.transfer_speed, c.sand_tol_m, self.t_out),
                      self.move(2, self.in_sand(shifted), "along the plate", c.transfer_speed, c.sand_tol_m, self.t_out,
                                settle_s=c.settle_s),
                      self.lateral_probe(2, u, c.second_touch_speed, travel, "second touch")],
                     lambda o, m: self.after_second_touch(o, m, side))

    def after_second_touch(self, obs: Obs, mem: ExpertMemory, side: int) -> Phase:
        found = mem.found
        result, c1, u = found.probe, found.c1, found.u
        if result.found:
            c2 = result.pose[:3].copy()
            d = c2[:2] - c1[:2]
        elif side == 0:
            return self.second_touch(mem, side=1)
        else:
            c2, d = c1.copy(), np.array([1.0, 0.0])            # one touch only: assume the plate along x
        d = d / np.linalg.norm(d)
        m_dir = np.array([-d[1], d[0]])
        if m_dir @ u[:2] > 0:                                  # m points from the plate to the fingers
            m_dir = -m_dir
        # grasp between the two touches: both lie on the plate, so their midpoint is at least half
        # their distance from either end of it
        g = 0.5 * (self.mid_plane_point(c1, m_dir) + self.mid_plane_point(c2, m_dir))
        found.plane = PlateEstimate(g, m_dir, grasp_yaw_for_normal(m_dir))
        found.retries = 0
        return self.top_touch(mem)

    def top_touch(self, mem: ExpertMemory) -> Phase:
        """Rise above the sand, turn the fingers across the plate, touch its top edge from above."""
        c = self.cfg
        g, yaw = mem.found.plane.g, mem.found.plane.yaw
        z0 = self.surface + c.top_probe_start_m + PAD_BELOW_TCP
        up = tool_pose([mem.target[0], mem.target[1], z0], 0.0)
        over = tool_pose([g[0], g[1], z0], yaw)
        return Phase("top touch",
                     [self.move(2, up, "out of the sand", c.transfer_speed, c.air_tol_m, self.t_out),
                      self.move(2, over, "over the edge", c.transfer_speed, c.fine_tol_m, self.t_out, settle_s=c.settle_s),
                      self.vertical_probe(2, c.top_probe_speed, z0 - self.depth_z, c.top_probe_rise_N,
                                          "touch the top edge", over)],
                     self.after_top_touch)

    def after_top_touch(self, obs: Obs, mem: ExpertMemory) -> Phase:
        found = mem.found
        if found.probe.found:
            found.z_top = float(found.probe.pose[2] - PAD_BELOW_TCP)
            return self.grasp(mem)
        return self.retry(mem, subtask=2)          # nothing under the fingers: the plane estimate is off

    def grasp(self, mem: ExpertMemory) -> Phase:
        """Over the edge, open, and straddle it."""
        c, found = self.cfg, mem.found
        plane, z_top = found.plane, found.z_top
        found.z_grasp = self.grasp_height(z_top)
        travel = c.grasp_clearance_m + self.params["grasp_overlap"]
        return Phase("grasp",
                     [*self.open_over_edge(plane.g, plane.yaw, z_top, self.t_out),
                      self.vertical_probe(3, c.grasp_descend_speed, travel, c.straddle_rise_N, "straddle the edge",
                                          self.above_edge(plane.g, plane.yaw, z_top), moment=c.straddle_moment_Nm)],
                     self.after_straddle)

    def after_straddle(self, obs: Obs, mem: ExpertMemory) -> Phase:
        c, found = self.cfg, mem.found
        if found.probe.found:
            # a finger landed on the edge: where, across the fingers, from the sensed torque
            found.plane.g = found.plane.g + self.edge_offset(found.probe, found.plane.yaw)
            found.retries += 1
            if found.retries > c.max_grasp_retries:
                return self.give_up(mem)
            return self.grasp(mem)
        return Phase("close", [Step(3, lambda o, m: Gripper(0.0, wait_s=c.close_wait_s), "close")], self.after_close)

    def after_close(self, obs: Obs, mem: ExpertMemory) -> Phase:
        c, found = self.cfg, mem.found
        if obs.gripper < c.min_grip_opening_m:        # closed on nothing
            return self.retry(mem, subtask=3)
        plane = found.plane
        pull = tool_pose([plane.g[0], plane.g[1], found.z_grasp + c.pull_height_m], plane.yaw)
        return Phase("pull", [self.move(3, pull, "pull", c.pull_speed, c.pull_tol_m, self.t_out, settle_s=c.pause_s)],
                     self.after_pull)

    def after_pull(self, obs: Obs, mem: ExpertMemory) -> Phase:
        c, found = self.cfg, mem.found
        load = -float((obs.R @ obs.wrench[:3])[2])            # the plate pulls the fingers down
        if obs.gripper < c.min_grip_opening_m or load < c.min_pull_load_N:
            return self.retry(mem, subtask=3)
        plane = found.plane
        return Phase("lift", [self.lift(self.lift_pose(plane.g, plane.yaw, found.z_grasp, found.z_top), self.t_out)])

    def retry(self, mem: ExpertMemory, subtask: int) -> Phase:
        """The plate is not where the fingers went: let go, rise above the edge, come down beside
        the estimated plane and find the face again with a short sweep across it, then touch the
        top edge or grasp again."""
        c, found = self.cfg, mem.found
        found.retries += 1
        if found.retries > c.max_grasp_retries:
            return self.give_up(mem)
        g, mdir = found.plane.g, found.plane.m
        z_top = found.z_top if found.z_top is not None else self.surface
        start = self.clamp_inside(g + mdir * c.relocate_offset_m)
        z_up = max(z_top, self.surface) + c.grasp_clearance_m + PAD_BELOW_TCP
        up = tool_pose([mem.target[0], mem.target[1], z_up], 0.0)
        over = tool_pose([start[0], start[1], z_up], 0.0)
        travel = float(np.linalg.norm(start - g)) + c.relocate_offset_m
        u = np.array([-mdir[0], -mdir[1], 0.0])
        # a failed grip lets go first (the fingers may still hold the plate); after a missed
        # edge the fingers are closed already
        opening = self.params["grasp_opening"] if subtask == 3 else 0.0
        release = ([Step(subtask, lambda o, m: Gripper(opening, wait_s=c.open_wait_s), "release")]
                   if subtask == 3 else [])
        return Phase(f"relocate ({subtask})",
                     [*release,
                      self.move(subtask, up, "rise", c.transfer_speed, c.sand_tol_m, self.t_out, gripper=opening),
                      self.move(subtask, over, "beside the plate", c.transfer_speed, c.air_tol_m, self.t_out,
                                gripper=0.0),
                      self.vertical_probe(subtask, c.entry_speed, z_up - self.depth_z, c.entry_rise_N, "into the sand",
                                          over)],
                     lambda o, m: self.after_relocate_descent(o, m, subtask, u, travel))

    def after_relocate_descent(self, obs: Obs, mem: ExpertMemory, subtask: int, u: np.ndarray, travel: float) -> Phase:
        found = mem.found
        if found.probe.found:       # the fingers came down on the plate's edge: it is right here
            found.plane.g = found.probe.pose[:2].copy()
            found.z_top = float(found.probe.pose[2] - PAD_BELOW_TCP)
            return self.grasp(mem)
        return Phase(f"find the face ({subtask})",
                     [self.lateral_probe(subtask, u, self.cfg.second_touch_speed, travel, "find the face again")],
                     lambda o, m: self.after_relocate(o, m, subtask))

    def after_relocate(self, obs: Obs, mem: ExpertMemory, subtask: int) -> Phase:
        found = mem.found
        if not found.probe.found:
            return self.give_up(mem)
        found.plane.g = self.mid_plane_point(found.probe.pose[:3], found.plane.m)
        return self.top_touch(mem) if subtask == 2 or found.z_top is None else self.grasp(mem)
