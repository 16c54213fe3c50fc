"""versions, show, tag, compare, gc, dag: the commands that read the store."""

from __future__ import annotations

import csv
import io
import json

from conftest import ran


def _tagged_variants(toy):
    toy.poke("run", "sink")
    toy.poke("tag", "double@latest", "full")
    toy.poke("run", "sink", "-s", "double.factor=3")
    toy.poke("tag", "double", "triple")
    return toy.poke("show", "double@full", "--json"), toy.poke("show", "double@triple", "--json")


def test_show_json_has_manifest_metrics_and_path(toy):
    full, triple = (json.loads(p.stdout) for p in _tagged_variants(toy))
    assert full["tags"] == ["full"] and triple["tags"] == ["triple"]
    assert full["metrics"] == {"sum": 6.0, "nested": {"max": 4.0, "first": 0.0}}
    assert full["params"] == {"double": {"factor": 2}}
    assert full["inputs"]["numbers"]["stage"] == "source"
    assert full["outputs"]["scaled"]["files"] == 1
    assert (toy.store / "double" / full["version"]).samefile(full["path"])
    assert {"started", "finished", "duration_s", "host", "key", "key_parts", "files"} <= set(full)
    assert "stage double version" in (toy.store / "double" / full["version"] / "log.txt").read_text()
    text = toy.poke("show", "double@full").stdout
    assert "metrics:" in text and "nested.max = 4.0" in text


def test_compare_markdown_rows_params_and_deltas(toy):
    _tagged_variants(toy)
    md = toy.poke("compare", "double@full", "double@triple", "--md").stdout
    lines = md.strip().splitlines()
    assert lines[0] == "| version | double.factor | sum | nested.max | nested.first |"
    assert lines[2].startswith("| double@") and "[full] | 2 | 6 | 4 | 0 |" in lines[2]
    assert "[triple] | 3 | 9 (+3) | 6 (+2) | 0 (+0) |" in lines[3]


def test_compare_metrics_of_a_downstream_stage_as_csv(toy):
    _tagged_variants(toy)
    out = toy.poke("compare", "double@full", "double@triple", "--metrics-of", "sink", "--csv").stdout
    rows = list(csv.reader(io.StringIO(out)))
    assert rows[0] == ["version", "double.factor", "score", "score Δ"]
    assert rows[1][1:] == ["2", "0.6", ""]
    assert rows[2][1] == "3" and float(rows[2][2]) == 0.9 and abs(float(rows[2][3]) - 0.3) < 1e-9


def test_compare_filters_metrics_and_notes_missing_downstream(toy):
    toy.poke("run", "double")
    toy.poke("tag", "double", "a")
    toy.poke("run", "double", "-s", "double.factor=4")
    toy.poke("tag", "double", "b")
    out = toy.poke("compare", "double@a", "double@b", "--metric", "nested.*").stdout
    assert "nested.max" in out and " sum" not in out
    out = toy.poke("compare", "double@a", "double@b", "--metrics-of", "sink").stdout
    assert "no 'sink' version computed from it yet" in out


def test_compare_finds_a_downstream_version_reused_from_an_identical_sibling(toy):
    toy.poke("run", "sink")
    first = toy.versions("double")
    toy.poke("run", "double", "--force")  # a second version of the same key, same bytes
    second = [v for v in toy.versions("double") if v not in first]
    assert len(second) == 1
    toy.reset_counter()
    toy.poke("run", "sink")
    assert toy.runs() == []  # sink is reused: its manifest names the first double version
    out = toy.poke("compare", f"double@{second[0]}", "--metrics-of", "sink", "--csv").stdout
    rows = list(csv.reader(io.StringIO(out)))
    assert rows[0][-2:] == ["score", "score Δ"] and rows[1][-2] == "0.6"
    assert "computed from it yet" not in out


def test_versions_lists_latest_and_tags(toy):
    _tagged_variants(toy)
    out = toy.poke("versions", "double").stdout
    lines = [line for line in out.splitlines() if line[:1] in ("*", " ") and "-" in line and ":" in line]
    assert len(lines) == 2
    assert lines[0].rstrip().endswith("full") and lines[1].startswith("*") and lines[1].rstrip().endswith("triple")


def _version_rows(out: str) -> list[str]:
    """The version ids in `poke versions` output."""
    return [line[2:].split()[0] for line in out.splitlines()
            if line[:1] in ("*", " ") and line[2:3].isalnum() and not line.startswith("  version")]


