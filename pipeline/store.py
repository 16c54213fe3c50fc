"""The artifact store: ``<root>/<stage>/<version>/`` folders, each with ``manifest.json``.

Layout::

    <root>/<stage>/<version>/...        a committed version (immutable); manifest.json last
    <root>/<stage>/_tmp/<version>__<host>__<pid>/   a run in progress
    <root>/<stage>/_locks/<key>.lock    per-version-key locks
    <root>/<stage>/_tags/<tag>          a tag: the file holds a version id
    <root>/<stage>/_latest              the version the latest run used
    <root>/<stage>/_failed/*.log        logs of failed runs
    <root>/<stage>/_corrupt/...         versions whose files no longer match their manifest
    <root>/_meta/hashes.sqlite          the file-hash memo
    <root>/_meta/runs/*.json            one record per ``poke run``

A folder without ``manifest.json`` is not a version: it is what a killed run left behind,
removed by the next run of the same key or by ``poke gc``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import stat
import time
from pathlib import Path
from typing import Any, Iterator

from pipeline.errors import StoreError
from pipeline.hashing import HashMemo, hash_file_contents, hash_listing
from pipeline.locks import FileLock, pid_alive

MANIFEST = "manifest.json"
LOG = "log.txt"
_TAG = re.compile(r"^[A-Za-z][A-Za-z0-9_.-]{0,63}$")


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` so that readers see the old file or the new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=False, allow_nan=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Store:
    def __init__(self, root: Path):
        self.root = Path(root).resolve()
        self.memo = HashMemo(self.root / "_meta" / "hashes.sqlite")
        self._manifests: dict[tuple[str, str], dict] = {}

    # -- paths ------------------------------------------------------------------------
    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def version_dir(self, stage: str, version: str) -> Path:
        return self.root / stage / version

    def lock_for(self, stage: str, key: str, timeout_s: float, on_wait=None) -> FileLock:
        return FileLock(self.root / stage / "_locks" / f"{key}.lock", timeout_s, on_wait)

    def new_tmp_dir(self, stage: str, version: str) -> Path:
        path = self.root / stage / "_tmp" / f"{version}__{socket.gethostname()}__{os.getpid()}"
        if path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True)
        return path

    # -- versions ---------------------------------------------------------------------
    def manifest(self, stage: str, version: str) -> dict:
        """The manifest of a committed version (StoreError if there is none)."""
        cached = self._manifests.get((stage, version))
        if cached is not None:
            return cached
        path = self.version_dir(stage, version) / MANIFEST
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise StoreError(f"{stage}@{version} is not a committed version (no {path})") from None
        except ValueError as exc:
            raise StoreError(f"{path} is not valid JSON: {exc}") from None
        self._manifests[(stage, version)] = data
        return data

    def version_ids(self, stage: str) -> list[str]:
        """Committed versions of ``stage``, oldest first."""
        d = self.stage_dir(stage)
        if not d.is_dir():
            return []
        ids = [p.name for p in d.iterdir() if not p.name.startswith(("_", ".")) and (p / MANIFEST).is_file()]
        return sorted(ids, key=lambda v: (self.manifest(stage, v).get("finished", 0), v))

    def stages_in_store(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(("_", ".")))

    def find_by_key(self, stage: str, key: str) -> str | None:
        """The newest committed version of ``stage`` with version key ``key``."""
        d = self.stage_dir(stage)
        if not d.is_dir():
            return None
        best: tuple[float, str] | None = None
        for p in d.glob(key[:12] + "*"):
            if not (p / MANIFEST).is_file():
                continue
            m = self.manifest(stage, p.name)
            if m.get("key") == key and (best is None or m.get("finished", 0) > best[0]):
                best = (m.get("finished", 0), p.name)
        return best[1] if best else None

    def versions_with_key(self, stage: str, key: str) -> list[str]:
        """Every committed version of ``stage`` with version key ``key``, oldest first."""
        d = self.stage_dir(stage)
        if not d.is_dir():
            return []
        found = [p.name for p in d.glob(key[:12] + "*") if (p / MANIFEST).is_file()]
        found = [v for v in found if self.manifest(stage, v).get("key") == key]
        return sorted(found, key=lambda v: (self.manifest(stage, v).get("finished", 0), v))

    def next_version_id(self, stage: str, key: str) -> str:
        """``key[:12]``, or ``key[:12]-N`` when that id is taken (a ``--force`` rerun)."""
        base = key[:12]
        d = self.stage_dir(stage)
        taken = {p.name for p in d.glob(base + "*")} if d.is_dir() else set()
        if base not in taken:
            return base
        n = 2
        while f"{base}-{n}" in taken:
            n += 1
        return f"{base}-{n}"

    def remove_incomplete(self, stage: str, key: str) -> list[Path]:
        """Delete what killed runs of ``key`` left. Call only while holding ``key``'s lock."""
        removed = []
        d = self.stage_dir(stage)
        for p in list(d.glob(key[:12] + "*")) + list((d / "_tmp").glob(key[:12] + "*")):
            if p.is_dir() and not (p / MANIFEST).is_file():
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
        return removed

    def commit(self, stage: str, tmp: Path, version: str, manifest: dict, outputs: dict[str, str]) -> dict:
        """Hash ``tmp``, move it to its version folder, then write the manifest (last).

        Returns the manifest as written. Raises StoreError when a declared output is missing.
        """
        missing = [f"{name} ({rel})" for name, rel in outputs.items() if not (tmp / rel).exists()]
        if missing:
            raise StoreError(f"stage '{stage}' did not write its declared outputs: {', '.join(missing)}")
        files: dict[str, dict] = {}
        for path in sorted(_walk_files(tmp)):
            rel = path.relative_to(tmp).as_posix()
            if rel == MANIFEST:
                continue
            files[rel] = {"hash": hash_file_contents(path), "size": path.stat().st_size}
        out_info = {}
        for name, rel in outputs.items():
            prefix = rel.rstrip("/")
            entries = [(r, f["hash"]) for r, f in files.items() if r == prefix or r.startswith(prefix + "/")]
            out_info[name] = {"path": rel, "content": hash_listing(entries), "files": len(entries)}
        manifest = dict(manifest)
        manifest.update(
            version=version,
            files=files,
            outputs=out_info,
            content=hash_listing((r, f["hash"]) for r, f in files.items() if r != LOG),
            bytes=sum(f["size"] for f in files.values()),
        )
        final = self.version_dir(stage, version)
        for path in _walk_files(tmp):
            path.chmod(path.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
        os.rename(tmp, final)
        _fsync_dir(final.parent)
        write_json_atomic(final / MANIFEST, manifest)
        for rel in files:
            p = final / rel
            self.memo.remember(p, os.stat(p), files[rel]["hash"], trust_recent=True)
        self.memo.flush()
        self._manifests[(stage, version)] = manifest
        return manifest

    def verify(self, stage: str, version: str) -> list[str]:
        """Files of a version that are missing or differ from its manifest (memoized hashes)."""
        m = self.manifest(stage, version)
        base = self.version_dir(stage, version)
        problems = []
        for rel, info in m.get("files", {}).items():
            if rel == LOG:
                continue
            path = base / rel
            try:
                digest = self.memo.hash_file(path, trust_recent=True)
            except FileNotFoundError:
                problems.append(f"missing {rel}")
                continue
            if digest != info["hash"]:
                problems.append(f"changed {rel}")
        self.memo.flush()
        return problems

    def quarantine(self, stage: str, version: str) -> Path:
        """Move a damaged version aside (never deleted: someone may want to look at it)."""
        dest = self.stage_dir(stage) / "_corrupt" / f"{version}.{int(time.time())}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.rename(self.version_dir(stage, version), dest)
        self._manifests.pop((stage, version), None)
        if self.latest(stage) == version:
            (self.stage_dir(stage) / "_latest").unlink(missing_ok=True)
        return dest

    def save_failed_log(self, stage: str, key: str, log: Path) -> Path | None:
        if not log.is_file():
            return None
        dest = self.stage_dir(stage) / "_failed" / f"{time.strftime('%Y%m%d-%H%M%S')}-{key[:12]}-{os.getpid()}.log"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(log, dest)
        return dest

    # -- pointers: latest and tags ----------------------------------------------------
    def latest(self, stage: str) -> str | None:
        try:
            version = (self.stage_dir(stage) / "_latest").read_text().strip()
        except FileNotFoundError:
            return None
        return version if (self.version_dir(stage, version) / MANIFEST).is_file() else None

    def set_latest(self, stage: str, version: str) -> None:
        self.stage_dir(stage).mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.stage_dir(stage) / "_latest", version + "\n")

    def tags(self, stage: str) -> dict[str, str]:
        d = self.stage_dir(stage) / "_tags"
        if not d.is_dir():
            return {}
        return {p.name: p.read_text().strip() for p in sorted(d.iterdir()) if not p.name.startswith(".")}

    def set_tag(self, stage: str, version: str, tag: str) -> None:
        if not _TAG.match(tag):
            raise StoreError(f"tag {tag!r} must start with a letter and hold only letters, digits, '_', '.', '-'")
        self.manifest(stage, version)  # must exist
        d = self.stage_dir(stage) / "_tags"
        d.mkdir(parents=True, exist_ok=True)
        write_text_atomic(d / tag, version + "\n")

    def remove_tag(self, stage: str, tag: str) -> None:
        path = self.stage_dir(stage) / "_tags" / tag
        if not path.is_file():
            raise StoreError(f"stage '{stage}' has no tag '{tag}'")
        path.unlink()

    def resolve(self, stage: str, spec: str | None) -> str:
        """A version id from ``None``/``latest``, a tag, a version id or a unique prefix."""
        if spec in (None, "", "latest"):
            version = self.latest(stage)
            if version is None:
                ids = self.version_ids(stage)
                if not ids:
                    raise StoreError(f"stage '{stage}' has no committed version in {self.root}")
                version = ids[-1]
            return version
        tags = self.tags(stage)
        if spec in tags:
            return tags[spec]
        ids = self.version_ids(stage)
        if spec in ids:
            return spec
        matches = [v for v in ids if v.startswith(spec)]
        if len(matches) == 1:
            return matches[0]
        if matches:
            raise StoreError(f"'{stage}@{spec}' is ambiguous: {', '.join(matches)}")
        raise StoreError(
            f"stage '{stage}' has no version or tag '{spec}' (tags: {', '.join(tags) or 'none'}; "
            f"see 'poke versions {stage}')"
        )

    # -- run records ------------------------------------------------------------------
    def record_run(self, record: dict) -> Path:
        d = self.root / "_meta" / "runs"
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.json"
        write_json_atomic(path, record)
        return path

    def garbage(self) -> Iterator[Path]:
        """Folders left by killed runs whose process is gone (safe to delete any time)."""
        host = socket.gethostname()
        for stage in self.stages_in_store():
            d = self.stage_dir(stage)
            for p in d.iterdir():
                if not p.name.startswith(("_", ".")) and p.is_dir() and not (p / MANIFEST).is_file():
                    if time.time() - p.stat().st_mtime > 60:  # not one being committed right now
                        yield p
            for p in (d / "_tmp").glob("*") if (d / "_tmp").is_dir() else []:
                parts = p.name.rsplit("__", 2)
                if len(parts) == 3 and parts[1] == host and parts[2].isdigit() and not pid_alive(int(parts[2])):
                    yield p


def _walk_files(root: Path) -> Iterator[Path]:
    for dirpath, _dirs, names in os.walk(root):
        for name in names:
            yield Path(dirpath) / name


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in _walk_files(path) if not p.is_symlink())
