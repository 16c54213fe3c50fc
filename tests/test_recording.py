"""The ROS 2 MCAP recording (stages/recording/): real files in tmp_path, read back by our
reader and by an independent one (rosbags)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer

from stages.geometry.transforms import make_transform, rotvec_to_matrix
from stages.recording.errors import RecordingError
from stages.recording.messages import CAMERA_FRAME, TOPIC_TYPES, TOPICS, message_definition
from stages.recording.reader import Recording
from stages.recording.rosbag2 import write_rosbag2_metadata
from stages.recording.writer import RecordingWriter

H, W = 48, 64
N_FRAMES = 5
T0 = 1_700_000_000_000_000_000  # ns
FRAME_DT = 100_000_000  # 10 Hz
JOINT_DT = 30_000_000  # ~33 Hz
JOINTS = [f"ur5_joint_{k}" for k in range(6)]
K = np.array([[52.5, 0.0, 31.7], [0.0, 51.25, 23.9], [0.0, 0.0, 1.0]])
T_WORLD_BASE = make_transform(rotvec_to_matrix(np.array([0.0, 0.0, 0.3])), [0.5, -0.2, 0.0])
T_WORLD_CAM = make_transform(rotvec_to_matrix(np.array([2.2, -0.4, 0.7])), [0.1, 0.9, 1.3])


def _content(seed: int = 0) -> dict:
    """Synthetic recording content: frames, joint states (higher rate), events."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(N_FRAMES):
        rgb = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
        depth = rng.integers(300, 3000, size=(H, W)).astype(np.uint16)
        depth[rng.random((H, W)) < 0.2] = 0
        depth[0, :] = 0
        frames.append((T0 + 20_000_000 + i * FRAME_DT, rgb, depth))
    # joint states start after frame 0 (so it has none), then run at ~33 Hz; one lands exactly
    # on frame 2's stamp and is written after that frame
    joints = [(T0 + 50_000_000 + k * JOINT_DT, rng.normal(size=6)) for k in range(16)]
    joints.append((frames[2][0], rng.normal(size=6)))
    events = [
        (T0 + 150_000_000, {"proposal": 2, "iteration": 1, "phase": "start",
                            "start": [0.1, 0.2, 0.05], "end": [0.3, 0.2, 0.05]}),
        (T0 + 350_000_000, {"proposal": 2, "iteration": 1, "phase": "end"}),
    ]
    return {"frames": frames, "joints": joints, "events": events}


def _write(path: Path, content: dict) -> Path:
    """Interleave everything in time order (the tie at frame 2's stamp: frame first)."""
    items = [(t, 0, ("frame", t, rgb, d)) for t, rgb, d in content["frames"]]
    items += [(t, 1, ("joint", t, q)) for t, q in content["joints"]]
    items += [(t, 2, ("event", t, ev)) for t, ev in content["events"]]
    with RecordingWriter(path) as w:
        w.write_static_transforms(T0, [("world", "base_link", T_WORLD_BASE),
                                       ("world", CAMERA_FRAME, T_WORLD_CAM)])
        for _, _, item in sorted(items, key=lambda x: (x[0], x[1])):
            if item[0] == "frame":
                w.write_frame(item[1], item[2], item[3], K)
            elif item[0] == "joint":
                w.write_joint_state(item[1], JOINTS, item[2], velocities=np.zeros(6))
            else:
                w.write_poke_event(item[1], item[2])
    return path


@pytest.fixture(scope="module")
def content() -> dict:
    return _content()


@pytest.fixture(scope="module")
def recording_path(tmp_path_factory, content) -> Path:
    return _write(tmp_path_factory.mktemp("rec") / "recording.mcap", content)


# --------------------------------------------------------------------------------------------
# round trip
# --------------------------------------------------------------------------------------------