def test_show_versions_and_path_find_the_version_a_config_gives(toy):
    toy.write("configs/three.yaml", "double:\n  factor: 3\n")
    toy.write("configs/four.yaml", "source:\n  n: 4\ndouble:\n  factor: 4\n")
    toy.poke("run", "sink", "-c", "configs/three.yaml")
    toy.poke("run", "sink", "-c", "configs/four.yaml")
    toy.reset_counter()
    found = {}
    for cfg, factor in (("configs/three.yaml", 3), ("configs/four.yaml", 4)):
        shown = json.loads(toy.poke("show", "double", "-c", cfg, "--json").stdout)
        assert shown["params"] == {"double": {"factor": factor}}
        path = toy.poke("show", "double", "-c", cfg, "--path").stdout.strip()
        assert path == shown["path"] and (toy.store / "double" / shown["version"]).samefile(path)
        assert _version_rows(toy.poke("versions", "double", "-c", cfg).stdout) == [shown["version"]]
        sink = toy.poke("show", "sink", "-c", cfg, "--path").stdout.strip()
        found[cfg] = (shown["version"], sink)
    assert found["configs/three.yaml"][0] != found["configs/four.yaml"][0]
    assert found["configs/three.yaml"][1] != found["configs/four.yaml"][1]
    # the same config given as overrides finds the same version; without -c/-s: the latest
    by_set = toy.poke("show", "double", "-s", "double.factor=3", "--path").stdout.strip()
    assert by_set.endswith(found["configs/three.yaml"][0])
    assert toy.poke("show", "double", "--path").stdout.strip().endswith(found["configs/four.yaml"][0])
    assert len(_version_rows(toy.poke("versions", "double").stdout)) == 2
    assert toy.runs() == []  # looking a version up runs nothing
    toy.poke("run", "double", "-c", "configs/three.yaml", "--force")
    assert len(_version_rows(toy.poke("versions", "double", "-c", "configs/three.yaml").stdout)) == 2


def test_a_config_never_run_is_a_clear_error(toy):
    toy.poke("run", "sink", "-s", "double.factor=3")
    for args in (["show", "double"], ["show", "double", "--path"], ["versions", "double"]):
        proc = toy.poke(*args, "-s", "double.factor=7", check=False)
        assert proc.returncode == 1 and proc.stdout == ""
        assert "stage 'double' was never run with this config (configs/base.yaml + -s double.factor=7)" in proc.stderr
        assert "params changed: double.factor 3 → 7" in proc.stderr
        assert "to compute it: poke run double -s double.factor=7" in proc.stderr
    proc = toy.poke("show", "sink", "--base", "configs/base.yaml", check=False)  # factor 2: never run
    assert proc.returncode == 1 and "its upstream double has no version for it either" in proc.stderr
    assert "to compute it: poke run sink --base configs/base.yaml" in proc.stderr
    proc = toy.poke("show", "double@latest", "-s", "double.factor=3", check=False)
    assert proc.returncode == 1 and "give one or the other" in proc.stderr


def test_bad_specs_and_tags_are_clear_errors(toy):
    toy.poke("run", "double")
    proc = toy.poke("show", "double@nosuch", check=False)
    assert proc.returncode == 1 and "has no version or tag 'nosuch'" in proc.stderr
    proc = toy.poke("show", "never", check=False)
    assert "stage 'never' has no committed version" in proc.stderr
    proc = toy.poke("tag", "double", "9bad", check=False)
    assert proc.returncode == 1 and "must start with a letter" in proc.stderr


def test_gc_drops_only_unreachable_untagged_versions(toy):
    toy.poke("run", "sink")
    toy.poke("tag", "double", "keep")
    toy.poke("run", "sink", "-s", "double.factor=3")  # unreachable once we go back
    toy.poke("run", "sink", "-s", "double.factor=4")
    toy.poke("run", "sink")
    assert len(toy.versions("double")) == 3 and len(toy.versions("sink")) == 3
    dry = toy.poke("gc", "--dry-run").stdout
    assert dry.count("would drop double@") == 2 and dry.count("would drop sink@") == 2
    assert len(toy.versions("double")) == 3
    toy.poke("gc")
    assert len(toy.versions("double")) == 1 and len(toy.versions("sink")) == 1
    toy.reset_counter()
    assert ran(toy.poke("run", "sink")) == []


def test_dag_lists_stages_and_mermaid(toy):
    out = toy.poke("dag").stdout
    assert "double" in out and "numbers=source.numbers" in out
    mer = toy.poke("dag", "--mermaid").stdout
    assert mer.startswith("graph LR") and "source -->|numbers| double" in mer
    assert toy.poke("dag", "--has", "sink", check=False).returncode == 0
    assert toy.poke("dag", "--has", "evaluate", check=False).returncode == 1
