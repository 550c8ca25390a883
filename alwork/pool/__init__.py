"""The pool database and the acquisition round engine.

- ``db``: open the database (``open_db``), URL resolution, SQLite settings, schema checks.
- ``schema``: the tables.
- ``store``: experiments and frames (``create_experiment``, ``add_frames``, ``FrameRef``), each
  in the caller's session: ``with transaction(engine) as s: add_frames(s, name, rows)``.
- ``lock``: the experiment lock with its stale-lock rule.
- (the selection maths, ``Budget`` and the strategy registry are ``alwork.acquire.strategies``,
  which imports no database code.)
- ``selection``: the SQL side of selection (indexed top-k, loading candidates).
- ``backend``: the ``Backend`` protocol the detector implements, and its output checks.
- ``acquire``: labeling frames (acquisitions + split change in one transaction).
- ``plan``: what the next round does (``RoundPlan``), checked before any step writes.
- ``steps``: the steps of one round (score, select, label, train, evaluate, finish).
- ``rounds``: the round state machine (``run_round``, ``run_rounds``).
- ``labels``: export queries / import KITTI labels from people.
- ``report``: the ``alwork status`` table.

The package never imports the model: everything model-side goes through ``Backend``.
"""

from alwork.pool.backend import Backend
from alwork.pool.db import open_db, resolve_url, transaction
from alwork.pool.labels import ImportResult, count_kitti_boxes, export_queries, import_labels
from alwork.pool.lock import ExperimentLock, acquire_lock
from alwork.pool.report import STATUS_METRICS, status_table
from alwork.pool.plan import RoundPlan
from alwork.pool.rounds import RoundResult, run_round, run_rounds
from alwork.pool.store import verify_checkpoint
from alwork.pool.schema import ROUND_STATUSES, SCHEMA_VERSION
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.pool.store import FrameRef, add_frames, create_experiment, get_experiment, split_counts
from alwork.acquire.candidates import Candidates
from alwork.acquire.ranking import Selection
from alwork.acquire.strategies import STRATEGIES, get_strategy, select
from alwork.acquire.budget import Budget

__all__ = [
    "Backend",
    "Budget",
    "Candidates",
    "ExperimentLock",
    "FrameRef",
    "ImportResult",
    "ROUND_STATUSES",
    "RoundPlan",
    "RoundResult",
    "SCHEMA_VERSION",
    "SCORE_COLUMNS",
    "STATUS_METRICS",
    "STRATEGIES",
    "Selection",
    "acquire_lock",
    "add_frames",
    "count_kitti_boxes",
    "create_experiment",
    "export_queries",
    "get_experiment",
    "get_strategy",
    "import_labels",
    "open_db",
    "resolve_url",
    "run_round",
    "run_rounds",
    "select",
    "split_counts",
    "status_table",
    "transaction",
    "verify_checkpoint",
]
