"""Granular resistance of a sand bed: the drag on bodies moving below the sand's surface.

Sand is neither a fluid nor a solid: below its surface a moving body meets a resistive stress
that grows with depth and hardly with speed (resistive force theory, Li, Zhang & Goldman,
Science 2013: sigma = zeta * depth for a plate element, zeta of order 1e5 N/m^3 for dry sand),
and a body at rest is held in place until the load exceeds that resistance, when the sand
flows around it. `SandDrag` models both with one elasto-plastic element per sample point:

- Each dragged body B is represented by a box (its resistive shape) sampled on a grid of points
  Q. A point's depth is d = max(0, z_surface - z_Q) inside the bed's footprint, 0 outside.
- Each submerged point carries an anchor A (where the sand around it "is"); the elastic
  displacement e = R_WB^T (p_WQ - p_WA) is measured in B's axes. Along B's axis j the point's
  share of the body's resistance is F_y,j = zeta * d * a_j / n * b_j, with a_j the box's
  projected area normal to that axis (the face it pushes with) and n the number of points. The
  sand's force is
      F_j = -clip(F_y,j * e_j / e_y, -F_y,j, F_y,j) - (F_y,j / e_y) * tau_d * v_j
  (elastic up to the yield displacement e_y, then perfectly plastic; a Kelvin-Voigt damping term
  with time constant tau_d damps the elastic range). When |e_j| exceeds e_y the anchor slides
  with the point (the sand flows), so a steadily moving body feels the yield force: rate
  independent, proportional to depth and to the face it pushes with, opposing its motion.
- Sand bears more than it drags: a face pushed down into it meets more resistance than one
  pushed sideways, and one pulled up less (resistive force theory's intrusion/extraction
  asymmetry). b_j = 1 + (beta - 1) c_j^2 when the displacement along axis j points downwards in
  W (c_j the vertical component of B's axis j), else 1: beta is the bed's bearing factor.
- A point above the surface, or outside the footprint, feels nothing and its anchor follows it.

A buried object at rest is thus held elastically in place and upright (the anchors resist
translation and, being spread over the body, rotation) until it is pushed or pulled harder than
the sand's resistance; a tool sweeping through the sand feels a steady drag. The sand has no
collision geometry: only this force acts.

Stability: the force is explicit (computed from the previous step's state, one step delayed).
The elastic stiffness of a body, k = zeta * depth * a / e_y, must satisfy sqrt(k / m) * dt < 1 for
its mass m at the update period dt; `max_stiffness_ratio` reports the largest k dt^2 / m of the
configured bodies at a given depth so a task can check its numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numba import njit
from pydrake.common.value import AbstractValue
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import LeafSystem

from fvla_drake.config import RATES


@dataclass(frozen=True)
class SandBody:
    """A body that the sand resists, with the box that represents its resistive shape."""

    name: str
    """Body name in the plant."""
    size: tuple[float, float, float]
    """Box extents along the body frame's x, y, z, m."""
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Box centre in the body frame B, m."""
    grid: tuple[int, int, int] = (1, 1, 1)
    """Sample points along x, y, z (cell centres of a regular grid over the box)."""
    model_instance: str | None = None
    """Model instance name, when the body name alone is ambiguous."""

    def areas(self) -> np.ndarray:
        """Projected areas of the box normal to B's x, y, z axes, m^2."""
        a, b, c = self.size
        return np.array([b * c, a * c, a * b])

    def points(self) -> np.ndarray:
        """Sample points p_BQ, (n, 3), m."""
        axes = []
        for k in range(3):
            n = int(self.grid[k])
            axes.append(self.center[k] + self.size[k] * ((np.arange(n) + 0.5) / n - 0.5))
        X, Y, Z = np.meshgrid(*axes, indexing="ij")
        return np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])


@dataclass(frozen=True)
class SandBed:
    """The sand bed: where it is and how it resists."""

    surface_z: float
    """Height of the sand's free surface in W, m."""
    footprint: tuple[float, float, float, float]
    """(x_min, x_max, y_min, y_max) of the bed in W, m (the box's inner walls)."""
    resistivity: float
    """zeta: resistive stress per unit depth, N/m^3 (stress = zeta * depth)."""
    yield_displacement: float
    """e_y: elastic displacement at which the sand starts to flow, m."""
    damping_time: float
    """tau_d: damping time constant of the elastic range, s."""
    bearing_factor: float
    """beta >= 1: resistance to downward motion over the sideways one (1: isotropic)."""


