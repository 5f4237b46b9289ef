"""retrieve_plate's success monitor, on privileged state: the plate's pose and its contacts."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.plant import ContactResults

from fvla_drake.tasks.base import Outcome
from fvla_drake.tasks.monitor import HoldTimer, TaskMonitor
from fvla_drake.tasks.retrieve_plate.config import RetrievePlateConfig

FAILURE_NOT_FOUND = "plate_not_found"
"""The trial ended undecided and no part of the gripper ever touched the plate."""
FAILURE_PLATE_DROPPED = "plate_dropped"
"""Once out of the sand, the plate fell `drop_distance_m` below its highest point."""
FAILURE_NOT_LIFTED = "plate_not_lifted"
"""The trial ended undecided with the plate touched but never out of the sand."""


class RetrievePlateMonitor(TaskMonitor):
    """Success: the plate's lowest point >= `lift_clearance_m` above the sand, touching a finger,
    for `hold_s`. plate_dropped: once out of the sand, it fell `drop_distance_m` below its highest
    point. At the end of a trial left undecided: plate_not_found if no part of the gripper ever
    touched the plate, plate_not_lifted if the plate never left the sand, else timeout.

    @system
    name: RetrievePlateMonitor
    input_ports:
    - controller_fault (1)
    - body_poses       (abstract: the plate's pose, privileged)
    - contact_results  (abstract: the plant's contacts, to see the plate in the fingers)
    @endsystem

    Memory: held_since (s, -1 while not held up), longest_hold (s), touched (0/1), out_of_sand
    (0/1), highest_since_out (the plate bottom's highest z since it left the sand, m), dropped
    (0/1), highest (its highest z overall, m).
    """

    memory_fields = {"held_since": -1.0, "longest_hold": 0.0, "touched": 0.0, "out_of_sand": 0.0,
                     "highest_since_out": -1.0e3, "dropped": 0.0, "highest": -1.0e3}

    def __init__(self, plant, cfg: RetrievePlateConfig, surface_z: float, plate_size: tuple[float, float, float]):
        super().__init__(rate_hz=cfg.monitor_rate_hz)
        self._cfg = cfg
        self._surface = float(surface_z)
        self._half = np.asarray(plate_size, dtype=float) / 2
        self._plate = int(plant.GetBodyByName("plate", plant.GetModelInstanceByName("sand_box")).index())
        robot = plant.GetModelInstanceByName("rizon4s_ag95")
        self._fingers = {int(plant.GetBodyByName(n, robot).index()) for n in ("left_finger", "right_finger")}
        self._gripper = self._fingers | {int(plant.GetBodyByName("gripper_base", robot).index())}
        self._poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._contacts = self.DeclareAbstractInputPort("contact_results", AbstractValue.Make(ContactResults()))
        self._hold = HoldTimer("held_since", "longest_hold")

    def plate_bottom(self, X_WP: RigidTransform) -> float:
        """Height of the plate's lowest corner in W, m."""
        R = X_WP.rotation().matrix()
        return float(X_WP.translation()[2] - np.abs(R[2, :]) @ self._half)

    def touching(self, contacts: ContactResults) -> tuple[bool, bool]:
        """(plate touches the gripper, plate touches a finger)."""
        gripper = finger = False
        for i in range(contacts.num_point_pair_contacts()):
            info = contacts.point_pair_contact_info(i)
            a, b = int(info.bodyA_index()), int(info.bodyB_index())
            if self._plate in (a, b):
                other = b if a == self._plate else a
                gripper |= other in self._gripper
                finger |= other in self._fingers
        return gripper, finger

    def evaluate(self, mem, t: float, bottom: float, touch: bool, finger: bool) -> None:
        """One monitor tick on given privileged state, updating the named memory `mem` in place:
        the plate's lowest point `bottom` (m, W), whether it touches the gripper and whether it
        touches a finger."""
        c = self._cfg
        if touch:
            mem.touched = 1.0
        mem.highest = max(mem.highest, bottom)
        if bottom >= self._surface:
            mem.out_of_sand = 1.0
        if mem.out_of_sand > 0:
            mem.highest_since_out = max(mem.highest_since_out, bottom)
            if mem.highest_since_out - bottom > c.drop_distance_m and not finger:
                mem.dropped = 1.0
        self._hold.update(mem, t, finger and bottom >= self._surface + c.lift_clearance_m)

    def track(self, context, mem, t):
        bottom = self.plate_bottom(self._poses.Eval(context)[self._plate])
        touch, finger = self.touching(self._contacts.Eval(context))
        self.evaluate(mem, t, bottom, touch, finger)

    def check(self, context, mem):
        if mem.dropped > 0:
            return False, FAILURE_PLATE_DROPPED
        return bool(mem.longest_hold >= self._cfg.hold_s), None

    def outcome(self, context, timed_out: bool = False) -> Outcome:
        out = super().outcome(context, timed_out)
        mem = self.memory(context)
        if not self.decided(context):
            if mem.touched == 0:
                out = Outcome(False, FAILURE_NOT_FOUND, self.details(context))
            elif mem.out_of_sand == 0:
                out = Outcome(False, FAILURE_NOT_LIFTED, self.details(context))
        return out

    def details(self, context):
        mem = self.memory(context)
        return {"longest_hold_s": round(float(mem.longest_hold), 3), "plate_touched": bool(mem.touched > 0),
                "highest_clearance_m": round(float(mem.highest - self._surface), 4)}
