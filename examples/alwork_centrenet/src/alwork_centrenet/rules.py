"""An acquisition rule of the example's own: mutual information per box to label.

A frame's MI says how much the model would learn from it; its boxes say what labeling it
costs. Ranking by ``mi / max(1, n_boxes)`` spends a box budget where each box buys the
most uncertainty (a frame of unknown box count, -1, counts as one box). Pure: a function
of the candidates, the budget and the options (``max_per_drive``) alone.
"""

from __future__ import annotations

import numpy as np

from alwork.api import Budget, Candidates, SelectContext, Selection, Strategy, drive_cap, select_by_score


def mi_per_box(cands: Candidates, budget: Budget, ctx: SelectContext) -> Selection:
    boxes = np.maximum(cands.n_boxes, 1).astype(np.float64)
    return select_by_score(cands, cands.column("mi") / boxes, budget, drive_cap(ctx.options))


MI_PER_BOX = Strategy("mi_per_box", mi_per_box, "mutual information per box to label", needs=("mi",))
