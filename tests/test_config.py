"""Strict configs: unknown keys and wrong types are refused with the key's name."""

from dataclasses import dataclass, field

import pytest

from alwork.data.bev import BevGrid
from alwork.config.load import from_dict, load_toml
from alwork.errors import ConfigError


@dataclass
class Inner:
    rate: float = 0.5
    names: tuple[str, ...] = ("Car",)


@dataclass
class Outer:
    seed: int = 0
    inner: Inner = field(default_factory=Inner)


def test_from_dict_fills_defaults_and_coerces_ints_to_floats():
    cfg = from_dict(Outer, {"seed": 3, "inner": {"rate": 1}})
    assert cfg == Outer(seed=3, inner=Inner(rate=1.0))
    assert isinstance(cfg.inner.rate, float)


def test_unknown_key_names_its_full_path():
    with pytest.raises(ConfigError, match=r"config\.inner\.ratee: unknown key"):
        from_dict(Outer, {"inner": {"ratee": 0.1}})


def test_wrong_type_is_refused():
    with pytest.raises(ConfigError, match=r"config\.seed: expected an integer"):
        from_dict(Outer, {"seed": "zero"})
    with pytest.raises(ConfigError, match=r"config\.inner\.rate: expected a number"):
        from_dict(Outer, {"inner": {"rate": True}})


def test_bev_grid_from_toml_values_and_bad_extent(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text("[grid]\nx_range = [0, 100]\ny_range = [-30, 30]\nresolution = 0.1\n")
    grid = from_dict(BevGrid, load_toml(path)["grid"], "grid")
    assert grid.shape == (6, 1000, 600)
    with pytest.raises(ConfigError, match="whole number"):
        BevGrid(x_range=(0.0, 10.0), resolution=0.3)


def test_toml_syntax_error_names_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[grid\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_toml(path)
    with pytest.raises(ConfigError, match="not found"):
        load_toml(tmp_path / "missing.toml")


def test_every_shipped_config_loads_and_is_complete():
    from pathlib import Path

    from alwork.config.settings import load_settings
    from alwork.study.roles import FULL, seeds_of
    from alwork.study.design import load_study, plan_runs, strategies_of

    configs = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))
    assert {p.name for p in configs} >= {"demo.toml", "highway_to_urban.toml", "paper.toml", "table1.toml"}
    for path in configs:
        if path.name == "table1.toml":
            assert load_settings(path).model.variant == "baseline"
            continue
        study, base = load_study(path)
        runs = plan_runs(study, base)
        # The A/A control (aa_control) adds random_aa to the listed strategies; exploratory
        # rules and the full-pool reference may run on fewer seeds than the primaries.
        full = len(seeds_of(study, FULL)) if study.full_reference else 0
        assert len(runs) == sum(len(seeds_of(study, s)) for s in strategies_of(study)) + full
        assert sum(r.strategy == FULL for r in runs) == full
        assert len(strategies_of(study)) == len(study.strategies) + int(study.aa_control)
    _, paper = load_study(configs[[p.name for p in configs].index("paper.toml")])
    assert paper.grid.shape == (6, 1000, 600) and paper.model.widths == (64, 128, 256, 512)
