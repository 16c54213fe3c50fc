"""Parallel-jaw grasps on the reconstructed meshes: the gripper, antipodal contacts, their quality, the planner."""
