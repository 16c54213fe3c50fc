"""Stage ``flow``: dense optical flow between consecutive recorded frames.

Stored compactly: one float16 ``(H, W, 2)`` array per frame pair in pixels (``flow/<i>.npz``
holds the flow from frame i to frame i+1), with ``pairs.json`` listing the frame ids and
stamps. Backend: OpenCV's DIS (``flow.backend: dis``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pipeline import Stage
from stages.perception.optical_flow import FlowParams


@dataclass
class FlowStageParams:
    backend: Literal["dis"] = "dis"
    dis: FlowParams = field(default_factory=FlowParams)


def run(ctx) -> None:
    import json

    import numpy as np

    from stages.perception.optical_flow import dis_flow
    from stages.recording.mcap_io import Recording

    p: FlowStageParams = ctx.params.flow
    rec = Recording(ctx.inputs["recording"])
    out = ctx.outputs["flow"]
    out.mkdir()
    pairs, norms = [], []
    prev = None
    for frame in ctx.progress(rec.frames(), total=len(rec), desc="optical flow", unit="pair"):
        if prev is not None:
            f = dis_flow(prev.rgb, frame.rgb, p.dis)
            np.savez_compressed(out / f"{prev.index:06d}.npz", flow=f.astype(np.float16))
            pairs.append({"from": prev.index, "to": frame.index, "from_stamp_ns": prev.stamp_ns, "to_stamp_ns": frame.stamp_ns})
            norms.append(float(np.percentile(np.linalg.norm(f, axis=2), 99)))
        prev = frame
    (out / "pairs.json").write_text(json.dumps({"backend": p.backend, "pairs": pairs}, indent=1))
    ctx.metrics["pairs"] = len(pairs)
    ctx.metrics["p99_flow_px_median"] = float(np.median(norms)) if norms else 0.0


STAGE = Stage(
    name="flow",
    run=run,
    inputs={"recording": "poke.recording"},
    params={"flow": FlowStageParams},
    outputs={"flow": "flow"},
    description="dense optical flow between consecutive frames (float16)",
)
