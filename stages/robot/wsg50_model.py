"""The UR5 with a Schunk WSG 50-110 parallel gripper on its flange, in place of the pusher,
as a URDF (for executing grasps in the simulator).

The gripper's meshes are pybullet_data's (``gripper/meshes``), placed as its SDF places
them (``stages.grasping.gripper``). Each finger is one prismatic joint along the closing axis
whose value is the finger's travel inwards from the model's zero (pads 104 mm apart): the
pads' gap is ``ref_gap - 2 q``. Collision shapes are boxes around the palm, the guides, the
fingers' roots and their pads; the pads carry the friction. The tool frame (``TCP_LINK``) is
the grasp frame G: midway between the pads at their middle, z along the fingers, x closing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.grasping.gripper import (FINGER_IN_LINK_Z_M, GUIDE_IN_LINK_Z_M, LEFT_FINGER_LINK_M, PAD_CENTRE_Z_M,
                                     wsg50_mesh_dir)
from stages.robot.ur5_model import UR5_URDF, resolve_urdf_path, robot_share_dir

TCP_LINK = "grasp_tcp"
FINGER_JOINTS = ("wsg_left_joint", "wsg_right_joint")
REF_GAP_M = 0.104  # the pads' gap at the finger joints' zero (the meshes' placement)
# collision boxes of the left finger in W (m): (min corner, max corner), from its meshes
_LEFT_BOXES = {
    "guide": ((-0.073, -0.015, 0.0594), (-0.055, 0.015, 0.0965)),
    "root": ((-0.075, -0.015, 0.0805), (-0.055, 0.015, 0.123)),
    "pad": ((-0.066, -0.010, 0.128), (-0.052, 0.010, 0.1535)),
}
PALM_BOX = ((-0.073, -0.025, 0.0), (0.073, 0.025, 0.0725))


def _box_xml(lo, hi, mirror: bool = False) -> str:
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    if mirror:
        lo, hi = lo * [-1, 1, 1], hi * [-1, 1, 1]
    centre, size = (lo + hi) / 2, np.abs(hi - lo)
    return (f'<collision><origin xyz="{centre[0]:.5f} {centre[1]:.5f} {centre[2]:.5f}"/><geometry><box size="'
            f'{size[0]:.5f} {size[1]:.5f} {size[2]:.5f}"/></geometry></collision>')


def _finger_xml(side: str, meshes: Path, pad_friction: float, max_force_n: float) -> str:
    mirror = side == "right"
    sign = -1.0 if mirror else 1.0
    yaw = np.pi if mirror else 0.0
    link = LEFT_FINGER_LINK_M * [sign, 1, 1]
    visuals = "".join(
        f'<visual><origin xyz="{link[0]:.5f} 0 {link[2] + dz:.5f}" rpy="0 0 {yaw:.6f}"/><geometry><mesh '
        f'filename="{meshes / name}" scale="0.001 0.001 0.001"/></geometry></visual>'
        for name, dz in (("GUIDE_WSG50_110.stl", GUIDE_IN_LINK_Z_M), ("WSG-FMF.stl", FINGER_IN_LINK_Z_M)))
    boxes = "".join(_box_xml(lo, hi, mirror) for lo, hi in _LEFT_BOXES.values())
    return f"""
  <joint name="wsg_{side}_joint" type="prismatic">
    <parent link="wsg_base"/><child link="wsg_{side}"/><origin xyz="0 0 0"/>
    <axis xyz="{sign:.0f} 0 0"/><limit lower="-0.01" upper="0.05" effort="{max_force_n}" velocity="0.2"/>
  </joint>
  <link name="wsg_{side}">
    <contact><lateral_friction value="{pad_friction}"/><spinning_friction value="0.002"/></contact>
    {visuals}{boxes}
    <inertial><origin xyz="{link[0]:.5f} 0 0.1"/><mass value="0.1"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
  </link>"""


def write_gripper_robot_urdf(out_path: Path, pad_friction: float = 1.0, max_force_n: float = 80.0,
                             base_urdf: str = UR5_URDF) -> Path:
    """Write the UR5 + WSG 50 URDF to ``out_path`` (absolute mesh paths). ``pad_friction``:
    the pads' Coulomb coefficient (pybullet multiplies the two bodies', so 1.0 leaves the
    object's own); ``max_force_n``: each finger joint's force limit (the WSG 50 grips with up
    to 80 N)."""
    meshes = wsg50_mesh_dir()
    text = resolve_urdf_path(base_urdf).read_text().replace("package://", f"{robot_share_dir()}/")
    fingers = "".join(_finger_xml(side, meshes, pad_friction, max_force_n) for side in ("left", "right"))
    gripper = f"""
  <joint name="tool0-wsg_joint" type="fixed">
    <parent link="tool0"/><child link="wsg_base"/><origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="wsg_base">
    <visual><geometry><mesh filename="{meshes / 'WSG50_110.stl'}" scale="1 1 1"/></geometry>
      <material name="wsg_grey"><color rgba="0.35 0.4 0.55 1"/></material></visual>
    {_box_xml(*PALM_BOX)}
    <inertial><origin xyz="0 0 0.036"/><mass value="1.2"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial>
  </link>{fingers}
  <joint name="wsg_tcp_joint" type="fixed">
    <parent link="wsg_base"/><child link="{TCP_LINK}"/><origin xyz="0 0 {PAD_CENTRE_Z_M}" rpy="0 0 0"/>
  </joint>
  <link name="{TCP_LINK}">
    <inertial><mass value="0.001"/><inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/></inertial>
  </link>
"""
    idx = text.rfind("</robot>")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(text[:idx] + gripper + text[idx:])
    return out_path


def finger_travel(gap_m: float) -> float:
    """The finger joints' value (m, inwards) at which the pads are ``gap_m`` apart."""
    return (REF_GAP_M - float(gap_m)) / 2.0
