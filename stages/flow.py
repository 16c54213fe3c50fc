"""Stage ``flow``: dense optical flow between consecutive recorded frames.

Stored compactly: one float16 ``(H, W, 2)`` array per frame pair in pixels (``flow/<i>.npz``
holds the flow from frame i to frame i+1), with ``pairs.json`` listing the frame ids and
stamps. Backend: OpenCV's DIS (``flow.backend: dis``; ``stages/perception/optical_flow.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pipeline import Stage
from pipeline.params import choice
from stages.perception.optical_flow import FlowParams


@dataclass
class FlowStageParams:
    backend: Literal["dis"] = choice("dis", "dis")
    dis: FlowParams = field(default_factory=FlowParams)


def run(ctx) -> None:
    import json

    import numpy as np

    from stages.perception.optical_flow import write_recording_flow
    from stages.recording.reader import Recording

    p: FlowStageParams = ctx.params.flow
    rec = Recording(ctx.inputs["recording"])
    out = ctx.outputs["flow"]
    out.mkdir()
    pairs, norms = write_recording_flow(rec.frames(), len(rec), out, p.dis, ctx.progress)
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
