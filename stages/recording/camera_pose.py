"""A recording with another camera pose: the same messages, but /tf_static says the camera is
elsewhere (a calibrated ``T_world_cam`` in place of the recorded one). Every stage that reads
the recording then sees the new pose; nothing else changes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.geometry.transforms import invert, matrix_to_quat
from stages.recording.errors import RecordingError
from stages.recording.messages import TOPICS, WORLD_FRAME


def _as_dict(msg) -> dict:
    """A decoded TFMessage as the plain dict the ROS 2 encoder takes."""
    return {"transforms": [{
        "header": {"stamp": {"sec": t.header.stamp.sec, "nanosec": t.header.stamp.nanosec},
                   "frame_id": t.header.frame_id},
        "child_frame_id": t.child_frame_id,
        "transform": {"translation": {k: getattr(t.transform.translation, k) for k in "xyz"},
                      "rotation": {k: getattr(t.transform.rotation, k) for k in "xyzw"}},
    } for t in msg.transforms]}


def write_with_camera_pose(src: Path, dst: Path, T_world_cam: np.ndarray) -> dict:
    """Copy the recording ``src`` to ``dst`` (MCAP, ZSTD chunks) with the /tf_static transform
    whose child is the colour camera's frame set so that ``T_world_cam`` (4, 4) holds; every
    other message as it was. Returns what was changed: the transform's parent and child frames
    and the old and new ``T_parent_cam``. RecordingError when no /tf_static transform has the
    camera frame as its child."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from mcap_ros2._dynamic import serialize_dynamic
    from mcap_ros2.decoder import DecoderFactory

    from stages.recording.reader import Recording

    rec = Recording(src, require=("color", "tf_static"))
    cam = rec.camera_frame
    parents = sorted(p for (p, c) in rec._tf if c == cam)
    if not parents:
        raise RecordingError(src, f"no /tf_static transform has the camera frame {cam!r} as its child",
                             TOPICS["tf_static"])
    parent = parents[0]
    old = rec._tf[(parent, cam)]
    new = invert(rec.transform(WORLD_FRAME, parent)) @ np.asarray(T_world_cam, dtype=np.float64)
    q = matrix_to_quat(new[:3, :3])
    decoders, encoders, schemas, channels = DecoderFactory(), {}, {}, {}
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f, decoder_factories=[decoders])
        writer = Writer(g, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        header = reader.get_header()
        writer.start(profile=header.profile, library=header.library)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas.get(channel.schema_id, 0), channel.metadata)
            data = message.data
            if channel.topic == TOPICS["tf_static"]:
                msg = _as_dict(decoders.decoder_for(channel.message_encoding, schema)(data))
                for t in msg["transforms"]:
                    if t["header"]["frame_id"] == parent and t["child_frame_id"] == cam:
                        t["transform"] = {"translation": dict(zip("xyz", map(float, new[:3, 3]))),
                                          "rotation": dict(zip("xyzw", map(float, q)))}
                if schema.name not in encoders:
                    encoders[schema.name] = serialize_dynamic(schema.name, schema.data.decode())[schema.name]
                data = encoders[schema.name](msg)
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time,
                               message.sequence)
        writer.finish()
    return {"parent": parent, "child": cam, "T_parent_cam_recorded": np.round(old, 9).tolist(),
            "T_parent_cam": np.round(new, 9).tolist()}
