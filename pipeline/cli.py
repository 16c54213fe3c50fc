"""The ``poke`` command line: run, status, versions, show, tag, compare, dag, gc, config."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from pipeline.errors import PipelineError

_STATUS_WORD = {"up-to-date": "up-to-date", "restore": "cached", "will run": "will run", "blocked": "blocked"}


_SHOW_HELP = """\
Without -c/-s/--base: the version STAGE@VERSION or STAGE@TAG names, or, with no @, the
latest (the one the latest run used; the newest if no run used one).

With -c/-s/--base (the same as 'poke run' takes, no @VERSION then): the version that config
gives, the one 'poke run STAGE' with those options would restore, found by the version key the
run would compute (its upstream resolve the same way). Nothing runs. If the stage was never run
with that config, poke says so, with the command that computes it, and exits 1.

  poke show evaluate -c configs/ablations/no_sparsity.yaml --path
"""

_VERSIONS_HELP = """\
Without -c/-s/--base: every committed version of STAGE, oldest first.

With -c/-s/--base (the same as 'poke run' takes): only the versions that config gives (those with
the version key 'poke run STAGE' would compute for it; more than one after 'poke run --force').
Nothing runs. If the stage was never run with that config, poke says so and exits 1.
"""


def _config_args(parser: argparse.ArgumentParser, what: str) -> None:
    """-c/-s/--base, the config options ``poke run`` takes; ``what`` says what they pick."""
    parser.add_argument("--base", type=Path,
                        help="base config (default: [tool.poke] base_config, configs/default.yaml)")
    parser.add_argument("-c", "--config", action="append", default=[], metavar="FILE",
                        help=f"config variant layered on the base (repeatable){what}")
    parser.add_argument("-s", "--set", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override one param (repeatable){what}")


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--project", type=Path,
                        help="project folder (default: nearest with [tool.poke] in pyproject.toml)")
    common.add_argument("--store", type=Path, help="artifact store (default: the project's, usually artifacts/)")

    cfg = argparse.ArgumentParser(add_help=False)
    _config_args(cfg, "")

    p = argparse.ArgumentParser(prog="poke", description="Run and inspect the cached stage DAG.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", parents=[common, cfg], help="bring stages up to date (runs stale upstream stages too)")
    r.add_argument("targets", nargs="*", help="stages to bring up to date (default: every sink of the DAG)")
    r.add_argument("--only", action="store_true", help="run just the targets; their upstream must be up to date")
    r.add_argument("--force", action="store_true",
                   help="rerun the targets even if cached (both versions are kept)")
    r.add_argument("--force-all", action="store_true", help="rerun every stage on the way, cached or not")
    r.add_argument("-j", "--jobs", type=int, default=1, help="run up to N independent stages at once")
    r.add_argument("--lock-timeout", type=float, default=600.0, metavar="S",
                   help="seconds to wait for a lock held by another run")
    r.add_argument("-v", "--verbose", action="store_true", help="echo stage output and info logs to the terminal")

    s = sub.add_parser("status", parents=[common, cfg], help="dry run: what would run, and why")
    s.add_argument("targets", nargs="*")
    s.add_argument("--only", action="store_true")
    s.add_argument("--force", action="store_true")

    lookup = "; picks the version this config gives"
    v = sub.add_parser("versions", parents=[common], help="list a stage's versions (or those a config gives)",
                       description=_VERSIONS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    v.add_argument("stage", metavar="STAGE")
    _config_args(v, lookup)

    sh = sub.add_parser("show", parents=[common], help="a version's manifest, metrics and path (or a config's version)",
                        description=_SHOW_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    sh.add_argument("spec", metavar="STAGE[@VERSION|@TAG]")
    sh.add_argument("--json", action="store_true")
    sh.add_argument("--path", action="store_true", help="print only the version's folder")
    _config_args(sh, lookup)

    t = sub.add_parser("tag", parents=[common], help="name a version (poke tag reconstruct@ab12 full)")
    t.add_argument("spec", metavar="STAGE[@VERSION]")
    t.add_argument("tag")
    t.add_argument("--delete", action="store_true", help="remove the tag instead")

    c = sub.add_parser("compare", parents=[common], help="params that differ and metrics with deltas")
    c.add_argument("specs", nargs="+", metavar="STAGE@VERSION")
    c.add_argument("--metrics-of", metavar="STAGE", help="take metrics from this downstream stage")
    c.add_argument("--metric", action="append", default=[], metavar="GLOB",
                   help="keep only metrics matching (repeatable)")
    fmt = c.add_mutually_exclusive_group()
    fmt.add_argument("--md", dest="markdown", action="store_true", help="Markdown table")
    fmt.add_argument("--csv", action="store_true", help="CSV (deltas in their own columns)")
    c.add_argument("-o", "--output", type=Path, help="also write the table to this file")

    d = sub.add_parser("dag", parents=[common, cfg], help="the stage graph (as the config wires it)")
    d.add_argument("--mermaid", action="store_true")
    d.add_argument("--has", metavar="STAGE", help="exit 0 if the DAG has this stage, 1 if not")

    g = sub.add_parser("gc", parents=[common], help="drop untagged versions the latest runs do not use")
    g.add_argument("--dry-run", action="store_true", help="only list what would be dropped")

    cf = sub.add_parser("config", parents=[common, cfg], help="the validated params and where each was set",
                       description="Print every param with where it was set. The config is validated first: an "
                                   "unknown key, a value of the wrong type or outside its declared range is an "
                                   "error naming the key, the value, where it was set and the valid range.")
    cf.add_argument("--json", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _dispatch(args, " ".join(["poke", *(sys.argv[1:] if argv is None else argv)]))
    except BrokenPipeError:  # `poke versions | head`: the reader left; not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except PipelineError as exc:
        print(f"poke: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("poke: interrupted", file=sys.stderr)
        return 130


def _dispatch(args: argparse.Namespace, command: str) -> int:
    from pipeline.project import Project
    from pipeline.store import Store

    project = Project.find(args.project, args.store)
    store = Store(project.store_root)
    handler = globals()[f"_cmd_{args.command}"]
    return handler(args, project, store, command)


def _scheduler(args, project, store):
    from pipeline.scheduler import Scheduler

    dag, config = project.configured(args.config, args.set, args.base)
    return dag, Scheduler(project, dag, config, store)


def _cmd_run(args, project, store, command) -> int:
    from pipeline.executors import make_executor

    dag, sched = _scheduler(args, project, store)
    if not dag.stages:
        print(f"the DAG is empty: no stage declared in {project.stages_package}/ yet; nothing to run")
        return 0
    t0 = time.monotonic()
    with make_executor(args.jobs) as executor:
        summary = sched.run(
            args.targets,
            only=args.only,
            force=args.force,
            force_all=args.force_all,
            executor=executor,
            lock_timeout_s=args.lock_timeout,
            verbose=args.verbose,
            command=command,
        )
    ran = summary.ran()
    rest = len(summary.order) - len(ran)
    print(f"done in {time.monotonic() - t0:.2f} s: {len(ran)} ran, {rest} up to date or cached")
    return 0


def _cmd_status(args, project, store, command) -> int:
    dag, sched = _scheduler(args, project, store)
    if not dag.stages:
        print(f"the DAG is empty: no stage declared in {project.stages_package}/ yet")
        return 0
    targets = args.targets or dag.sinks()
    plans = sched.plan(targets, only=args.only, force=targets if args.force else ())
    width = max(len(p.stage) for p in plans)
    for p in plans:
        print(f"  {p.stage:<{width}}  {_STATUS_WORD[p.status]:<10}  {p.version or '-':<15} {p.reason}".rstrip())
    return 0


def _split_spec(spec: str) -> tuple[str, str | None]:
    stage, _, version = spec.partition("@")
    return stage, version or None


def _config_given(args: argparse.Namespace) -> bool:
    return bool(args.config or args.set or args.base)


def _config_versions(args: argparse.Namespace, project, store, stage: str):
    """The stage's versions the config of ``-c/-s/--base`` gives (PipelineError if none)."""
    _, sched = _scheduler(args, project, store)
    found = sched.lookup(stage)
    if found.versions:
        return found
    config = " + ".join(sched.config.sources) or "defaults only"
    if found.missing_upstream:
        why = f"its upstream {', '.join(found.missing_upstream)} has no version for it either"
    elif found.reason == "never run":
        why = "it has no version at all"
    else:
        why = f"against its latest version, {found.reason}"
    raise PipelineError(
        f"stage '{stage}' was never run with this config ({config}): {why}\n"
        f"  to compute it: {_run_command(args, stage)}"
    )


