"""Acquisition rules registered by entry point (group ``alwork.strategies``): found by name,
capped per drive like the built-in ones, listed by ``alwork round --help``, refused in one
line when broken, and run by a study by name."""

from pathlib import Path

import numpy as np
import pytest
from plugin_helpers import cli, register, tiny_config

from alwork.errors import AlworkError, PluginError
from alwork.acquire.candidates import Candidates
from alwork.acquire.strategies import STRATEGIES, get_strategy, select, strategy_names
from alwork.acquire.budget import Budget

RULES = '''
from alwork.api import Strategy, select_by_score
from alwork.acquire.ranking import drive_cap


def fewest_boxes(cands, budget, ctx):
    """Frames with the fewest boxes first (the cheapest to label)."""
    return select_by_score(cands, -cands.n_boxes.astype(float), budget, drive_cap(ctx.options))


def _mi_plus(cands, budget, ctx):
    bonus = float(ctx.options.get("bonus", 0.0))
    return select_by_score(cands, cands.column("mi") + bonus * cands.n_boxes, budget, drive_cap(ctx.options))


MI_PLUS = Strategy("ignored", _mi_plus, "MI plus a bonus per box", needs=("mi",), options=("bonus",))
BAD_COLUMN = Strategy("bad", _mi_plus, "ranks by a column nobody stores", column="confidence")
NOT_A_RULE = 7
'''


@pytest.fixture
def rules(tmp_path, monkeypatch):
    site = tmp_path / "site"
    site.mkdir()
    (site / "myrules.py").write_text(RULES)
    register(site, "myrules", {"alwork.strategies": {
        "fewest_boxes": "myrules:fewest_boxes", "mi_plus": "myrules:MI_PLUS",
        "bad_column": "myrules:BAD_COLUMN", "not_a_rule": "myrules:NOT_A_RULE", "gone": "myrules:nothing",
    }})
    monkeypatch.syspath_prepend(str(site))
    return site


def _cands() -> Candidates:
    return Candidates.build([5, 3, 9, 7], [4, 1, 1, 0], {"mi": [0.1, 0.5, 0.2, 0.3]}, drive=["a", "b", "b", "a"])


def test_a_registered_rule_selects_by_its_own_score(rules):
    strategy = get_strategy("fewest_boxes")
    assert (strategy.name, strategy.summary) == ("fewest_boxes", "Frames with the fewest boxes first (the cheapest to label).")
    # -n_boxes: frame 7 (0 boxes), then 3 and 9 (1 box each), ties by ascending id.
    picked = select("fewest_boxes", _cands(), Budget("frames", 3), seed=0, round_index=1)
    assert picked.frame_id.tolist() == [7, 3, 9]
    # At most one frame per drive: 7 takes drive a, 3 drive b; 9 (b) and 5 (a) are skipped.
    capped = select("fewest_boxes_cap1", _cands(), Budget("frames", 3), seed=0, round_index=1)
    assert capped.frame_id.tolist() == [7, 3]


def test_a_declared_strategy_keeps_its_needs_and_options(rules):
    strategy = get_strategy("mi_plus")
    assert (strategy.name, strategy.needs, strategy.options) == ("mi_plus", ("mi",), ("bonus",))
    # mi + 0.1 * boxes: 5 -> 0.5, 3 -> 0.6, 9 -> 0.3, 7 -> 0.3
    picked = select("mi_plus", _cands(), Budget("frames", 2), seed=0, round_index=1, options={"bonus": 0.1})
    assert picked.frame_id.tolist() == [3, 5]
    np.testing.assert_allclose(picked.score, [0.6, 0.5])
    with pytest.raises(AlworkError, match="unknown option 'weight'"):
        select("mi_plus", _cands(), Budget("frames", 2), seed=0, round_index=1, options={"weight": 1})


def test_broken_or_unknown_rules_are_one_line(rules):
    with pytest.raises(PluginError, match="column 'confidence' is not a stored score"):
        get_strategy("bad_column")
    with pytest.raises(PluginError, match="strategy 'not_a_rule' is a int, not a Strategy"):
        get_strategy("not_a_rule")
    with pytest.raises(PluginError, match="module 'myrules' has no attribute 'nothing'"):
        get_strategy("gone")
    last_builtin = list(STRATEGIES)[-1]  # the plug-ins follow every built-in rule
    with pytest.raises(AlworkError, match=rf"unknown strategy 'fewest'.*{last_builtin}, bad_column, fewest_boxes"):
        get_strategy("fewest")
    assert strategy_names()[-5:] == ["bad_column", "fewest_boxes", "gone", "mi_plus", "not_a_rule"]
    assert get_strategy("mi").column == "mi"  # a built-in is never shadowed


def test_round_help_lists_the_plugin_rules(rules, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")
    assert cli("round", "--help") == 0
    out = " ".join(capsys.readouterr().out.split())
    assert f"{list(STRATEGIES)[-1]}, bad_column, fewest_boxes, gone, mi_plus, not_a_rule" in out


def test_a_study_runs_a_plugin_rule_by_name(rules, tmp_path, monkeypatch):
    from alwork.study.design import load_study
    from alwork.study.run import run_study_config

    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    (rules / "minimal_backend.py").write_text(_doc_backend())
    config = tiny_config(tmp_path, '\n[backend]\nfactory = "minimal_backend:make_backend"\n'
                                   '[study]\nname = "plug"\nstrategies = ["random", "fewest_boxes"]\n'
                                   'seeds = [0]\nrounds = 1\nfull_reference = false\n')
    study, base = load_study(config)
    db = f"sqlite:///{tmp_path}/a.sqlite"
    lines = run_study_config(study, base, db, workers=1)
    assert [line.split(":")[0] for line in lines] == ["plug-fewest_boxes-s0", "plug-random-s0"]
    from alwork.pool import export_queries, open_db

    queries = export_queries(open_db(db), "plug-fewest_boxes-s0", 1, None)
    # The rule's stored score is -n_boxes: the two frames with the fewest boxes, fewest first.
    assert len(queries) == 2 and queries["score"].is_monotonic_decreasing


def _doc_backend() -> str:
    import re

    text = (Path(__file__).parents[2] / "docs" / "backends.md").read_text()
    section = text.split("## A complete minimal backend", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)
