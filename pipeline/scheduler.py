"""Deciding what is stale and running it: version keys, the run cache, the DAG loop.

A stage's version key is a digest of (engine key schema, stage name, code fingerprint,
the params subtrees it reads, the content digests of the upstream outputs it reads).
Because inputs enter by content, a rerun upstream that writes the same bytes does not
invalidate anything downstream.
"""

from __future__ import annotations

import concurrent.futures as cf
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from pipeline.config import ResolvedConfig
from pipeline.dag import Dag
from pipeline.errors import PipelineError, StageFailed
from pipeline.execute import JobResult, StageJob
from pipeline.executors import Executor, InlineExecutor
from pipeline.fingerprint import CodeFingerprinter
from pipeline.hashing import hash_json
from pipeline.project import Project
from pipeline.store import Store

KEY_SCHEMA = 1


@dataclass
class StagePlan:
    """What ``poke status`` says about one stage."""

    stage: str
    status: str  # "up-to-date" | "restore" | "will run" | "blocked"
    version: str | None
    reason: str


@dataclass
class RunSummary:
    results: dict[str, JobResult] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)

    def ran(self) -> list[str]:
        return [s for s in self.order if s in self.results and self.results[s].status == "ran"]

    def version(self, stage: str) -> str | None:
        r = self.results.get(stage)
        return r.version if r else None


@dataclass
class ConfigVersions:
    """The versions of a stage that one config gives (see :meth:`Scheduler.lookup`)."""

    stage: str
    key: str | None  # None when an upstream stage has no version for this config
    versions: list[str]  # committed versions with that key, oldest first (a run restores the newest)
    reason: str  # how the config differs from the stage's latest version ("never run" if it has none)
    missing_upstream: list[str] = field(default_factory=list)


@dataclass
class _RunOptions:
    """The arguments of one ``Scheduler.run``."""

    targets: list[str]
    only: bool
    force: bool
    force_all: bool
    lock_timeout_s: float
    verbose: bool
    command: str


@dataclass
class _RunState:
    """Where one ``Scheduler.run`` stands: stages waiting, running, resolved to a version, failed."""

    summary: RunSummary
    pending: list[str]
    resolved: dict[str, str] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    running: dict[cf.Future, tuple[str, float]] = field(default_factory=dict)


