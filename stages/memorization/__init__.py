"""Memorization (the paper's Sec. III-C): the reconstructed objects rendered into a synthetic
training set in the BOP layout, a PVNet trained on it and on the recorded frames, and poses
of the objects in new images by keypoint voting, PnP and ICP against the depth."""