def _run_command(args: argparse.Namespace, stage: str) -> str:
    """The ``poke run`` command line for ``stage`` with the same project, store and config."""
    words = ["poke", "run", stage]
    for flag, value in (("--project", args.project), ("--store", args.store), ("--base", args.base)):
        if value:
            words += [flag, str(value)]
    for f in args.config:
        words += ["-c", str(f)]
    for o in args.set:
        words += ["-s", o]
    return shlex.join(words)


def _cmd_versions(args, project, store, command) -> int:
    if _config_given(args):
        found = _config_versions(args, project, store, args.stage)
        print(f"# versions of '{args.stage}' with this config's key {found.key[:12]}")
        ids = found.versions
    else:
        ids = store.version_ids(args.stage)
    if not ids:
        print(f"stage '{args.stage}' has no committed version in {store.root}")
        return 0
    latest = store.latest(args.stage)
    tags: dict[str, list[str]] = {}
    for tag, v in store.tags(args.stage).items():
        tags.setdefault(v, []).append(tag)
    print(f"  {'version':<15} {'finished':<19} {'duration':>9} {'size':>9}  tags")
    for v in ids:
        m = store.manifest(args.stage, v)
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(m.get("finished", 0)))
        mark = "*" if v == latest else " "
        size = _size(m.get("bytes", 0))
        print(f"{mark} {v:<15} {when:<19} {m.get('duration_s', 0):>8.2f}s {size:>9}  {', '.join(tags.get(v, []))}")
    print("(* = used by the latest run)")
    return 0


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return str(n)


