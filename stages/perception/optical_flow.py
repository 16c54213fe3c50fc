"""Dense optical flow between two RGB images (OpenCV's DIS, tuned for textured objects), and
the flow of a whole recording as the ``flow`` stage stores it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Literal

import numpy as np

from pipeline.params import choice, non_negative, positive


@dataclass
class FlowParams:
    """OpenCV DIS optical flow settings (``cv2.DISOpticalFlow``), on top of its ``preset``."""

    preset: Literal["ultrafast", "fast", "medium"] = choice("medium", "ultrafast", "fast", "medium")
    finest_scale: int = non_negative(1)  # the finest pyramid level computed (0: full resolution)
    patch_size: int = positive(8)  # pixels
    patch_stride: int = positive(3)  # pixels between patches
    grad_descent_iterations: int = non_negative(25)
    variational_refinement_iterations: int = non_negative(5)  # 0: no variational refinement
    use_spatial_propagation: bool = True


def dis_flow(rgb_a: np.ndarray, rgb_b: np.ndarray, params: FlowParams | None = None) -> np.ndarray:
    """Flow (H, W, 2) float32 in pixels such that pixel (u, v) of ``rgb_a`` moves to
    (u + flow[v, u, 0], v + flow[v, u, 1]) in ``rgb_b``. Images (H, W, 3) uint8 RGB."""
    import cv2

    params = params or FlowParams()
    cv2.setNumThreads(1)  # deterministic and fair on 2 cores
    preset = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
              "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}[params.preset]
    dis = cv2.DISOpticalFlow_create(preset)
    dis.setFinestScale(params.finest_scale)
    dis.setPatchSize(params.patch_size)
    dis.setPatchStride(params.patch_stride)
    dis.setGradientDescentIterations(params.grad_descent_iterations)
    dis.setVariationalRefinementIterations(params.variational_refinement_iterations)
    dis.setUseSpatialPropagation(params.use_spatial_propagation)
    a = cv2.cvtColor(np.ascontiguousarray(rgb_a), cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(np.ascontiguousarray(rgb_b), cv2.COLOR_RGB2GRAY)
    return dis.calc(a, b, None).astype(np.float32)


def load_flow(folder, index: int):
    """Flow (H, W, 2) float32 from frame ``index`` to ``index + 1`` as the ``flow`` stage stores it
    (``folder/<index:06d>.npz``, float16 on disk)."""
    with np.load(folder / f"{index:06d}.npz") as data:
        return data["flow"].astype(np.float32)


def write_recording_flow(frames: Iterable, total: int, out: Path, params: FlowParams,
                         progress: Callable[..., Iterable]) -> tuple[list[dict], list[float]]:
    """The flow between each pair of consecutive ``frames`` (recorded frames with ``index``,
    ``stamp_ns`` and ``rgb`` (H, W, 3) uint8; ``total`` of them), saved to ``out`` as the
    ``flow`` stage stores it: ``<from:06d>.npz`` holds the float16 (H, W, 2) flow in pixels
    from frame ``from`` to the next. Returns the pairs ({from, to, from_stamp_ns, to_stamp_ns})
    and each pair's 99th percentile flow norm (pixels)."""
    pairs, norms = [], []
    prev = None
    for frame in progress(frames, total=total, desc="optical flow", unit="pair"):
        if prev is not None:
            f = dis_flow(prev.rgb, frame.rgb, params)
            np.savez_compressed(out / f"{prev.index:06d}.npz", flow=f.astype(np.float16))
            pairs.append({"from": prev.index, "to": frame.index, "from_stamp_ns": prev.stamp_ns,
                          "to_stamp_ns": frame.stamp_ns})
            norms.append(float(np.percentile(np.linalg.norm(f, axis=2), 99)))
        prev = frame
    return pairs, norms
