"""Experiment tracking: a study's runs in MLflow, read from the database.

``[tracking]`` in a study config (``backend = "mlflow"``, ``tracking_uri`` default the
local folder ``mlruns/``, ``experiment`` the MLflow experiment, default ``"alwork"``)
makes ``alwork study`` mirror the study into MLflow when it has written its report:

- the study is one parent run (tag ``alwork.study``) holding the report's files
  (``report.md``, ``report.html``, ``paired.csv``, ``labels_saved.csv``) as artifacts;
- each experiment of the study is a child run (tag ``alwork.experiment``) with its stored
  config, flattened, as parameters, every finished round's metrics as steps whose step is
  the labels acquired so far on the study's budget axis (frames or boxes), and each
  round's selection table (``selections/round_<r>.csv``: rank, frame, score) as an
  artifact.

A lone experiment (``alwork init --config`` with ``[tracking]``, then ``alwork round`` /
``alwork run``) is mirrored the same way, one run per experiment without a parent, after
every round the command finishes (:func:`sync_experiment`, called by
:mod:`alwork.commands.pool` once the round has committed: the round itself knows nothing
of tracking). ``alwork init`` keeps the section beside the experiment's checkpoints
(``runs/<name>/tracking.json``, :func:`save_experiment_tracking`), so the later rounds,
which read no config file, mirror to the same place.

The database stays the source of truth: :func:`sync_study` finds the runs by their tags
and logs only the rounds they lack, so a study resumed after a crash, or synced twice,
has one run per experiment and one point per round. A tracker that cannot be reached (or
refuses a write) is warned about once and the study goes on: tracking never loses or
blocks a round.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import pandas as pd
from sqlalchemy import Engine, select

from alwork.config.load import from_dict, load_toml
from alwork.errors import AlworkError, ConfigError
from alwork.fileio import atomic_write

STUDY_TAG = "alwork.study"
EXPERIMENT_TAG = "alwork.experiment"
LAST_ROUND_TAG = "alwork.last_round"
REPORT_FILES = ("report.md", "report.html", "paired.csv", "labels_saved.csv")
TRACKING_FILE = "tracking.json"


@dataclass(frozen=True)
class TrackingConfig:
    """The ``[tracking]`` section: where runs are mirrored (``backend = "none"``: nowhere)."""

    backend: Literal["none", "mlflow"] = "none"
    tracking_uri: str = "mlruns"
    experiment: str = "alwork"


def load_tracking(path: str | Path) -> TrackingConfig:
    """The ``[tracking]`` section of a config file (defaults where it has none).

    Raises:
        ConfigError: a bad section, or ``backend = "mlflow"`` without MLflow installed
            (found here, before a study runs, not when it has finished).
    """
    return _checked(load_toml(path).get("tracking", {}), path, "tracking: must be a table")


def _checked(data: Any, path: str | Path, not_a_table: str) -> TrackingConfig:
    """``data`` (the section read from ``path``) as a checked :class:`TrackingConfig`;
    ``not_a_table`` is the error when it is not a mapping. MLflow must be importable
    when it is named."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: {not_a_table}")
    cfg = from_dict(TrackingConfig, data, f"{path}: tracking: ")
    if cfg.backend == "mlflow":
        _mlflow_client(f"{path}: ")
    return cfg


def _mlflow_client(where: str = "") -> Any:
    try:
        from mlflow.tracking import MlflowClient
    except ImportError:
        raise ConfigError(f"{where}tracking.backend = 'mlflow' needs MLflow: pip install -e '.[tracking]'") from None
    return MlflowClient


def metric_key(column: str) -> str:
    """A rounds-table column as an MLflow metric name: ``'test_urban f1@0.5'`` ->
    ``'test_urban/f1_at_0.5'`` (MLflow refuses ``@``)."""
    return column.replace(" ", "/").replace("@", "_at_")


def flat_params(config: dict[str, Any], prefix: str = "") -> dict[str, str]:
    """A nested config as ``section.key -> value`` strings (MLflow parameters are flat)."""
    out: dict[str, str] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flat_params(value, f"{name}."))
        else:
            out[name] = str(value)[:6000]
    return out


def _uri(uri: str) -> str:
    """A tracking URI; a bare folder (``mlruns``) becomes its absolute ``file:`` URI."""
    return uri if "://" in uri or uri.startswith("file:") else Path(uri).resolve().as_uri()


