"""The ROS 2 MCAP recording: the boundary between the robot (or the simulator) and everything
downstream.

A recording is one MCAP file (profile ``ros2``, CDR messages, ``ros2msg`` schemas, chunked and
zstd-compressed) that ``ros2 bag`` (with ``rosbag2.write_rosbag2_metadata``), Foxglove and the
``rosbags`` package open as they are. Its topics (role in ``messages.TOPICS``: topic, type):

- ``color``: ``/camera/color/image_raw``, ``sensor_msgs/msg/Image``, encoding ``rgb8``,
  (H, W, 3) uint8.
- ``depth``: ``/camera/aligned_depth_to_color/image_raw``, ``sensor_msgs/msg/Image``,
  encoding ``16UC1``: depth aligned to the colour image, uint16 millimetres, 0 = no
  measurement.
- ``camera_info``: ``/camera/color/camera_info``, ``sensor_msgs/msg/CameraInfo``: K, R = I,
  P = [K | 0], D zeros (``plumb_bob``); one per colour frame.
- ``joint_states``: ``/joint_states``, ``sensor_msgs/msg/JointState``: arm joint positions
  (rad) and velocities (rad/s), usually at a higher rate than the camera.
- ``tf_static``: ``/tf_static``, ``tf2_msgs/msg/TFMessage``: static transforms (e.g.
  world -> base_link, world -> camera_color_optical_frame), offered transient-local like
  ROS's static broadcaster.
- ``poke_events``: ``/poke/events``, ``std_msgs/msg/String``: one JSON object per event
  (free-form keys, e.g. ``{"proposal": 2, "iteration": 1, "phase": "start", "start": [x, y,
  z], "end": [x, y, z]}``).

Colour, depth and camera info of one frame carry the same stamp; images are in the frame
``camera_color_optical_frame`` (OpenCV convention: x right, y down, z forward). Every
timestamp is integer nanoseconds: a message's MCAP log time, publish time and
``header.stamp`` are all that one value.

Inside the code lengths are metres and angles radians; only the depth image is stored as
uint16 millimetres (ROS convention for ``16UC1``) and read back as float32 metres with NaN
where there was no measurement.

Modules: ``messages`` (topics, frames, message definitions, QoS), ``writer``
(``RecordingWriter``, used by the simulator and a robot driver), ``reader`` (``Recording``,
what downstream stages read instead of MCAP), ``mcap_file`` (the checks and the time index
made when a file is opened), ``images`` (``Frame`` and image decoding), ``rosbag2``
(``metadata.yaml``), ``errors`` (``RecordingError``).
"""
