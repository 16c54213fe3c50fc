# Perfect depth: the Kinect-like noise model off (only the sensor's range limits apply).
scene:
  depth_noise:
    enabled: false
