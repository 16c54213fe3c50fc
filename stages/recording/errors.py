"""The error a recording raises when it cannot be read as asked."""

from __future__ import annotations

from pathlib import Path


class RecordingError(Exception):
    """A recording cannot be read as asked. The message always names the file, and the
    topic when one is concerned (``.path``, ``.topic``)."""

    def __init__(self, path: Path | str, message: str, topic: str | None = None):
        self.path = Path(path)
        self.topic = topic
        where = f"recording {self.path}"
        if topic is not None:
            where += f", topic {topic}"
        super().__init__(f"{where}: {message}")

