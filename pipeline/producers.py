"""Which stage produces an input, chosen by config.

A stage declares what it reads by name (``"poke.recording"``). The config's
``pipeline.producers`` maps such an output to another stage's output that every reader takes
in its place::

    pipeline:
      producers:
        poke.recording: ingest.recording   # the DAG runs from a user's bag instead of the simulator

The replacing stage itself, and every stage it reads from, keep the original (the replacement
may be made from it: a recording with a calibrated camera is made from the recorded one). The
redirected DAG is what ``poke dag -c ...`` prints and what the scheduler runs; an input's
reference is part of its reader's version key, so a redirected stage has versions of its own.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from pipeline.dag import Dag
from pipeline.errors import DagError
from pipeline.spec import InputRef

SECTION = "pipeline"  # the engine's own config section


@dataclass
class PipelineParams:
    # "stage.output" that stages read -> the "stage.output" they read instead (the replacing
    # stage and its upstream keep the original)
    producers: dict[str, str] = field(default_factory=dict)


def _checked_ref(dag: Dag, text: str, what: str) -> InputRef:
    ref = InputRef.parse(text)
    if ref.stage not in dag.stages or ref.output is None or ref.output not in dag.stages[ref.stage].outputs:
        known = ", ".join(f"{s}.{o}" for s in dag.order for o in dag.stages[s].outputs)
        raise DagError(f"config key '{SECTION}.producers': {what} {text!r} is no stage's output (outputs: {known})")
    return ref


def with_producers(dag: Dag, producers: dict[str, str]) -> Dag:
    """``dag`` with every input that reads a key of ``producers`` reading its value instead,
    except in the value's own stage and its ancestors; ``dag`` itself without any. DagError
    for an unknown output on either side, or a cycle the redirection would make."""
    if not producers:
        return dag
    plan = {}
    for old, new in producers.items():
        _checked_ref(dag, old, "the output replaced")
        new_ref = _checked_ref(dag, new, "its replacement")
        plan[old] = (new, dag.ancestors([new_ref.stage]))
    stages = []
    for name in dag.order:
        stage = dag.stages[name]
        inputs = {local: plan[ref][0] if ref in plan and name not in plan[ref][1] else ref
                  for local, ref in stage.inputs.items()}
        stages.append(dataclasses.replace(stage, inputs=inputs) if inputs != stage.inputs else stage)
    return Dag(stages)


def redirected(dag: Dag, other: Dag) -> dict[str, dict[str, tuple[str, str]]]:
    """Per stage of ``other`` (``dag`` redirected), its inputs that differ from ``dag``'s:
    local name -> (declared, read)."""
    out = {}
    for name, stage in other.stages.items():
        changed = {k: (dag.stages[name].inputs[k], v) for k, v in stage.inputs.items()
                   if dag.stages[name].inputs.get(k) != v}
        if changed:
            out[name] = changed
    return out
