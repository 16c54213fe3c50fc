"""Config layering and validation: typed params, unknown keys with file, line and nearest key."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from pipeline.config import build_schema, load_layers, resolve
from pipeline.errors import ConfigError, DagError
from pipeline.params import choice, positive, share


@dataclass
class Optim:
    lr: float = 5e-4
    betas: tuple[float, float] = (0.9, 0.99)


@dataclass
class Recon:
    iters: int = 2000
    mode: str = "grid"
    use_sparsity: bool = True
    optim: Optim = field(default_factory=Optim)
    objects: list[str] = field(default_factory=list)


SCHEMA = build_schema([("reconstruct", "reconstruct", Recon), ("mesh", "mesh.export", Optim)])


def _write(tmp_path: Path, name: str, text: str) -> tuple[Path, str]:
    p = tmp_path / name
    p.write_text(text)
    return p, name


def test_layers_and_overrides_merge_in_order(tmp_path):
    base = _write(tmp_path, "base.yaml", "reconstruct:\n  iters: 100\n  optim:\n    lr: 1.0e-3\n")
    variant = _write(tmp_path, "variant.yaml", "reconstruct:\n  use_sparsity: false\n")
    raw = load_layers([base, variant], ["reconstruct.optim.lr=2e-3", "reconstruct.objects=[cat, duck]"])
    cfg = resolve(raw, SCHEMA)
    r = cfg.section("reconstruct")
    assert r.iters == 100 and r.use_sparsity is False
    assert r.optim.lr == pytest.approx(2e-3)  # "2e-3" is a YAML string; float fields accept it
    assert r.optim.betas == (0.9, 0.99) and r.objects == ["cat", "duck"]
    assert cfg.origins["reconstruct.iters"] == "base.yaml:2"
    assert cfg.origins["reconstruct.use_sparsity"] == "variant.yaml:2"
    assert cfg.origins["reconstruct.optim.lr"] == "-s reconstruct.optim.lr=2e-3"
    assert cfg.canonical("mesh.export") == {"lr": 5e-4, "betas": [0.9, 0.99]}


def test_unknown_key_names_file_line_and_nearest_key(tmp_path):
    f = _write(tmp_path, "bad.yaml", "reconstruct:\n  iters: 10\n  iterz: 20\n")
    with pytest.raises(ConfigError) as exc:
        resolve(load_layers([f]), SCHEMA)
    msg = str(exc.value)
    assert "unknown config key 'reconstruct.iterz' at bad.yaml:3" in msg
    assert "did you mean 'reconstruct.iters'?" in msg


def test_unknown_section_and_nested_keys(tmp_path):
    f = _write(tmp_path, "bad.yaml", "reconstrct:\n  iters: 1\nmesh:\n  exprt:\n    lr: 1\n")
    with pytest.raises(ConfigError) as exc:
        resolve(load_layers([f]), SCHEMA)
    msg = str(exc.value)
    assert "'reconstrct' at bad.yaml:1; did you mean 'reconstruct'?" in msg
    assert "'mesh.exprt' at bad.yaml:4; did you mean 'mesh.export'?" in msg


def test_unknown_override_key_points_at_the_override():
    with pytest.raises(ConfigError) as exc:
        resolve(load_layers([], ["reconstruct.optim.lrr=1"]), SCHEMA)
    expected = "'reconstruct.optim.lrr' at -s reconstruct.optim.lrr=1; did you mean 'reconstruct.optim.lr'?"
    assert expected in str(exc.value)


@pytest.mark.parametrize(
    "override, expected",
    [
        ("reconstruct.iters=abc", "expected int, got str 'abc'"),
        ("reconstruct.iters=2.5", "expected int, got float 2.5"),
        ("reconstruct.use_sparsity=1", "expected bool, got int 1"),
        ("reconstruct.optim.betas=[1]", "expected tuple[float, float]"),
        ("reconstruct.optim=3", "expected Optim, got int 3"),
    ],
)
def test_type_errors_name_the_key_and_the_value(override, expected):
    with pytest.raises(ConfigError) as exc:
        resolve(load_layers([], [override]), SCHEMA)
    assert expected in str(exc.value)
    assert override.split("=")[0] in str(exc.value)


def test_duplicate_keys_and_bad_yaml_are_errors(tmp_path):
    dup = _write(tmp_path, "dup.yaml", "reconstruct:\n  iters: 1\n  iters: 2\n")
    with pytest.raises(ConfigError, match="duplicate config key 'reconstruct.iters' at dup.yaml:3"):
        load_layers([dup])
    bad = _write(tmp_path, "bad.yaml", "reconstruct: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_layers([bad])
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_layers([(tmp_path / "missing.yaml", "missing.yaml")])


def test_all_errors_are_reported_at_once(tmp_path):
    f = _write(tmp_path, "bad.yaml", "reconstruct:\n  iters: x\n  mode: 3\n  foo: 1\n")
    with pytest.raises(ConfigError) as exc:
        resolve(load_layers([f]), SCHEMA)
    assert str(exc.value).count("\n") == 3


def test_conflicting_schemas_are_dag_errors():
    with pytest.raises(DagError, match="different types"):
        build_schema([("a", "x", Recon), ("b", "x", Optim)])
    with pytest.raises(DagError, match="lies inside"):
        build_schema([("a", "x", Recon), ("b", "x.y", Optim)])


def test_cli_reports_unknown_key_with_file_and_line(toy):
    toy.write("configs/typo.yaml", "double:\n  factr: 3\n")
    proc = toy.poke("run", "sink", "-c", "configs/typo.yaml", check=False)
    assert proc.returncode == 1
    assert "unknown config key 'double.factr' at configs/typo.yaml:2; did you mean 'double.factor'?" in proc.stderr
    assert not toy.store.exists() or not any(toy.store.glob("*/*/manifest.json"))


def test_cli_config_shows_values_and_origins(toy):
    out = toy.poke("config", "-s", "other.inner.size=4").stdout
    assert "double.factor = 2   # configs/base.yaml:4" in out
    assert "other.inner.size = 4   # -s other.inner.size=4" in out
    assert "other.rate = 0.001   # default" in out


@dataclass
class Item:
    scale: float = positive(1.0)


@dataclass
class Ranged:
    width: int = positive(640)
    share_: float = share(0.5)
    mode: str = choice("grid", "grid", "frequency")
    items: list[Item] = field(default_factory=list)


RANGED = build_schema([("s", "r", Ranged)])


def test_list_items_remember_their_line_and_an_override_replaces_them(tmp_path):
    f = _write(tmp_path, "items.yaml", "r:\n  items:\n    - scale: 2.0\n    - scale: -1.0\n")
    with pytest.raises(ConfigError) as exc:
        resolve(load_layers([f]), RANGED)
    assert "config key 'r.items[1].scale' = -1.0 at items.yaml:4 is out of range: must be > 0" in str(exc.value)
    raw = load_layers([f], ["r.items=[{scale: 3}]"])
    assert raw.origins["r.items[0].scale"] == "-s r.items=[{scale: 3}]" and "r.items[1]" not in raw.origins
    assert resolve(raw, RANGED).section("r").items == [Item(3.0)]


def test_a_value_of_the_wrong_type_is_not_also_reported_out_of_range():
    with pytest.raises(ConfigError) as exc:
        resolve(load_layers([], ["r.mode=3", "r.width=-1", "r.share_=.nan"]), RANGED)
    msg = str(exc.value)
    assert msg.count("\n") == 3 and msg.count("'r.mode'") == 1
    assert "config key 'r.mode' at -s r.mode=3: expected str, got int 3" in msg
    assert "config key 'r.width' = -1 at -s r.width=-1 is out of range: must be > 0" in msg
    assert "'r.share_' = nan at -s r.share_=.nan is out of range: must be finite and in [0, 1]" in msg
