# Ablation "no_fg_sampling" (paper Table III): the joint phase draws its rays uniformly over
# the image instead of half inside the object masks (still none inside the robot masks).
reconstruct:
  sampling: uniform
