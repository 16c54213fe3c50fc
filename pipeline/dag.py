"""The DAG built from stage declarations: validation, topological order, closures."""

from __future__ import annotations

from graphlib import CycleError, TopologicalSorter
from typing import Iterable

from pipeline.errors import DagError
from pipeline.spec import Stage


class Dag:
    """Stages indexed by name, checked for missing inputs and cycles."""

    def __init__(self, stages: Iterable[Stage]):
        self.stages: dict[str, Stage] = {}
        for stage in stages:
            if stage.name in self.stages:
                raise DagError(f"two stages are named '{stage.name}'")
            self.stages[stage.name] = stage
        self._check_inputs()
        self.order = self._topological_order()

    def _check_inputs(self) -> None:
        for stage in self.stages.values():
            for local, ref in stage.input_refs.items():
                if ref.stage not in self.stages:
                    raise DagError(
                        f"stage '{stage.name}' input '{local}' reads '{ref}', but no stage is named "
                        f"'{ref.stage}' (stages: {', '.join(sorted(self.stages)) or 'none'})"
                    )
                up = self.stages[ref.stage]
                if ref.output is not None and ref.output not in up.outputs:
                    raise DagError(
                        f"stage '{stage.name}' input '{local}' reads '{ref}', but stage '{ref.stage}' "
                        f"has no output '{ref.output}' (outputs: {', '.join(up.outputs) or 'none'})"
                    )

    def _topological_order(self) -> list[str]:
        sorter = TopologicalSorter({name: s.upstream for name, s in sorted(self.stages.items())})
        try:
            return list(sorter.static_order())
        except CycleError as exc:
            cycle = exc.args[1]
            raise DagError("the stages form a cycle: " + " -> ".join(reversed(cycle))) from None

    def __contains__(self, name: str) -> bool:
        return name in self.stages

    def __getitem__(self, name: str) -> Stage:
        try:
            return self.stages[name]
        except KeyError:
            raise DagError(
                f"no stage named '{name}' (stages: {', '.join(self.order) or 'none'})"
            ) from None

    def ancestors(self, names: Iterable[str]) -> set[str]:
        """``names`` and every stage they read from, transitively."""
        seen: set[str] = set()
        todo = [self[n].name for n in names]
        while todo:
            name = todo.pop()
            if name not in seen:
                seen.add(name)
                todo.extend(self.stages[name].upstream)
        return seen

    def descendants(self, names: Iterable[str]) -> set[str]:
        """``names`` and every stage that reads from them, transitively."""
        children: dict[str, list[str]] = {n: [] for n in self.stages}
        for s in self.stages.values():
            for up in s.upstream:
                children[up].append(s.name)
        seen: set[str] = set()
        todo = [self[n].name for n in names]
        while todo:
            name = todo.pop()
            if name not in seen:
                seen.add(name)
                todo.extend(children[name])
        return seen

    def closure_order(self, targets: Iterable[str]) -> list[str]:
        """The stages needed for ``targets`` in topological order."""
        needed = self.ancestors(targets)
        return [n for n in self.order if n in needed]

    def sinks(self) -> list[str]:
        read = {up for s in self.stages.values() for up in s.upstream}
        return [n for n in self.order if n not in read]

    def mermaid(self) -> str:
        lines = ["graph LR"]
        for name in self.order:
            stage = self.stages[name]
            if not stage.inputs and not any(name in s.upstream for s in self.stages.values()):
                lines.append(f"  {name}")
            for local, ref in stage.input_refs.items():
                label = ref.output or "all"
                lines.append(f"  {ref.stage} -->|{label}| {name}")
        return "\n".join(lines)
