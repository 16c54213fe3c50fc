"""Dense optical flow between two RGB images (OpenCV's DIS, tuned for textured objects)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass
class FlowParams:
    preset: Literal["ultrafast", "fast", "medium"] = "medium"
    finest_scale: int = 1
    patch_size: int = 8
    patch_stride: int = 3
    grad_descent_iterations: int = 25
    variational_refinement_iterations: int = 5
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
