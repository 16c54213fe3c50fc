"""Layered YAML config, validated against the typed params the stages declare.

A config is a base file, variant files layered on top (``-c``), then ``-s key=value``
overrides. Every leaf remembers where it came from (``file:line`` or ``-s ...``) so that a
validation error can point at it. Each stage declares the subtrees it reads as dataclasses;
the union of those declarations is the whole schema: any other key is an error.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from pipeline.errors import ConfigError, DagError
from pipeline.params import Range, range_of


# ----------------------------------------------------------------------------- loading
@dataclass
class RawConfig:
    """Merged config data plus the origin of every key (dotted path -> where it was set)."""

    data: dict[str, Any] = field(default_factory=dict)
    origins: dict[str, str] = field(default_factory=dict)
    sources: list[str] = field(default_factory=list)


def load_yaml_file(path: Path, display: str | None = None) -> RawConfig:
    """Parse one YAML file, recording the line of every key. Duplicate keys are errors."""
    display = display or str(path)
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {display}: {exc.strerror}") from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {display} is not valid YAML: {exc}") from None
    if data is None:
        return RawConfig({}, {}, [display])
    if not isinstance(data, dict):
        raise ConfigError(f"config file {display} must hold a mapping at the top, got {type(data).__name__}")
    origins: dict[str, str] = {}
    _record_origins(node, "", display, origins)
    return RawConfig(data, origins, [display])


def _record_origins(node: yaml.Node, path: str, display: str, origins: dict[str, str]) -> None:
    """Record the ``file:line`` of every key and list item below ``node``, the value at ``path``.

    Keys are dotted (``scene.camera.width``), list items indexed (``scene.objects[1].scale``).
    """
    if isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            item_path = f"{path}[{i}]"
            origins[item_path] = f"{display}:{item.start_mark.line + 1}"
            _record_origins(item, item_path, display, origins)
        return
    if not isinstance(node, yaml.MappingNode):
        return
    seen: set[str] = set()
    for key_node, value_node in node.value:
        key = str(key_node.value)
        child = f"{path}.{key}" if path else key
        where = f"{display}:{key_node.start_mark.line + 1}"
        if key in seen:
            raise ConfigError(f"duplicate config key '{child}' at {where}")
        seen.add(key)
        origins[child] = where
        _record_origins(value_node, child, display, origins)


def merge(base: RawConfig, over: RawConfig) -> RawConfig:
    """``over`` layered on ``base``: mappings merge key by key, anything else replaces."""
    data = _deep_copy(base.data)
    origins = dict(base.origins)
    _merge_into(data, over.data, "", origins, over.origins)
    return RawConfig(data, origins, base.sources + over.sources)


def _merge_into(dst: dict, src: Mapping, prefix: str, origins: dict, src_origins: Mapping) -> None:
    for key, value in src.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and isinstance(dst.get(key), dict):
            origins[path] = src_origins.get(path, origins.get(path, "?"))
            _merge_into(dst[key], value, path + ".", origins, src_origins)
            continue
        for stale in [p for p in origins if _below(p, path)]:
            del origins[stale]
        dst[key] = _deep_copy(value)
        for p, where in src_origins.items():
            if p == path or _below(p, path):
                origins[p] = where


def _below(path: str, parent: str) -> bool:
    """Whether dotted ``path`` lies inside ``parent`` (a key or an item of it)."""
    return path.startswith((parent + ".", parent + "["))


def _deep_copy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deep_copy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_deep_copy(v) for v in value]
    return value


def parse_override(text: str) -> RawConfig:
    """``"a.b.c=value"`` -> a config with that one key; the value is parsed as YAML."""
    key, eq, raw = text.partition("=")
    key = key.strip()
    if not eq or not key:
        raise ConfigError(f"override '-s {text}' must look like key.path=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as exc:
        raise ConfigError(f"override '-s {text}': value is not valid YAML: {exc}") from None
    where = f"-s {text}"
    parts = key.split(".")
    data: dict[str, Any] = {}
    cursor = data
    origins = {}
    for i, part in enumerate(parts):
        origins[".".join(parts[: i + 1])] = where
        if i == len(parts) - 1:
            cursor[part] = value
        else:
            cursor = cursor.setdefault(part, {})
    _record_value_origins(value, key, where, origins)
    return RawConfig(data, origins, [where])


def _record_value_origins(value: Any, path: str, where: str, origins: dict[str, str]) -> None:
    """Every key and list item inside an override's value was set by that override."""
    children = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for k, v in children:
        child = f"{path}[{k}]" if isinstance(value, list) else f"{path}.{k}"
        origins[child] = where
        _record_value_origins(v, child, where, origins)


