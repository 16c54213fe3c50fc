"""What travels on a recording's topics: topic names and types, frame ids, image encodings,
the ROS 2 message definitions stored as MCAP schemas, and rosbag2's QoS channel metadata."""

from __future__ import annotations

#: role -> topic name.
TOPICS: dict[str, str] = {
    "color": "/camera/color/image_raw",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "camera_info": "/camera/color/camera_info",
    "joint_states": "/joint_states",
    "tf_static": "/tf_static",
    "poke_events": "/poke/events",
}

#: role -> ROS 2 message type (the MCAP schema name).
TOPIC_TYPES: dict[str, str] = {
    "color": "sensor_msgs/msg/Image",
    "depth": "sensor_msgs/msg/Image",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "joint_states": "sensor_msgs/msg/JointState",
    "tf_static": "tf2_msgs/msg/TFMessage",
    "poke_events": "std_msgs/msg/String",
}

WORLD_FRAME = "world"
BASE_FRAME = "base_link"
CAMERA_FRAME = "camera_color_optical_frame"

COLOR_ENCODING = "rgb8"
DEPTH_ENCODING = "16UC1"
DEPTH_SCALE_M = 1e-3  # metres per unit of the 16UC1 depth image

_SEP = "=" * 80

# Genuine ROS 2 Humble message definitions (fields, defaults; comments dropped), concatenated
# the way rosbag2 stores them: the main .msg text, then one "MSG: pkg/Type" section per
# dependency.
_MSG_TEXT: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/String": "string data\n",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "sensor_msgs/Image": (
        "std_msgs/Header header\n"
        "uint32 height\n"
        "uint32 width\n"
        "string encoding\n"
        "uint8 is_bigendian\n"
        "uint32 step\n"
        "uint8[] data\n"
    ),
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\n"
        "uint32 height\n"
        "uint32 width\n"
        "string distortion_model\n"
        "float64[] d\n"
        "float64[9]  k\n"
        "float64[9]  r\n"
        "float64[12] p\n"
        "uint32 binning_x\n"
        "uint32 binning_y\n"
        "RegionOfInterest roi\n"
    ),
    "sensor_msgs/JointState": (
        "std_msgs/Header header\n"
        "string[] name\n"
        "float64[] position\n"
        "float64[] velocity\n"
        "float64[] effort\n"
    ),
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
    ),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
}

# Dependencies of each type, depth first, in the order rosbag2 writes them.
_MSG_DEPS: dict[str, list[str]] = {
    "sensor_msgs/Image": ["std_msgs/Header", "builtin_interfaces/Time"],
    "sensor_msgs/CameraInfo": [
        "std_msgs/Header",
        "builtin_interfaces/Time",
        "sensor_msgs/RegionOfInterest",
    ],
    "sensor_msgs/JointState": ["std_msgs/Header", "builtin_interfaces/Time"],
    "tf2_msgs/TFMessage": [
        "geometry_msgs/TransformStamped",
        "std_msgs/Header",
        "builtin_interfaces/Time",
        "geometry_msgs/Transform",
        "geometry_msgs/Vector3",
        "geometry_msgs/Quaternion",
    ],
    "std_msgs/String": [],
}


def message_definition(msg_type: str) -> str:
    """The concatenated ``ros2msg`` text of ``msg_type`` (e.g. ``"sensor_msgs/msg/Image"``)."""
    pkg, _, name = msg_type.split("/")
    short = f"{pkg}/{name}"
    parts = [_MSG_TEXT[short]]
    for dep in _MSG_DEPS[short]:
        parts.append(f"{_SEP}\nMSG: {dep}\n{_MSG_TEXT[dep]}")
    return "".join(parts)


def qos_profile_yaml(*, transient_local: bool = False, depth: int = 10) -> str:
    """rosbag2 (Humble) ``offered_qos_profiles`` channel metadata: a YAML list of one
    profile, enums as integers (history 1 keep_last, reliability 1 reliable, durability
    1 transient_local / 2 volatile, liveliness 1 automatic); durations "infinite" as Humble
    reports them."""
    inf = "\n    sec: 2147483647\n    nsec: 4294967295"
    return (
        "- history: 1\n"
        f"  depth: {int(depth)}\n"
        "  reliability: 1\n"
        f"  durability: {1 if transient_local else 2}\n"
        f"  deadline:{inf}\n"
        f"  lifespan:{inf}\n"
        "  liveliness: 1\n"
        f"  liveliness_lease_duration:{inf}\n"
        "  avoid_ros_namespace_conventions: false"
    )

