"""A recording's folder as a rosbag2 bag: ``metadata.yaml`` beside the MCAP file, so that
``ros2 bag info`` and ``ros2 bag play`` open the folder."""

from __future__ import annotations

import json
from pathlib import Path

from stages.recording.reader import Recording


def write_rosbag2_metadata(mcap_path: Path | str) -> Path:
    """Write ``metadata.yaml`` (rosbag2 format version 5, as ROS 2 Humble writes it) next to
    ``mcap_path`` so that its folder is a rosbag2 bag (``ros2 bag info <folder>``,
    ``ros2 bag play <folder>``). Topics are listed in the file's channel order with their
    message counts and QoS. Deterministic. Returns the path of the metadata file."""
    mcap_path = Path(mcap_path)
    rec = Recording(mcap_path, require=())
    stamps = [s for s in rec._stamps.values() if len(s)]
    count = int(sum(len(s) for s in rec._stamps.values()))
    start = int(min(s[0] for s in stamps)) if stamps else 0
    end = int(max(s[-1] for s in stamps)) if stamps else 0
    duration = end - start

    def q(text: str) -> str:
        return json.dumps(text)  # a JSON string is a valid YAML double-quoted scalar

    channels = sorted(rec._channels_by_topic.values(), key=lambda cs: cs[0].id)
    lines = [
        "rosbag2_bagfile_information:",
        "  version: 5",
        "  storage_identifier: mcap",
        "  duration:",
        f"    nanoseconds: {duration}",
        "  starting_time:",
        f"    nanoseconds_since_epoch: {start}",
        f"  message_count: {count}",
        "  topics_with_message_count:",
    ]
    for ch, schema in channels:
        lines += [
            "    - topic_metadata:",
            f"        name: {q(ch.topic)}",
            f"        type: {q(schema.name if schema else '')}",
            f"        serialization_format: {q(ch.message_encoding)}",
            f"        offered_qos_profiles: {q(ch.metadata.get('offered_qos_profiles', ''))}",
            f"      message_count: {len(rec._stamps[ch.topic])}",
        ]
    lines += [
        '  compression_format: ""',
        '  compression_mode: ""',
        "  relative_file_paths:",
        f"    - {q(mcap_path.name)}",
        "  files:",
        f"    - path: {q(mcap_path.name)}",
        "      starting_time:",
        f"        nanoseconds_since_epoch: {start}",
        "      duration:",
        f"        nanoseconds: {duration}",
        f"      message_count: {count}",
    ]
    out = mcap_path.parent / "metadata.yaml"
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out