def load_layers(files: Iterable[tuple[Path, str]], overrides: Iterable[str] = ()) -> RawConfig:
    """Files (path, display name) layered in order, then ``key=value`` overrides."""
    raw = RawConfig()
    for path, display in files:
        raw = merge(raw, load_yaml_file(path, display))
    for text in overrides:
        raw = merge(raw, parse_override(text))
    return raw


# ----------------------------------------------------------------------------- schema
def build_schema(declared: Iterable[tuple[str, str, type]]) -> dict[str, Any]:
    """Namespace tree from (stage, params path, dataclass) declarations.

    Two stages may read the same subtree only through the same dataclass, and no declared
    subtree may sit inside another (it would have two types).
    """
    by_path: dict[str, tuple[str, type]] = {}
    for stage, path, cls in declared:
        if path in by_path and by_path[path][1] is not cls:
            other = by_path[path][0]
            raise DagError(
                f"stages '{other}' and '{stage}' declare params '{path}' with different types "
                f"({by_path[path][1].__name__} vs {cls.__name__}); share one dataclass"
            )
        by_path.setdefault(path, (stage, cls))
    paths = sorted(by_path)
    for a in paths:
        for b in paths:
            if b.startswith(a + "."):
                raise DagError(
                    f"params '{b}' (stage '{by_path[b][0]}') lies inside params '{a}' (stage '{by_path[a][0]}')"
                )
    tree: dict[str, Any] = {}
    for path, (_, cls) in by_path.items():
        node = tree
        *parents, leaf = path.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = cls
    return tree


