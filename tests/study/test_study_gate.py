"""The study report's gate on a strategy's frame-level Spearman."""

from __future__ import annotations

from alwork.study.gate import MIN_SPEARMAN, NOT_RANKING, gate_sentence


def test_a_score_below_the_bar_is_flagged_and_one_at_it_passes():
    assert NOT_RANKING == "this score does not rank the model's errors"
    assert gate_sentence(0.19) == NOT_RANKING
    assert gate_sentence(-0.5) == NOT_RANKING
    assert gate_sentence(MIN_SPEARMAN) is None  # 0.2 itself passes: "below 0.2" fails
    assert gate_sentence(0.45) is None
    assert gate_sentence(float("nan")) == NOT_RANKING
    assert gate_sentence(0.3, threshold=0.4) == NOT_RANKING
