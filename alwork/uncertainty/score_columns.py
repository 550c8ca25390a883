"""The names of the per-frame scores a round stores for every pool frame.

One score per heuristic (:class:`alwork.uncertainty.frame_scores.FrameScores` lists their
units): the pool's score table has one column of each name, a strategy with a ``column``
ranks by one of them, and a hybrid's shortlist may rank by any. A tuple of names only, so
that the selection rules can check a name without importing torch or the database.
"""

SCORE_COLUMNS: tuple[str, ...] = ("se", "mi", "tv", "aleatoric", "softmax_entropy", "miss_mass", "ens_mi",
                                  "ens_entropy", "mi_fused")