def _cmd_show(args, project, store, command) -> int:
    stage, spec = _split_spec(args.spec)
    if _config_given(args):
        if spec is not None:
            raise PipelineError(
                f"'poke show {args.spec}' names a version and -c/-s/--base pick one: give one or the other"
            )
        found = _config_versions(args, project, store, stage)
        version = store.find_by_key(stage, found.key)
    else:
        version = store.resolve(stage, spec)
    m = store.manifest(stage, version)
    path = store.version_dir(stage, version)
    if args.path:
        print(path)
        return 0
    if args.json:
        tags = [t for t, v in store.tags(stage).items() if v == version]
        print(json.dumps({"path": str(path), "tags": tags, **m}, indent=2))
        return 0
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(m.get("finished", 0)))
    print(f"{stage}@{version}")
    print(f"  path      {path}")
    print(f"  key       {m['key']}")
    forced = "  (forced)" if m.get("forced") else ""
    print(f"  finished  {when} on {m.get('host')} in {m.get('duration_s', 0):.2f} s{forced}")
    print(f"  log       {path / m.get('log', 'log.txt')}")
    tags = [t for t, v in store.tags(stage).items() if v == version]
    if tags:
        print(f"  tags      {', '.join(tags)}")
    from pipeline.compare import flatten

    for title, data in (("params", m.get("params", {})), ("metrics", m.get("metrics", {}))):
        flat = {k: v for k, v in flatten(data).items() if k}
        print(f"  {title}:" + ("" if flat else " none"))
        for k, val in flat.items():
            print(f"    {k} = {val}")
    print("  inputs:" + ("" if m.get("inputs") else " none"))
    for local, i in m.get("inputs", {}).items():
        print(f"    {local} = {i['stage']}{'.' + i['output'] if i.get('output') else ''}@{i['version']}")
    print("  outputs:")
    for name, o in m.get("outputs", {}).items():
        print(f"    {name} = {o['path']} ({o['files']} files)")
    print(f"  code:     {', '.join(m.get('key_parts', {}).get('code', {}))}")
    return 0


def _cmd_tag(args, project, store, command) -> int:
    stage, spec = _split_spec(args.spec)
    if args.delete:
        store.remove_tag(stage, args.tag)
        print(f"removed tag {stage}@{args.tag}")
        return 0
    version = store.resolve(stage, spec)
    store.set_tag(stage, version, args.tag)
    print(f"tagged {stage}@{version} as '{args.tag}'")
    return 0


def _cmd_compare(args, project, store, command) -> int:
    from pipeline.compare import compare

    pairs = []
    for spec in args.specs:
        stage, v = _split_spec(spec)
        pairs.append((stage, store.resolve(stage, v)))
    table = compare(store, pairs, args.metrics_of, args.metric, csv_deltas=args.csv)
    text = table.markdown() if args.markdown else table.csv() if args.csv else table.text()
    print(text)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
    return 0


def _cmd_dag(args, project, store, command) -> int:
    from pipeline.producers import redirected

    dag = project.configured(args.config, args.set, args.base)[0]
    moved = redirected(project.dag(), dag)
    if args.has:
        return 0 if args.has in dag else 1
    if args.mermaid:
        print(dag.mermaid())
        return 0
    if not dag.stages:
        print(f"the DAG is empty: no stage declared in {project.stages_package}/ yet")
        return 0
    for name in dag.order:
        s = dag.stages[name]
        was = moved.get(name, {})
        ins = ", ".join(f"{local}={ref}" + (f" (declared: {was[local][0]})" if local in was else "")
                        for local, ref in s.inputs.items()) or "-"
        params = ", ".join(s.params) or "-"
        print(f"  {name:<16} inputs: {ins}")
        print(f"  {'':<16} params: {params}   outputs: {', '.join(s.outputs) or '-'}")
        if s.description:
            print(f"  {'':<16} {s.description}")
    return 0


def _cmd_gc(args, project, store, command) -> int:
    from pipeline.gc import collect_garbage

    report = collect_garbage(store, dry_run=args.dry_run)
    verb = "would drop" if args.dry_run else "dropped"
    for label, _, size in report.dropped:
        print(f"  {verb} {label} ({_size(size)})")
    print(f"{verb} {len(report.dropped)} folders, {_size(report.bytes)}; kept {report.kept} versions")
    return 0


def _cmd_config(args, project, store, command) -> int:
    import dataclasses

    dag = project.dag()
    config = project.config(dag, args.config, args.set, args.base)
    if args.json:
        print(json.dumps({p: config.canonical(p) for p in config.params}, indent=2))
        return 0
    from pipeline.compare import flatten

    print(f"# from: {' + '.join(config.sources) or 'defaults only'}")
    for path in sorted(config.params):
        for key, value in flatten(dataclasses.asdict(config.params[path]), path + ".").items():
            print(f"{key} = {value!r}   # {config.origins.get(key, 'default')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
