"""The UR5 model with the paper's cylinder pusher on its flange, as a URDF.

The UR5 comes from example-robot-data (``ur5_robot.urdf``); its ``package://`` mesh paths
are resolved to absolute files, and a ``pusher`` cylinder plus a ``pusher_tip`` frame are
fixed to ``tool0``. The tip frame is the tool frame the robot interface moves.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.params import non_negative, positive

UR5_URDF = "example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"
TIP_LINK = "pusher_tip"
#: the UR controller's base frame ("base" in the URDF) is base_link turned by pi about z;
#: robot-frame poses (the robot interface, ur-rtde) are in that frame
T_BASELINK_BASE_YAW = 3.141592653589793
UR5_JOINTS = [
    "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
]


@dataclass
class PusherParams:
    length_m: float = positive(0.16)
    radius_m: float = positive(0.012)
    friction: float = non_negative(0.9)  # a rubber tip: the contact sticks instead of sliding off


def robot_share_dir() -> Path:
    """The folder ``package://`` URIs of example-robot-data resolve against."""
    import pybullet

    share = Path(pybullet.__file__).parent / "cmeel.prefix" / "share"
    if not (share / UR5_URDF).is_file():
        import sysconfig

        share = Path(sysconfig.get_paths()["purelib"]) / "cmeel.prefix" / "share"
    if not (share / UR5_URDF).is_file():
        raise FileNotFoundError(f"example-robot-data's {UR5_URDF} is not installed (looked in {share})")
    return share


def resolve_urdf_path(urdf: str) -> Path:
    """A URDF path from config: absolute, or relative to example-robot-data's share folder."""
    p = Path(urdf)
    return p if p.is_absolute() else robot_share_dir() / p


def write_robot_urdf(out_path: Path, pusher: PusherParams, base_urdf: str = UR5_URDF) -> Path:
    """Write the arm + pusher URDF to ``out_path`` with absolute mesh paths."""
    src = resolve_urdf_path(base_urdf)
    share = robot_share_dir()
    text = src.read_text().replace("package://", f"{share}/")
    L, r = pusher.length_m, pusher.radius_m
    pusher_xml = f"""
  <joint name="tool0-pusher_joint" type="fixed">
    <parent link="tool0"/>
    <child link="pusher"/>
    <origin xyz="0 0 {L / 2}" rpy="0 0 0"/>
  </joint>
  <link name="pusher">
    <contact>
      <lateral_friction value="{pusher.friction}"/>
    </contact>
    <visual>
      <geometry><cylinder radius="{r}" length="{L}"/></geometry>
      <material name="pusher_grey"><color rgba="0.55 0.55 0.6 1"/></material>
    </visual>
    <collision>
      <geometry><cylinder radius="{r}" length="{L}"/></geometry>
    </collision>
    <inertial>
      <mass value="0.2"/>
      <inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0003" iyz="0" izz="0.00002"/>
    </inertial>
  </link>
  <joint name="pusher-tip_joint" type="fixed">
    <parent link="pusher"/>
    <child link="{TIP_LINK}"/>
    <origin xyz="0 0 {L / 2}" rpy="0 0 0"/>
  </joint>
  <link name="{TIP_LINK}">
    <inertial>
      <mass value="0.001"/>
      <inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/>
    </inertial>
  </link>
"""
    idx = text.rfind("</robot>")
    text = text[:idx] + pusher_xml + text[idx:]
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(text)
    return out_path
