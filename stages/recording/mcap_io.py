"""The ROS 2 MCAP recording: the boundary between the robot (or the simulator) and everything
downstream.

A recording is one MCAP file (profile ``ros2``, CDR messages, ``ros2msg`` schemas, chunked and
zstd-compressed) that ``ros2 bag`` (with :func:`write_rosbag2_metadata`), Foxglove and the
``rosbags`` package open as they are. Its topics (role in :data:`TOPICS`: topic, type):

- ``color``: ``/camera/color/image_raw``, ``sensor_msgs/msg/Image``, encoding ``rgb8``,
  (H, W, 3) uint8.
- ``depth``: ``/camera/aligned_depth_to_color/image_raw``, ``sensor_msgs/msg/Image``,
  encoding ``16UC1``: depth aligned to the colour image, uint16 millimetres, 0 = no
  measurement.
- ``camera_info``: ``/camera/color/camera_info``, ``sensor_msgs/msg/CameraInfo``: K, R = I,
  P = [K | 0], D zeros (``plumb_bob``); one per colour frame.
- ``joint_states``: ``/joint_states``, ``sensor_msgs/msg/JointState``: arm joint positions
  (rad) and velocities (rad/s), usually at a higher rate than the camera.
- ``tf_static``: ``/tf_static``, ``tf2_msgs/msg/TFMessage``: static transforms (e.g.
  world -> base_link, world -> camera_color_optical_frame), offered transient-local like
  ROS's static broadcaster.
- ``poke_events``: ``/poke/events``, ``std_msgs/msg/String``: one JSON object per event
  (free-form keys, e.g. ``{"proposal": 2, "iteration": 1, "phase": "start", "start": [x, y,
  z], "end": [x, y, z]}``).

Colour, depth and camera info of one frame carry the same stamp; images are in the frame
``camera_color_optical_frame`` (OpenCV convention: x right, y down, z forward). Every
timestamp is given by the caller as integer nanoseconds: a message's MCAP log time, publish
time and ``header.stamp`` are all that one value, and nothing here reads the wall clock, so
the same calls give byte-identical files.

Inside the code lengths are metres and angles radians; only the depth image is stored as
uint16 millimetres (ROS convention for ``16UC1``) and read back as float32 metres with NaN
where there was no measurement.

Downstream stages read recordings through :class:`Recording` and never touch MCAP
themselves; the simulator and the robot driver write them through :class:`RecordingWriter`.
"""

from __future__ import annotations

import io
import json
import struct
from collections import defaultdict, deque
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, MessageIndex, Schema
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2 import __version__ as _MCAP_ROS2_VERSION
# The CDR encoder that mcap_ros2.writer.Writer uses internally; we drive mcap's own Writer so
# that channels can carry rosbag2's "offered_qos_profiles" metadata, which mcap_ros2's Writer
# cannot set.
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from stages.geometry.transforms import matrix_to_quat, quat_to_matrix

# --------------------------------------------------------------------------------------------
# Topics, frames and message definitions
# --------------------------------------------------------------------------------------------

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


_MCAP_MAGIC = b"\x89MCAP0\r\n"
_OPCODE_MESSAGE_INDEX = 0x07


# --------------------------------------------------------------------------------------------
# Errors and small helpers
# --------------------------------------------------------------------------------------------


class RecordingError(Exception):
    """A recording cannot be read as asked. The message always names the file, and the
    topic when one is concerned (``.path``, ``.topic``)."""

    def __init__(self, path: Path | str, message: str, topic: str | None = None):
        self.path = Path(path)
        self.topic = topic
        where = f"recording {self.path}"
        if topic is not None:
            where += f", topic {topic}"
        super().__init__(f"{where}: {message}")


def _check_stamp(stamp_ns: int) -> int:
    if isinstance(stamp_ns, (bool, np.bool_)) or not isinstance(stamp_ns, (int, np.integer)):
        raise ValueError(f"stamp_ns must be an integer number of nanoseconds, got {stamp_ns!r}")
    stamp = int(stamp_ns)
    if not 0 <= stamp < 2**63:
        raise ValueError(f"stamp_ns must be in [0, 2**63), got {stamp}")
    return stamp


def _ros_time(stamp_ns: int) -> dict[str, int]:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def _header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": _ros_time(stamp_ns), "frame_id": frame_id}


def _as_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    return K


