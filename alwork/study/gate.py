"""The gate a strategy's score passes before a study reads its result as a verdict.

A rule whose score does not rank the round-0 model's errors (frame-level Spearman between
the score and the frame's false positives + false negatives at 3D IoU 0.5, below
:data:`MIN_SPEARMAN`) selects frames no better informed than random does, so its tie with
random says nothing about active learning; the report says so next to it.
"""

from __future__ import annotations

import math

__all__ = ["MIN_SPEARMAN", "NOT_RANKING", "gate_sentence"]

MIN_SPEARMAN = 0.2
NOT_RANKING = "this score does not rank the model's errors"


def gate_sentence(spearman_frame_errors: float, threshold: float = MIN_SPEARMAN) -> str | None:
    """:data:`NOT_RANKING` when the strategy's frame-level Spearman on the round-0 model
    is below ``threshold`` (or was not measured: NaN), else None (the score passes).

    A score that cannot be measured has shown nothing, so it is reported as failing."""
    if spearman_frame_errors is None or math.isnan(float(spearman_frame_errors)):
        return NOT_RANKING
    return NOT_RANKING if float(spearman_frame_errors) < threshold else None