class SandDrag(LeafSystem):
    """The sand's resistance on a set of bodies, as externally applied spatial forces.

    @system
    name: SandDrag
    input_ports:
    - plant_state              (the plant's state [q; v]: the bodies' poses and velocities are
                                computed from it by the plant's own kinematics)
    output_ports:
    - applied_spatial_force    (abstract list of ExternallyAppliedSpatialForce, one per body
                                that is in the sand, at the body origin, expressed in W: to the
                                plant's applied_spatial_force)
    - drag                     (6 per body, in the order of `bodies`: [torque about Bo (3);
                                force (3)] in W, Nm and N: the same forces, for logs and tests)
    - submerged_depth          (1 per body: the deepest sample point's depth below the surface, m)
    @endsystem

    Rate: a periodic discrete update at `rate_hz` (the plant's 1 kHz by default) computes the
    bodies' poses and velocities from the plant's state, moves the anchors and computes the
    forces into the discrete state; every output is computed from that state only (held between
    updates, one step delayed, no feed-through). An initialization event puts the anchors at the
    points' initial positions, so a body buried at rest starts unloaded.

    Cost: one Python update and one output calculation per step. The kinematics comes from the
    plant's own model evaluated in a private scratch context, not from the plant's body_poses and
    body_spatial_velocities ports (which convert every body of the plant to Python objects at
    every step), and the arithmetic is compiled (numba). Measured: docs/performance.md.
    """

    def __init__(self, plant: MultibodyPlant, bodies: Sequence[SandBody], bed: SandBed,
                 rate_hz: float = RATES.plant_hz):
        super().__init__()
        _validate(bodies, bed, rate_hz)
        self._bed = bed
        self._bodies = tuple(bodies)
        self._dt = 1.0 / rate_hz
        self._body_index: list[int] = []
        self._mass: list[float] = []
        pts, owner, weights = [], [], []
        for i, b in enumerate(self._bodies):
            body = (plant.GetBodyByName(b.name, plant.GetModelInstanceByName(b.model_instance))
                    if b.model_instance else plant.GetBodyByName(b.name))
            self._body_index.append(int(body.index()))
            self._mass.append(float(body.default_mass()))
            p = b.points()
            pts.append(p)
            owner.append(np.full(len(p), i, dtype=np.int64))
            weights.append(np.tile(b.areas() / len(p), (len(p), 1)))
        self._p_BQ = np.vstack(pts)
        self._owner = np.concatenate(owner)
        self._area = np.vstack(weights)                   # (n, 3): a_j / n per point
        nb, n = len(self._bodies), len(self._p_BQ)
        x_min, x_max, y_min, y_max = bed.footprint
        self._box = (float(x_min), float(x_max), float(y_min), float(y_max))

        self._params = np.array([bed.surface_z, *self._box, bed.resistivity, bed.yield_displacement,
                                 bed.damping_time, bed.bearing_factor], dtype=float)
        self._scratch = self._zero_forces()
        """Reused force objects (no state lives in them: each update overwrites them before use)."""
        self._plant = plant
        self._body_objects = [plant.get_body(BodyIndex(i)) for i in self._body_index]
        self._scratch_context = plant.CreateDefaultContext()
        """Kinematics scratch: each update writes the plant's state into it before use (no state
        lives in it)."""
        self._state = self.DeclareVectorInputPort("plant_state", plant.num_multibody_states())
        # one group: [anchors p_WA (3 n), wrenches (6 nb), deepest depth per body (nb)]
        self._x = self.DeclareDiscreteState(np.zeros(3 * n + 7 * nb))
        ticket = {self.discrete_state_ticket(self._x)}
        self.DeclareAbstractOutputPort("applied_spatial_force", lambda: AbstractValue.Make(self._zero_forces()),
                                       self._calc_forces, ticket)
        self.DeclareVectorOutputPort("drag", 6 * nb, lambda c, o: o.SetFromVector(
            c.get_discrete_state(self._x).get_value()[3 * n:3 * n + 6 * nb]), ticket)
        self.DeclareVectorOutputPort("submerged_depth", nb, lambda c, o: o.SetFromVector(
            c.get_discrete_state(self._x).get_value()[3 * n + 6 * nb:]), ticket)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(self._dt, 0.0, self._update)

    # --- public helpers -------------------------------------------------------------------
    @property
    def bed(self) -> SandBed:
        return self._bed

    @property
    def bodies(self) -> tuple[SandBody, ...]:
        return self._bodies

    def yield_force(self, body: int, depth_of_points: np.ndarray | float) -> np.ndarray:
        """The steady (flowing) resistance of body `body` along its x, y, z axes, N, when its
        sample points are at the given depths (scalar: all at one depth), for motion that is not
        downwards (downwards: times the bearing factor along the vertical)."""
        sel = self._owner == body
        d = np.broadcast_to(np.asarray(depth_of_points, dtype=float), (int(sel.sum()),))
        return self._bed.resistivity * (np.maximum(d, 0.0)[:, None] * self._area[sel]).sum(axis=0)

    def max_stiffness_ratio(self, depth: float) -> float:
        """max over bodies and axes of k dt^2 / m at a uniform depth (explicit stability: keep < 1)."""
        worst = 0.0
        for i in range(len(self._bodies)):
            k = self.yield_force(i, depth) * self._bed.bearing_factor / self._bed.yield_displacement
            worst = max(worst, float(k.max()) * self._dt**2 / max(self._mass[i], 1e-9))
        return worst

    # --- the model ------------------------------------------------------------------------
    def _zero_forces(self) -> list:
        out = []
        for index in self._body_index:
            f = ExternallyAppliedSpatialForce()
            f.body_index = BodyIndex(index)
            f.p_BoBq_B = np.zeros(3)
            f.F_Bq_W = SpatialForce(np.zeros(3), np.zeros(3))
            out.append(f)
        return out

    def _kinematics(self, context) -> tuple[np.ndarray, np.ndarray]:
        """X (nb, 3, 4): [R_WB | p_WB] of each dragged body; V (nb, 6): [w_WB; v_WB] in W."""
        plant, scratch = self._plant, self._scratch_context
        plant.SetPositionsAndVelocities(scratch, self._state.Eval(context))
        X = np.array([plant.EvalBodyPoseInWorld(scratch, b).GetAsMatrix34() for b in self._body_objects])
        V = np.array([plant.EvalBodySpatialVelocityInWorld(scratch, b).get_coeffs()
                      for b in self._body_objects])
        return X, V

    def compute(self, X: np.ndarray, V: np.ndarray, anchors: np.ndarray):
        """The model for given body kinematics (X (nb, 3, 4) = [R_WB | p_WB], V (nb, 6) = [w_WB;
        v_WB] in W) and anchors (n, 3) in W. Returns (wrenches (nb, 6): [torque about Bo; force]
        in W, new anchors (n, 3), the deepest sample point's depth per body (nb,))."""
        anchors = np.array(anchors, dtype=float).reshape(-1, 3)
        wrench = np.zeros((len(self._bodies), 6))
        depth = np.zeros(len(self._bodies))
        sand_kernel(np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(V, dtype=float),
                    self._p_BQ, self._owner, self._area, anchors, self._params, wrench, depth)
        return wrench, anchors, depth

    def _initialize(self, context, discrete_state) -> None:
        X, _ = self._kinematics(context)
        x = context.get_discrete_state(self._x).get_value().copy()
        n3 = 3 * len(self._p_BQ)
        R, p = X[:, :, :3], X[:, :, 3]
        x[:n3] = (p[self._owner] + np.einsum("nij,nj->ni", R[self._owner], self._p_BQ)).ravel()
        discrete_state.get_mutable_vector(self._x).set_value(x)

    def _update(self, context, discrete_state) -> None:
        X, V = self._kinematics(context)
        x = context.get_discrete_state(self._x).get_value().copy()
        n3, nb = 3 * len(self._p_BQ), len(self._bodies)
        sand_kernel(X, V, self._p_BQ, self._owner, self._area, x[:n3].reshape(-1, 3), self._params,
                    x[n3:n3 + 6 * nb].reshape(nb, 6), x[n3 + 6 * nb:])
        discrete_state.get_mutable_vector(self._x).set_value(x)

    def _calc_forces(self, context, output) -> None:
        x = context.get_discrete_state(self._x).get_value()
        n3, nb = 3 * len(self._p_BQ), len(self._bodies)
        wrench = x[n3:n3 + 6 * nb].reshape(nb, 6)
        depth = x[n3 + 6 * nb:]
        forces = []                          # only the bodies the sand acts on (the plant sums them)
        for i, f in enumerate(self._scratch):
            if depth[i] > 0.0:
                f.F_Bq_W = SpatialForce(wrench[i])
                forces.append(f)
        output.set_value(forces)


