"""An input's producer chosen by config (``pipeline.producers``): the DAG as the config wires
it, in `poke dag`, the version keys and the runs."""

from __future__ import annotations

import json

from conftest import ran

SHIFTED = """
    from pipeline import Stage

    def run(ctx):
        values = [float(x) + 100 for x in ctx.inputs["numbers"].read_text().split()]
        ctx.outputs["numbers"].write_text("\\n".join(str(v) for v in values))

    STAGE = Stage(name="shifted", run=run, inputs={"numbers": "source.numbers"}, outputs={"numbers": "numbers.txt"})
"""
REDIRECT = """
    pipeline:
      producers:
        source.numbers: shifted.numbers
"""


def _metrics(toy, stage: str, *args: str) -> dict:
    return json.loads(toy.poke("show", stage, "--json", *args).stdout)


def test_a_config_has_every_reader_but_the_replacement_read_another_stages_output(toy):
    toy.write("toy/shifted.py", SHIFTED)
    toy.write("configs/shifted.yaml", REDIRECT)
    plain = toy.poke("run", "sink")
    assert "shifted" not in ran(plain)
    score = _metrics(toy, "sink")["metrics"]["score"]  # (0 + 1 + 2) * 2 / 10
    redirected = toy.poke("run", "sink", "slow", "-c", "configs/shifted.yaml")
    assert sorted(ran(redirected)) == ["double", "shifted", "sink", "slow"]
    shifted_score = _metrics(toy, "sink", "-c", "configs/shifted.yaml")["metrics"]["score"]
    assert (score, shifted_score) == (0.6, 60.6)  # (100 + 101 + 102) * 2 / 10
    double = _metrics(toy, "double", "-c", "configs/shifted.yaml")
    assert double["inputs"]["numbers"]["stage"] == "shifted"
    # the replacement still reads the original, and the plain config still has its versions
    assert _metrics(toy, "shifted", "-c", "configs/shifted.yaml")["inputs"]["numbers"]["stage"] == "source"
    assert ran(toy.poke("run", "sink")) == []
    dag = toy.poke("dag", "-c", "configs/shifted.yaml").stdout
    assert "numbers=shifted.numbers (declared: source.numbers)" in dag
    assert "numbers=source.numbers (declared" not in dag
    assert "(declared" not in toy.poke("dag").stdout


def test_a_producer_that_is_no_stages_output_is_refused_by_name(toy):
    proc = toy.poke("run", "sink", "-s", "pipeline.producers={source.numbers: nowhere.numbers}", check=False)
    assert proc.returncode != 0
    assert "pipeline.producers" in proc.stderr and "'nowhere.numbers' is no stage's output" in proc.stderr
    proc = toy.poke("dag", "-s", "pipeline.producers={source.count: double.scaled}", check=False)
    assert proc.returncode != 0 and "'source.count'" in proc.stderr
    proc = toy.poke("run", "sink", "-s", "pipeline.producer={}", check=False)
    assert proc.returncode != 0 and "pipeline.producer" in proc.stderr
