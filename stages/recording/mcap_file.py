"""Opening a recording's MCAP file for :class:`~stages.recording.reader.Recording`: the checks
made on it (MCAP magic and footer, topics with their types and messages, colour frames paired
with depth images, image sizes), the index of message times read from the MCAP message indexes
(no chunk is decompressed), and the static content decoded up front (``/tf_static``, the first
camera info and the first colour and depth frames)."""

from __future__ import annotations

import io
import struct
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Channel, MessageIndex, Schema

from stages.geometry.transforms import quat_to_matrix
from stages.recording.errors import RecordingError
from stages.recording.images import decode_image_array
from stages.recording.messages import CAMERA_FRAME, TOPIC_TYPES, TOPICS

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_OPCODE_MESSAGE_INDEX = 0x07

#: topic -> (channel, schema or None)
Channels = dict[str, tuple[Channel, Schema | None]]


def check_file(path: Path) -> None:
    """RecordingError unless ``path`` is a file that starts and ends with the MCAP magic."""
    if not path.exists():
        raise RecordingError(path, "file does not exist")
    if not path.is_file():
        raise RecordingError(path, "is not a file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(_MCAP_MAGIC))
        if head != _MCAP_MAGIC:
            raise RecordingError(path, f"not an MCAP file (it starts with {head[:8]!r}, not the MCAP magic)")
        if size < 2 * len(_MCAP_MAGIC) + 29:
            raise RecordingError(path, f"truncated or damaged MCAP file (only {size} bytes)")
        f.seek(-len(_MCAP_MAGIC), io.SEEK_END)
        if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
            raise RecordingError(
                path,
                "truncated or damaged MCAP file: it does not end with the MCAP footer "
                "magic (was the writer closed?)",
            )


@contextmanager
def open_mcap(path: Path, decoders: Any) -> Iterator[tuple[SeekingReader, Any]]:
    """An MCAP reader on the file (decoding with the factory ``decoders``) and its summary
    (None if the file has none)."""
    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f, validate_crcs=True, decoder_factories=[decoders])
            summary = reader.get_summary()
        except Exception as exc:
            raise RecordingError(path, f"truncated or damaged MCAP file ({exc})") from exc
        yield reader, summary


def read_channels(path: Path, reader: SeekingReader, summary: Any) -> Channels:
    """Every channel of the file with its schema, from the summary (or a scan without one)."""
    out: Channels = {}
    try:
        if summary is not None and summary.channels:
            for ch in summary.channels.values():
                out[ch.topic] = (ch, summary.schemas.get(ch.schema_id))
        else:  # no summary: scan the file
            for schema, ch, _ in reader.iter_messages(log_time_order=False):
                out.setdefault(ch.topic, (ch, schema))
    except RecordingError:
        raise
    except Exception as exc:
        raise RecordingError(path, f"truncated or damaged MCAP file ({exc})") from exc
    return out


def check_topics(path: Path, channels: Channels, require: tuple[str, ...]) -> None:
    """RecordingError if a ``require``d topic role is missing, or a known topic has another
    type or encoding than a recording's (cdr messages, ros2msg schemas)."""
    for role in require:
        topic = TOPICS[role]
        if topic not in channels:
            have = ", ".join(sorted(channels)) or "none"
            raise RecordingError(path, f"missing topic (the recording has: {have})", topic)
    for role, topic in TOPICS.items():
        if topic not in channels:
            continue
        ch, schema = channels[topic]
        name = schema.name if schema is not None else None
        if name != TOPIC_TYPES[role]:
            raise RecordingError(path, f"type is {name!r}, expected {TOPIC_TYPES[role]!r}", topic)
        if schema.encoding != "ros2msg" or ch.message_encoding != "cdr":
            raise RecordingError(
                path,
                f"encoding is {ch.message_encoding!r}/{schema.encoding!r}, expected cdr/ros2msg",
                topic,
            )


def index_stamps(path: Path, reader: SeekingReader, summary: Any, channels: Channels) -> dict[str, np.ndarray]:
    """Sorted int64 log times (ns) of every message, per topic, from the message indexes (no
    chunk is decompressed); a linear scan when the file has no indexes."""
    per_channel: dict[int, list[int]] = defaultdict(list)
    try:
        chunks = summary.chunk_indexes if summary is not None else []
        indexed = bool(chunks) and all(c.message_index_offsets for c in chunks)
        if indexed:
            with open(path, "rb") as f:
                for chunk in chunks:
                    for channel_id, offset in chunk.message_index_offsets.items():
                        f.seek(offset)
                        opcode, length = struct.unpack("<BQ", f.read(9))
                        if opcode != _OPCODE_MESSAGE_INDEX:
                            raise ValueError(f"expected a message index at offset {offset}")
                        data = f.read(length)
                        index = MessageIndex.read(ReadDataStream(io.BytesIO(data)))
                        per_channel[channel_id].extend(t for t, _ in index.records)
        else:
            for _, ch, msg in reader.iter_messages(log_time_order=False):
                per_channel[ch.id].append(msg.log_time)
    except Exception as exc:
        raise RecordingError(path, f"truncated or damaged MCAP file ({exc})") from exc
    out = {}
    for topic, (ch, _) in channels.items():
        out[topic] = np.sort(np.asarray(per_channel.get(ch.id, []), dtype=np.int64), kind="stable")
    return out