def test_round_trip(recording_path, content):
    rec = Recording(recording_path)
    assert len(rec) == N_FRAMES
    assert rec.image_size == (W, H)
    np.testing.assert_array_equal(rec.K, K)
    np.testing.assert_allclose(rec.T_world_cam, T_WORLD_CAM, atol=1e-9, rtol=0)
    np.testing.assert_allclose(rec.transform("world", "base_link"), T_WORLD_BASE, atol=1e-9, rtol=0)
    # composed and inverted along the static tree
    np.testing.assert_allclose(rec.transform("base_link", CAMERA_FRAME),
                               np.linalg.inv(T_WORLD_BASE) @ T_WORLD_CAM, atol=1e-9, rtol=0)
    stamps = [t for t, _, _ in content["frames"]]
    np.testing.assert_array_equal(rec.stamps_ns(), stamps)
    assert rec.stamps_ns().dtype == np.int64

    joint_t = np.array([t for t, _ in content["joints"]])
    joint_q = np.stack([q for _, q in content["joints"]])
    frames = list(rec.frames())
    assert [f.index for f in frames] == list(range(N_FRAMES))
    for f, (t, rgb, depth_mm) in zip(frames, content["frames"]):
        assert f.stamp_ns == t
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
        np.testing.assert_array_equal(f.rgb, rgb)
        assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
        np.testing.assert_array_equal(np.isnan(f.depth), depth_mm == 0)
        valid = depth_mm > 0
        np.testing.assert_allclose(f.depth[valid], depth_mm[valid] / 1000.0, rtol=1e-6)
        np.testing.assert_array_equal(f.K, K)
        np.testing.assert_allclose(f.T_world_cam, T_WORLD_CAM, atol=1e-9, rtol=0)
        before = np.nonzero(joint_t <= t)[0]
        if len(before) == 0:
            assert f.joint_positions.shape == (0,)
        else:
            latest = before[np.argmax(joint_t[before])]
            assert f.joint_names == JOINTS
            np.testing.assert_array_equal(f.joint_positions, joint_q[latest])
    assert frames[0].joint_positions.shape == (0,)  # before the first joint state
    np.testing.assert_array_equal(frames[2].joint_positions, content["joints"][-1][1])  # tie

    # random access agrees with the sequential pass; indices in the order given
    for i in (3, 0, -1):
        f = rec.frame(i)
        assert f.index == i % N_FRAMES
        np.testing.assert_array_equal(f.rgb, frames[i].rgb)
        np.testing.assert_array_equal(f.depth, frames[i].depth)
        np.testing.assert_array_equal(f.joint_positions, frames[i].joint_positions)
    assert [f.index for f in rec.frames([4, 1, 2])] == [4, 1, 2]
    with pytest.raises(IndexError):
        rec.frame(N_FRAMES)

    names, js_t, js_q = rec.joint_states()
    order = np.argsort(joint_t, kind="stable")
    assert names == JOINTS
    np.testing.assert_array_equal(js_t, joint_t[order])
    np.testing.assert_array_equal(js_q, joint_q[order])
    assert js_q.shape == (len(content["joints"]), 6)

    events = rec.poke_events()
    assert events == [dict(ev, stamp_ns=t) for t, ev in content["events"]]


# --------------------------------------------------------------------------------------------
# independent reader
# --------------------------------------------------------------------------------------------


