# Ablation "no_stagewise" (paper Table III): no background-only or objects-only phases;
# the joint phase alone, from the same initialisation, with the same total iterations, its
# poses moving from its first iteration (the default holds them for its first 30 %, a stage
# of its own)
reconstruct:
  schedule:
    background_iterations: 0
    object_iterations: 0
    joint_iterations: 1800
    freeze_poses_first: 0.0
