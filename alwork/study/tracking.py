"""Experiment tracking: a study's runs in MLflow and as TensorBoard event files, read
from the database.

``[tracking]`` in a study config (``backend = "mlflow"``, ``"tensorboard"`` or both as a
list; ``tracking_uri`` MLflow's store, default the local folder ``mlruns/``;
``experiment`` the MLflow experiment, default ``"alwork"``; ``logdir`` TensorBoard's
folder, default ``runs/<study or experiment>/tensorboard``) makes ``alwork study`` mirror
the study when it has written its report. In MLflow:

- the study is one parent run (tag ``alwork.study``) holding the report's files
  (``report.md``, ``report.html``, ``paired.csv``, ``labels_saved.csv``) as artifacts;
- each experiment of the study is a child run (tag ``alwork.experiment``) with its stored
  config, flattened, as parameters, every finished round's metrics as steps whose step is
  the labels acquired so far on the study's budget axis (frames or boxes), and each
  round's selection table (``selections/round_<r>.csv``: rank, frame, score) as an
  artifact.

In TensorBoard each experiment is a run folder ``<logdir>/<experiment>`` with its stored
config as a text (tag ``config``) and every finished round's metrics as scalars, under
MLflow's names and steps; the folder's one event file is rebuilt from the database at
every sync (:mod:`alwork.study.event_files`).

A lone experiment (``alwork init --config`` with ``[tracking]``, then ``alwork round`` /
``alwork run``) is mirrored the same way, one run per experiment without a parent, after
every round the command finishes (:func:`sync_experiment`, called by
:mod:`alwork.commands.pool` once the round has committed: the round itself knows nothing
of tracking). ``alwork init`` keeps the section beside the experiment's checkpoints
(``runs/<name>/tracking.json``, :func:`save_experiment_tracking`), so the later rounds,
which read no config file, mirror to the same place.

The database stays the source of truth: :func:`sync_study` finds the MLflow runs by their
tags and logs only the rounds they lack, and rewrites each event file whole, so a study
resumed after a crash, or synced twice, has one run per experiment and one point per
round. A tracker that cannot be reached (or refuses a write) is warned about once and
the study goes on: tracking never loses or blocks a round.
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
from sqlalchemy.orm import Session

from alwork.config.load import from_dict, load_toml
from alwork.errors import AlworkError, ConfigError
from alwork.fileio import atomic_write
from alwork.names import runs_dir

STUDY_TAG = "alwork.study"
EXPERIMENT_TAG = "alwork.experiment"
LAST_ROUND_TAG = "alwork.last_round"
REPORT_FILES = ("report.md", "report.html", "paired.csv", "labels_saved.csv")
TRACKING_FILE = "tracking.json"
CONFIG_TEXT = "config"  # the TensorBoard text tag of a run's stored config

Backend = Literal["none", "mlflow", "tensorboard"]


@dataclass(frozen=True)
class TrackingConfig:
    """The ``[tracking]`` section: where runs are mirrored (``backend = "none"``: nowhere;
    a list names several trackers). ``tracking_uri`` and ``experiment`` are MLflow's,
    ``logdir`` TensorBoard's (empty: ``runs/<study or experiment>/tensorboard``)."""

    backend: Backend | tuple[Backend, ...] = "none"
    tracking_uri: str = "mlruns"
    experiment: str = "alwork"
    logdir: str = ""

    @property
    def backends(self) -> tuple[str, ...]:
        """The trackers named, in order, each once (empty: tracking is off)."""
        named = (self.backend,) if isinstance(self.backend, str) else self.backend
        return tuple(dict.fromkeys(b for b in named if b != "none"))


def load_tracking(path: str | Path) -> TrackingConfig:
    """The ``[tracking]`` section of a config file (defaults where it has none).

    Raises:
        ConfigError: a bad section, or ``backend = "mlflow"`` without MLflow installed
            (found here, before a study runs, not when it has finished).
    """
    return _checked(load_toml(path).get("tracking", {}), path, "tracking: must be a table")


