"""Stage ``synthesize``: a synthetic training set of the reconstructed objects (paper Sec. III-C:
"we render the reconstructed objects at poses sampled over 30 hemispheres of different radii,
with in-plane rotation, on random backgrounds"), in the BOP layout.

Each image is an object-centred crop: what a window of the real camera's image around the
object, resized to ``image_size``, would show, rendered from the mesh's vertex colours with
that window's intrinsics (``stages.memorization.crops``), sometimes partly hidden by another
object, over a recorded frame with the objects inpainted away, a procedural texture or a user
image. The test images are cropped the same way around each detection, so the network sees
objects at one scale in both. Reads no simulator ground truth.
"""

from __future__ import annotations

from pipeline import Stage
from stages.memorization.synthesis_params import SynthesizeParams


def run(ctx) -> None:
    from stages.memorization.synthetic_set import synthesize

    metrics = synthesize(
        meshes_dir=ctx.inputs["meshes"], recording_path=ctx.inputs["recording"], masks_dir=ctx.inputs["masks"],
        poses_dir=ctx.inputs["poses"], params=ctx.params.synthesize, out_dir=ctx.outputs["synthetic"],
        preview_path=ctx.outputs["preview"], progress=ctx.progress, log=ctx.log,
    )
    ctx.metrics.update(metrics)


STAGE = Stage(
    name="synthesize",
    run=run,
    inputs={"meshes": "mesh.meshes", "recording": "poke.recording", "masks": "reconstruct.masks",
            "poses": "reconstruct.poses"},
    params={"synthesize": SynthesizeParams},
    outputs={"synthetic": "synthetic", "preview": "preview.png"},
    description="object-centred crops of the reconstructed meshes over random backgrounds, BOP layout (paper III-C)",
)