def _warn(message: str) -> None:
    print(message, file=sys.stderr)


def sync_study(engine: Engine, study: str, cfg: TrackingConfig, report_dir: str | Path | None = None,
               warn: Callable[[str], None] = _warn) -> list[str]:
    """Mirror ``study`` into the tracker ``cfg`` names; return the child runs' ids (empty
    when tracking is off or the tracker failed, which ``warn`` is told once).

    Raises:
        ConfigError: ``backend = "mlflow"`` without MLflow installed.
    """
    if cfg.backend == "none":
        return []
    client_class = _mlflow_client()
    from alwork.pool.db import transaction
    from alwork.study.tables import study_experiments

    try:
        with transaction(engine, read_only=True) as s:
            study_experiments(s, study)
    except AlworkError:
        return []  # nothing of the study in the database yet: nothing to mirror
    try:
        return _sync(_client(client_class, cfg), engine, study, cfg, report_dir)
    except Exception as exc:  # noqa: BLE001 - any tracker failure: the study's data is safe in the database
        warn(_failed(cfg, exc, "the study goes on, and its results are in the database"))
        return []


def _client(client_class: Any, cfg: TrackingConfig) -> Any:
    uri = _uri(cfg.tracking_uri)
    if uri.startswith("file:"):
        # MLflow 3 keeps its folder store behind this opt-out (its only switch is the
        # environment); the folder is what [tracking]'s default promises.
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    return client_class(tracking_uri=uri)


def _failed(cfg: TrackingConfig, exc: Exception, goes_on: str) -> str:
    return f"tracking: could not write to {cfg.tracking_uri} ({type(exc).__name__}: {exc}); {goes_on}"


def _find_run(client: Any, exp_id: str, tag: str, value: str) -> Any | None:
    found = client.search_runs([exp_id], filter_string=f"tags.`{tag}` = '{value}'", max_results=2)
    return found[0] if found else None


def _sync(client: Any, engine: Engine, study: str, cfg: TrackingConfig, report_dir: str | Path | None) -> list[str]:
    from alwork.pool.db import transaction
    from alwork.study.tables import rounds_table, study_experiments

    exp_id = _experiment_id(client, cfg)
    parent = _find_run(client, exp_id, STUDY_TAG, study) or client.create_run(
        exp_id, run_name=study, tags={STUDY_TAG: study})
    with transaction(engine, read_only=True) as s:
        table, exps = rounds_table(s, study), study_experiments(s, study)
    ids = [_sync_run(client, exp_id, engine, row, table, {"mlflow.parentRunId": parent.info.run_id})
           for row in exps.itertuples(index=False)]
    if report_dir is not None:
        for name in REPORT_FILES:
            if (Path(report_dir) / name).is_file():
                client.log_artifact(parent.info.run_id, str(Path(report_dir) / name))
    return ids


def _experiment_id(client: Any, cfg: TrackingConfig) -> str:
    exp = client.get_experiment_by_name(cfg.experiment)
    return exp.experiment_id if exp is not None else client.create_experiment(cfg.experiment)


def _sync_run(client: Any, exp_id: str, engine: Engine, row: Any, table: pd.DataFrame,
              tags: dict[str, str]) -> str:
    """Mirror one experiment (``row``: a row of :func:`~alwork.study.tables.study_experiments`)
    into its run, found by its tag or created with ``tags`` besides alwork's: the
    config as parameters once, then the done rounds of ``table`` the run lacks. Returns
    the run's id."""
    from mlflow.entities import Metric, RunTag

    from alwork.pool.db import transaction
    from alwork.study.tables import budget_axis, metric_columns, stored_config

    name = str(row.experiment)
    run = _find_run(client, exp_id, EXPERIMENT_TAG, name)
    if run is None:
        run = client.create_run(exp_id, run_name=name, tags={
            EXPERIMENT_TAG: name, "alwork.strategy": str(row.strategy), "alwork.seed": str(row.seed),
            LAST_ROUND_TAG: "-1", **tags})
    run_id = run.info.run_id
    if not run.data.params:  # also a run created by a sync cut short before its parameters
        with transaction(engine, read_only=True) as s:
            config = stored_config(s, name)
        for key, value in flat_params(config).items():
            client.log_param(run_id, key, value)
    last = int(client.get_run(run_id).data.tags.get(LAST_ROUND_TAG, "-1"))
    own = table[(table["experiment"] == name) & (table["status"] == "done") & (table["round"] > last)]
    axis, metrics = budget_axis(table), metric_columns(table)
    for values in own.to_dict("records"):
        step, now = int(values[axis]), int(time.time() * 1000)
        points = [Metric(metric_key(c), float(values[c]), now, step) for c in metrics if pd.notna(values[c])]
        points.append(Metric("labeled_frames", float(values["labeled_frames"]), now, step))
        _log_selection(client, engine, run_id, int(row.experiment_id), int(values["round"]))
        # The round's points and its "logged" mark in one batch: a sync cut short
        # between them would log the round twice on the next one.
        client.log_batch(run_id, metrics=points, tags=[RunTag(LAST_ROUND_TAG, str(int(values["round"])))])
    return run_id