def _as_transform(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what}: transform must be a finite (4, 4) matrix, got {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{what}: the rotation part is not a rotation matrix")
    return T


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


class RecordingWriter:
    """Writes a recording (see the module docstring for the topics).

    Channels are registered on first use, so a writer that never calls, say,
    :meth:`write_poke_event` leaves that topic out. Messages may be written in any order, but
    writing them in time order keeps chunks time-local (faster random access).
    Deterministic: the same calls in the same order give byte-identical files.
    """

    def __init__(
        self,
        path: Path | str,
        *,
        camera_frame: str = CAMERA_FRAME,
        chunk_size: int = 1024 * 1024,
    ):
        self.path = Path(path)
        self.camera_frame = camera_frame
        self._file: IO[bytes] | None = open(self.path, "wb")
        self._writer = McapWriter(
            self._file,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
        )
        library = f"poking-perception stages/recording.py; mcap-ros2-support/{_MCAP_ROS2_VERSION}"
        self._writer.start(profile="ros2", library=library)
        self._schema_ids: dict[str, int] = {}
        self._encoders: dict[str, Any] = {}
        self._channel_ids: dict[str, int] = {}
        self._sequence: dict[str, int] = defaultdict(int)

    # -- low level ---------------------------------------------------------------------------

    def _channel(self, role: str) -> int:
        topic = TOPICS[role]
        if topic not in self._channel_ids:
            msg_type = TOPIC_TYPES[role]
            if msg_type not in self._schema_ids:
                text = message_definition(msg_type)
                self._schema_ids[msg_type] = self._writer.register_schema(
                    name=msg_type, encoding="ros2msg", data=text.encode()
                )
                self._encoders[msg_type] = serialize_dynamic(msg_type, text)[msg_type]
            metadata = {
                "offered_qos_profiles": qos_profile_yaml(
                    transient_local=(role == "tf_static"), depth=1 if role == "tf_static" else 10
                )
            }
            self._channel_ids[topic] = self._writer.register_channel(
                topic=topic,
                message_encoding="cdr",
                schema_id=self._schema_ids[msg_type],
                metadata=metadata,
            )
        return self._channel_ids[topic]

    def _write(self, role: str, stamp_ns: int, message: dict[str, Any]) -> None:
        if self._file is None:
            raise ValueError(f"{self.path}: the recording writer is closed")
        channel_id = self._channel(role)
        data = self._encoders[TOPIC_TYPES[role]](message)
        self._writer.add_message(
            channel_id=channel_id,
            log_time=stamp_ns,
            publish_time=stamp_ns,
            sequence=self._sequence[role],
            data=data,
        )
        self._sequence[role] += 1

    # -- per topic ---------------------------------------------------------------------------

    def write_color(self, stamp_ns: int, rgb: np.ndarray) -> None:
        """Colour image ``rgb`` (H, W, 3) uint8 on ``/camera/color/image_raw``."""
        stamp = _check_stamp(stamp_ns)
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        h, w = rgb.shape[:2]
        self._write(
            "color",
            stamp,
            {
                "header": _header(stamp, self.camera_frame),
                "height": h,
                "width": w,
                "encoding": COLOR_ENCODING,
                "is_bigendian": 0,
                "step": 3 * w,
                "data": np.ascontiguousarray(rgb).tobytes(),
            },
        )

    def write_depth(self, stamp_ns: int, depth_mm: np.ndarray) -> None:
        """Depth ``depth_mm`` (H, W) uint16 millimetres, 0 = no measurement, on
        ``/camera/aligned_depth_to_color/image_raw``."""
        stamp = _check_stamp(stamp_ns)
        depth_mm = np.asarray(depth_mm)
        if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
            raise ValueError(
                f"depth_mm must be (H, W) uint16 millimetres, got {depth_mm.shape} {depth_mm.dtype}"
            )
        h, w = depth_mm.shape
        self._write(
            "depth",
            stamp,
            {
                "header": _header(stamp, self.camera_frame),
                "height": h,
                "width": w,
                "encoding": DEPTH_ENCODING,
                "is_bigendian": 0,
                "step": 2 * w,
                "data": np.ascontiguousarray(depth_mm, dtype="<u2").tobytes(),
            },
        )

    def write_camera_info(self, stamp_ns: int, K: np.ndarray, width: int, height: int) -> None:
        """Pinhole intrinsics ``K`` (3, 3) in pixels for a ``width`` x ``height`` image on
        ``/camera/color/camera_info`` (R identity, P = [K | 0], D zeros, ``plumb_bob``)."""
        stamp = _check_stamp(stamp_ns)
        K = _as_K(K)
        P = np.zeros((3, 4))
        P[:, :3] = K
        self._write(
            "camera_info",
            stamp,
            {
                "header": _header(stamp, self.camera_frame),
                "height": int(height),
                "width": int(width),
                "distortion_model": "plumb_bob",
                "d": [0.0] * 5,
                "k": [float(v) for v in K.ravel()],
                "r": [float(v) for v in np.eye(3).ravel()],
                "p": [float(v) for v in P.ravel()],
                "binning_x": 0,
                "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            },
        )

    def write_frame(
        self, stamp_ns: int, rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray
    ) -> None:
        """One camera frame: colour ``rgb`` (H, W, 3) uint8, aligned depth ``depth_mm``
        (H, W) uint16 millimetres (0 = no measurement) and intrinsics ``K`` (3, 3), all with
        ``stamp_ns``. Raises ValueError on a wrong dtype or shape (nothing is written then)."""
        _check_stamp(stamp_ns)
        rgb = np.asarray(rgb)
        depth_mm = np.asarray(depth_mm)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
            raise ValueError(
                f"depth_mm must be (H, W) uint16 millimetres, got {depth_mm.shape} {depth_mm.dtype}"
            )
        if depth_mm.shape != rgb.shape[:2]:
            raise ValueError(
                f"depth {depth_mm.shape[1]}x{depth_mm.shape[0]} and colour "
                f"{rgb.shape[1]}x{rgb.shape[0]} (width x height) differ"
            )
        _as_K(K)
        h, w = depth_mm.shape
        self.write_color(stamp_ns, rgb)
        self.write_depth(stamp_ns, depth_mm)
        self.write_camera_info(stamp_ns, K, width=w, height=h)

    def write_static_transforms(
        self, stamp_ns: int, transforms: list[tuple[str, str, np.ndarray]]
    ) -> None:
        """One ``/tf_static`` message: ``(parent_frame, child_frame, T_parent_child)`` with
        ``T_parent_child`` (4, 4) rigid, metres (maps points from child to parent)."""
        stamp = _check_stamp(stamp_ns)
        entries = []
        for parent, child, T in transforms:
            T = _as_transform(T, f"{parent} -> {child}")
            q = matrix_to_quat(T[:3, :3])
            entries.append(
                {
                    "header": _header(stamp, str(parent)),
                    "child_frame_id": str(child),
                    "transform": {
                        "translation": dict(zip("xyz", (float(v) for v in T[:3, 3]))),
                        "rotation": dict(zip("xyzw", (float(v) for v in q))),
                    },
                }
            )
        self._write("tf_static", stamp, {"transforms": entries})

    def write_joint_state(
        self,
        stamp_ns: int,
        names: list[str],
        positions: np.ndarray,
        velocities: np.ndarray | None = None,
    ) -> None:
        """``/joint_states``: ``positions`` (n,) rad, ``velocities`` (n,) rad/s or None (then
        left empty, as ROS allows); effort is left empty."""
        stamp = _check_stamp(stamp_ns)
        names = [str(n) for n in names]
        positions = np.asarray(positions, dtype=np.float64).reshape(-1)
        if positions.shape != (len(names),):
            raise ValueError(f"{len(names)} joint names but positions has shape {positions.shape}")
        vel: list[float] = []
        if velocities is not None:
            v = np.asarray(velocities, dtype=np.float64).reshape(-1)
            if v.shape != positions.shape:
                raise ValueError(f"velocities {v.shape} and positions {positions.shape} differ")
            vel = [float(x) for x in v]
        self._write(
            "joint_states",
            stamp,
            {
                "header": _header(stamp, ""),
                "name": names,
                "position": [float(x) for x in positions],
                "velocity": vel,
                "effort": [],
            },
        )

    def write_poke_event(self, stamp_ns: int, event: dict) -> None:
        """``/poke/events``: ``event`` as a JSON object (keys sorted; numpy values become
        lists/numbers). ``stamp_ns`` is reserved: the reader adds it from the message time."""
        stamp = _check_stamp(stamp_ns)
        if not isinstance(event, dict):
            raise ValueError(f"a poke event must be a dict, got {type(event).__name__}")
        if "stamp_ns" in event and event["stamp_ns"] != stamp:
            raise ValueError("event key 'stamp_ns' is reserved (it is the message stamp)")
        event = {k: v for k, v in event.items() if k != "stamp_ns"}
        text = json.dumps(event, sort_keys=True, separators=(",", ":"), default=_json_default,
                          allow_nan=False)
        self._write("poke_events", stamp, {"data": text})

    # -- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        """Write the summary and footer and close the file. Idempotent."""
        if self._file is None:
            return
        try:
            self._writer.finish()
        finally:
            self._file.close()
            self._file = None

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


@dataclass
class Frame:
    """One colour frame with its aligned depth, intrinsics, camera pose and arm joints."""

    index: int  # 0-based colour frame index in the recording
    stamp_ns: int
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, NaN where there is no measurement (0 in the file)
    K: np.ndarray  # (3, 3) float64, pixels
    T_world_cam: np.ndarray  # (4, 4) from /tf_static (world -> camera_color_optical_frame)
    joint_names: list[str] = field(default_factory=list)
    joint_positions: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,) rad


def _decode_image_array(msg: Any, role: str) -> tuple[np.ndarray | None, str]:
    """Raw pixel array of an Image message: (H, W, C) or (H, W); None and a reason if the
    encoding is not supported for ``role``."""
    h, w, step, enc = int(msg.height), int(msg.width), int(msg.step), str(msg.encoding)
    data = msg.data
    if role == "color":
        channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(enc)
        if channels is None:
            return None, f"unsupported colour encoding {enc!r} (expected 'rgb8')"
        dtype = np.dtype(np.uint8)
    else:
        channels = 1
        if enc in ("16UC1", "mono16"):
            dtype = np.dtype(">u2" if msg.is_bigendian else "<u2")
        elif enc == "32FC1":
            dtype = np.dtype(">f4" if msg.is_bigendian else "<f4")
        else:
            return None, f"unsupported depth encoding {enc!r} (expected '16UC1')"
    row = w * channels * dtype.itemsize
    if step < row or len(data) < step * h:
        return None, (
            f"image data of {len(data)} bytes does not fit {w}x{h} {enc} with step {step}"
        )
    buf = np.frombuffer(data, dtype=np.uint8, count=step * h).reshape(h, step)[:, :row]
    arr = np.ascontiguousarray(buf).view(dtype).reshape((h, w, channels) if channels > 1 else (h, w))
    if role == "color":
        if enc.startswith("bgr"):
            arr = arr[..., 2::-1] if channels == 3 else arr[..., [2, 1, 0]]
        arr = np.ascontiguousarray(arr[..., :3])
        return arr, enc
    if dtype.kind == "u":
        depth = arr.astype(np.float32) * np.float32(DEPTH_SCALE_M)
        depth[arr == 0] = np.nan
    else:
        depth = arr.astype(np.float32)
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    return depth, enc


class Recording:
    """Reads a recording; downstream stages use this and never touch MCAP themselves.

    Opening validates the file (exists, is an MCAP, is not truncated, has the ``require``d
    topics with the expected types and messages, colour/depth/camera-info sizes agree, every
    colour frame has a depth image of the same stamp) and indexes message times from the MCAP
    message indexes (no image is decompressed beyond the first frame). Frames are decoded on
    demand. Stamps are the MCAP log times (:class:`RecordingWriter` makes them equal to
    ``header.stamp``); colour and depth are paired by identical stamps.
    """

    def __init__(
        self,
        path: Path | str,
        require: tuple[str, ...] = ("color", "depth", "camera_info", "tf_static"),
    ):
        self.path = Path(path)
        for role in require:
            if role not in TOPICS:
                raise ValueError(f"unknown topic role {role!r}; known: {sorted(TOPICS)}")
        self._decoders = DecoderFactory()
        self._small: tuple[Any, ...] | None = None  # lazily: joint states, poke events

        self._check_file()
        with self._open() as (reader, summary):
            self._channels_by_topic = self._read_channels(reader, summary)
            self._check_topics(require)
            self._stamps = self._index_stamps(reader, summary)
            self._check_counts(require)
            self._read_statics(reader)

    # -- opening -----------------------------------------------------------------------------

    def _error(self, message: str, topic: str | None = None) -> RecordingError:
        return RecordingError(self.path, message, topic)

    def _check_file(self) -> None:
        if not self.path.exists():
            raise self._error("file does not exist")
        if not self.path.is_file():
            raise self._error("is not a file")
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(len(_MCAP_MAGIC))
            if head != _MCAP_MAGIC:
                raise self._error(
                    f"not an MCAP file (it starts with {head[:8]!r}, not the MCAP magic)"
                )
            if size < 2 * len(_MCAP_MAGIC) + 29:
                raise self._error(f"truncated or damaged MCAP file (only {size} bytes)")
            f.seek(-len(_MCAP_MAGIC), io.SEEK_END)
            if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                raise self._error(
                    "truncated or damaged MCAP file: it does not end with the MCAP footer "
                    "magic (was the writer closed?)"
                )

    @contextmanager
    def _open(self) -> Iterator[tuple[SeekingReader, Any]]:
        """An MCAP reader on the file and its summary (None if the file has none)."""
        with open(self.path, "rb") as f:
            try:
                reader = SeekingReader(f, validate_crcs=True, decoder_factories=[self._decoders])
                summary = reader.get_summary()
            except Exception as exc:
                raise self._error(f"truncated or damaged MCAP file ({exc})") from exc
            yield reader, summary

    def _read_channels(self, reader: SeekingReader, summary: Any) -> dict[str, tuple[Channel, Schema | None]]:
        out: dict[str, tuple[Channel, Schema | None]] = {}
        try:
            if summary is not None and summary.channels:
                for ch in summary.channels.values():
                    out[ch.topic] = (ch, summary.schemas.get(ch.schema_id))
            else:  # no summary: scan the file
                for schema, ch, _ in reader.iter_messages(log_time_order=False):
                    out.setdefault(ch.topic, (ch, schema))
        except RecordingError:
            raise
        except Exception as exc:
            raise self._error(f"truncated or damaged MCAP file ({exc})") from exc
        return out

    def _check_topics(self, require: tuple[str, ...]) -> None:
        for role in require:
            topic = TOPICS[role]
            if topic not in self._channels_by_topic:
                have = ", ".join(sorted(self._channels_by_topic)) or "none"
                raise self._error(f"missing topic (the recording has: {have})", topic)
        for role, topic in TOPICS.items():
            if topic not in self._channels_by_topic:
                continue
            ch, schema = self._channels_by_topic[topic]
            name = schema.name if schema is not None else None
            if name != TOPIC_TYPES[role]:
                raise self._error(f"type is {name!r}, expected {TOPIC_TYPES[role]!r}", topic)
            if schema.encoding != "ros2msg" or ch.message_encoding != "cdr":
                raise self._error(
                    f"encoding is {ch.message_encoding!r}/{schema.encoding!r}, expected cdr/ros2msg",
                    topic,
                )

    def _index_stamps(self, reader: SeekingReader, summary: Any) -> dict[str, np.ndarray]:
        """Sorted int64 log times of every message, per topic, from the message indexes (no
        chunk is decompressed); a linear scan when the file has no indexes."""
        per_channel: dict[int, list[int]] = defaultdict(list)
        try:
            chunks = summary.chunk_indexes if summary is not None else []
            indexed = bool(chunks) and all(c.message_index_offsets for c in chunks)
            if indexed:
                with open(self.path, "rb") as f:
                    for chunk in chunks:
                        for channel_id, offset in chunk.message_index_offsets.items():
                            f.seek(offset)
                            opcode, length = struct.unpack("<BQ", f.read(9))
                            if opcode != _OPCODE_MESSAGE_INDEX:
                                raise ValueError(f"expected a message index at offset {offset}")
                            data = f.read(length)
                            index = MessageIndex.read(ReadDataStream(io.BytesIO(data)))
                            per_channel[channel_id].extend(t for t, _ in index.records)
            else:
                for _, ch, msg in reader.iter_messages(log_time_order=False):
                    per_channel[ch.id].append(msg.log_time)
        except Exception as exc:
            raise self._error(f"truncated or damaged MCAP file ({exc})") from exc
        out = {}
        for topic, (ch, _) in self._channels_by_topic.items():
            out[topic] = np.sort(np.asarray(per_channel.get(ch.id, []), dtype=np.int64), kind="stable")
        return out

    def _check_counts(self, require: tuple[str, ...]) -> None:
        for role in require:
            if role in ("joint_states", "poke_events"):
                continue
            topic = TOPICS[role]
            if len(self._stamps[topic]) == 0:
                raise self._error("topic has no messages", topic)
        color, depth = TOPICS["color"], TOPICS["depth"]
        if color in self._stamps:
            st = self._stamps[color]
            if len(st) > 1 and np.any(np.diff(st) == 0):
                dup = int(st[1:][np.diff(st) == 0][0])
                raise self._error(f"two colour frames have the same stamp {dup} ns", color)
            if depth in self._stamps:
                missing = np.setdiff1d(st, self._stamps[depth])
                if len(missing):
                    i = int(np.searchsorted(st, missing[0]))
                    raise self._error(
                        f"colour frame {i} (stamp {int(missing[0])} ns) has no depth image of "
                        f"the same stamp on {depth} ({len(missing)} colour frames lack one)",
                        color,
                    )

    def _read_statics(self, reader: SeekingReader) -> None:
        """Decode /tf_static, the first camera info and the first colour/depth frame, and
        check that the sizes agree."""
        self._tf: dict[tuple[str, str], np.ndarray] = {}
        tf_topic = TOPICS["tf_static"]
        for stamp in np.unique(self._stamps.get(tf_topic, np.zeros(0, np.int64))):
            for msg in self._decoded(reader, [tf_topic], int(stamp)):
                for t in msg.transforms:
                    tr, q = t.transform.translation, t.transform.rotation
                    T = np.eye(4)
                    T[:3, :3] = quat_to_matrix(np.array([q.x, q.y, q.z, q.w]))
                    T[:3, 3] = [tr.x, tr.y, tr.z]
                    self._tf[(str(t.header.frame_id), str(t.child_frame_id))] = T

        self._K: np.ndarray | None = None
        self._camera_frame = CAMERA_FRAME
        sizes: dict[str, tuple[int, int]] = {}
        info_topic = TOPICS["camera_info"]
        if len(self._stamps.get(info_topic, ())):
            stamp = int(self._stamps[info_topic][0])
            info = next(iter(self._decoded(reader, [info_topic], stamp)))
            self._K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
            sizes[info_topic] = (int(info.width), int(info.height))
        for role in ("color", "depth"):
            topic = TOPICS[role]
            if not len(self._stamps.get(topic, ())):
                continue
            stamp = int(self._stamps[topic][0])
            msg = next(iter(self._decoded(reader, [topic], stamp)))
            arr, reason = _decode_image_array(msg, role)
            if arr is None:
                raise self._error(reason, topic)
            sizes[topic] = (int(msg.width), int(msg.height))
            if role == "color":
                self._camera_frame = str(msg.header.frame_id) or CAMERA_FRAME
        if len(set(sizes.values())) > 1:
            desc = ", ".join(f"{t} is {w}x{h}" for t, (w, h) in sizes.items())
            raise self._error(f"image sizes disagree (width x height): {desc}")
        self._size = next(iter(sizes.values()), None)

    def _decoded(self, reader: SeekingReader, topics: list[str], stamp: int) -> list[Any]:
        """Decoded messages on ``topics`` with log time ``stamp``."""
        try:
            return [
                m.decoded_message
                for m in reader.iter_decoded_messages(topics, starting_at=stamp, ending_at=stamp)
            ]
        except Exception as exc:
            raise self._error(f"damaged message ({exc})", ", ".join(topics)) from exc

    # -- basic properties --------------------------------------------------------------------

    def __len__(self) -> int:
        """Number of colour frames."""
        return len(self._stamps.get(TOPICS["color"], ()))

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, {len(self)} frames)"

    def topics(self) -> dict[str, int]:
        """topic -> message count, for every topic in the file."""
        return {t: len(s) for t, s in sorted(self._stamps.items())}

    def _need(self, role: str) -> str:
        topic = TOPICS[role]
        if topic not in self._channels_by_topic or not len(self._stamps[topic]):
            raise self._error("missing topic (or it has no messages)", topic)
        return topic

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        if self._size is None:
            raise self._error("no images or camera info", TOPICS["color"])
        return self._size

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics in pixels, from the first camera info."""
        if self._K is None:
            self._need("camera_info")
        return self._K.copy()

    @property
    def camera_frame(self) -> str:
        """The colour images' frame id (``camera_color_optical_frame``)."""
        return self._camera_frame

    def stamps_ns(self) -> np.ndarray:
        """(N,) int64 stamps of the colour frames, ns, increasing."""
        return self._stamps.get(TOPICS["color"], np.zeros(0, np.int64)).copy()

    # -- transforms --------------------------------------------------------------------------

    def transform(self, parent: str, child: str) -> np.ndarray:
        """``T_parent_child`` (4, 4) from /tf_static, composing (and inverting) static
        transforms along the tree as needed. RecordingError naming both frames if no chain of
        static transforms connects them."""
        if parent == child:
            return np.eye(4)
        edges: dict[str, list[tuple[str, np.ndarray]]] = defaultdict(list)
        for (p, c), T in self._tf.items():
            edges[p].append((c, T))
            edges[c].append((p, np.linalg.inv(T)))
        # breadth-first search from parent; T accumulates T_parent_frame
        seen = {parent: np.eye(4)}
        queue = deque([parent])
        while queue:
            frame = queue.popleft()
            for nxt, T in edges[frame]:
                if nxt not in seen:
                    seen[nxt] = seen[frame] @ T
                    if nxt == child:
                        return seen[nxt].copy()
                    queue.append(nxt)
        known = ", ".join(f"{p}->{c}" for p, c in sorted(self._tf)) or "none"
        raise self._error(
            f"no static transform from {parent!r} to {child!r} (known: {known})",
            TOPICS["tf_static"],
        )

    @property
    def T_world_cam(self) -> np.ndarray:
        """(4, 4) ``T_world_cam``: world -> the colour camera's optical frame."""
        return self.transform(WORLD_FRAME, self._camera_frame)

    # -- small topics ------------------------------------------------------------------------

    def _load_small(self) -> tuple[Any, ...]:
        if self._small is not None:
            return self._small
        js_topic, ev_topic = TOPICS["joint_states"], TOPICS["poke_events"]
        topics = [t for t in (js_topic, ev_topic) if t in self._channels_by_topic]
        names: list[str] | None = None
        stamps: list[int] = []
        rows: list[np.ndarray] = []
        events: list[dict] = []
        if topics:
            with self._open() as (reader, _):
                try:
                    for m in reader.iter_decoded_messages(topics):
                        t = m.message.log_time
                        if m.channel.topic == js_topic:
                            msg_names = [str(n) for n in m.decoded_message.name]
                            pos = np.asarray(m.decoded_message.position, dtype=np.float64)
                            if len(pos) != len(msg_names):
                                raise self._error(
                                    f"message at {t} ns has {len(msg_names)} names and "
                                    f"{len(pos)} positions", js_topic)
                            if names is None:
                                names = msg_names
                            elif msg_names != names:
                                if sorted(msg_names) != sorted(names):
                                    raise self._error(
                                        f"joint names change at {t} ns: {msg_names} vs {names}",
                                        js_topic)
                                order = [msg_names.index(n) for n in names]
                                pos = pos[order]
                            stamps.append(t)
                            rows.append(pos)
                        else:
                            try:
                                ev = json.loads(m.decoded_message.data)
                            except json.JSONDecodeError as exc:
                                raise self._error(f"event at {t} ns is not JSON ({exc})",
                                                  ev_topic) from exc
                            if not isinstance(ev, dict):
                                raise self._error(f"event at {t} ns is not a JSON object",
                                                  ev_topic)
                            ev["stamp_ns"] = int(t)
                            events.append(ev)
                except RecordingError:
                    raise
                except Exception as exc:
                    raise self._error(f"damaged message ({exc})", ", ".join(topics)) from exc
        n = len(names or [])
        positions = np.stack(rows) if rows else np.zeros((0, n))
        self._small = (names or [], np.asarray(stamps, dtype=np.int64), positions, events)
        return self._small

    def joint_states(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """(names, stamps (M,) int64 ns, positions (M, n) rad) of /joint_states, in time
        order, columns in the order of the first message's names."""
        names, stamps, positions, _ = self._load_small()
        return list(names), stamps.copy(), positions.copy()

    def poke_events(self) -> list[dict]:
        """The /poke/events JSON objects in time order, each with ``"stamp_ns"`` added."""
        return [dict(ev) for ev in self._load_small()[3]]

    # -- frames ------------------------------------------------------------------------------

    def _resolve(self, index: int) -> int:
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"recording {self.path}: frame {index} out of range ({n} frames)")
        return i

    def _make_frame(self, i: int, stamp: int, msgs: dict[str, list[Any]], T_world_cam: np.ndarray,
                    joints: tuple[Any, ...]) -> Frame:
        color_t, depth_t, info_t = TOPICS["color"], TOPICS["depth"], TOPICS["camera_info"]
        if not msgs.get(color_t):
            raise self._error(f"colour frame {i} (stamp {stamp} ns) not found", color_t)
        if not msgs.get(depth_t):
            raise self._error(
                f"colour frame {i} (stamp {stamp} ns) has no depth image of the same stamp",
                depth_t)
        cmsg, dmsg = msgs[color_t][0], msgs[depth_t][0]
        rgb, reason = _decode_image_array(cmsg, "color")
        if rgb is None:
            raise self._error(f"frame {i}: {reason}", color_t)
        depth, reason = _decode_image_array(dmsg, "depth")
        if depth is None:
            raise self._error(f"frame {i}: {reason}", depth_t)
        if depth.shape != rgb.shape[:2]:
            raise self._error(
                f"frame {i}: depth {depth.shape[1]}x{depth.shape[0]} and colour "
                f"{rgb.shape[1]}x{rgb.shape[0]} (width x height) differ", depth_t)
        K = self._K
        if msgs.get(info_t):
            K = np.asarray(msgs[info_t][0].k, dtype=np.float64).reshape(3, 3)
        if K is None:
            self._need("camera_info")
        names, js_stamps, js_pos, _ = joints
        j = int(np.searchsorted(js_stamps, stamp, side="right")) - 1
        q = js_pos[j].copy() if j >= 0 else np.zeros(0)
        return Frame(index=i, stamp_ns=stamp, rgb=rgb, depth=depth, K=K.copy(),
                     T_world_cam=T_world_cam.copy(), joint_names=list(names) if j >= 0 else [],
                     joint_positions=q)

    def frames(self, indices: Iterable[int] | None = None) -> Iterator[Frame]:
        """Decoded frames: all in time order (one pass over the file), or those of
        ``indices`` in the order given (a time-windowed read per frame)."""
        self._need("color")
        self._need("depth")
        T_world_cam = self.T_world_cam
        if indices is not None:
            indices = [self._resolve(i) for i in indices]
        joints = self._load_small()
        topics = [TOPICS["color"], TOPICS["depth"]]
        if TOPICS["camera_info"] in self._channels_by_topic:
            topics.append(TOPICS["camera_info"])
        return self._iter_frames(indices, topics, T_world_cam, joints)

    def _iter_frames(self, indices: list[int] | None, topics: list[str],
                     T_world_cam: np.ndarray, joints: tuple[Any, ...]) -> Iterator[Frame]:
        stamps = self._stamps[TOPICS["color"]]
        with self._open() as (reader, _):
            if indices is None:
                yield from self._frames_all(reader, topics, stamps, T_world_cam, joints)
                return
            for i in indices:
                stamp = int(stamps[i])
                msgs: dict[str, list[Any]] = defaultdict(list)
                try:
                    for m in reader.iter_decoded_messages(topics, starting_at=stamp,
                                                          ending_at=stamp):
                        msgs[m.channel.topic].append(m.decoded_message)
                except Exception as exc:
                    raise self._error(f"damaged frame {i} ({exc})", ", ".join(topics)) from exc
                yield self._make_frame(i, stamp, msgs, T_world_cam, joints)

    def _frames_all(self, reader: SeekingReader, topics: list[str], stamps: np.ndarray,
                    T_world_cam: np.ndarray, joints: tuple[Any, ...]) -> Iterator[Frame]:
        """One log-time-ordered pass; messages of one stamp are grouped and only then
        decoded."""
        position = {int(s): i for i, s in enumerate(stamps)}
        group: dict[str, list[Message]] = defaultdict(list)
        group_time: int | None = None
        decoders: dict[str, Any] = {}
        for t in topics:
            ch, schema = self._channels_by_topic[t]
            decoders[t] = self._decoders.decoder_for(ch.message_encoding, schema)

        def flush() -> Frame | None:
            if group_time is None or group_time not in position:
                return None
            try:
                decoded = {t: [decoders[t](m.data) for m in ms] for t, ms in group.items()}
            except Exception as exc:
                raise self._error(f"damaged frame {position[group_time]} ({exc})",
                                  ", ".join(topics)) from exc
            return self._make_frame(position[group_time], group_time, decoded, T_world_cam,
                                    joints)

        iterator = reader.iter_messages(topics)
        while True:
            try:
                item = next(iterator, None)
            except Exception as exc:
                raise self._error(f"truncated or damaged MCAP file ({exc})",
                                  ", ".join(topics)) from exc
            if item is None:
                break
            _, ch, msg = item
            if msg.log_time != group_time:
                frame = flush()
                if frame is not None:
                    yield frame
                group = defaultdict(list)
                group_time = msg.log_time
            group[ch.topic].append(msg)
        frame = flush()
        if frame is not None:
            yield frame

    def frame(self, index: int) -> Frame:
        """Frame ``index`` (negative counts from the end); IndexError if out of range."""
        return next(self.frames([index]))

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()


