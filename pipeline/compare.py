"""Tables comparing versions: the params that differ and the metrics with deltas.

One row per version, ready to paste as an ablation table (Markdown or CSV). With
``metrics_of``, the metrics come from the newest version of a downstream stage (say
``evaluate``) that was computed from the row's version.
"""

from __future__ import annotations

import csv
import fnmatch
import io
import math
from dataclasses import dataclass
from typing import Any, Iterable

from pipeline.store import Store


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> ``{"a.b.c": leaf}``."""
    if isinstance(obj, dict):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: obj} if prefix else {"": obj}


def descends_from(store: Store, stage: str, version: str, ancestor: tuple[str, str], _memo: dict | None = None) -> bool:
    """Whether ``stage@version`` was computed (transitively) from ``ancestor``.

    Inputs enter a key by content, so a downstream version reused from the cache may name a
    sibling of ``ancestor`` (or of one of its descendants) that wrote the same bytes: an
    input counts as coming from ``ancestor`` when any version of its stage whose output has
    that input's content descends from it."""
    memo = {} if _memo is None else _memo
    node = (stage, version)
    if node == ancestor:
        return True
    if node in memo:
        return memo[node]
    memo[node] = False
    try:
        inputs = store.manifest(stage, version).get("inputs", {})
    except Exception:
        return False
    result = any(descends_from(store, src, v, ancestor, memo)
                 for i in inputs.values() for src, v in _same_content_versions(store, i, memo))
    memo[node] = result
    return result


def _same_content_versions(store: Store, inp: dict, memo: dict) -> list[tuple[str, str]]:
    """(stage, version) of every version of ``inp``'s stage whose output ``inp["output"]``
    has ``inp["content"]`` (the named version first)."""
    out = [(inp["stage"], inp["version"])]
    content = inp.get("content")
    if content is None or "output" not in inp:
        return out
    key = ("content", inp["stage"], inp["output"])
    if key not in memo:
        index: dict[str, list[str]] = {}
        for v in store.version_ids(inp["stage"]):
            try:
                c = store.manifest(inp["stage"], v)["outputs"][inp["output"]]["content"]
            except Exception:
                continue
            index.setdefault(c, []).append(v)
        memo[key] = index
    out += [(inp["stage"], v) for v in memo[key].get(content, []) if v != inp["version"]]
    return out


def downstream_version(store: Store, stage: str, of: tuple[str, str]) -> str | None:
    """The newest version of ``stage`` computed from ``of`` (a (stage, version) pair)."""
    memo: dict = {}
    for version in reversed(store.version_ids(stage)):
        if descends_from(store, stage, version, of, memo):
            return version
    return None


@dataclass
class Table:
    columns: list[str]
    rows: list[list[Any]]
    notes: list[str]

    def markdown(self) -> str:
        head = "| " + " | ".join(self.columns) + " |"
        sep = "|" + "|".join("---" for _ in self.columns) + "|"
        body = ["| " + " | ".join(_cell(c) for c in row) + " |" for row in self.rows]
        return "\n".join([head, sep, *body, *(f"\n{n}" for n in self.notes)])

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.columns)
        for row in self.rows:
            w.writerow(["" if c is None else c for c in row])
        return buf.getvalue()

    def text(self) -> str:
        cells = [self.columns] + [[_cell(c) for c in r] for r in self.rows]
        widths = [max(len(str(r[i])) for r in cells) for i in range(len(self.columns))]
        lines = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
        lines.insert(1, "  ".join("-" * w for w in widths))
        return "\n".join(lines + self.notes)


def _cell(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return _num(value)
    return str(value)


def _num(x: float) -> str:
    if math.isnan(x) or math.isinf(x):
        return str(x)
    if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
        return f"{x:.3g}"
    return f"{x:.4g}" if abs(x) >= 1 else f"{x:.3f}".rstrip("0").rstrip(".") if x else "0"


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def compare(
    store: Store,
    versions: list[tuple[str, str]],
    metrics_of: str | None = None,
    metric_patterns: Iterable[str] = (),
    csv_deltas: bool = False,
) -> Table:
    """Build the comparison table of ``versions`` ((stage, version) pairs), first row = baseline."""
    patterns = list(metric_patterns)
    notes: list[str] = []
    params_rows, metric_rows, labels = [], [], []
    for stage, version in versions:
        m = store.manifest(stage, version)
        tags = [t for t, v in store.tags(stage).items() if v == version]
        labels.append(f"{stage}@{version}" + (f" [{', '.join(tags)}]" if tags else ""))
        params_rows.append(flatten(m.get("params", {})))
        source = m
        if metrics_of and metrics_of != stage:
            down = downstream_version(store, metrics_of, (stage, version))
            if down is None:
                notes.append(f"{stage}@{version}: no '{metrics_of}' version computed from it yet")
                source = {}
            else:
                source = store.manifest(metrics_of, down)
        metric_rows.append({k: v for k, v in flatten(source.get("metrics", {})).items() if k})
    param_keys = sorted(
        k for k in set().union(*params_rows) if len({repr(p.get(k)) for p in params_rows}) > 1
    )
    metric_keys = list(dict.fromkeys(k for row in metric_rows for k in row))
    if patterns:
        metric_keys = [k for k in metric_keys if any(fnmatch.fnmatchcase(k, p) for p in patterns)]
    columns = ["version", *param_keys, *metric_keys]
    if csv_deltas:
        columns += [f"{k} Δ" for k in metric_keys if any(_is_number(r.get(k)) for r in metric_rows)]
    base = metric_rows[0] if metric_rows else {}
    rows = []
    for label, p, mrow in zip(labels, params_rows, metric_rows):
        row: list[Any] = [label, *[p.get(k) for k in param_keys]]
        deltas = []
        for k in metric_keys:
            v, b = mrow.get(k), base.get(k)
            if csv_deltas:
                row.append(v)
                if any(_is_number(r.get(k)) for r in metric_rows):
                    deltas.append(v - b if _is_number(v) and _is_number(b) and mrow is not base else None)
            elif _is_number(v) and _is_number(b) and mrow is not base:
                d = v - b
                row.append(f"{_num(float(v))} ({'+' if d >= 0 else '−'}{_num(abs(float(d)))})")
            else:
                row.append(float(v) if _is_number(v) else v)
        rows.append(row + deltas)
    return Table(columns, rows, notes)