def check_counts(path: Path, stamps: dict[str, np.ndarray], require: tuple[str, ...]) -> None:
    """RecordingError if a ``require``d topic (other than joint states and poke events) has no
    messages, two colour frames share a stamp, or a colour frame has no depth image of its
    stamp."""
    for role in require:
        if role in ("joint_states", "poke_events"):
            continue
        topic = TOPICS[role]
        if len(stamps[topic]) == 0:
            raise RecordingError(path, "topic has no messages", topic)
    color, depth = TOPICS["color"], TOPICS["depth"]
    if color in stamps:
        st = stamps[color]
        if len(st) > 1 and np.any(np.diff(st) == 0):
            dup = int(st[1:][np.diff(st) == 0][0])
            raise RecordingError(path, f"two colour frames have the same stamp {dup} ns", color)
        if depth in stamps:
            missing = np.setdiff1d(st, stamps[depth])
            if len(missing):
                i = int(np.searchsorted(st, missing[0]))
                raise RecordingError(
                    path,
                    f"colour frame {i} (stamp {int(missing[0])} ns) has no depth image of "
                    f"the same stamp on {depth} ({len(missing)} colour frames lack one)",
                    color,
                )


@dataclass
class Statics:
    """What a recording decodes when it is opened."""

    #: (parent frame, child frame) -> T_parent_child (4, 4), metres, from /tf_static
    tf: dict[tuple[str, str], np.ndarray]
    #: (3, 3) intrinsics in pixels from the first camera info; None without camera info
    K: np.ndarray | None
    #: the first colour image's frame id
    camera_frame: str
    #: (width, height) in pixels; None without images or camera info
    size: tuple[int, int] | None


def read_statics(path: Path, reader: SeekingReader, stamps: dict[str, np.ndarray]) -> Statics:
    """Decode /tf_static, the first camera info and the first colour/depth frame, and
    check that the sizes agree."""
    tf: dict[tuple[str, str], np.ndarray] = {}
    tf_topic = TOPICS["tf_static"]
    for stamp in np.unique(stamps.get(tf_topic, np.zeros(0, np.int64))):
        for msg in decoded(path, reader, [tf_topic], int(stamp)):
            for t in msg.transforms:
                tr, q = t.transform.translation, t.transform.rotation
                T = np.eye(4)
                T[:3, :3] = quat_to_matrix(np.array([q.x, q.y, q.z, q.w]))
                T[:3, 3] = [tr.x, tr.y, tr.z]
                tf[(str(t.header.frame_id), str(t.child_frame_id))] = T

    K: np.ndarray | None = None
    camera_frame = CAMERA_FRAME
    sizes: dict[str, tuple[int, int]] = {}
    info_topic = TOPICS["camera_info"]
    if len(stamps.get(info_topic, ())):
        stamp = int(stamps[info_topic][0])
        info = next(iter(decoded(path, reader, [info_topic], stamp)))
        K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
        sizes[info_topic] = (int(info.width), int(info.height))
    for role in ("color", "depth"):
        topic = TOPICS[role]
        if not len(stamps.get(topic, ())):
            continue
        stamp = int(stamps[topic][0])
        msg = next(iter(decoded(path, reader, [topic], stamp)))
        arr, reason = decode_image_array(msg, role)
        if arr is None:
            raise RecordingError(path, reason, topic)
        sizes[topic] = (int(msg.width), int(msg.height))
        if role == "color":
            camera_frame = str(msg.header.frame_id) or CAMERA_FRAME
    if len(set(sizes.values())) > 1:
        desc = ", ".join(f"{t} is {w}x{h}" for t, (w, h) in sizes.items())
        raise RecordingError(path, f"image sizes disagree (width x height): {desc}")
    return Statics(tf, K, camera_frame, next(iter(sizes.values()), None))


def decoded(path: Path, reader: SeekingReader, topics: list[str], stamp: int) -> list[Any]:
    """Decoded messages on ``topics`` with log time ``stamp`` (ns)."""
    try:
        return [
            m.decoded_message
            for m in reader.iter_decoded_messages(topics, starting_at=stamp, ending_at=stamp)
        ]
    except Exception as exc:
        raise RecordingError(path, f"damaged message ({exc})", ", ".join(topics)) from exc
