"""Robot arms behind one interface: the pybullet simulation and a real UR5 through ur-rtde."""