def _checked(data: Any, path: str | Path, not_a_table: str) -> TrackingConfig:
    """``data`` (the section read from ``path``) as a checked :class:`TrackingConfig`;
    ``not_a_table`` is the error when it is not a mapping. A tracker named must be
    importable."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: {not_a_table}")
    cfg = from_dict(TrackingConfig, data, f"{path}: tracking: ")
    _require(cfg, f"{path}: ")
    return cfg


def _require(cfg: TrackingConfig, where: str = "") -> None:
    """Refuse a tracker ``cfg`` names that is not installed (a ConfigError naming ``where``)."""
    if "mlflow" in cfg.backends:
        _mlflow_client(where)
    if "tensorboard" in cfg.backends:
        _require_tensorboard(where)


def _mlflow_client(where: str = "") -> Any:
    try:
        from mlflow.tracking import MlflowClient
    except ImportError:
        raise ConfigError(f"{where}tracking.backend = 'mlflow' needs MLflow: pip install -e '.[tracking]'") from None
    return MlflowClient


def _require_tensorboard(where: str = "") -> None:
    try:
        import tensorboard.summary.writer.record_writer  # noqa: F401 - only whether it imports
    except ImportError:
        raise ConfigError(f"{where}tracking.backend = 'tensorboard' needs TensorBoard: "
                          "pip install -e '.[tracking]'") from None


def describe(cfg: TrackingConfig, name: str) -> list[str]:
    """Where ``cfg`` mirrors the study or experiment ``name``, one line per tracker."""
    out = []
    for backend in cfg.backends:
        if backend == "mlflow":
            out.append(f"mlflow at {cfg.tracking_uri} (experiment {cfg.experiment})")
        else:
            out.append(f"tensorboard at {logdir(cfg, name)} (tensorboard --logdir {logdir(cfg, name)})")
    return out


def logdir(cfg: TrackingConfig, name: str) -> Path:
    """TensorBoard's folder for the study or experiment ``name``: ``cfg.logdir``, or
    ``runs/<name>/tensorboard`` beside its checkpoints."""
    return Path(cfg.logdir) if cfg.logdir else runs_dir(name) / "tensorboard"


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
    """Mirror ``study`` into each tracker ``cfg`` names; return what was written, in the
    order of ``cfg.backends``: MLflow's child runs' ids, TensorBoard's run folders. Empty
    when tracking is off; a tracker that failed adds nothing and ``warn`` is told once.

    Raises:
        ConfigError: a tracker named that is not installed.
    """
    if not cfg.backends:
        return []
    _require(cfg)
    from alwork.pool.db import transaction
    from alwork.study.tables import rounds_table, study_experiments

    try:
        with transaction(engine, read_only=True) as s:
            study_experiments(s, study)
    except AlworkError:
        return []  # nothing of the study in the database yet: nothing to mirror
    written: list[str] = []
    for backend in cfg.backends:
        try:
            if backend == "mlflow":
                written += _sync(_client(_mlflow_client(), cfg), engine, study, cfg, report_dir)
            else:
                folder = logdir(cfg, study)
                with transaction(engine, read_only=True) as s:
                    table = rounds_table(s, study)
                    written += [_sync_events(s, folder, row, table)
                                for row in study_experiments(s, study).itertuples(index=False)]
        except Exception as exc:  # noqa: BLE001 - any tracker failure: the study's data is safe in the database
            warn(_failed(_target(cfg, backend, study), exc, "the study goes on, and its results are in the database"))
    return written


def _client(client_class: Any, cfg: TrackingConfig) -> Any:
    uri = _uri(cfg.tracking_uri)
    if uri.startswith("file:"):
        # MLflow 3 keeps its folder store behind this opt-out (its only switch is the
        # environment); the folder is what [tracking]'s default promises.
        os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    return client_class(tracking_uri=uri)


def _failed(target: str, exc: Exception, goes_on: str) -> str:
    return f"tracking: could not write to {target} ({type(exc).__name__}: {exc}); {goes_on}"


def _target(cfg: TrackingConfig, backend: str, name: str) -> str:
    return cfg.tracking_uri if backend == "mlflow" else str(logdir(cfg, name))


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
        points = [Metric(key, value, now, step) for key, value in round_values(values, metrics).items()]
        _log_selection(client, engine, run_id, int(row.experiment_id), int(values["round"]))
        # The round's points and its "logged" mark in one batch: a sync cut short
        # between them would log the round twice on the next one.
        client.log_batch(run_id, metrics=points, tags=[RunTag(LAST_ROUND_TAG, str(int(values["round"])))])
    return run_id


def round_values(values: dict[str, Any], metrics: list[str]) -> dict[str, float]:
    """A rounds-table row's points: each metric of ``metrics`` it has (under
    :func:`metric_key`), then ``labeled_frames``."""
    points = {metric_key(c): float(values[c]) for c in metrics if pd.notna(values[c])}
    points["labeled_frames"] = float(values["labeled_frames"])
    return points


def _sync_events(s: Session, folder: Path, row: Any, table: pd.DataFrame) -> str:
    """Rewrite the TensorBoard run ``folder/<experiment>`` of one experiment (``row``: a
    row of :func:`~alwork.study.tables.study_experiments`) from the database: its stored
    config as text, then each done round of ``table`` as scalars at the labels acquired
    so far, stamped when the round finished. Returns the run folder."""
    from alwork.markdown import markdown_table
    from alwork.study.event_files import Step, event_file, write_run
    from alwork.study.tables import budget_axis, metric_columns, stored_config

    name = str(row.experiment)
    created, finished = _round_times(s, int(row.experiment_id))
    own = table[(table["experiment"] == name) & (table["status"] == "done")]
    axis, metrics = budget_axis(table), metric_columns(table)
    steps = [Step(int(v[axis]), finished.get(int(v["round"]), created), round_values(v, metrics))
             for v in own.to_dict("records")]
    params = pd.DataFrame(list(flat_params(stored_config(s, name)).items()), columns=["key", "value"])
    write_run(folder / name, event_file(created, {CONFIG_TEXT: markdown_table(params)}, steps))
    return str(folder / name)


def _round_times(s: Session, experiment_id: int) -> tuple[float, dict[int, float]]:
    """When the experiment was created and when each of its rounds finished (started,
    for one not finished), in seconds since the epoch: the event files' wall times, read
    from the database so that a rewrite gives the same bytes."""
    from alwork.pool.schema import Experiment, Round

    created = s.execute(select(Experiment.created).where(Experiment.id == experiment_id)).scalar_one()
    rows = s.execute(select(Round.round_index, Round.finished, Round.started)
                     .where(Round.experiment_id == experiment_id)).all()
    return created.timestamp(), {int(r): (done or begun).timestamp() for r, done, begun in rows}


def sync_experiment(engine: Engine, experiment: str, cfg: TrackingConfig,
                    warn: Callable[[str], None] = _warn) -> str | None:
    """Mirror the lone experiment ``experiment`` into its own run of each tracker ``cfg``
    names (no parent run); return the MLflow run's id (with TensorBoard alone, or MLflow
    failed, the TensorBoard run folder), None when tracking is off or every tracker
    failed (``warn`` is told of each failure).

    Raises:
        ConfigError: a tracker named that is not installed.
    """
    if not cfg.backends:
        return None
    _require(cfg)
    from alwork.pool.db import transaction
    from alwork.study.tables import experiment_row, rounds_table

    with transaction(engine, read_only=True) as s:
        exps = experiment_row(s, experiment)
        table = rounds_table(s, experiment, exps=exps)
    row = next(exps.itertuples(index=False))
    written: dict[str, str] = {}
    for backend in cfg.backends:
        try:
            if backend == "mlflow":
                client = _client(_mlflow_client(), cfg)
                written[backend] = _sync_run(client, _experiment_id(client, cfg), engine, row, table, {})
            else:
                with transaction(engine, read_only=True) as s:
                    written[backend] = _sync_events(s, logdir(cfg, experiment), row, table)
        except Exception as exc:  # noqa: BLE001 - any tracker failure: the round is committed in the database
            warn(_failed(_target(cfg, backend, experiment), exc, "the round is done and kept in the database"))
    return written.get("mlflow", written.get("tensorboard"))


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
    if not cfg.backends:
        path.unlink(missing_ok=True)
        return
    # A folder store (and TensorBoard's folder) absolute: a round run from another
    # working directory writes where init named, not to a new folder there.
    cfg = replace(cfg, tracking_uri=_uri(cfg.tracking_uri),
                  logdir=str(Path(cfg.logdir).resolve()) if cfg.logdir else "")
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(asdict(cfg), indent=2, sort_keys=True) + "\n")


def experiment_tracking(folder: Path) -> TrackingConfig:
    """The tracking :func:`save_experiment_tracking` kept in ``folder`` (none: off).

    Raises:
        ConfigError: the file is not a tracking section, or names a tracker that is not installed.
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
