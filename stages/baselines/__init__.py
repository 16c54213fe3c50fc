"""Baselines the paper compares against: the MaskFusion-like one (ICP tracking against a TSDF
model fused from the same initial masks and poses, ``maskfusion``)."""
