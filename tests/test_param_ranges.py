"""Params declare their valid range (pipeline.params); the config is refused before anything runs
when a value lies outside it, with the key, the value, where it was set and the range."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import pytest
import yaml

from conftest import POKE_CMD, REPO
from pipeline.config import build_schema, merge, parse_override, resolve
from pipeline.errors import ConfigError
from pipeline.params import Range, range_of
from pipeline.project import Project

# ----------------------------------------------------------------------------- the toy project
RANGED_STAGE = """
    from dataclasses import dataclass, field
    from pipeline import Stage
    from pipeline.params import choice, non_negative, param, positive, share

    @dataclass
    class Limits:
        low: float = param(0.5, gt=0, le=1)

    @dataclass
    class RangedParams:
        width: int = positive(640)
        fps: float = positive(15.0)
        retries: int = non_negative(3)
        dropout: float = share(0.25)
        mode: str = choice("grid", "grid", "frequency")
        weights: list[float] = param(factory=lambda: [1.0, 2.0], ge=0)
        limits: Limits = field(default_factory=Limits)

    def run(ctx):
        ctx.outputs["out"].write_text(str(ctx.params.ranged.width))

    STAGE = Stage(name="ranged", run=run, params={"ranged": RangedParams}, outputs={"out": "out.txt"})
"""


@pytest.fixture
def ranged(toy):
    toy.write("toy/ranged.py", RANGED_STAGE)
    return toy


@pytest.mark.parametrize(
    "override, message",
    [
        ("ranged.width=-5", "config key 'ranged.width' = -5 at -s ranged.width=-5 is out of range: must be > 0"),
        ("ranged.fps=0", "config key 'ranged.fps' = 0.0 at -s ranged.fps=0 is out of range: must be > 0"),
        ("ranged.retries=-1", "config key 'ranged.retries' = -1 at -s ranged.retries=-1 is out of range: must be >= 0"),
        ("ranged.dropout=1.5", "'ranged.dropout' = 1.5 at -s ranged.dropout=1.5 is out of range: must be in [0, 1]"),
        ("ranged.mode=hash", "'ranged.mode' = 'hash' at -s ranged.mode=hash is out of range: "
                             "must be one of 'grid', 'frequency'"),
        ("ranged.weights=[1, -2]", "'ranged.weights' = [1.0, -2.0] at -s ranged.weights=[1, -2] is out of range: "
                                   "every item must be >= 0"),
        ("ranged.limits.low=0", "'ranged.limits.low' = 0.0 at -s ranged.limits.low=0 is out of range: "
                                "must be > 0 and <= 1"),
        ("ranged.dropout=.nan", "'ranged.dropout' = nan at -s ranged.dropout=.nan is out of range: "
                                "must be finite and in [0, 1]"),
        ("source.offset=.nan", "'source.offset' = nan at -s source.offset=.nan is out of range: must be finite"),
        ("source.offset=-.inf", "'source.offset' = -inf at -s source.offset=-.inf is out of range: must be finite"),
    ],
)
def test_poke_status_refuses_an_out_of_range_override(ranged, override, message):
    proc = ranged.poke("status", "-s", override, check=False)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert message in proc.stderr
    assert proc.stdout == ""


def test_every_command_that_takes_a_config_refuses_it_before_anything_runs(ranged):
    ranged.write("configs/bad.yaml", "ranged:\n  width: 640\n  fps: -1\n")
    commands = (["config"], ["status"], ["run"], ["run", "ranged"], ["show", "ranged"], ["show", "ranged", "--path"],
                ["versions", "ranged"])
    for command in commands:
        proc = ranged.poke(*command, "-c", "configs/bad.yaml", check=False)
        assert proc.returncode == 1, (command, proc.stdout, proc.stderr)
        assert "config key 'ranged.fps' = -1.0 at configs/bad.yaml:3 is out of range: must be > 0" in proc.stderr
    assert ranged.runs() == [] and not any(ranged.store.glob("*/*/manifest.json"))
    ranged.poke("run", "ranged", "-s", "ranged.width=1", "-s", "ranged.dropout=0", "-s", "ranged.dropout=1")
    assert ranged.versions("ranged")


def test_a_list_item_out_of_range_names_its_index_and_line(ranged):
    ranged.write("configs/bad.yaml", "ranged:\n  weights:\n    - 1.0\n    - -3.0\n")
    proc = ranged.poke("status", "-c", "configs/bad.yaml", check=False)
    assert proc.returncode == 1
    assert "'ranged.weights' = [1.0, -3.0] at configs/bad.yaml:2 is out of range: every item must be >= 0" \
        in proc.stderr


# ----------------------------------------------------------------------------- the repository's params
@dataclass
class RangedField:
    """One dataclass field reachable from a stage's params, and how an override reaches it."""

    key: str  # what resolve names, e.g. scene.camera.width or scene.objects[0].scale
    set_key: str  # the key an override sets, e.g. scene.objects for a field of a list item
    wrap: Callable[[Any], Any]  # the field's value -> the override's value at set_key
    field: dataclasses.Field
    tp: Any


