"""Shared fixtures: a small project of toy stages in a temporary folder, and `poke` as a
real subprocess running against it."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_POKE = Path(sys.executable).parent / "poke"
POKE_CMD = [str(_POKE)] if _POKE.exists() else [sys.executable, "-m", "pipeline.cli"]

TOY_PYPROJECT = """
[tool.poke]
stages = "toy"
store = "artifacts"
base_config = "configs/base.yaml"
"""

# A small DAG:  source -> double -> sink <- other,   source -> slow (sleeps; for kill tests)
TOY_FILES = {
    "toy/__init__.py": '"""Toy stages for the engine tests."""\n',
    "toy/helpers.py": """
        def scale(values, factor):
            return [v * factor for v in values]
    """,
    "toy/counting.py": """
        import os

        def _count(stage):
            path = os.environ.get("TOY_COUNTER")
            if path:
                with open(path, "a") as f:
                    f.write(stage + "\\n")
    """,
    "toy/source.py": """
        from dataclasses import dataclass
        from pipeline import Stage
        from toy.counting import _count

        @dataclass
        class SourceParams:
            n: int = 3
            offset: float = 0.0

        def run(ctx):
            p = ctx.params.source
            _count(ctx.stage)
            values = [i + p.offset for i in range(p.n)]
            ctx.outputs["numbers"].write_text("\\n".join(str(v) for v in values))
            ctx.metrics["count"] = p.n
            print("wrote", p.n, "numbers")

        STAGE = Stage(name="source", run=run, params={"source": SourceParams}, outputs={"numbers": "numbers.txt"})
    """,
    "toy/double.py": """
        from dataclasses import dataclass
        from pipeline import Stage
        from toy.counting import _count

        @dataclass
        class DoubleParams:
            factor: int = 2

        def run(ctx):
            from toy.helpers import scale
            _count(ctx.stage)
            values = [float(x) for x in ctx.inputs["numbers"].read_text().split()]
            out = scale(values, ctx.params.double.factor)
            ctx.outputs["scaled"].mkdir()
            (ctx.outputs["scaled"] / "values.txt").write_text("\\n".join(str(v) for v in out))
            ctx.metrics["sum"] = sum(out)
            ctx.metrics["nested"] = {"max": max(out), "first": out[0]}

        STAGE = Stage(name="double", run=run, inputs={"numbers": "source.numbers"},
                      params={"double": DoubleParams}, outputs={"scaled": "scaled"})
    """,
    "toy/other.py": """
        from dataclasses import dataclass, field
        from pipeline import Stage
        from toy.counting import _count

        @dataclass
        class Inner:
            size: int = 1
            names: list[str] = field(default_factory=lambda: ["a"])

        @dataclass
        class OtherParams:
            text: str = "hello"
            rate: float = 1e-3
            inner: Inner = field(default_factory=Inner)

        def run(ctx):
            _count(ctx.stage)
            ctx.outputs["text"].write_text(ctx.params.other.text * ctx.params.other.inner.size)

        STAGE = Stage(name="other", run=run, params={"other": OtherParams}, outputs={"text": "text.txt"})
    """,
    "toy/sink.py": """
        from pipeline import Stage
        from toy.counting import _count

        def run(ctx):
            _count(ctx.stage)
            values = (ctx.inputs["scaled"] / "values.txt").read_text().split()
            text = ctx.inputs["text"].read_text()
            ctx.outputs["report"].write_text(f"{text}: {len(values)} values")
            ctx.metrics["score"] = float(sum(float(v) for v in values)) / 10

        STAGE = Stage(name="sink", run=run, inputs={"scaled": "double.scaled", "text": "other.text"},
                      outputs={"report": "report.txt"})
    """,
    "toy/slow.py": """
        import os
        import time
        from dataclasses import dataclass
        from pipeline import Stage
        from toy.counting import _count

        @dataclass
        class SlowParams:
            sleep_s: float = 0.0
            fail: bool = False
            write_output: bool = True

        def run(ctx):
            p = ctx.params.slow
            _count(ctx.stage)
            for _ in ctx.progress(range(3), desc="warm-up", unit="step"):
                pass
            (ctx.workdir / "partial.bin").write_bytes(b"x" * 1000)
            if not os.environ.get("TOY_NO_SLEEP"):  # lets a test rerun the same key quickly
                time.sleep(p.sleep_s)
            if p.fail:
                raise ValueError("slow was told to fail")
            if p.write_output:
                ctx.outputs["done"].write_text(ctx.inputs["numbers"].read_text())

        STAGE = Stage(name="slow", run=run, inputs={"numbers": "source.numbers"},
                      params={"slow": SlowParams}, outputs={"done": "done.txt"})
    """,
    "configs/base.yaml": """
        source:
          n: 3
        double:
          factor: 2
    """,
}


@dataclass
class ToyProject:
    root: Path
    counter: Path

    @property
    def store(self) -> Path:
        return self.root / "artifacts"

    def env(self, **extra: str) -> dict:
        env = dict(os.environ, **extra)
        env["TOY_COUNTER"] = str(self.counter)
        env["PYTHONPATH"] = str(REPO)
        env.pop("POKE_PROJECT", None)
        return env

    def poke(self, *args: str, check: bool = True, timeout: float = 120,
             env: dict | None = None) -> subprocess.CompletedProcess:
        proc = subprocess.run(
            [*POKE_CMD, *args], cwd=self.root, env=self.env(**(env or {})), capture_output=True, text=True,
            timeout=timeout,
        )
        if check and proc.returncode != 0:
            raise AssertionError(f"poke {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
        return proc

    def spawn(self, *args: str) -> subprocess.Popen:
        return subprocess.Popen(
            [*POKE_CMD, *args], cwd=self.root, env=self.env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True, start_new_session=True,
        )

    def runs(self) -> list[str]:
        """Stages whose run() executed since the last reset, in order."""
        return self.counter.read_text().split() if self.counter.exists() else []

    def reset_counter(self) -> None:
        self.counter.unlink(missing_ok=True)

    def write(self, rel: str, text: str) -> None:
        path = self.root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text).lstrip())

    def versions(self, stage: str) -> list[str]:
        d = self.store / stage
        if not d.is_dir():
            return []
        return sorted(p.name for p in d.iterdir() if (p / "manifest.json").is_file())


def ran(proc: subprocess.CompletedProcess) -> list[str]:
    """Stage names the run's summary lines report as 'ran'."""
    out = []
    for line in proc.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[2] == "ran":
            out.append(parts[0])
    return out


def status_of(proc: subprocess.CompletedProcess) -> dict[str, str]:
    """stage -> the status word in `poke run`/`poke status` lines."""
    out = {}
    for line in proc.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and not line.startswith("done"):
            out[parts[0]] = line
    return out


@pytest.fixture
def toy(tmp_path: Path) -> ToyProject:
    root = tmp_path / "proj"
    root.mkdir()
    (root / "pyproject.toml").write_text(TOY_PYPROJECT)
    project = ToyProject(root, tmp_path / "counter.txt")
    for rel, text in TOY_FILES.items():
        project.write(rel, text)
    return project
