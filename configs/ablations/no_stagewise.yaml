# Ablation "no_stagewise" (paper Table III): no background-only or objects-only phases;
# the joint phase alone, from the same initialisation, with the same total iterations.
reconstruct:
  schedule:
    background_iterations: 0
    object_iterations: 0
    joint_iterations: 1800