def _walk(cls: type, key: str, inside: tuple[str, Callable] | None = None) -> Iterator[RangedField]:
    """Every non-dataclass field of ``cls`` (the params at ``key``), nested and list items too."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp, fkey = hints[f.name], f"{key}.{f.name}"
        if inside is None:
            set_key, wrap = fkey, (lambda v: v)
        else:
            set_key, wrap = inside[0], (lambda v, outer=inside[1], name=f.name: outer({name: v}))
        item = _list_item(tp)
        if dataclasses.is_dataclass(tp):
            yield from _walk(tp, fkey, None if inside is None else (set_key, wrap))
        elif item is not None:
            yield from _walk(item, f"{fkey}[0]", (set_key, lambda v, outer=wrap: outer([v])))
        else:
            yield RangedField(fkey, set_key, wrap, f, tp)


def _list_item(tp: Any) -> type | None:
    """The dataclass of ``list[SomeDataclass]``, else None."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (list, tuple) and args and dataclasses.is_dataclass(args[0]):
        return args[0]
    return None


def _shape(tp: Any) -> tuple[Any, int | None]:
    """(element type, None for a scalar or the number of items a list of the type needs)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return _shape(next(a for a in args if a is not type(None)))
    if origin in (list, tuple) or tp in (list, tuple):
        if origin is tuple and args and args[-1] is not Ellipsis:
            return args[0], len(args)
        return (args[0] if args else float), 1
    return tp, None


def _out_of_range(rng: Range, element: Any) -> list[Any]:
    """Values of type ``element`` just outside ``rng``: below gt/ge, above lt/le, not a choice, NaN."""
    if rng.choices is not None:
        return ["not-one-of-the-choices"]
    integer = element is int
    out = []
    if rng.gt is not None:
        out.append(math.floor(rng.gt) if integer else float(rng.gt))
    if rng.ge is not None:
        out.append(math.ceil(rng.ge) - 1 if integer else rng.ge - max(1.0, abs(rng.ge)))
    if rng.lt is not None:
        out.append(math.ceil(rng.lt) if integer else float(rng.lt))
    if rng.le is not None:
        out.append(math.floor(rng.le) + 1 if integer else rng.le + max(1.0, abs(rng.le)))
    if element is float and rng.finite:
        out.append(float("nan"))
    return out


def _range_words(rng: Range) -> str:
    """The range as the error message words it: bounds or choices, else "finite"."""
    bounds = dataclasses.replace(rng, finite=False).describe()
    return "finite" if bounds == "any number" else bounds


def _yaml(value: Any) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=10**9).removesuffix("\n...\n").strip()


@pytest.fixture(scope="module")
def repo_params():
    """(schema, the default config's raw layers, every field of every stage's params)."""
    project = Project.find(REPO)
    declared = [(s.name, path, cls) for s in project.load_stages() for path, cls in s.params.items()]
    schema = build_schema(declared)
    fields = {}
    for _, path, cls in declared:
        for rf in _walk(cls, path):
            fields.setdefault(rf.key, rf)
    return schema, project.raw_config(), list(fields.values())


def test_the_default_config_is_in_range(repo_params):
    schema, raw, _ = repo_params
    resolve(raw, schema)


def test_every_default_lies_in_its_range(repo_params):
    wrong = []
    for rf in repo_params[2]:
        f = rf.field
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        problem = range_of(f).problem(default)
        if problem:
            wrong.append(f"{rf.key} = {default!r}: {problem}")
    assert not wrong, "\n".join(wrong)


def test_every_numeric_param_declares_its_range(repo_params):
    """Scalars only: a point or a pose (a tuple of coordinates) has no range beyond finite."""
    undeclared = [rf.key for rf in repo_params[2]
                  if _shape(rf.tp) in ((int, None), (float, None)) and "range" not in rf.field.metadata]
    assert not undeclared, "declare a range with pipeline.params (positive, non_negative, share, param):\n" + \
        "\n".join(undeclared)


def test_resolve_refuses_a_value_outside_every_declared_range(repo_params):
    schema, raw, fields = repo_params
    tried, missed = 0, []
    for rf in fields:
        if "range" not in rf.field.metadata:
            continue
        rng = range_of(rf.field)
        element, items = _shape(rf.tp)
        expected = _range_words(rng)
        for bad in _out_of_range(rng, element):
            value = bad if items is None else [bad] * items
            override = f"{rf.set_key}={_yaml(rf.wrap(value))}"
            tried += 1
            try:
                resolve(merge(raw, parse_override(override)), schema)
            except ConfigError as exc:
                msg = str(exc)
                literal = typing.get_origin(element) is typing.Literal
                if f"config key '{rf.key}'" not in msg or not (literal or expected in msg):
                    missed.append(f"-s {override}: the error does not name '{rf.key}' and '{expected}':\n{msg}")
            else:
                missed.append(f"-s {override}: accepted ({rng.describe()})")
    assert not missed, "\n".join(missed)
    assert tried or not any("range" in rf.field.metadata for rf in fields)


@pytest.mark.parametrize(
    "override", ["scene.camera.width=-5", "scene.camera.fps=0", "poking.iterations=-1", "reconstruct.losses.depth=.nan"]
)
def test_poke_status_on_the_repository_refuses_the_issues_examples(tmp_path, repo_params, override):
    key = override.split("=")[0]
    rf = next((rf for rf in repo_params[2] if rf.key == key), None)
    assert rf is not None, f"the repository has no param '{key}'"
    rng = range_of(rf.field)
    proc = subprocess.run([*POKE_CMD, "status", "-s", override, "--store", str(tmp_path / "store")],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert f"config key '{key}' = " in proc.stderr and f"at -s {override} is out of range" in proc.stderr
    assert _range_words(rng) in proc.stderr, proc.stderr
