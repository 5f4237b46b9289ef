"""End-effector pose from joint measurements (forward kinematics of the controller's model)."""

from __future__ import annotations

from pydrake.systems.framework import LeafSystem

from fvla_drake.robot_model import NUM_ARM_JOINTS, RizonModel


class EndEffectorPoseSensor(LeafSystem):
    """The TCP pose a real robot reports: forward kinematics of its measured joint angles.

    @system
    name: EndEffectorPoseSensor
    input_ports:
    - robot_state  (14: arm q rad, v rad/s)
    output_ports:
    - ee_pose      (7: p_WE m, q_WE [w, x, y, z] in the reference hemisphere, q_WE . REF >= 0)
    @endsystem

    Rate: none of its own; computed when read (the policy reads it at the frame rate).

    q and -q are one rotation: q_WE is the one with q_WE . REF >= 0, REF =
    `config.ORIENTATION_HEMISPHERE_REF` (the tool pointing straight down), not the usual w >= 0,
    which would put every downward tool (w ~ 0) on the sign boundary and flip it from frame to
    frame (`RizonModel.ee_pose`).
    """

    def __init__(self, model: RizonModel):
        super().__init__()
        self._model = model
        self.DeclareVectorInputPort("robot_state", 2 * NUM_ARM_JOINTS)
        self.DeclareVectorOutputPort("ee_pose", 7, self._calc)

    def _calc(self, context, output) -> None:
        q = self.get_input_port(0).Eval(context)[:NUM_ARM_JOINTS]
        output.SetFromVector(self._model.ee_pose(q))
