# Ablation "no_rest_prior" (ours, not in the paper's Table III): no prior holding each rest's
# pose near pose_init's registration on its averaged depth (both weights 0, the paper's).
reconstruct:
  losses:
    rest_rotation_prior: 0.0
    rest_translation_prior: 0.0
