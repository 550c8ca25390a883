"""``[study] primary``, ``exploratory_seeds`` and ``full_pool_seeds``: which rules run on
which seeds, each rule's role, and the refusals."""

from __future__ import annotations

import pytest

from alwork.errors import ConfigError
from alwork.study.roles import FULL, role_of, seeds_of
from alwork.study.design import load_study, plan_runs


def _load(tmp_path, study: str):
    path = tmp_path / "study.toml"
    path.write_text(f'[study]\nname = "t"\n{study}\n')
    return path, load_study(path)


def test_primaries_and_baselines_run_on_every_seed_exploratory_rules_on_fewer(tmp_path):
    _, (cfg, base) = _load(tmp_path, 'strategies = ["random", "mi", "tv", "count", "coreset"]\n'
                                     'aa_control = true\nprimary = ["mi"]\nseeds = [0, 1, 2]\n'
                                     'exploratory_seeds = [0, 1]\nfull_pool_seeds = [2]\nrounds = 1')
    runs = {(r.strategy, r.seed) for r in plan_runs(cfg, base)}
    every = {0, 1, 2}
    expected = {(s, seed) for s in ("random", "mi", "count", "random_aa") for seed in every}
    expected |= {(s, seed) for s in ("tv", "coreset") for seed in (0, 1)} | {(FULL, 2)}
    assert runs == expected
    assert [role_of(cfg, s) for s in ("mi", "random", "random_aa", "count", FULL, "tv")] == [
        "primary", "baseline", "baseline", "baseline", "baseline", "exploratory"]
    assert seeds_of(cfg, "coreset") == (0, 1) and seeds_of(cfg, FULL) == (2,)


def test_without_a_design_every_rule_runs_on_every_seed(tmp_path):
    _, (cfg, base) = _load(tmp_path, 'strategies = ["random", "mi"]\nseeds = [0, 1]')
    assert cfg.primary == () and len(plan_runs(cfg, base)) == 6  # 2 rules + full, 2 seeds
    assert role_of(cfg, "mi") == "exploratory" and seeds_of(cfg, "mi") == (0, 1)


@pytest.mark.parametrize(
    "study, message",
    [
        ('primary = ["mi", "tv", "se", "coreset"]', "study.primary: at most 3 pre-registered rules, got 4"),
        ('primary = ["mi", "mi"]', "study.primary: 'mi' is listed twice"),
        ('primary = ["nope"]', "study.primary: unknown strategy 'nope'"),
        ('primary = ["random"]', "study.primary: 'random' is the baseline every rule is compared with"),
        ('primary = ["tv"]', "study.primary: 'tv' is not one of study.strategies (random, mi)"),
        ("seeds = [0, 1]\nexploratory_seeds = [2]", "study.exploratory_seeds: seed 2 is not in study.seeds (0, 1)"),
        ("seeds = [0, 1]\nfull_pool_seeds = [1, 1]", "study.full_pool_seeds: 1 is listed twice"),
        ("full_pool_seeds = [0]\nfull_reference = false",
         "study.full_pool_seeds: set, but full_reference is false"),
    ],
)
def test_bad_designs_are_refused_with_the_key(tmp_path, study, message):
    path = tmp_path / "study.toml"
    path.write_text(f'[study]\nname = "t"\nstrategies = ["random", "mi"]\n{study}\n')
    with pytest.raises(ConfigError) as info:
        load_study(path)
    assert str(path) in str(info.value) and message in str(info.value)


@pytest.mark.parametrize("name", ["highway_to_urban_v3", "highway_to_urban_fleet"])
def test_the_v3_configs_hold_the_designs_sizes(name):
    from pathlib import Path

    from alwork.study.roles import CONFIRMATORY_BASELINES

    path = Path(__file__).parents[2] / "configs" / f"{name}.toml"
    study, base = load_study(path)
    d = base.data
    pool = d.urban_pool_frames() + d.pool_highway
    assert d.pool_drives >= 100 and d.frames_per_drive == 10
    assert base.al.batch_frames <= 0.03 * pool and study.rounds >= 4
    assert study.rounds * base.al.batch_frames <= 0.15 * pool
    assert d.test_urban_drives() >= 30 and d.test_urban_drives() * d.frames_per_drive >= 300
    assert 0 < base.al.candidates < pool
    runs = plan_runs(study, base)
    seeds = {s: {r.seed for r in runs if r.strategy == s} for s in {r.strategy for r in runs}}
    for rule in (*study.primary, *(b for b in CONFIRMATORY_BASELINES if b in seeds)):
        assert len(seeds[rule]) >= 8
    assert all(len(v) >= 4 for k, v in seeds.items() if k != FULL)
    if name.endswith("fleet"):
        assert d.pool_highway > d.urban_pool_frames()  # the known domain is most of the pool


# The modules that read a finished study back (report, tables, planner, HTML pages, the
# `alwork plan` command) and the design they share with the runner.
READING_SIDE = (
    "alwork.study.design", "alwork.study.roles", "alwork.study.report", "alwork.study.tables",
    "alwork.study.paired", "alwork.study.planner", "alwork.study.plan_report",
    "alwork.study.html_report", "alwork.study.html_data", "alwork.study.budget",
    "alwork.study.figures", "alwork.study.report_sections", "alwork.study.gallery",
    "alwork.commands.plan",
)


def test_the_reading_side_and_the_design_import_without_torch():
    """A report or a plan on a machine without torch (or without paying its import):
    only the runner and the model need it."""
    import subprocess
    import sys

    code = ("import importlib, sys\n"
            f"for m in {READING_SIDE!r}:\n"
            "    importlib.import_module(m)\n"
            "    assert 'torch' not in sys.modules, m\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_an_unknown_study_strategy_is_refused_when_the_config_is_read(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text('[study]\nname = "t"\nstrategies = ["random", "bald"]\n')
    with pytest.raises(ConfigError) as info:
        load_study(path)
    assert str(info.value).startswith(f"{path}: study.strategies: unknown strategy 'bald' (known: random, ")
