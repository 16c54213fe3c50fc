"""DAG construction from declarations: cycles, missing inputs, bad names, mermaid."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from pipeline import Stage
from pipeline.dag import Dag
from pipeline.errors import DagError


def _noop(ctx):
    pass


def _stage(name, inputs=None, outputs=("out",)):
    return Stage(name=name, run=_noop, inputs=inputs or {}, outputs=outputs)


def test_topological_order_and_closures():
    dag = Dag([
        _stage("c", {"x": "b.out"}),
        _stage("a"),
        _stage("b", {"x": "a.out"}),
        _stage("d", {"x": "a"}),
    ])
    assert dag.order.index("a") < dag.order.index("b") < dag.order.index("c")
    assert dag.closure_order(["c"]) == ["a", "b", "c"]
    assert dag.descendants(["b"]) == {"b", "c"}
    assert sorted(dag.sinks()) == ["c", "d"]
    mermaid = dag.mermaid()
    assert "a -->|out| b" in mermaid and "a -->|all| d" in mermaid


def test_cycle_names_the_stages():
    with pytest.raises(DagError) as exc:
        Dag([_stage("a", {"x": "c.out"}), _stage("b", {"x": "a.out"}), _stage("c", {"x": "b.out"})])
    msg = str(exc.value)
    assert "cycle" in msg and all(n in msg for n in "abc")


def test_missing_stage_and_missing_output_are_named():
    with pytest.raises(DagError, match="stage 'b' input 'x' reads 'nope.out', but no stage is named 'nope'"):
        Dag([_stage("a"), _stage("b", {"x": "nope.out"})])
    with pytest.raises(DagError, match="stage 'a' has no output 'missing' \\(outputs: out\\)"):
        Dag([_stage("a"), _stage("b", {"x": "a.missing"})])
    with pytest.raises(DagError, match="two stages are named 'a'"):
        Dag([_stage("a"), _stage("a")])
    with pytest.raises(DagError, match="no stage named 'zzz'"):
        Dag([_stage("a")])["zzz"]


def test_declaration_checks():
    with pytest.raises(DagError, match="must match"):
        _stage("Bad-Name")
    with pytest.raises(DagError, match="must be a dataclass"):
        Stage(name="a", run=_noop, params={"a": dict})
    with pytest.raises(DagError, match="must be relative"):
        Stage(name="a", run=_noop, outputs={"o": "../escape"})

    @dataclass
    class P:
        x: int = 1

    s = Stage(name="a", run=_noop, params={"a.sub": P}, outputs=["o1", "o2"])
    assert s.outputs == {"o1": "o1", "o2": "o2"}


def test_cli_dag_on_a_cycle_fails_clearly(toy):
    toy.write("toy/loop.py", """
        from pipeline import Stage
        def run(ctx):
            pass
        STAGE = Stage(name="loop", run=run, inputs={"a": "loop2.o"}, outputs=["o"])
    """)
    toy.write("toy/loop2.py", """
        from pipeline import Stage
        def run(ctx):
            pass
        STAGE = Stage(name="loop2", run=run, inputs={"a": "loop.o"}, outputs=["o"])
    """)
    proc = toy.poke("dag", check=False)
    assert proc.returncode == 1
    assert "cycle" in proc.stderr and "loop" in proc.stderr and "loop2" in proc.stderr
