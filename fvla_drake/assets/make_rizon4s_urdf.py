"""Writes `rizon4s_ag95.urdf`: the Flexiv Rizon 4s, a 6-axis F/T sensor and an AG-95-like gripper.

Run `python -m fvla_drake.assets.make_rizon4s_urdf` to regenerate the committed file; a test
checks that the committed file equals what this script writes, so the numbers below are the
single source of the model.

Kinematics, joint limits and masses: Flexiv's public RDK kinematics file, as tabulated in
`shared/reference/rizon4s.md`. Flexiv's meshes are not public, so each link is a capsule-like
cylinder sized to its offset to the next joint. The vendor's inertias are "blurred" and several
are zero; where a vendor inertia is not physically valid (zero or failing the triangle
inequality) it is replaced by that of a solid cylinder of the link's mass and size.

Frames below the flange (docs/conventions.md):
- `ft_sensor`: the sensor body, welded to the flange (fixed joint `flange_to_ft_sensor`).
- `gripper_base`: welded to the sensor by `ft_sensor_joint`, the MEASURING weld. Its child frame
  is the sensor frame S: origin on the sensor's tool-side face, axes parallel to the flange.
- `left_finger`, `right_finger`: prismatic along S's y, each 0 to 47.5 mm (95 mm stroke).
- `tcp`: the end-effector frame E between the finger pads, axes parallel to S.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fvla_drake.config import GRIPPER_MAX_OPENING_M

PI = math.pi

# name, parent, child, xyz, rpy, axis, lower, upper, effort Nm, velocity rad/s (rizon4s.md)
ARM_JOINTS = [
    ("joint1", "base_link", "link1", (0, 0, 0.155), (0, 0, -PI), (0, 0, 1), -2.7925, 2.7925, 123, 2.0944),
    ("joint2", "link1", "link2", (0, 0.03, 0.21), (0, 0, 0), (0, 1, 0), -2.2689, 2.2689, 123, 2.0944),
    ("joint3", "link2", "link3", (0, 0.035, 0.205), (0, 0, 0), (0, 0, 1), -2.9671, 2.9671, 64, 2.4435),
    ("joint4", "link3", "link4", (-0.02, -0.03, 0.19), (0, 0, -PI), (0, 1, 0), -1.8675, 2.6878, 64, 2.4435),
    ("joint5", "link4", "link5", (-0.02, 0.025, 0.195), (0, 0, -PI), (0, 0, 1), -2.9671, 2.9671, 39, 4.8869),
    ("joint6", "link5", "link6", (0, 0.03, 0.19), (0, 0, 0), (0, 1, 0), -1.3963, 4.5379, 39, 4.8869),
    ("joint7", "link6", "link7", (-0.055, 0.07, 0.11), (0, -PI / 2, 0), (0, 0, 1), -2.9671, 2.9671, 39, 4.8869),
]
FLANGE_XYZ = (0, 0, 0.124)
FLANGE_RPY = (0, 0, -PI)

# link: mass kg, com xyz m, vendor (ixx, iyy, izz) kg m^2 (rizon4s.md, "blurred")
ARM_DYNAMICS = {
    "base_link": (3.7, (0, 0, 0.09), (0.02, 0.02, 0.01)),
    "link1": (3.7, (0, 0.01, 0.15), (0.03, 0.03, 0.01)),
    "link2": (2.7, (0, 0.04, 0.10), (0.02, 0.02, 0.00)),
    "link3": (2.4, (-0.01, 0, 0.13), (0.01, 0.01, 0.00)),
    "link4": (2.4, (-0.01, 0.03, 0.10), (0.02, 0.02, 0.00)),
    "link5": (2.4, (0, 0, 0.13), (0.01, 0.01, 0.00)),
    "link6": (2.1, (-0.01, 0.06, 0.07), (0.01, 0.01, 0.00)),
    "link7": (1.4, (0, 0, 0.05), (0.00, 0.00, 0.00)),
}
ARM_LINK_RADIUS = {"base_link": 0.065, "link1": 0.06, "link2": 0.055, "link3": 0.05,
                   "link4": 0.05, "link5": 0.045, "link6": 0.045, "link7": 0.04}

# Below the flange.
FT_SENSOR_MASS = 0.30          # kg; a 6-axis sensor of the Axia80 class
FT_SENSOR_RADIUS = 0.04        # m
FT_SENSOR_HEIGHT = 0.035       # m; S is on the tool-side face
GRIPPER_BASE_MASS = 0.80       # kg; AG-95 is about 1 kg with its fingers (rizon4s.md)
GRIPPER_BASE_SIZE = (0.06, 0.12, 0.11)   # m; x, y, z (z along the tool axis)
FINGER_MASS = 0.10             # kg each
FINGER_SIZE = (0.02, 0.012, 0.05)        # m; pad width x, thickness y, length z
FINGER_STROKE = GRIPPER_MAX_OPENING_M / 2   # m each side: the AG-95 opening, 0-95 mm
PAD_STIFFNESS = 3.0e4         # N/m; rubber finger pads (point-contact stiffness)
PAD_DISSIPATION = 20.0        # s/m; Hunt-Crossley dissipation of the rubber pads
PAD_FRICTION = (1.0, 0.9)     # static, dynamic: rubber on most surfaces
FINGER_EFFORT = 160.0          # N; AG-95 maximum grip force
FINGER_VELOCITY = 0.15         # m/s
TCP_Z = GRIPPER_BASE_SIZE[2] + 0.04      # m from S to E: between the finger pads
STUD_RADIUS = 0.0025          # m; rubber studs on each pad's inner face (multi-point grasp contact)
STUD_PROTRUSION = 0.001       # m; how far a stud stands out of the pad face
STUD_X = (-0.006, 0.006)      # m; stud columns across the pad (S's x)
STUD_Z = (0.014, 0.026, 0.038, 0.046)    # m; stud rows along the pad, from the finger frame
"""A box-on-box point contact is a single point, on which a grasped part pivots and slides; the
studs give each pad eight contact points, as a real pad's area would."""


