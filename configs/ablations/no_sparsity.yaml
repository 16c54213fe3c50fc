# Ablation "no_sparsity" (paper Table III): the sparsity loss off (w4 = 0).
reconstruct:
  losses:
    sparsity: 0.0