@njit(cache=True)
def sand_kernel(X, V, p_BQ, owner, area, anchors, params, wrench, depth):
    """One step of the model (see the module docstring), compiled.

    X (nb, 3, 4) = [R_WB | p_WB] and V (nb, 6) = [w_WB; v_WB]: body poses and velocities in W;
    p_BQ (n, 3) sample points in their body's frame, owner (n,) their body, area (n, 3) their
    share of the body's projected areas; anchors (n, 3) in W, updated in place; params =
    [surface_z, x_min, x_max, y_min, y_max, zeta, e_y, tau_d, beta]. Writes wrench (nb, 6) =
    [torque about Bo; force] in W and depth (nb,) = the deepest point's depth."""
    surface, x_min, x_max, y_min, y_max = params[0], params[1], params[2], params[3], params[4]
    zeta, e_y, tau, beta = params[5], params[6], params[7], params[8]
    wrench[:, :] = 0.0
    depth[:] = 0.0
    r = np.empty(3)
    q = np.empty(3)
    vq = np.empty(3)
    e = np.empty(3)
    vb = np.empty(3)
    fb = np.empty(3)
    fw = np.empty(3)
    for i in range(p_BQ.shape[0]):
        b = owner[i]
        for a in range(3):
            r[a] = X[b, a, 0] * p_BQ[i, 0] + X[b, a, 1] * p_BQ[i, 1] + X[b, a, 2] * p_BQ[i, 2]
            q[a] = X[b, a, 3] + r[a]
        vq[0] = V[b, 3] + V[b, 1] * r[2] - V[b, 2] * r[1]
        vq[1] = V[b, 4] + V[b, 2] * r[0] - V[b, 0] * r[2]
        vq[2] = V[b, 5] + V[b, 0] * r[1] - V[b, 1] * r[0]
        d = surface - q[2]
        if d <= 0.0 or q[0] <= x_min or q[0] >= x_max or q[1] <= y_min or q[1] >= y_max:
            anchors[i, 0] = q[0]
            anchors[i, 1] = q[1]
            anchors[i, 2] = q[2]
            continue
        if d > depth[b]:
            depth[b] = d
        for a in range(3):           # e = R^T (q - anchor), vb = R^T vq: in B's axes
            e[a] = (X[b, 0, a] * (q[0] - anchors[i, 0]) + X[b, 1, a] * (q[1] - anchors[i, 1])
                    + X[b, 2, a] * (q[2] - anchors[i, 2]))
            vb[a] = X[b, 0, a] * vq[0] + X[b, 1, a] * vq[1] + X[b, 2, a] * vq[2]
        for a in range(3):
            if e[a] > e_y:           # plastic flow: the anchor slides with the point
                e[a] = e_y
            elif e[a] < -e_y:
                e[a] = -e_y
            k = zeta * d * area[i, a] / e_y
            c = X[b, 2, a]               # vertical component of B's axis a
            if e[a] * c < 0.0:           # displaced downwards: the sand bears
                k *= 1.0 + (beta - 1.0) * c * c
            fb[a] = -k * (e[a] + tau * vb[a])
        for a in range(3):
            anchors[i, a] = q[a] - (X[b, a, 0] * e[0] + X[b, a, 1] * e[1] + X[b, a, 2] * e[2])
            fw[a] = X[b, a, 0] * fb[0] + X[b, a, 1] * fb[1] + X[b, a, 2] * fb[2]
            wrench[b, 3 + a] += fw[a]
        wrench[b, 0] += r[1] * fw[2] - r[2] * fw[1]
        wrench[b, 1] += r[2] * fw[0] - r[0] * fw[2]
        wrench[b, 2] += r[0] * fw[1] - r[1] * fw[0]


