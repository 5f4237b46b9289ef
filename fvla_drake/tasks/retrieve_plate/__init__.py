"""retrieve_plate: find a plate buried edge-up in a sand box by touch, grasp it and lift it out.

Objects (written here, primitives only): an open box (floor and four walls, rigid, visible) filled
with sand, and a rigid rectangular plate buried in it on its long edge, just above the box floor,
carried by the sand. The sand has
no collision geometry: it is an opaque visual slab (seen by every camera and by the replay) that
hides the plate, and a resistance (`fvla_drake.systems.sand_drag.SandDrag`) acting on the gripper
and on the plate while they are below its surface. The sand holds the buried plate in place and
upright (elastically, up to its yield force) and lets a tool sweep through it against a steady,
depth-dependent drag.

Hidden (vision cannot resolve them, privileged): where the plate is in the box (its centre and its
yaw), how tall it is (so how deep its top edge lies under the surface) and how strongly the sand
resists (its resistivity). Visible: the box's place and the sand's surface.

The scripted demonstrator (hybrid) does what an operator with force feedback does: it sweeps the
closed gripper through the sand along lanes until the F/T sensor feels more resistance than the
sand's own drag (the plate), feels along the plate a second time to get its direction, touches
its top edge from above, turns the fingers across the plate's thickness, straddles the edge and
grips (a finger landing on the edge is felt, located from the sensed torque and corrected; a grip
that closes on nothing, or that does not carry the plate when pulled, is retried), then lifts the
plate clear of the sand and holds it. The position-only demonstrator sees the box but not the
plate: it grasps at the nominal place (the box centre, the nominal yaw and height) with position
control only, which holds for the seeds where the plate happens to lie under its fingers.

Success: the plate's lowest point held at least `lift_clearance_m` above the sand's surface, in
contact with the fingers, for `hold_s`. Failures: overload, invalid_command (the controller's
latched faults), plate_dropped (the plate was out of the sand and fell back), and, for a trial
that ends undecided, plate_not_found (the gripper never touched the plate), plate_not_lifted
(it touched it but the plate never left the sand) or timeout.

The package: `config` (RetrievePlateConfig: every number), `scene` (the task: the draw, the box,
the sand and the plate), `expert` (the sand probe and the two demonstrators, the hybrid one an
explicit state machine) and `monitor` (the success check).
"""

from fvla_drake.tasks.expert import PAD_BELOW_TCP
from fvla_drake.tasks.retrieve_plate.config import CFG, RetrievePlateConfig
from fvla_drake.tasks.retrieve_plate.expert import (CLOSED_BLOCK_HALF, NominalGraspPlan, PlateEstimate, PlateSearchPlan,
                                                    ProbeResult, SandProbe, SearchRecord, TimedMove, grasp_yaw_for_normal,
                                                    tool_pose)
from fvla_drake.tasks.retrieve_plate.monitor import (FAILURE_NOT_FOUND, FAILURE_NOT_LIFTED, FAILURE_PLATE_DROPPED,
                                                     RetrievePlateMonitor)
from fvla_drake.tasks.retrieve_plate.scene import RetrievePlate

__all__ = ["CFG", "CLOSED_BLOCK_HALF", "FAILURE_NOT_FOUND", "FAILURE_NOT_LIFTED", "FAILURE_PLATE_DROPPED",
           "NominalGraspPlan", "PAD_BELOW_TCP", "PlateEstimate", "PlateSearchPlan", "ProbeResult", "RetrievePlate",
           "RetrievePlateConfig", "RetrievePlateMonitor", "SandProbe", "SearchRecord", "TimedMove",
           "grasp_yaw_for_normal", "tool_pose"]
