"""Version keys: what reruns when params, code or inputs change, and the run cache."""

from __future__ import annotations

import json

from conftest import ran, status_of


def test_first_run_runs_everything_then_nothing(toy):
    first = toy.poke("run", "sink")
    assert sorted(ran(first)) == ["double", "other", "sink", "source"]
    assert (toy.store / "sink").is_dir()
    toy.reset_counter()
    second = toy.poke("run", "sink")
    assert ran(second) == []
    assert toy.runs() == []
    assert all("up-to-date" in line for line in status_of(second).values())


def test_param_change_reruns_only_that_stage_and_descendants(toy):
    toy.poke("run", "sink")
    toy.reset_counter()
    proc = toy.poke("run", "sink", "-s", "double.factor=3")
    assert sorted(toy.runs()) == ["double", "sink"]
    assert "cached" not in status_of(proc)["source"]
    # the other subtree is isolated from double's params
    toy.reset_counter()
    toy.poke("run", "sink", "-s", "double.factor=3", "-s", "other.text=bye")
    assert sorted(toy.runs()) == ["other", "sink"]


def test_switching_a_param_back_restores_from_cache(toy):
    toy.poke("run", "sink")
    toy.poke("run", "sink", "-s", "double.factor=5")
    toy.reset_counter()
    back = toy.poke("run", "sink")
    assert toy.runs() == []
    lines = status_of(back)
    assert "cached" in lines["double"] and "cached" in lines["sink"]
    assert len(toy.versions("double")) == 2


def test_code_change_in_imported_helper_reruns_its_importers_only(toy):
    toy.poke("run", "sink")
    toy.reset_counter()
    toy.write("toy/helpers.py", """
        def scale(values, factor):
            return [v * factor + 1 for v in values]
    """)
    toy.poke("run", "sink")
    assert sorted(toy.runs()) == ["double", "sink"]


def test_comment_and_docstring_edits_do_not_rerun(toy):
    toy.poke("run", "sink")
    toy.reset_counter()
    toy.write("toy/helpers.py", '''
        """Helpers, now documented."""

        # a comment
        def scale(values, factor):
            """Multiply."""
            return [v * factor   for v in values]
    ''')
    toy.poke("run", "sink")
    assert toy.runs() == []


def test_identical_upstream_output_does_not_rerun_downstream(toy):
    """Inputs enter keys by content: a rerun writing the same bytes stops there."""
    toy.poke("run", "sink")
    toy.reset_counter()
    src = (toy.root / "toy/source.py").read_text()
    toy.write("toy/source.py", src.replace('print("wrote", p.n, "numbers")', 'print("now wrote", p.n)'))
    toy.poke("run", "sink")
    assert toy.runs() == ["source"]


def test_force_reruns_target_and_keeps_both_versions(toy):
    toy.poke("run", "double")
    toy.reset_counter()
    proc = toy.poke("run", "double", "--force")
    assert toy.runs() == ["double"]
    versions = toy.versions("double")
    assert len(versions) == 2
    assert versions[0] + "-2" == versions[1] or versions[1] + "-2" == versions[0]
    m = json.loads(toy.poke("show", "double", "--json").stdout)
    assert m["forced"] is True and m["version"].endswith("-2")
    assert "ran" in status_of(proc)["double"]


def test_only_runs_the_target_and_refuses_stale_upstream(toy):
    toy.poke("run", "sink")
    toy.reset_counter()
    toy.poke("run", "double", "--only", "--force")
    assert toy.runs() == ["double"]
    bad = toy.poke("run", "sink", "--only", "-s", "source.n=7", check=False)
    assert bad.returncode == 1
    assert "upstream stage 'source' is not up to date" in bad.stderr
    assert "source.n 3 → 7" in bad.stderr


def test_status_explains_each_reason(toy):
    toy.poke("run", "sink")
    st = status_of(toy.poke("status", "sink", "-s", "double.factor=3"))
    assert "up-to-date" in st["source"] and "up-to-date" in st["other"]
    assert "will run" in st["double"] and "params changed: double.factor 2 → 3" in st["double"]
    assert "will run" in st["sink"] and "input changed: double" in st["sink"]

    toy.write("toy/helpers.py", "def scale(values, factor):\n    return [v * factor * 2 for v in values]\n")
    st = status_of(toy.poke("status", "sink"))
    assert "code changed: toy/helpers.py" in st["double"]

    toy.write("toy/helpers.py", "def scale(values, factor):\n    return [v * factor for v in values]\n")
    toy.poke("run", "sink", "-s", "double.factor=3")
    toy.reset_counter()
    st = status_of(toy.poke("status", "sink"))
    assert "cached" in st["double"] and "restored from cache" in st["double"]
    assert "double.factor 3 → 2" in st["double"]
    assert toy.runs() == []  # status is a dry run


def test_parallel_jobs_run_independent_stages_at_once(toy):
    # 4 s each: the second worker process is spawned on demand and must start (imports
    # included) before the first job ends, which takes over a second on a loaded 2-core machine
    toy.write("configs/slow.yaml", "slow:\n  sleep_s: 4.0\n")
    toy.write("toy/slow2.py", """
        from pipeline import Stage
        from toy.slow import SlowParams, run

        STAGE = Stage(name="slow2", run=run, inputs={"numbers": "source.numbers"},
                      params={"slow": SlowParams}, outputs={"done": "done.txt"})
    """)
    import json

    proc = toy.poke("run", "slow", "slow2", "-j", "2", "-c", "configs/slow.yaml")
    assert sorted(ran(proc)) == ["slow", "slow2", "source"]
    # the two sleeps overlapped: each started before the other finished (the stages'
    # own clocks, so a loaded machine does not fail it)
    spans = {}
    for stage in ("slow", "slow2"):
        manifest = json.loads((toy.store / stage / toy.versions(stage)[0] / "manifest.json").read_text())
        spans[stage] = (manifest["started"], manifest["finished"])
    (a0, a1), (b0, b1) = spans["slow"], spans["slow2"]
    assert a1 - a0 >= 4.0 and b1 - b0 >= 4.0
    assert a0 < b1 and b0 < a1, spans
    log = (toy.store / "slow" / toy.versions("slow")[0] / "log.txt").read_text()
    assert "input numbers = source@" in log
    assert "warm-up: 3 step in" in log  # the progress bar leaves a summary in the log
