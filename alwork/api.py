"""What a plug-in may rely on: the public surface for a backend or a strategy of one's own.

Everything a package outside alwork needs is importable from here, and only this module's
names are promised to stay (``docs/backends.md`` walks through a complete backend):

- a backend factory receives a :class:`BackendContext` and returns an object with the
  four methods of :class:`Backend` (``score``, ``train``, ``planned_steps``, ``evaluate``);
- ``score`` returns one row per :class:`FrameRef` it was given: ``frame_id``
  (:attr:`FrameRef.id`), ``n_detections`` (an integer >= 0), any of :data:`SCORE_COLUMNS`
  in the units of :data:`SCORE_UNITS` (a score the model cannot give: NaN or left out,
  stored as NULL), and optionally ``feature`` (a 1-D float vector per frame);
- ``planned_steps`` returns the optimiser steps ``train`` will take, or None when the
  backend cannot know (the round then stores no step count);
- ``evaluate`` returns an :class:`Evaluation`: ``Evaluation({metric: value})``, or with a
  per-frame counts table as its second field;
- a strategy is a :class:`Strategy` (or a bare function) with the built-in rules'
  signature ``select(candidates, budget, context) -> Selection``; see
  :mod:`alwork.acquire.strategies` for the rules a selection obeys.

:data:`DETERMINISM` states the contract the round engine's crash recovery depends on.
"""

from __future__ import annotations

from alwork.acquire.plugins import STRATEGY_GROUP
from alwork.backends.plugins import BACKEND_GROUP, BackendContext
from alwork.pool.backend import Backend, Evaluation
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.pool.store import FrameRef
from alwork.seeding import derive_seed, numpy_rng
from alwork.acquire.candidates import Candidates
from alwork.acquire.ranking import SelectContext, Selection, drive_cap, fill_in_order, rank_order, select_by_score
from alwork.acquire.strategies import Strategy
from alwork.acquire.budget import Budget

SCORE_UNITS: dict[str, str] = {
    "se": "nats",  # Shannon entropy of the MC-mean class probabilities
    "mi": "nats",  # mutual information (epistemic)
    "tv": "m^2",  # total variance of the MC box-corner samples
    "aleatoric": "m^2",  # the model's own spatial variance
    "softmax_entropy": "nats",  # entropy of one deterministic pass
}
"""Unit of each stored score column (:data:`SCORE_COLUMNS`). Higher means more uncertain:
the column strategies rank by it descending."""

REQUIRED_SCORE_COLUMNS = ("frame_id", "n_detections")
"""Columns every ``Backend.score`` table must hold."""

DETERMINISM = (
    "train(labeled, init_checkpoint, round_index) must write the same checkpoint for the "
    "same arguments: a crashed round trains again, and a study compares rules that share "
    "round 0. Derive every random stream from BackendContext.seed and the round index "
    "(alwork.api.derive_seed / numpy_rng), never from global state. score and evaluate "
    "must be functions of the checkpoint and the frames alone (a resumed round scores "
    "only the frames it has not stored yet)."
)
"""The determinism contract a backend keeps."""

__all__ = [
    "BACKEND_GROUP",
    "DETERMINISM",
    "REQUIRED_SCORE_COLUMNS",
    "SCORE_COLUMNS",
    "SCORE_UNITS",
    "STRATEGY_GROUP",
    "Backend",
    "BackendContext",
    "Budget",
    "Candidates",
    "Evaluation",
    "FrameRef",
    "SelectContext",
    "Selection",
    "Strategy",
    "derive_seed",
    "drive_cap",
    "fill_in_order",
    "numpy_rng",
    "rank_order",
    "select_by_score",
]
