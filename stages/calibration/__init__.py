"""Eye-to-hand calibration: the camera's pose in the robot base from the recorded arm."""
