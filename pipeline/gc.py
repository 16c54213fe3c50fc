"""Garbage collection: drop versions nothing points at any more.

Kept: tagged versions, each stage's latest version (what the latest run that included the
stage used), and every version those were computed from. Also removed: folders left by
killed runs whose process is gone.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.store import Store, folder_bytes


@dataclass
class GcReport:
    dropped: list[tuple[str, Path, int]] = field(default_factory=list)  # (label, path, bytes)
    kept: int = 0

    @property
    def bytes(self) -> int:
        return sum(b for _, _, b in self.dropped)


def reachable_versions(store: Store) -> set[tuple[str, str]]:
    roots = []
    for stage in store.stages_in_store():
        latest = store.latest(stage)
        if latest:
            roots.append((stage, latest))
        roots.extend((stage, v) for v in store.tags(stage).values())
    keep: set[tuple[str, str]] = set()
    while roots:
        node = roots.pop()
        if node in keep:
            continue
        try:
            manifest = store.manifest(*node)
        except Exception:
            continue
        keep.add(node)
        roots.extend((i["stage"], i["version"]) for i in manifest.get("inputs", {}).values())
    return keep


def collect_garbage(store: Store, dry_run: bool = True) -> GcReport:
    keep = reachable_versions(store)
    report = GcReport(kept=len(keep))
    for stage in store.stages_in_store():
        for version in store.version_ids(stage):
            if (stage, version) not in keep:
                path = store.version_dir(stage, version)
                report.dropped.append((f"{stage}@{version}", path, folder_bytes(path)))
    for path in store.garbage():
        report.dropped.append((f"incomplete {path.relative_to(store.root)}", path, folder_bytes(path)))
    if not dry_run:
        for _, path, _ in report.dropped:
            shutil.rmtree(path, ignore_errors=True)
            store.memo.forget_under(path)
    return report
