"""Declaring a param's valid range beside its default, checked when the config is resolved.

A stage's params are dataclasses. A field declared with :func:`param` (or one of its
shorthands) carries a :class:`Range` in its metadata; ``pipeline.config.resolve`` checks
every value against it before anything runs, and reports the key, the value, where it was
set and the range. Every float must be finite unless its range says otherwise, so a NaN
weight is refused even where no range is declared.

    @dataclass
    class CameraParams:
        width: int = positive(640)            # pixels
        fps: float = positive(15.0)           # frames per second
        dropout: float = share(0.7)           # in [0, 1]
        encoding: str = choice("grid", "grid", "frequency")
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterator

_MISSING = dataclasses.MISSING


@dataclass(frozen=True)
class Range:
    """Bounds (``gt``/``ge``/``lt``/``le``) or ``choices`` for a value; a list is checked item by item."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple | None = None
    finite: bool = True

    def describe(self) -> str:
        """The bounds in words, e.g. ``> 0``, ``in [0, 1]``, ``one of 'grid', 'frequency'``."""
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.ge is not None and self.le is not None:
            return f"in [{_num(self.ge)}, {_num(self.le)}]"
        parts = [f"{op} {_num(bound)}" for op, bound in
                 ((">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le)) if bound is not None]
        return " and ".join(parts) or "any number"

    def problem(self, value: Any) -> str | None:
        """None if ``value`` (a number, a string, or lists / dicts of them, checked item by item)
        is in range, else what is wrong with it, e.g. ``must be > 0``, ``every item must be finite``."""
        leaves = list(_leaves(value))
        each = "every item " if isinstance(value, (list, tuple, dict)) else ""
        bounds = self.describe()
        if self.choices is not None:
            return None if all(v is None or v in self.choices for v in leaves) else f"{each}must be {bounds}"
        numbers = [v for v in leaves if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if self.finite and any(isinstance(v, float) and not math.isfinite(v) for v in numbers):
            return f"{each}must be finite" + ("" if bounds == "any number" else f" and {bounds}")
        if any((self.gt is not None and not v > self.gt) or (self.ge is not None and not v >= self.ge)
               or (self.lt is not None and not v < self.lt) or (self.le is not None and not v <= self.le)
               for v in numbers):
            return f"{each}must be {bounds}"
        return None


def _leaves(value: Any) -> Iterator[Any]:
    if isinstance(value, dict):
        value = list(value.values())
    if isinstance(value, (list, tuple)):
        for item in value:
            yield from _leaves(item)
    else:
        yield value


ANY_FINITE = Range()


def param(
    default: Any = _MISSING,
    *,
    factory: Callable[[], Any] | None = None,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    choices: tuple | list | None = None,
    finite: bool = True,
) -> Any:
    """A dataclass field with a default (or ``factory``) and its valid range."""
    rng = Range(gt=gt, ge=ge, lt=lt, le=le, choices=tuple(choices) if choices is not None else None, finite=finite)
    metadata = {"range": rng}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def positive(default: Any = _MISSING, **kw: Any) -> Any:
    """A size, rate, count or weight that must be > 0."""
    return param(default, gt=0, **kw)


def non_negative(default: Any = _MISSING, **kw: Any) -> Any:
    """A count or weight that may be 0 (often: off) but not negative."""
    return param(default, ge=0, **kw)


def share(default: Any = _MISSING, **kw: Any) -> Any:
    """A fraction in [0, 1]."""
    return param(default, ge=0, le=1, **kw)


def choice(default: Any, *options: Any, **kw: Any) -> Any:
    """One of ``options`` (the default must be among them)."""
    if default not in options and not isinstance(default, (list, tuple)):
        raise ValueError(f"default {default!r} is not one of {options!r}")
    return param(default, choices=options, **kw)


def range_of(f: dataclasses.Field) -> Range:
    """The declared range of a dataclass field (finite numbers if none was declared)."""
    return f.metadata.get("range", ANY_FINITE)


def _num(x: float) -> str:
    return f"{x:g}"
