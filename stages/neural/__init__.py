"""Decomposed neural fields (paper Sec. III-B).

The model: encodings and fields (fields), rays and compositing (renderers, samplers), the
scene of fields and per-frame object poses (scene, se3). The training: its data (data), labels
(labels), losses (losses), the stage-wise loop (training), the solid cores (space_carving).
Its results: checkpoints, rendered masks (mask_rendering), previews. The reconstruction end
to end: reconstruction; its params: params.
"""
