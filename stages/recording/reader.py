"""Reading a recording: :class:`Recording`, what downstream stages read instead of MCAP.

Stamps are integer nanoseconds; lengths metres, angles radians. Depth comes back as float32
metres with NaN where there was no measurement (the file stores uint16 millimetres).
"""

from __future__ import annotations

import json
from collections import defaultdict, deque
from collections.abc import Iterable, Iterator
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import SeekingReader
from mcap.records import Message
from mcap_ros2.decoder import DecoderFactory

from stages.recording import mcap_file
from stages.recording.errors import RecordingError
from stages.recording.images import Frame, decode_image_array
from stages.recording.messages import TOPICS, WORLD_FRAME


class Recording:
    """Reads a recording; downstream stages use this and never touch MCAP themselves.

    Opening validates the file (exists, is an MCAP, is not truncated, has the ``require``d
    topics with the expected types and messages, colour/depth/camera-info sizes agree, every
    colour frame has a depth image of the same stamp) and indexes message times from the MCAP
    message indexes (no image is decompressed beyond the first frame). Frames are decoded on
    demand. Stamps are the MCAP log times (``RecordingWriter`` makes them equal to
    ``header.stamp``); colour and depth are paired by identical stamps.
    """

    def __init__(
        self,
        path: Path | str,
        require: tuple[str, ...] = ("color", "depth", "camera_info", "tf_static"),
    ):
        self.path = Path(path)
        for role in require:
            if role not in TOPICS:
                raise ValueError(f"unknown topic role {role!r}; known: {sorted(TOPICS)}")
        self._decoders = DecoderFactory()
        self._small: tuple[Any, ...] | None = None  # lazily: joint states, poke events

        mcap_file.check_file(self.path)
        with self._open() as (reader, summary):
            self._channels_by_topic = mcap_file.read_channels(self.path, reader, summary)
            mcap_file.check_topics(self.path, self._channels_by_topic, require)
            self._stamps = mcap_file.index_stamps(self.path, reader, summary, self._channels_by_topic)
            mcap_file.check_counts(self.path, self._stamps, require)
            statics = mcap_file.read_statics(self.path, reader, self._stamps)
        self._tf = statics.tf
        self._K = statics.K
        self._camera_frame = statics.camera_frame
        self._size = statics.size

    # -- opening -----------------------------------------------------------------------------

    def _error(self, message: str, topic: str | None = None) -> RecordingError:
        return RecordingError(self.path, message, topic)

    def _open(self) -> AbstractContextManager[tuple[SeekingReader, Any]]:
        """An MCAP reader on the file and its summary (None if the file has none)."""
        return mcap_file.open_mcap(self.path, self._decoders)

    # -- basic properties --------------------------------------------------------------------

    def __len__(self) -> int:
        """Number of colour frames."""
        return len(self._stamps.get(TOPICS["color"], ()))

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, {len(self)} frames)"

    def topics(self) -> dict[str, int]:
        """topic -> message count, for every topic in the file."""
        return {t: len(s) for t, s in sorted(self._stamps.items())}

    def _need(self, role: str) -> str:
        topic = TOPICS[role]
        if topic not in self._channels_by_topic or not len(self._stamps[topic]):
            raise self._error("missing topic (or it has no messages)", topic)
        return topic

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        if self._size is None:
            raise self._error("no images or camera info", TOPICS["color"])
        return self._size

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics in pixels, from the first camera info."""
        if self._K is None:
            self._need("camera_info")
        return self._K.copy()

    @property
    def camera_frame(self) -> str:
        """The colour images' frame id (``camera_color_optical_frame``)."""
        return self._camera_frame

    def stamps_ns(self) -> np.ndarray:
        """(N,) int64 stamps of the colour frames, ns, increasing."""
        return self._stamps.get(TOPICS["color"], np.zeros(0, np.int64)).copy()

    # -- transforms --------------------------------------------------------------------------

    def transform(self, parent: str, child: str) -> np.ndarray:
        """``T_parent_child`` (4, 4) from /tf_static, composing (and inverting) static
        transforms along the tree as needed. RecordingError naming both frames if no chain of
        static transforms connects them."""
        if parent == child:
            return np.eye(4)
        edges: dict[str, list[tuple[str, np.ndarray]]] = defaultdict(list)
        for (p, c), T in self._tf.items():
            edges[p].append((c, T))
            edges[c].append((p, np.linalg.inv(T)))
        # breadth-first search from parent; T accumulates T_parent_frame
        seen = {parent: np.eye(4)}
        queue = deque([parent])
        while queue:
            frame = queue.popleft()
            for nxt, T in edges[frame]:
                if nxt not in seen:
                    seen[nxt] = seen[frame] @ T
                    if nxt == child:
                        return seen[nxt].copy()
                    queue.append(nxt)
        known = ", ".join(f"{p}->{c}" for p, c in sorted(self._tf)) or "none"
        raise self._error(
            f"no static transform from {parent!r} to {child!r} (known: {known})",
            TOPICS["tf_static"],
        )

    @property
    def T_world_cam(self) -> np.ndarray:
        """(4, 4) ``T_world_cam``: world -> the colour camera's optical frame."""
        return self.transform(WORLD_FRAME, self._camera_frame)

    # -- small topics ------------------------------------------------------------------------

    def _load_small(self) -> tuple[Any, ...]:
        if self._small is not None:
            return self._small
        js_topic, ev_topic = TOPICS["joint_states"], TOPICS["poke_events"]
        topics = [t for t in (js_topic, ev_topic) if t in self._channels_by_topic]
        names: list[str] | None = None
        stamps: list[int] = []
        rows: list[np.ndarray] = []
        events: list[dict] = []
        if topics:
            with self._open() as (reader, _):
                try:
                    for m in reader.iter_decoded_messages(topics):
                        t = m.message.log_time
                        if m.channel.topic == js_topic:
                            msg_names = [str(n) for n in m.decoded_message.name]
                            pos = np.asarray(m.decoded_message.position, dtype=np.float64)
                            if len(pos) != len(msg_names):
                                raise self._error(
                                    f"message at {t} ns has {len(msg_names)} names and "
                                    f"{len(pos)} positions", js_topic)
                            if names is None:
                                names = msg_names
                            elif msg_names != names:
                                if sorted(msg_names) != sorted(names):
                                    raise self._error(
                                        f"joint names change at {t} ns: {msg_names} vs {names}",
                                        js_topic)
                                order = [msg_names.index(n) for n in names]
                                pos = pos[order]
                            stamps.append(t)
                            rows.append(pos)
                        else:
                            try:
                                ev = json.loads(m.decoded_message.data)
                            except json.JSONDecodeError as exc:
                                raise self._error(f"event at {t} ns is not JSON ({exc})",
                                                  ev_topic) from exc
                            if not isinstance(ev, dict):
                                raise self._error(f"event at {t} ns is not a JSON object",
                                                  ev_topic)
                            ev["stamp_ns"] = int(t)
                            events.append(ev)
                except RecordingError:
                    raise
                except Exception as exc:
                    raise self._error(f"damaged message ({exc})", ", ".join(topics)) from exc
        n = len(names or [])
        positions = np.stack(rows) if rows else np.zeros((0, n))
        self._small = (names or [], np.asarray(stamps, dtype=np.int64), positions, events)
        return self._small

    def joint_states(self) -> tuple[list[str], np.ndarray, np.ndarray]:
        """(names, stamps (M,) int64 ns, positions (M, n) rad) of /joint_states, in time
        order, columns in the order of the first message's names."""
        names, stamps, positions, _ = self._load_small()
        return list(names), stamps.copy(), positions.copy()

    def poke_events(self) -> list[dict]:
        """The /poke/events JSON objects in time order, each with ``"stamp_ns"`` added."""
        return [dict(ev) for ev in self._load_small()[3]]

    # -- frames ------------------------------------------------------------------------------

    def _resolve(self, index: int) -> int:
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"recording {self.path}: frame {index} out of range ({n} frames)")
        return i

    def _make_frame(self, i: int, stamp: int, msgs: dict[str, list[Any]], T_world_cam: np.ndarray,
                    joints: tuple[Any, ...]) -> Frame:
        color_t, depth_t, info_t = TOPICS["color"], TOPICS["depth"], TOPICS["camera_info"]
        if not msgs.get(color_t):
            raise self._error(f"colour frame {i} (stamp {stamp} ns) not found", color_t)
        if not msgs.get(depth_t):
            raise self._error(
                f"colour frame {i} (stamp {stamp} ns) has no depth image of the same stamp",
                depth_t)
        cmsg, dmsg = msgs[color_t][0], msgs[depth_t][0]
        rgb, reason = decode_image_array(cmsg, "color")
        if rgb is None:
            raise self._error(f"frame {i}: {reason}", color_t)
        depth, reason = decode_image_array(dmsg, "depth")
        if depth is None:
            raise self._error(f"frame {i}: {reason}", depth_t)
        if depth.shape != rgb.shape[:2]:
            raise self._error(
                f"frame {i}: depth {depth.shape[1]}x{depth.shape[0]} and colour "
                f"{rgb.shape[1]}x{rgb.shape[0]} (width x height) differ", depth_t)
        K = self._K
        if msgs.get(info_t):
            K = np.asarray(msgs[info_t][0].k, dtype=np.float64).reshape(3, 3)
        if K is None:
            self._need("camera_info")
        names, js_stamps, js_pos, _ = joints
        j = int(np.searchsorted(js_stamps, stamp, side="right")) - 1
        q = js_pos[j].copy() if j >= 0 else np.zeros(0)
        return Frame(index=i, stamp_ns=stamp, rgb=rgb, depth=depth, K=K.copy(),
                     T_world_cam=T_world_cam.copy(), joint_names=list(names) if j >= 0 else [],
                     joint_positions=q)

    def frames(self, indices: Iterable[int] | None = None) -> Iterator[Frame]:
        """Decoded frames: all in time order (one pass over the file), or those of
        ``indices`` in the order given (a time-windowed read per frame)."""
        self._need("color")
        self._need("depth")
        T_world_cam = self.T_world_cam
        if indices is not None:
            indices = [self._resolve(i) for i in indices]
        joints = self._load_small()
        topics = [TOPICS["color"], TOPICS["depth"]]
        if TOPICS["camera_info"] in self._channels_by_topic:
            topics.append(TOPICS["camera_info"])
        return self._iter_frames(indices, topics, T_world_cam, joints)

    def _iter_frames(self, indices: list[int] | None, topics: list[str],
                     T_world_cam: np.ndarray, joints: tuple[Any, ...]) -> Iterator[Frame]:
        stamps = self._stamps[TOPICS["color"]]
        with self._open() as (reader, _):
            if indices is None:
                yield from self._frames_all(reader, topics, stamps, T_world_cam, joints)
                return
            for i in indices:
                stamp = int(stamps[i])
                msgs: dict[str, list[Any]] = defaultdict(list)
                try:
                    for m in reader.iter_decoded_messages(topics, starting_at=stamp,
                                                          ending_at=stamp):
                        msgs[m.channel.topic].append(m.decoded_message)
                except Exception as exc:
                    raise self._error(f"damaged frame {i} ({exc})", ", ".join(topics)) from exc
                yield self._make_frame(i, stamp, msgs, T_world_cam, joints)

    def _frames_all(self, reader: SeekingReader, topics: list[str], stamps: np.ndarray,
                    T_world_cam: np.ndarray, joints: tuple[Any, ...]) -> Iterator[Frame]:
        """One log-time-ordered pass; messages of one stamp are grouped and only then
        decoded."""
        position = {int(s): i for i, s in enumerate(stamps)}
        group: dict[str, list[Message]] = defaultdict(list)
        group_time: int | None = None
        decoders: dict[str, Any] = {}
        for t in topics:
            ch, schema = self._channels_by_topic[t]
            decoders[t] = self._decoders.decoder_for(ch.message_encoding, schema)

        def flush() -> Frame | None:
            if group_time is None or group_time not in position:
                return None
            try:
                decoded = {t: [decoders[t](m.data) for m in ms] for t, ms in group.items()}
            except Exception as exc:
                raise self._error(f"damaged frame {position[group_time]} ({exc})",
                                  ", ".join(topics)) from exc
            return self._make_frame(position[group_time], group_time, decoded, T_world_cam,
                                    joints)

        iterator = reader.iter_messages(topics)
        while True:
            try:
                item = next(iterator, None)
            except Exception as exc:
                raise self._error(f"truncated or damaged MCAP file ({exc})",
                                  ", ".join(topics)) from exc
            if item is None:
                break
            _, ch, msg = item
            if msg.log_time != group_time:
                frame = flush()
                if frame is not None:
                    yield frame
                group = defaultdict(list)
                group_time = msg.log_time
            group[ch.topic].append(msg)
        frame = flush()
        if frame is not None:
            yield frame

    def frame(self, index: int) -> Frame:
        """Frame ``index`` (negative counts from the end); IndexError if out of range."""
        return next(self.frames([index]))

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()
