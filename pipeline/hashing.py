"""Fast content hashing with a persistent memo keyed by (path, inode, size, mtime_ns).

Hashes are xxHash3-128 hex digests. The memo lives in a SQLite file inside the store, so
a no-op run over gigabytes of artifacts only stats files instead of reading them.
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from pathlib import Path
from typing import Any, Iterable

import xxhash

_CHUNK = 4 << 20
# A file modified less than this long ago may change again within the same mtime tick;
# such hashes are not memoized (git's "racy clean" problem).
_RACY_S = 2.0


def hash_bytes(data: bytes) -> str:
    """xxh3-128 hex digest of ``data``."""
    return xxhash.xxh3_128_hexdigest(data)


def hash_json(obj: Any) -> str:
    """Digest of ``obj`` serialised as canonical JSON (sorted keys, no whitespace)."""
    return hash_bytes(canonical_json(obj).encode())


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)


def hash_file_contents(path: Path) -> str:
    """Read ``path`` in chunks and return its xxh3-128 hex digest."""
    h = xxhash.xxh3_128()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def hash_listing(entries: Iterable[tuple[str, str]]) -> str:
    """Digest of a set of (relative path, file hash) pairs, independent of their order."""
    h = xxhash.xxh3_128()
    for rel, digest in sorted(entries):
        h.update(f"{rel}\0{digest}\n".encode())
    return h.hexdigest()


class HashMemo:
    """Memo of file digests keyed by (path, inode, size, mtime_ns), stored in SQLite.

    The memo is only a cache: if its file is unreadable it is recreated, and a stat
    mismatch always means "hash again".
    """

    def __init__(self, db_path: Path):
        self.db_path = Path(db_path)
        self._conn: sqlite3.Connection | None = None
        self._pending: list[tuple] = []

    # -- connection -------------------------------------------------------------------
    def _connect(self) -> sqlite3.Connection:
        if self._conn is None:
            self.db_path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self._conn = self._open()
            except sqlite3.DatabaseError:
                self.db_path.unlink(missing_ok=True)
                self._conn = self._open()
        return self._conn

    def _open(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.db_path, timeout=60, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.execute(
            "CREATE TABLE IF NOT EXISTS memo (path TEXT PRIMARY KEY, ino INTEGER, size INTEGER,"
            " mtime_ns INTEGER, digest TEXT)"
        )
        return conn

    def close(self) -> None:
        self.flush()
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    # -- lookups ----------------------------------------------------------------------
    def lookup(self, path: Path, st: os.stat_result) -> str | None:
        """The memoized digest of ``path`` if its stat still matches, else None."""
        row = self._connect().execute(
            "SELECT ino, size, mtime_ns, digest FROM memo WHERE path = ?", (str(path),)
        ).fetchone()
        if row and row[:3] == (st.st_ino, st.st_size, st.st_mtime_ns):
            return row[3]
        return None

    def remember(self, path: Path, st: os.stat_result, digest: str, trust_recent: bool = False) -> None:
        """Queue ``digest`` for ``path``; written on :meth:`flush`.

        ``trust_recent`` memoizes even a just-modified file: right for immutable
        artifacts that were hashed as they were committed.
        """
        if not trust_recent and time.time() - st.st_mtime_ns / 1e9 < _RACY_S:
            return
        self._pending.append((str(path), st.st_ino, st.st_size, st.st_mtime_ns, digest))

    def flush(self) -> None:
        if not self._pending:
            return
        conn = self._connect()
        with conn:
            conn.execute("BEGIN")
            conn.executemany("INSERT OR REPLACE INTO memo VALUES (?, ?, ?, ?, ?)", self._pending)
        self._pending.clear()

    def forget_under(self, prefix: Path) -> None:
        """Drop memo rows of every file under directory ``prefix``."""
        conn = self._connect()
        conn.execute("DELETE FROM memo WHERE path LIKE ? ESCAPE '\\'", (_like_prefix(prefix),))

    def hash_file(self, path: Path, trust_recent: bool = False) -> str:
        """Digest of ``path``, from the memo when its stat is unchanged."""
        st = os.stat(path)
        digest = self.lookup(path, st)
        if digest is None:
            digest = hash_file_contents(path)
            self.remember(path, st, digest, trust_recent=trust_recent)
        return digest


def _like_prefix(prefix: Path) -> str:
    s = str(prefix).rstrip("/") + "/"
    return s.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
