# The paper's model and config (docs/design.md): MLPs with positional encoding (VolSDF's 8 x 256
# SDF network, an 8 x 256 background NeRF), 192 uniform samples per ray shared by all fields
# (no per-object or depth-guided samples), Adam 5e-4 (fields) / 1e-3 (poses), 10k + 10k + 50k
# iterations. Slow on a CPU: bench/recon_speed.py runs it under wall-clock budgets.
# Layer it on the default: poke run evaluate -c configs/variants/paper.yaml
reconstruct:
  rays_per_batch: 1024
  samples:
    background: 192
    near_depth: 0
    object: 0
  object_field:
    encoding: frequency
    frequencies: 6
    hidden: 256
    layers: 8
    colour_layers: 4
    activation: softplus
    beta_init_m: 0.04  # VolSDF's 0.1 in its unit sphere, for a scene of about 0.4 m
  losses:
    sparsity_sample_spacing_m: 0.0  # the paper's sum over its uniform samples, unweighted
    surface: 0.0  # the paper has neither of our two geometric terms
    solid_core: 0.0
    rest_rotation_prior: 0.0  # nor a prior on the rests' poses
    rest_translation_prior: 0.0
  background_field:
    encoding: frequency
    frequencies: 10
    hidden: 256
    layers: 8
    activation: softplus
  schedule:
    background_iterations: 10000
    object_iterations: 10000
    joint_iterations: 50000
    lr_network: 0.0005
    lr_poses: 0.001
    lr_pose_rotation: 0.001
    first_pose_min_share: 0.0  # frame 0's pose always held
    freeze_poses_first: 0.0  # the poses move from the joint phase's first iteration
