"""The ROS 2 MCAP recording: the boundary between the robot (or simulator) and the rest."""
