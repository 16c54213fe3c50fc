"""A decoded recording frame, and decoding of ``sensor_msgs/Image`` pixels (colour to
(H, W, 3) uint8 RGB, depth to (H, W) float32 metres with NaN where there was no measurement)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stages.recording.messages import DEPTH_SCALE_M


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


def decode_image_array(msg: Any, role: str) -> tuple[np.ndarray | None, str]:
    """The pixels of Image message ``msg`` for ``role`` (``"color"`` or ``"depth"``) and its
    encoding: colour as (H, W, 3) uint8 RGB (BGR and alpha encodings converted), depth as
    (H, W) float32 metres, NaN where there is no measurement. None and a reason if the
    encoding is not supported for ``role`` or the data does not fit its size."""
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

