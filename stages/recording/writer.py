"""Writing a recording: :class:`RecordingWriter`, used by the simulator's poking session and
a robot driver (the topics and their messages are listed in the package docstring).

Every timestamp is given by the caller as integer nanoseconds: a message's MCAP log time,
publish time and ``header.stamp`` are all that one value, and nothing here reads the wall
clock, so the same calls give byte-identical files.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2 import __version__ as _MCAP_ROS2_VERSION
# The CDR encoder that mcap_ros2.writer.Writer uses internally; we drive mcap's own Writer so
# that channels can carry rosbag2's "offered_qos_profiles" metadata, which mcap_ros2's Writer
# cannot set.
from mcap_ros2._dynamic import serialize_dynamic

from stages.geometry.transforms import matrix_to_quat
from stages.recording.messages import (CAMERA_FRAME, COLOR_ENCODING, DEPTH_ENCODING, TOPIC_TYPES, TOPICS,
                                       message_definition, qos_profile_yaml)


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


class RecordingWriter:
    """Writes a recording (the package docstring lists the topics).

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
        library = f"poking-perception stages/recording/writer.py; mcap-ros2-support/{_MCAP_ROS2_VERSION}"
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

