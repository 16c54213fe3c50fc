# The paper's full Kinect resolution (1344x648) instead of the default half. Slower.
scene:
  camera:
    width: 1344
    height: 648
    fx: 1120.0
    fy: 1120.0