def sync_experiment(engine: Engine, experiment: str, cfg: TrackingConfig,
                    warn: Callable[[str], None] = _warn) -> str | None:
    """Mirror the lone experiment ``experiment`` into its own run of the tracker ``cfg``
    names (no parent run); return the run's id, None when tracking is off or the
    tracker failed (which ``warn`` is told).

    Raises:
        ConfigError: ``backend = "mlflow"`` without MLflow installed.
    """
    if cfg.backend == "none":
        return None
    client_class = _mlflow_client()
    from alwork.pool.db import transaction
    from alwork.study.tables import experiment_row, rounds_table

    with transaction(engine, read_only=True) as s:
        exps = experiment_row(s, experiment)
        table = rounds_table(s, experiment, exps=exps)
    try:
        client = _client(client_class, cfg)
        return _sync_run(client, _experiment_id(client, cfg), engine, next(exps.itertuples(index=False)), table, {})
    except Exception as exc:  # noqa: BLE001 - any tracker failure: the round is committed in the database
        warn(_failed(cfg, exc, "the round is done and kept in the database"))
        return None


def warn_once(warn: Callable[[str], None] = _warn) -> Callable[[str], None]:
    """``warn`` that passes on only its first message: a command that runs several rounds
    against a tracker that is down says so once."""
    told: list[str] = []

    def once(message: str) -> None:
        if not told:
            told.append(message)
            warn(message)

    return once


def save_experiment_tracking(cfg: TrackingConfig, folder: Path) -> None:
    """Keep ``cfg`` in ``folder/tracking.json`` (the experiment's runs folder), where the
    experiment's later rounds find it (:func:`experiment_tracking`); ``backend = "none"``
    removes it."""
    path = folder / TRACKING_FILE
    if cfg.backend == "none":
        path.unlink(missing_ok=True)
        return
    # A folder store as its absolute URI: a round run from another working directory
    # writes to the store init named, not to a new one there.
    cfg = replace(cfg, tracking_uri=_uri(cfg.tracking_uri))
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(asdict(cfg), indent=2, sort_keys=True) + "\n")


def experiment_tracking(folder: Path) -> TrackingConfig:
    """The tracking :func:`save_experiment_tracking` kept in ``folder`` (none: off).

    Raises:
        ConfigError: the file is not a tracking section, or names MLflow and it is not installed.
    """
    path = folder / TRACKING_FILE
    if not path.is_file():
        return TrackingConfig()
    try:
        data = json.loads(path.read_text())
    except ValueError as exc:
        raise ConfigError(f"{path}: not JSON ({exc})") from None
    return _checked(data, path, "must be a JSON object")


def _log_selection(client: Any, engine: Engine, run_id: str, experiment_id: int, round_index: int) -> None:
    """Round ``round_index``'s selection table as the artifact ``selections/round_<r>.csv``."""
    from alwork.pool.db import transaction
    from alwork.pool.schema import Frame, Query, Round

    if round_index < 1:
        return
    with transaction(engine, read_only=True) as s:
        rows = s.execute(
            select(Query.rank, Frame.key, Query.score, Frame.drive_id)
            .join(Round, Round.id == Query.round_id).join(Frame, Frame.id == Query.frame_id)
            .where(Round.experiment_id == experiment_id, Round.round_index == round_index)
            .order_by(Query.rank)
        ).all()
    table = pd.DataFrame(rows, columns=["rank", "frame_key", "score", "drive_id"])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"round_{round_index}.csv"
        table.to_csv(path, index=False)
        client.log_artifact(run_id, str(path), artifact_path="selections")
