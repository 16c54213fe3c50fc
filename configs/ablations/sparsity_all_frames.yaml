# Ablation "sparsity_all_frames": the sparsity loss with the paper's z_m, each pixel's largest
# depth over all frames (the default takes the farther of that and the table plane's depth).
reconstruct:
  losses:
    sparsity_depth: all_frames
