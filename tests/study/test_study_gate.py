"""The study report's gate on a strategy's frame-level Spearman."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
from sqlalchemy import select

from alwork.config.load import to_dict
from alwork.config.settings import load_settings
from alwork.pool import transaction
from alwork.pool.schema import Experiment
from alwork.study.gate import (
    ESTIMATOR_TABLE,
    MIN_SPEARMAN,
    NOT_RANKING,
    gate_sentence,
    gated_score,
    read_gates,
    study_gates,
)
from alwork.study.html_report import read_page_data
from alwork.study.report import write_report
from alwork.study.tables import study_experiments
from html_study import build_study


def test_a_score_below_the_bar_is_flagged_and_one_at_it_passes():
    assert NOT_RANKING == "this score does not rank the model's errors"
    assert gate_sentence(0.19) == NOT_RANKING
    assert gate_sentence(-0.5) == NOT_RANKING
    assert gate_sentence(MIN_SPEARMAN) is None  # 0.2 itself passes: "below 0.2" fails
    assert gate_sentence(0.45) is None
    assert gate_sentence(float("nan")) == NOT_RANKING
    assert gate_sentence(0.3, threshold=0.4) == NOT_RANKING


# The study report's gate: which rules are gated, where their Spearman comes from, and
# that both reports print it beside the verdicts. The synthetic studies are
# tests/html_study.py's (random and mi on seeds 0-2, 4 urban test frames each).

ESTIMATORS = ESTIMATOR_TABLE.parent / "config.toml"


def _set_configs(engine, config: dict) -> None:
    """Every experiment of the study stores ``config`` (its own strategy and seed kept)."""
    with transaction(engine) as s:
        for exp in s.execute(select(Experiment)).scalars():
            exp.config = {**config, "seed": exp.config["seed"], "al": {"strategy": exp.config["al"]["strategy"]}}


def _gates(engine, study: str = "pg", **kwargs):
    """:func:`study_gates` of ``study``, read in one read-only transaction as a report reads it."""
    with transaction(engine, read_only=True) as s:
        return study_gates(s, study_experiments(s, study), **kwargs)


def _estimator_config(**scoring) -> dict:
    """The estimator table's config resolved and stored as `alwork init` stores one."""
    config = json.loads(json.dumps(to_dict(load_settings(ESTIMATORS))))
    return {**config, "scoring": {**config["scoring"], **scoring}}


def test_only_rules_that_rank_by_one_stored_score_are_gated():
    assert gated_score("mi") == "mi"
    assert gated_score("entropy") == "se"  # the strategy's name is not its column's
    assert gated_score("mc_mi_fused") == "mi_fused"
    assert gated_score("mi_cap2") == "mi"  # a drive cap changes the picks, not the score
    assert gated_score("softmax_entropy") == "softmax_entropy"
    for rule in ("random", "random_aa", "random_drive", "count", "mi_tv", "mi_diverse", "hybrid", "coreset",
                 "typicality", "full"):
        assert gated_score(rule) is None, rule


def test_the_table_gives_the_row_of_the_studys_own_design(tmp_path):
    engine = build_study(tmp_path, seeds={"random": (0,), "mi": (0,), "miss_mass": (0,), "entropy": (0,)},
                         full=False)
    table = pd.read_csv(ESTIMATOR_TABLE)
    paper = table[table["setting"].str.startswith("paper")].set_index("score")["spearman_frame_errors"]
    _set_configs(engine, _estimator_config())  # 20 passes: the paper design
    gates = {g.strategy: g for g in _gates(engine)}
    assert sorted(gates) == ["entropy", "mi", "miss_mass"]  # random is not gated
    assert gates["mi"].spearman == paper["mi"] and gates["mi"].sentence is None
    assert gates["entropy"].spearman == paper["se"] and gates["entropy"].score == "se"
    assert gates["miss_mass"].spearman == pytest.approx(0.0078)
    assert gates["miss_mass"].sentence == NOT_RANKING  # 0.0078 < 0.2
    assert "estimators.csv, mc_dropout `paper" in gates["mi"].source
    assert "stores no round-0 scores of test frames" in gates["mi"].source
    # 10 passes (the demo's): only MI was measured at 10 passes.
    _set_configs(engine, _estimator_config(mc_samples=10))
    gates = {g.strategy: g for g in _gates(engine)}
    assert gates["mi"].spearman == pytest.approx(0.2794) and "`10 passes`" in gates["mi"].source
    assert math.isnan(gates["entropy"].spearman) and gates["entropy"].sentence == NOT_RANKING
    assert "no `se` row for this study's [uncertainty] design" in gates["entropy"].source
    engine.dispose()


def test_a_study_unlike_the_table_is_not_measured_and_says_which_setting_differs(tmp_path):
    engine = build_study(tmp_path, seeds={"random": (0,), "mi": (0,)}, full=False)
    config = _estimator_config()
    _set_configs(engine, {**config, "train": {**config["train"], "steps": 200}})
    (gate,) = _gates(engine)
    assert math.isnan(gate.spearman) and gate.sentence == NOT_RANKING
    assert "train.steps: 200 vs 300" in gate.source
    assert "gate: not measured" in gate.words()
    engine.dispose()


def test_both_reports_print_the_gate_beside_the_verdict(tmp_path):
    engine = build_study(tmp_path, seeds={"random": (0, 1, 2), "mi": (0, 1, 2)}, full=False)
    _set_configs(engine, _estimator_config(mc_samples=10))
    out = tmp_path / "out"
    write_report(engine, "pg", out, html=True, detect_top=0)
    gate = "gate: Spearman 0.279 on the round-0 model (estimators.csv, mc_dropout `10 passes`"
    lines = (out / "report.md").read_text().splitlines()
    mi = [line for line in lines if line.startswith("- mi vs random")]
    assert mi and all(gate in line and line.endswith("the score ranks the errors") for line in mi)
    assert "| mi | mi | 0.279 |" in "\n".join(lines)
    page = read_page_data((out / "report.html").read_text())
    assert f"f1@0.5: {mi[0][2:]}" in page["verdicts"]  # the same sentence, from the same code
    assert page["tables"]["gate"]["display"] == [["mi", "mi", "0.279", gate.split(" (", 1)[1].rstrip("`") + "`"
                                                  + "; no gate_scores.csv: no round-0 checkpoint of seeds 0, 1, 2 is on disk",
                                                  "passes"]]
    assert pd.read_csv(out / "gate.csv")["spearman"].tolist() == [pytest.approx(0.2794)]
    (back,) = read_gates(out / "gate.csv")  # what `alwork study` prints beside its verdicts
    assert mi[0].endswith(back.words())
    engine.dispose()