def _check_with_rosbags(path: Path) -> None:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability

    expected_counts = {
        TOPICS["color"]: N_FRAMES,
        TOPICS["depth"]: N_FRAMES,
        TOPICS["camera_info"]: N_FRAMES,
        TOPICS["joint_states"]: 17,
        TOPICS["tf_static"]: 1,
        TOPICS["poke_events"]: 2,
    }
    with AnyReader([path]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {t: c.msgcount for t, c in conns.items()} == expected_counts
        for role, topic in TOPICS.items():
            assert conns[topic].msgtype == TOPIC_TYPES[role]
        assert conns[TOPICS["tf_static"]].ext.offered_qos_profiles[0].durability == (
            QosDurability.TRANSIENT_LOCAL)
        assert conns[TOPICS["color"]].ext.offered_qos_profiles[0].durability == (
            QosDurability.VOLATILE)

        seen: dict[str, list] = {}
        for conn, stamp, raw in reader.messages():
            seen.setdefault(conn.topic, []).append((stamp, reader.deserialize(raw, conn.msgtype)))
    assert {t: len(v) for t, v in seen.items()} == expected_counts

    stamp, img = seen[TOPICS["color"]][0]
    assert (img.width, img.height, img.encoding, img.step) == (W, H, "rgb8", 3 * W)
    assert len(img.data) == H * W * 3
    assert img.header.frame_id == CAMERA_FRAME
    assert img.header.stamp.sec * 10**9 + img.header.stamp.nanosec == stamp
    _, depth = seen[TOPICS["depth"]][0]
    assert (depth.width, depth.height, depth.encoding, depth.step) == (W, H, "16UC1", 2 * W)
    assert len(depth.data) == H * W * 2
    _, info = seen[TOPICS["camera_info"]][0]
    np.testing.assert_array_equal(np.asarray(info.k).reshape(3, 3), K)
    assert (info.width, info.height, info.distortion_model) == (W, H, "plumb_bob")
    np.testing.assert_array_equal(np.asarray(info.p).reshape(3, 4)[:, :3], K)
    _, tf = seen[TOPICS["tf_static"]][0]
    assert [(t.header.frame_id, t.child_frame_id) for t in tf.transforms] == [
        ("world", "base_link"), ("world", CAMERA_FRAME)]
    tr = tf.transforms[1].transform.translation
    np.testing.assert_allclose([tr.x, tr.y, tr.z], T_WORLD_CAM[:3, 3], atol=1e-12)
    _, js = seen[TOPICS["joint_states"]][0]
    assert list(js.name) == JOINTS and len(js.position) == 6
    _, ev = seen[TOPICS["poke_events"]][0]
    assert json.loads(ev.data)["phase"] == "start"


def test_rosbags_reads_the_bare_mcap_file(recording_path):
    _check_with_rosbags(recording_path)


def test_rosbags_reads_it_as_a_rosbag2_directory(recording_path, tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    shutil.copy(recording_path, bag / "recording.mcap")
    meta = write_rosbag2_metadata(bag / "recording.mcap")
    assert meta == bag / "metadata.yaml"
    assert "rosbag2_bagfile_information" in meta.read_text()
    _check_with_rosbags(bag)
    # deterministic too
    text = meta.read_text()
    write_rosbag2_metadata(bag / "recording.mcap")
    assert meta.read_text() == text


def test_schemas_are_the_genuine_ros2_humble_definitions(recording_path):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    humble = get_typestore(Stores.ROS2_HUMBLE)
    with open(recording_path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        for role, topic in TOPICS.items():
            ch = channels[topic]
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "cdr" and schema.encoding == "ros2msg"
            assert schema.name == TOPIC_TYPES[role]
            assert schema.data.decode() == message_definition(schema.name)
            types = get_types_from_msg(schema.data.decode(), schema.name)
            assert schema.name in types
            for name, fielddefs in types.items():
                assert fielddefs == humble.fielddefs[name], name
        # chunked and compressed
        assert summary.chunk_indexes
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)


# --------------------------------------------------------------------------------------------
# determinism
# --------------------------------------------------------------------------------------------


def test_same_content_gives_byte_identical_files(tmp_path, content):
    a = _write(tmp_path / "a.mcap", content)
    b = _write(tmp_path / "b.mcap", content)
    assert a.read_bytes() == b.read_bytes()
    c = _write(tmp_path / "c.mcap", _content(seed=1))
    assert c.read_bytes() != a.read_bytes()


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------


def test_truncated_file(recording_path, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = recording_path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(RecordingError) as err:
        Recording(cut)
    msg = str(err.value)
    assert str(cut) in msg
    assert "truncated" in msg or "damaged" in msg


def test_damaged_chunk(recording_path, tmp_path):
    bad = tmp_path / "bad.mcap"
    data = bytearray(recording_path.read_bytes())
    with open(recording_path, "rb") as f:
        chunk = max(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_length)
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + 64] = bytes(255 - b for b in data[middle : middle + 64])
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError) as err:
        list(Recording(bad).frames())
    assert str(bad) in str(err.value) and "damaged" in str(err.value)


@pytest.mark.parametrize("kind", ["random", "text", "empty"])
def test_foreign_file(tmp_path, kind):
    path = tmp_path / f"foreign_{kind}.mcap"
    if kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "text":
        path.write_text("this is not a recording\n" * 20)
    else:
        path.write_bytes(b"")
    with pytest.raises(RecordingError) as err:
        Recording(path)
    assert str(path) in str(err.value)
    assert "not an MCAP file" in str(err.value)


def test_nonexistent_path(tmp_path):
    path = tmp_path / "nowhere" / "recording.mcap"
    with pytest.raises(RecordingError) as err:
        Recording(path)
    assert str(path) in str(err.value) and "does not exist" in str(err.value)


def _partial(path: Path, *, depth_shape: tuple[int, int] | None, info: bool = True) -> Path:
    rgb = np.zeros((H, W, 3), np.uint8)
    with RecordingWriter(path) as w:
        w.write_static_transforms(0, [("world", CAMERA_FRAME, T_WORLD_CAM)])
        w.write_color(T0, rgb)
        if depth_shape is not None:
            w.write_depth(T0, np.ones(depth_shape, np.uint16))
        if info:
            w.write_camera_info(T0, K, width=W, height=H)
    return path


def test_missing_depth_topic(tmp_path):
    path = _partial(tmp_path / "no_depth.mcap", depth_shape=None)
    with pytest.raises(RecordingError) as err:
        Recording(path)
    assert str(path) in str(err.value)
    assert "/camera/aligned_depth_to_color/image_raw" in str(err.value)
    # a reader that does not need depth opens it, and says so when frames are asked for
    rec = Recording(path, require=("color", "camera_info"))
    assert len(rec) == 1 and rec.image_size == (W, H)
    with pytest.raises(RecordingError, match="/camera/aligned_depth_to_color/image_raw"):
        rec.frames()


def test_depth_size_differs_from_colour(tmp_path):
    path = _partial(tmp_path / "sizes.mcap", depth_shape=(24, 32))
    with pytest.raises(RecordingError) as err:
        Recording(path)
    msg = str(err.value)
    assert str(path) in msg
    assert f"{W}x{H}" in msg and "32x24" in msg
    assert TOPICS["color"] in msg and TOPICS["depth"] in msg


def test_colour_frame_without_depth_of_the_same_stamp(tmp_path):
    path = tmp_path / "unpaired.mcap"
    with RecordingWriter(path) as w:
        w.write_static_transforms(0, [("world", CAMERA_FRAME, T_WORLD_CAM)])
        w.write_frame(T0, np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.uint16), K)
        w.write_color(T0 + FRAME_DT, np.zeros((H, W, 3), np.uint8))
        w.write_depth(T0 + FRAME_DT + 1, np.ones((H, W), np.uint16))
        w.write_camera_info(T0 + FRAME_DT, K, width=W, height=H)
    with pytest.raises(RecordingError) as err:
        Recording(path)
    assert str(path) in str(err.value) and "no depth image" in str(err.value)
    assert str(T0 + FRAME_DT) in str(err.value)