class Scheduler:
    def __init__(self, project: Project, dag: Dag, config: ResolvedConfig, store: Store,
                 echo: Callable[[str], None] | None = None, fingerprinter: CodeFingerprinter | None = None):
        """``fingerprinter``: share one between schedulers of the same code (its file digests
        are cached), e.g. to plan several configs in one process."""
        self.project = project
        self.dag = dag
        self.config = config
        self.store = store
        self.fingerprinter = fingerprinter or CodeFingerprinter(project.root, store.memo)
        self.echo = echo or (lambda line: print(line, flush=True))

    # -- keys -------------------------------------------------------------------------
    def partial_parts(self, name: str) -> dict[str, Any]:
        """The key parts that do not depend on upstream versions (code and params)."""
        stage = self.dag[name]
        if stage.module_file is None:
            raise PipelineError(f"stage '{name}': cannot find the source file of its run function")
        return {
            "engine": KEY_SCHEMA,
            "stage": name,
            "code": self.fingerprinter.fingerprint(stage.module_file, stage.code),
            "params": {path: self.config.canonical(path) for path in sorted(stage.params)},
        }

    def input_info(self, name: str, resolved: dict[str, str]) -> dict[str, dict]:
        """Input name -> {stage, output, version, content, path} given upstream versions."""
        info = {}
        for local, ref in self.dag[name].input_refs.items():
            version = resolved[ref.stage]
            m = self.store.manifest(ref.stage, version)
            vdir = self.store.version_dir(ref.stage, version)
            if ref.output is None:
                content, path = m["content"], vdir
            else:
                out = m["outputs"][ref.output]
                content, path = out["content"], vdir / out["path"]
            info[local] = {
                "stage": ref.stage, "output": ref.output, "version": version, "content": content, "path": str(path)
            }
        return info

    def key(self, name: str, resolved: dict[str, str]) -> tuple[str, dict[str, Any], dict[str, dict]]:
        parts = self.partial_parts(name)
        info = self.input_info(name, resolved)
        refs = self.dag[name].input_refs
        parts["inputs"] = {local: {"ref": str(refs[local]), "content": i["content"]} for local, i in info.items()}
        return hash_json(parts), parts, info

    def previous(self, name: str) -> dict | None:
        """The manifest to explain staleness against: the latest run's version, else the newest."""
        version = self.store.latest(name)
        if version is None:
            ids = self.store.version_ids(name)
            version = ids[-1] if ids else None
        return self.store.manifest(name, version) if version else None

    # -- status -----------------------------------------------------------------------
    def plan(self, targets: Iterable[str], only: bool = False, force: Iterable[str] = ()) -> list[StagePlan]:
        targets = list(targets) or self.dag.sinks()
        force = set(force)
        order = self.dag.closure_order(targets)
        resolved: dict[str, str] = {}
        plans = []
        for name in order:
            ups = self.dag[name].upstream
            pending = [u for u in ups if u not in resolved]
            prev = self.previous(name)
            if pending:
                reason = explain_change(self.partial_parts(name), prev, pending_inputs=pending)
                status = "blocked" if only and name not in targets else "will run"
                plans.append(StagePlan(name, status, None, reason))
                continue
            key, parts, _ = self.key(name, resolved)
            found = self.store.find_by_key(name, key)
            if found and name not in force:
                resolved[name] = found
                if self.store.latest(name) == found:
                    plans.append(StagePlan(name, "up-to-date", found, ""))
                else:
                    why = explain_change(parts, prev)
                    reason = f"restored from cache ({why})" if prev else "restored from cache"
                    plans.append(StagePlan(name, "restore", found, reason))
            else:
                reason = "forced" if name in force else explain_change(parts, prev)
                status = "blocked" if only and name not in targets else "will run"
                plans.append(StagePlan(name, status, None, reason))
        return plans

    # -- lookup -----------------------------------------------------------------------
    def lookup(self, name: str) -> ConfigVersions:
        """The versions of ``name`` this config gives: those with the key ``poke run`` would compute.

        Upstream stages resolve as ``poke status`` resolves them (a cached version with their
        key); nothing is run or restored.
        """
        self.dag[name]  # names a missing stage clearly
        resolved: dict[str, str] = {}
        for stage in self.dag.closure_order([name]):
            if stage != name and all(u in resolved for u in self.dag[stage].upstream):
                found = self.store.find_by_key(stage, self.key(stage, resolved)[0])
                if found is not None:
                    resolved[stage] = found
        prev = self.previous(name)
        missing = [u for u in self.dag[name].upstream if u not in resolved]
        if missing:
            reason = explain_change(self.partial_parts(name), prev, pending_inputs=missing)
            return ConfigVersions(name, None, [], reason, missing)
        key, parts, _ = self.key(name, resolved)
        return ConfigVersions(name, key, self.store.versions_with_key(name, key), explain_change(parts, prev))

    # -- run --------------------------------------------------------------------------
    def run(
        self,
        targets: Iterable[str],
        only: bool = False,
        force: bool = False,
        force_all: bool = False,
        executor: Executor | None = None,
        lock_timeout_s: float = 600.0,
        verbose: bool = False,
        command: str = "",
    ) -> RunSummary:
        """Bring ``targets`` up to date: restore cached versions, run stale stages.

        ``only``: run just the targets; their upstream must already be up to date.
        ``force``: rerun the targets even if cached (keeps both versions); ``force_all``
        reruns every stage on the way.
        """
        targets = list(targets) or self.dag.sinks()
        for t in targets:
            self.dag[t]  # names a missing stage clearly
        executor = executor or InlineExecutor()
        order = self.dag.closure_order(targets)
        opts = _RunOptions(targets, only, force, force_all, lock_timeout_s, verbose, command)
        state = _RunState(RunSummary(order=order), pending=list(order))
        started = time.time()
        while state.pending or state.running:
            progressed = self._start_ready(state, opts, executor)
            if progressed:  # restored stages may have made others ready: look again first
                done = [f for f in state.running if f.done()]
            elif state.running:
                done, _ = cf.wait(list(state.running), return_when=cf.FIRST_COMPLETED)
            else:
                raise PipelineError(f"internal error: stages {state.pending} can never become ready")
            for fut in done:
                self._finish(fut, state)
        self.store.record_run(
            {
                "started": started,
                "finished": time.time(),
                "targets": targets,
                "command": command,
                "config": self.config.sources,
                "stages": {n: {"status": r.status, "version": r.version} for n, r in state.summary.results.items()},
            }
        )
        self.store.memo.flush()
        _raise_failures(state.summary)
        return state.summary

    def _start_ready(self, state: _RunState, opts: _RunOptions, executor: Executor) -> bool:
        """Skip, restore or submit every pending stage whose upstream is settled; True if any was."""
        progressed = False
        for name in list(state.pending):
            ups = self.dag[name].upstream
            if any(u in state.failed for u in ups):
                state.pending.remove(name)
                state.failed[name] = "skipped"
                state.summary.results[name] = JobResult(name, "skipped")
                self._line(name, None, "skipped", note="upstream failed")
                progressed = True
                continue
            if not all(u in state.resolved for u in ups):
                continue
            state.pending.remove(name)
            progressed = True
            self._start(name, state, opts, executor)
        return progressed

    def _start(self, name: str, state: _RunState, opts: _RunOptions, executor: Executor) -> None:
        """Restore ``name`` from the cache if a valid version has its key, else submit its job."""
        key, parts, info = self.key(name, state.resolved)
        forced = opts.force_all or (opts.force and name in opts.targets)
        if not forced:
            version = self._restore(name, key)
            if version is not None:
                status = "up-to-date" if self.store.latest(name) == version else "cached"
                state.resolved[name] = version
                state.summary.results[name] = JobResult(name, status, version)
                self.store.set_latest(name, version)
                self._line(name, version, status)
                return
        if opts.only and name not in opts.targets:
            prev = self.previous(name)
            raise PipelineError(
                f"--only {' '.join(opts.targets)}: upstream stage '{name}' is not up to date "
                f"({explain_change(parts, prev)}); run 'poke run {' '.join(opts.targets)}' without --only"
            )
        job = StageJob(
            project_root=str(self.project.root),
            stages_package=self.project.stages_package,
            stage=name,
            store_root=str(self.store.root),
            key=key,
            key_parts=parts,
            params={p: self.config.section(p) for p in self.dag[name].params},
            inputs={local: i["path"] for local, i in info.items()},
            input_info={local: {k: v for k, v in i.items() if k != "path"} for local, i in info.items()},
            force=forced,
            lock_timeout_s=opts.lock_timeout_s,
            verbose=opts.verbose,
            command=opts.command,
        )
        if isinstance(executor, InlineExecutor) and sys.stdout.isatty():
            print(f"  {name:<16} {'':<15} running ...", end="\r", flush=True)
        state.running[executor.submit(job)] = (name, time.monotonic())

    def _finish(self, fut: cf.Future, state: _RunState) -> None:
        """Record the result of a finished job: a new version, or a failure."""
        name, t0 = state.running.pop(fut)
        try:
            result = fut.result()
        except Exception as exc:  # a worker process died
            result = JobResult(name, "failed", error=f"worker died: {type(exc).__name__}: {exc}")
        state.summary.results[name] = result
        for note in result.notes:
            self.echo(f"  {name}: {note}")
        if result.status == "failed":
            state.failed[name] = result.error or "failed"
            self._line(name, None, "FAILED", result.duration_s)
        else:
            state.resolved[name] = result.version
            self.store.set_latest(name, result.version)
            self._line(name, result.version, result.status, result.duration_s)

    def _restore(self, name: str, key: str) -> str | None:
        version = self.store.find_by_key(name, key)
        if version is None:
            return None
        problems = self.store.verify(name, version)
        if problems:
            dest = self.store.quarantine(name, version)
            self.echo(
                f"  {name}: version {version} no longer matches its manifest ({', '.join(problems[:3])}); "
                f"moved to {dest.relative_to(self.store.root)} and running again"
            )
            return None
        return version

    def _line(self, name: str, version: str | None, status: str, duration: float | None = None, note: str = "") -> None:
        dur = f"{duration:8.2f} s" if duration is not None else ""
        extra = f"  ({note})" if note else ""
        self.echo(f"  {name:<16} {version or '-':<15} {status:<11}{dur}{extra}")