# --------------------------------------------------------------------------------------------
# rosbag2 directory metadata
# --------------------------------------------------------------------------------------------


def write_rosbag2_metadata(mcap_path: Path | str) -> Path:
    """Write ``metadata.yaml`` (rosbag2 format version 5, as ROS 2 Humble writes it) next to
    ``mcap_path`` so that its folder is a rosbag2 bag (``ros2 bag info <folder>``,
    ``ros2 bag play <folder>``). Topics are listed in the file's channel order with their
    message counts and QoS. Deterministic. Returns the path of the metadata file."""
    mcap_path = Path(mcap_path)
    rec = Recording(mcap_path, require=())
    stamps = [s for s in rec._stamps.values() if len(s)]
    count = int(sum(len(s) for s in rec._stamps.values()))
    start = int(min(s[0] for s in stamps)) if stamps else 0
    end = int(max(s[-1] for s in stamps)) if stamps else 0
    duration = end - start

    def q(text: str) -> str:
        return json.dumps(text)  # a JSON string is a valid YAML double-quoted scalar

    channels = sorted(rec._channels_by_topic.values(), key=lambda cs: cs[0].id)
    lines = [
        "rosbag2_bagfile_information:",
        "  version: 5",
        "  storage_identifier: mcap",
        "  duration:",
        f"    nanoseconds: {duration}",
        "  starting_time:",
        f"    nanoseconds_since_epoch: {start}",
        f"  message_count: {count}",
        "  topics_with_message_count:",
    ]
    for ch, schema in channels:
        lines += [
            "    - topic_metadata:",
            f"        name: {q(ch.topic)}",
            f"        type: {q(schema.name if schema else '')}",
            f"        serialization_format: {q(ch.message_encoding)}",
            f"        offered_qos_profiles: {q(ch.metadata.get('offered_qos_profiles', ''))}",
            f"      message_count: {len(rec._stamps[ch.topic])}",
        ]
    lines += [
        '  compression_format: ""',
        '  compression_mode: ""',
        "  relative_file_paths:",
        f"    - {q(mcap_path.name)}",
        "  files:",
        f"    - path: {q(mcap_path.name)}",
        "      starting_time:",
        f"        nanoseconds_since_epoch: {start}",
        "      duration:",
        f"        nanoseconds: {duration}",
        f"      message_count: {count}",
    ]
    out = mcap_path.parent / "metadata.yaml"
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out