def test_wrong_message_type_on_a_topic(tmp_path):
    path = tmp_path / "wrong_type.mcap"
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("std_msgs/msg/String", "string data")
        w.write_message(TOPICS["color"], schema, {"data": "hello"}, log_time=T0)
        w.finish()
    with pytest.raises(RecordingError) as err:
        Recording(path, require=("color",))
    msg = str(err.value)
    assert str(path) in msg and TOPICS["color"] in msg and "sensor_msgs/msg/Image" in msg


def test_missing_static_transform_names_both_frames(recording_path):
    rec = Recording(recording_path)
    with pytest.raises(RecordingError) as err:
        rec.transform("world", "gripper")
    assert "'world'" in str(err.value) and "'gripper'" in str(err.value)


def test_write_frame_rejects_wrong_dtypes_and_shapes(tmp_path):
    path = tmp_path / "bad_input.mcap"
    rgb = np.zeros((H, W, 3), np.uint8)
    depth = np.zeros((H, W), np.uint16)
    with RecordingWriter(path) as w:
        w.write_static_transforms(0, [("world", CAMERA_FRAME, T_WORLD_CAM)])
        with pytest.raises(ValueError):
            w.write_frame(T0, rgb, depth.astype(np.float32), K)  # depth in metres, not mm
        with pytest.raises(ValueError):
            w.write_frame(T0, rgb.astype(np.float64), depth, K)
        with pytest.raises(ValueError):
            w.write_frame(T0, rgb[..., 0], depth, K)
        with pytest.raises(ValueError):
            w.write_frame(T0, rgb, depth[:-1], K)
        with pytest.raises(ValueError):
            w.write_frame(T0, rgb, depth, K[:2])
        with pytest.raises(ValueError):
            w.write_frame(0.5, rgb, depth, K)  # stamps are integer nanoseconds
        with pytest.raises(ValueError):
            w.write_joint_state(T0, JOINTS, np.zeros(5))
        w.write_frame(T0, rgb, depth, K)
    rec = Recording(path)  # the rejected calls wrote nothing
    assert len(rec) == 1 and rec.topics()[TOPICS["depth"]] == 1