def _validate(bodies: Sequence[SandBody], bed: SandBed, rate_hz: float) -> None:
    if not bodies:
        raise ValueError("SandDrag needs at least one body")
    for b in bodies:
        if len(b.size) != 3 or min(b.size) <= 0 or not all(math.isfinite(s) for s in b.size):
            raise ValueError(f"SandBody '{b.name}': size must be 3 positive extents, got {b.size}")
        if len(b.grid) != 3 or min(b.grid) < 1:
            raise ValueError(f"SandBody '{b.name}': grid must be 3 counts >= 1, got {b.grid}")
    x_min, x_max, y_min, y_max = bed.footprint
    if not (x_min < x_max and y_min < y_max):
        raise ValueError(f"SandBed.footprint must be (x_min < x_max, y_min < y_max), got {bed.footprint}")
    for name in ("resistivity", "yield_displacement"):
        v = float(getattr(bed, name))
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"SandBed.{name} must be positive and finite, got {v}")
    if not (math.isfinite(bed.damping_time) and bed.damping_time >= 0):
        raise ValueError(f"SandBed.damping_time must be >= 0, got {bed.damping_time}")
    if not (math.isfinite(bed.bearing_factor) and bed.bearing_factor >= 1.0):
        raise ValueError(f"SandBed.bearing_factor must be >= 1, got {bed.bearing_factor}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive and finite, got {rate_hz}")
