"""The simulated world in pybullet: table, objects, camera, depth noise, sessions."""
