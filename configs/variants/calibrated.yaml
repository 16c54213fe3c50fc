# Every stage after `calibrate` reads the recording with the camera pose that `calibrate`
# measured from the arm (rendered URDF against the depth) in place of the recorded /tf_static.
pipeline:
  producers:
    poke.recording: calibrate.recording