def _raise_failures(summary: RunSummary) -> None:
    """Raise StageFailed for the first failed stage (in DAG order), naming the others too."""
    results = summary.results
    failures = [results[n] for n in summary.order if n in results and results[n].status == "failed"]
    if failures:
        first = failures[0]
        err = StageFailed(first.stage, first.error or "failed", first.log_path)
        if len(failures) > 1:
            others = "; ".join(f"'{f.stage}': {f.error} (log: {f.log_path})" for f in failures[1:])
            err.args = (f"{err.args[0]}; also failed: {others}",)
        raise err


# ----------------------------------------------------------------------------- reasons
def _flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix.rstrip("."): obj}


def explain_change(parts: dict[str, Any], prev: dict | None, pending_inputs: Iterable[str] = ()) -> str:
    """Why a stage's key differs from the version it had: params, code, inputs."""
    if prev is None:
        return "never run"
    old = prev.get("key_parts", {})
    reasons = []
    if old.get("engine") != parts.get("engine"):
        reasons.append("engine key schema changed")
    new_p, old_p = _flatten(parts.get("params", {})), _flatten(old.get("params", {}))
    diffs = [
        f"{k} {_fmt(old_p.get(k, '(unset)'))} → {_fmt(new_p.get(k, '(unset)'))}"
        for k in sorted(set(new_p) | set(old_p))
        if new_p.get(k, "(unset)") != old_p.get(k, "(unset)")
    ]
    if diffs:
        reasons.append("params changed: " + ", ".join(diffs))
    new_c, old_c = parts.get("code", {}), old.get("code", {})
    changed = [f for f in sorted(set(new_c) | set(old_c)) if new_c.get(f) != old_c.get(f)]
    if changed:
        reasons.append("code changed: " + ", ".join(changed))
    changed_inputs = list(pending_inputs)
    if "inputs" in parts:
        new_i, old_i = parts["inputs"], old.get("inputs", {})
        for local in sorted(set(new_i) | set(old_i)):
            if new_i.get(local) != old_i.get(local):
                ref = (new_i.get(local) or old_i.get(local))["ref"]
                changed_inputs.append(ref.split(".")[0])
    if changed_inputs:
        reasons.append("input changed: " + ", ".join(dict.fromkeys(changed_inputs)))
    return "; ".join(reasons) or "same key as a cached version"


def _fmt(v: Any) -> str:
    return repr(v) if isinstance(v, str) and v != "(unset)" else str(v)