def _cylinder_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    """Solid cylinder along z: (ixx, iyy, izz) about its centre of mass."""
    ixx = mass * (3 * radius**2 + length**2) / 12.0
    return ixx, ixx, 0.5 * mass * radius**2


def _box_inertia(mass: float, size: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, z = size
    return mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12


def _valid_inertia(i: tuple[float, float, float]) -> bool:
    a, b, c = i
    return min(i) > 0 and a + b >= c and b + c >= a and a + c >= b


def _fmt(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def _segment_geometry(offset: np.ndarray, radius: float) -> tuple[str, str]:
    """Origin (xyz rpy) and length of a cylinder from the link origin to `offset`."""
    length = float(np.linalg.norm(offset))
    if length < 1e-9:
        return "0 0 0", "0 0 0", 0.0
    d = offset / length
    # Rotation taking z to d: pitch about y then yaw about z (URDF rpy = fixed-axis x-y-z).
    pitch = math.acos(max(-1.0, min(1.0, d[2])))
    yaw = math.atan2(d[1], d[0])
    mid = offset / 2
    return _fmt(mid), f"0 {pitch:.10g} {yaw:.10g}", length


def _link(name: str, mass: float, com, inertia, visuals: list[str], collisions: list[str]) -> str:
    ixx, iyy, izz = inertia
    body = [f'  <link name="{name}">']
    body.append("    <inertial>")
    body.append(f'      <origin xyz="{_fmt(com)}" rpy="0 0 0"/>')
    body.append(f'      <mass value="{mass:.10g}"/>')
    body.append(f'      <inertia ixx="{ixx:.10g}" iyy="{iyy:.10g}" izz="{izz:.10g}" ixy="0" ixz="0" iyz="0"/>')
    body.append("    </inertial>")
    body += visuals + collisions
    body.append("  </link>")
    return "\n".join(body)


def _shape(tag: str, xyz: str, rpy: str, geometry: str, material: str | None = None, name: str = "",
           extra: str = "") -> str:
    nm = f' name="{name}"' if name else ""
    mat = f'\n      <material name="{material}"/>' if material else ""
    return (f"    <{tag}{nm}>\n      <origin xyz=\"{xyz}\" rpy=\"{rpy}\"/>\n"
            f"      <geometry>{geometry}</geometry>{mat}{extra}\n    </{tag}>")


def _pad_properties() -> str:
    """Drake's proximity properties of the rubber pads (ignored by other URDF readers)."""
    return ("\n      <drake:proximity_properties>"
            f"\n        <drake:point_contact_stiffness value=\"{PAD_STIFFNESS:g}\"/>"
            f"\n        <drake:hunt_crossley_dissipation value=\"{PAD_DISSIPATION:g}\"/>"
            f"\n        <drake:mu_static value=\"{PAD_FRICTION[0]:g}\"/>"
            f"\n        <drake:mu_dynamic value=\"{PAD_FRICTION[1]:g}\"/>"
            "\n      </drake:proximity_properties>")


def build_urdf() -> str:
    out = ['<?xml version="1.0"?>',
           "<!-- Generated by fvla_drake/assets/make_rizon4s_urdf.py: edit that file, not this one. -->",
           '<robot name="rizon4s_ag95" xmlns:drake="http://drake.mit.edu">',
           '  <material name="arm_white"><color rgba="0.92 0.92 0.92 1"/></material>',
           '  <material name="joint_grey"><color rgba="0.35 0.35 0.38 1"/></material>',
           '  <material name="sensor_blue"><color rgba="0.15 0.35 0.75 1"/></material>',
           '  <material name="gripper_black"><color rgba="0.12 0.12 0.12 1"/></material>',
           '  <material name="pad_orange"><color rgba="0.95 0.55 0.10 1"/></material>']
    offsets = {j[1]: np.array(j[3], dtype=float) for j in ARM_JOINTS}
    offsets["link7"] = np.array(FLANGE_XYZ, dtype=float)
    for link, (mass, com, vendor_i) in ARM_DYNAMICS.items():
        r = ARM_LINK_RADIUS[link]
        xyz, rpy, length = _segment_geometry(offsets[link], r)
        inertia = vendor_i if _valid_inertia(vendor_i) else _cylinder_inertia(mass, r, max(length, 2 * r))
        cyl = f'<cylinder radius="{r}" length="{length:.10g}"/>'
        visuals = [_shape("visual", xyz, rpy, cyl, "arm_white"),
                   _shape("visual", "0 0 0", "0 0 0", f'<sphere radius="{r * 1.08:.4g}"/>', "joint_grey")]
        # Collision only where the arm meets the workspace: the wrist (link6, link7).
        collisions = []
        if link in ("link6", "link7"):
            collisions.append(_shape("collision", xyz, rpy, cyl, name=f"{link}_collision"))
        out.append(_link(link, mass, com, inertia, visuals, collisions))
    for name, parent, child, xyz, rpy, axis, lo, hi, effort, vel in ARM_JOINTS:
        out.append(f'  <joint name="{name}" type="revolute">\n    <parent link="{parent}"/>\n'
                   f'    <child link="{child}"/>\n    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n'
                   f'    <axis xyz="{_fmt(axis)}"/>\n'
                   f'    <limit lower="{lo}" upper="{hi}" effort="{effort}" velocity="{vel}"/>\n'
                   f'    <dynamics damping="0.0" friction="0.0"/>\n  </joint>')
    # Flange (massless frame welded to link7).
    out.append('  <link name="flange"/>')
    out.append(f'  <joint name="link7_to_flange" type="fixed">\n    <parent link="link7"/>\n'
               f'    <child link="flange"/>\n    <origin xyz="{_fmt(FLANGE_XYZ)}" rpy="{_fmt(FLANGE_RPY)}"/>\n  </joint>')
    # F/T sensor body.
    h, r = FT_SENSOR_HEIGHT, FT_SENSOR_RADIUS
    cyl = f'<cylinder radius="{r}" length="{h}"/>'
    out.append(_link("ft_sensor", FT_SENSOR_MASS, (0, 0, h / 2), _cylinder_inertia(FT_SENSOR_MASS, r, h),
                     [_shape("visual", f"0 0 {h / 2}", "0 0 0", cyl, "sensor_blue")],
                     [_shape("collision", f"0 0 {h / 2}", "0 0 0", cyl, name="ft_sensor_collision")]))
    out.append('  <joint name="flange_to_ft_sensor" type="fixed">\n    <parent link="flange"/>\n'
               '    <child link="ft_sensor"/>\n    <origin xyz="0 0 0" rpy="0 0 0"/>\n  </joint>')
    # Gripper base, its frame is S (the measuring weld's child frame).
    bx, by, bz = GRIPPER_BASE_SIZE
    box = f'<box size="{bx} {by} {bz}"/>'
    out.append(_link("gripper_base", GRIPPER_BASE_MASS, (0, 0, bz / 2), _box_inertia(GRIPPER_BASE_MASS, GRIPPER_BASE_SIZE),
                     [_shape("visual", f"0 0 {bz / 2}", "0 0 0", box, "gripper_black")],
                     [_shape("collision", f"0 0 {bz / 2}", "0 0 0", box, name="gripper_base_collision")]))
    out.append(f'  <joint name="ft_sensor_joint" type="fixed">\n    <parent link="ft_sensor"/>\n'
               f'    <child link="gripper_base"/>\n    <origin xyz="0 0 {h}" rpy="0 0 0"/>\n  </joint>')
    # Fingers: a pad hanging below the base, sliding along y. Finger frame origin on the
    # gripper's centre line at the base's bottom face; q = opening / 2.
    fx, fy, fz = FINGER_SIZE
    for side, sign in (("left", 1.0), ("right", -1.0)):
        pad_xyz = f"0 {sign * fy / 2:.10g} {fz / 2:.10g}"
        pad = f'<box size="{fx} {fy} {fz}"/>'
        studs = []
        for i, sx in enumerate(STUD_X):
            for j, sz in enumerate(STUD_Z):
                y = sign * (STUD_RADIUS - STUD_PROTRUSION)
                studs.append(_shape("collision", f"{sx:g} {y:.10g} {sz:g}", "0 0 0", f'<sphere radius="{STUD_RADIUS}"/>',
                                    name=f"{side}_finger_stud_{i}{j}", extra=_pad_properties()))
        out.append(_link(f"{side}_finger", FINGER_MASS, (0, sign * fy / 2, fz / 2), _box_inertia(FINGER_MASS, FINGER_SIZE),
                         [_shape("visual", pad_xyz, "0 0 0", pad, "pad_orange")],
                         [_shape("collision", pad_xyz, "0 0 0", pad, name=f"{side}_finger_collision",
                                 extra=_pad_properties())] + studs))
        out.append(f'  <joint name="{side}_finger_joint" type="prismatic">\n    <parent link="gripper_base"/>\n'
                   f'    <child link="{side}_finger"/>\n    <origin xyz="0 0 {bz}" rpy="0 0 0"/>\n'
                   f'    <axis xyz="0 {sign:g} 0"/>\n'
                   f'    <limit lower="0" upper="{FINGER_STROKE}" effort="{FINGER_EFFORT}" velocity="{FINGER_VELOCITY}"/>\n'
                   f'    <dynamics damping="2.0" friction="0.0"/>\n  </joint>')
    out.append('  <link name="tcp"/>')
    out.append(f'  <joint name="gripper_base_to_tcp" type="fixed">\n    <parent link="gripper_base"/>\n'
               f'    <child link="tcp"/>\n    <origin xyz="0 0 {TCP_Z:.10g}" rpy="0 0 0"/>\n  </joint>')
    for j in [j[0] for j in ARM_JOINTS] + ["left_finger_joint", "right_finger_joint"]:
        out.append(f'  <transmission name="{j}_tx">\n    <type>transmission_interface/SimpleTransmission</type>\n'
                   f'    <joint name="{j}"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>\n'
                   f'    <actuator name="{j}_motor"><mechanicalReduction>1</mechanicalReduction></actuator>\n'
                   f'  </transmission>')
    out.append("</robot>")
    return "\n".join(out) + "\n"


URDF_PATH = Path(__file__).with_name("rizon4s_ag95.urdf")


def main() -> None:
    URDF_PATH.write_text(build_urdf())
    print(URDF_PATH)


if __name__ == "__main__":
    main()