def schema_leaf_paths(tree: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Every valid dotted key of the schema (namespaces, dataclass fields, nested fields)."""
    out = []
    for name, node in tree.items():
        path = f"{prefix}{name}"
        out.append(path)
        if isinstance(node, dict):
            out.extend(schema_leaf_paths(node, path + "."))
        elif dataclasses.is_dataclass(node):
            out.extend(schema_leaf_paths(_fields_as_tree(node), path + "."))
    return out


def _fields_as_tree(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] if dataclasses.is_dataclass(hints[f.name]) else None for f in dataclasses.fields(cls)}


# ----------------------------------------------------------------------------- validation
@dataclass
class ResolvedConfig:
    """Validated params: one dataclass instance per declared subtree."""

    params: dict[str, Any]
    origins: dict[str, str]
    sources: list[str]

    def section(self, path: str) -> Any:
        return self.params[path]

    def canonical(self, path: str) -> dict[str, Any]:
        """The subtree as plain JSON-able data (what enters version keys and manifests)."""
        return _plain(dataclasses.asdict(self.params[path]))


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def resolve(raw: RawConfig, schema: Mapping[str, Any]) -> ResolvedConfig:
    """Validate ``raw`` against ``schema``; every problem is reported, each with its origin."""
    validator = _Validator(raw.origins, schema)
    params: dict[str, Any] = {}
    validator.namespace(raw.data, schema, "", params)
    if validator.errors:
        head = f"invalid config ({' + '.join(raw.sources) or 'defaults'}):"
        raise ConfigError("\n  ".join([head, *validator.errors]))
    return ResolvedConfig(params, dict(raw.origins), list(raw.sources))


class _Validator:
    def __init__(self, origins: Mapping[str, str], schema: Mapping[str, Any]):
        self.origins = origins
        self.all_paths = schema_leaf_paths(schema)
        self.errors: list[str] = []
        self.mistyped: set[str] = set()

    def where(self, path: str) -> str:
        return self.origins.get(path, "defaults")

    def unknown(self, path: str, siblings: Iterable[str], prefix: str) -> None:
        key = path[len(prefix):]
        near = difflib.get_close_matches(key, list(siblings), n=1, cutoff=0.6)
        if near:
            hint = f"did you mean '{prefix}{near[0]}'?"
        else:
            near_full = difflib.get_close_matches(path, self.all_paths, n=1, cutoff=0.6)
            if near_full:
                hint = f"did you mean '{near_full[0]}'?"
            else:
                valid = ", ".join(f"'{prefix}{s}'" for s in sorted(siblings)) or "none"
                hint = f"valid keys here: {valid}"
        self.errors.append(f"unknown config key '{path}' at {self.where(path)}; {hint}")

    def namespace(self, data: Any, tree: Mapping[str, Any], prefix: str, out: dict[str, Any]) -> None:
        if data is None:
            data = {}
        if not isinstance(data, dict):
            path = prefix.rstrip(".")
            self.errors.append(f"'{path}' at {self.where(path)} must be a mapping, got {type(data).__name__}")
            data = {}
        for key in data:
            if key not in tree:
                self.unknown(f"{prefix}{key}", tree.keys(), prefix)
        for name, node in tree.items():
            path = f"{prefix}{name}"
            if isinstance(node, dict):
                self.namespace(data.get(name), node, path + ".", out)
            else:
                out[path] = self.dataclass(data.get(name), node, path)
                if out[path] is not None:
                    self.ranges(out[path], path)

    def ranges(self, obj: Any, path: str) -> None:
        """Check every field of ``obj`` (set or default, nested too) against its declared range."""
        for f in dataclasses.fields(obj):
            fpath = f"{path}.{f.name}"
            if fpath not in self.mistyped:  # already reported as the wrong type
                self.in_range(getattr(obj, f.name), range_of(f), fpath, f"{type(obj).__name__}.{f.name}")

    def in_range(self, value: Any, rng: Range, path: str, field_name: str) -> None:
        """Report ``value`` (the field ``field_name`` at ``path``) if it lies outside ``rng``."""
        if dataclasses.is_dataclass(value):
            self.ranges(value, path)
            return
        if isinstance(value, (list, tuple)) and any(dataclasses.is_dataclass(v) for v in value):
            for i, item in enumerate(value):
                self.in_range(item, rng, f"{path}[{i}]", field_name)
            return
        problem = rng.problem(value)
        if problem:
            where = self.origins.get(path)
            at = f"at {where}" if where else f"(the default of {field_name})"
            self.errors.append(f"config key '{path}' = {value!r} {at} is out of range: {problem}")

    def dataclass(self, data: Any, cls: type, path: str) -> Any:
        if data is None:
            data = {}
        if not isinstance(data, dict):
            self.errors.append(f"'{path}' at {self.where(path)} must be a mapping, got {type(data).__name__}")
            data = {}
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key in data:
            if key not in fields:
                self.unknown(f"{path}.{key}", fields.keys(), path + ".")
        kwargs = {}
        for name, f in fields.items():
            fpath = f"{path}.{name}"
            if name in data:
                kwargs[name] = self.value(data[name], hints[name], fpath)
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                if dataclasses.is_dataclass(hints[name]):
                    kwargs[name] = self.dataclass({}, hints[name], fpath)
                else:
                    self.errors.append(f"missing required config key '{fpath}' (type {_type_name(hints[name])})")
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            self.errors.append(f"'{path}' at {self.where(path)}: {exc}")
            return None

    def value(self, value: Any, tp: Any, path: str) -> Any:
        try:
            return self._coerce(value, tp, path)
        except _Mismatch as exc:
            self.mistyped.add(path)
            self.errors.append(
                f"config key '{path}' at {self.where(path)}: expected {_type_name(tp)}, got {exc.got}"
            )
            return value

    def _coerce(self, value: Any, tp: Any, path: str) -> Any:
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if tp is Any:
            return value
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise _Mismatch(value)
            return self.dataclass(value, tp, path)
        if origin in (typing.Union, types.UnionType):
            if value is None and type(None) in args:
                return None
            for arg in args:
                if arg is type(None):
                    continue
                try:
                    return self._coerce(value, arg, path)
                except _Mismatch:
                    pass
            raise _Mismatch(value)
        if origin is typing.Literal:
            if value in args:
                return value
            raise _Mismatch(value)
        if tp is bool:
            if isinstance(value, bool):
                return value
            raise _Mismatch(value)
        if tp is int:
            if isinstance(value, int) and not isinstance(value, bool):
                return value
            raise _Mismatch(value)
        if tp is float:
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                return float(value)
            if isinstance(value, str):  # YAML 1.1 reads "1e-3" as a string
                try:
                    return float(value)
                except ValueError:
                    pass
            raise _Mismatch(value)
        if tp is str:
            if isinstance(value, str):
                return value
            raise _Mismatch(value)
        if origin in (list, tuple) or tp in (list, tuple):
            if not isinstance(value, (list, tuple)):
                raise _Mismatch(value)
            if origin is tuple and args and args[-1] is not Ellipsis:
                if len(value) != len(args):
                    raise _Mismatch(value)
                return tuple(self._coerce(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
            item = args[0] if args else Any
            items = [self._coerce(v, item, f"{path}[{i}]") for i, v in enumerate(value)]
            return tuple(items) if (origin or tp) is tuple else items
        if origin is dict or tp is dict:
            if not isinstance(value, dict):
                raise _Mismatch(value)
            vt = args[1] if args else Any
            return {str(k): self._coerce(v, vt, f"{path}.{k}") for k, v in value.items()}
        raise _Mismatch(value)


class _Mismatch(Exception):
    def __init__(self, value: Any):
        self.got = f"{type(value).__name__} {value!r}"


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")
