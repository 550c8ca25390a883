"""TensorBoard tracking (alwork.study.tracking with ``backend = "tensorboard"``), read back
through TensorBoard's own reader: each experiment a run folder whose scalars are its
finished rounds at the labels acquired so far, its config as text; a resumed round or a
second sync leaves one value per step, also for a TensorBoard already watching; a folder
that cannot be written warns once and the rounds go on."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from alwork.commands.pool import _track, _tracking
from alwork.errors import ConfigError
from alwork.pool import transaction
from alwork.pool.schema import Experiment, Round
from alwork.study.event_files import EVENT_FILE, Step, event_file, write_run
from alwork.study.tables import experiment_row, metric_columns, rounds_table
from alwork.study.tracking import (
    TrackingConfig,
    describe,
    load_tracking,
    metric_key,
    save_experiment_tracking,
    sync_experiment,
    sync_study,
    warn_once,
)
from html_study import build_study
from plugin_helpers import cli, tiny_config

pytest.importorskip("tensorboard", reason="pip install -e '.[tracking]' for the tracking tests")
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

F1 = metric_key("test_urban f1@0.5")


def _read(folder: str | Path) -> EventAccumulator:
    acc = EventAccumulator(str(folder))
    acc.Reload()
    return acc


def _series(acc: EventAccumulator, tag: str) -> list[tuple[int, float]]:
    return [(e.step, e.value) for e in acc.Scalars(tag)]


def _set_status(engine, experiment: str, round_index: int, status: str) -> None:
    with transaction(engine) as s:
        exp_id = s.execute(select(Experiment.id).where(Experiment.name == experiment)).scalar_one()
        s.execute(select(Round).where(Round.experiment_id == exp_id, Round.round_index == round_index)
                  ).scalar_one().status = status


@pytest.fixture
def study(tmp_path):
    engine = build_study(tmp_path, seeds={"random": (0,), "mi": (0,)}, rounds=2, per_round=3)
    yield engine, TrackingConfig(backend="tensorboard", logdir=str(tmp_path / "tb"))
    engine.dispose()


def test_each_experiment_is_a_run_whose_scalars_are_its_rounds_in_the_database(study, tmp_path):
    engine, cfg = study
    folders = sync_study(engine, "pg", cfg)
    assert folders == [str(tmp_path / "tb" / n) for n in ("pg-random-s0", "pg-mi-s0", "pg-full-s0")]
    # What `alwork study` prints once it has synced.
    assert describe(cfg, "pg") == [f"tensorboard at {tmp_path / 'tb'} (tensorboard --logdir {tmp_path / 'tb'})"]
    with transaction(engine, read_only=True) as s:
        table = rounds_table(s, "pg")
    for name in ("pg-random-s0", "pg-mi-s0", "pg-full-s0"):
        acc = _read(tmp_path / "tb" / name)
        own = table[table["experiment"] == name]
        expected = {metric_key(c) for c in metric_columns(table) if own[c].notna().any()} | {"labeled_frames"}
        assert set(acc.Tags()["scalars"]) == expected
        for column in metric_columns(table):
            done = own[own[column].notna()]
            # The step is the labels acquired so far; TensorBoard keeps a scalar as float32.
            assert _series(acc, metric_key(column)) == [
                (int(r.acquired_frames), float(np.float32(r[column]))) for _, r in done.iterrows()]
    mi = _read(tmp_path / "tb" / "pg-mi-s0")
    # Rounds 0, 1, 2 at 0, 3, 6 acquired frames; mi's per-frame tp = min(2, 2 labels // 4).
    f1 = dict(_series(mi, F1))
    assert sorted(f1) == [0, 3, 6]
    assert f1[0] == 0.0 and f1[6] == pytest.approx(2 * 2 / (2 * 2 + 1 + 0))
    assert _series(mi, "labeled_frames") == [(0, 2.0), (3, 5.0), (6, 8.0)]
    (config,) = mi.Tensors("config")
    text = config.tensor_proto.string_val[0].decode()
    assert "| al.strategy | mi |" in text and "| seed | 0 |" in text
    with transaction(engine, read_only=True) as s:
        exp_id = s.execute(select(Experiment.id).where(Experiment.name == "pg-mi-s0")).scalar_one()
        times = s.execute(select(Round.finished, Round.started).where(Round.experiment_id == exp_id)
                          .order_by(Round.round_index)).all()
    # Stamped when the round finished (this hand-built study stores only when it started).
    assert [e.wall_time for e in mi.Scalars(F1)] == [(done or begun).timestamp() for done, begun in times]


def test_a_resumed_round_leaves_one_value_per_step_and_a_watching_tensorboard_sees_it_once(study, tmp_path):
    engine, cfg = study
    _set_status(engine, "pg-mi-s0", 2, "labeled")  # cut short after labeling: not done yet
    sync_study(engine, "pg", cfg)
    run = tmp_path / "tb" / "pg-mi-s0"
    watching = _read(run)  # a TensorBoard opened on the folder before the round finished
    assert [s for s, _ in _series(watching, F1)] == [0, 3]
    before = (run / EVENT_FILE).read_bytes()
    _set_status(engine, "pg-mi-s0", 2, "done")  # resumed: trained, evaluated, done
    sync_study(engine, "pg", cfg)
    after = (run / EVENT_FILE).read_bytes()
    sync_study(engine, "pg", cfg)  # and synced once more
    assert (run / EVENT_FILE).read_bytes() == after  # rebuilt from the database: the same bytes
    assert after.startswith(before) and len(after) > len(before)
    assert [p.name for p in run.iterdir()] == [EVENT_FILE]  # no second file, no temporary left
    watching.Reload()
    assert [s for s, _ in _series(watching, F1)] == [0, 3, 6]
    assert [s for s, _ in _series(_read(run), "labeled_frames")] == [0, 3, 6]


def test_the_file_is_built_under_a_name_tensorboard_does_not_read(tmp_path, monkeypatch):
    import os

    from tensorboard.backend.event_processing.io_wrapper import IsSummaryEventsFile

    renames: list[tuple[str, str]] = []
    real = os.replace

    def replace_(src, dst):
        renames.append((Path(src).name, Path(dst).name))
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace_)
    path = write_run(tmp_path / "run", event_file(0.0, {}, [Step(3, 1.0, {"b": 2.0, "a": 1.0})]))
    ((temporary, final),) = renames
    # A watching TensorBoard would read a half-written *tfevents* file as a second run file.
    assert final == EVENT_FILE and IsSummaryEventsFile(final) and not IsSummaryEventsFile(temporary)
    assert [(e.step, e.value) for e in _read(path.parent).Scalars("a")] == [(3, 1.0)]


def test_a_folder_that_cannot_be_written_warns_once_and_the_rounds_go_on(tmp_path):
    engine = build_study(tmp_path, seeds={"mi": (0,)}, rounds=2, per_round=3, full=False)
    (tmp_path / "taken").write_text("a file where the folder should be\n")
    cfg = TrackingConfig(backend="tensorboard", logdir=str(tmp_path / "taken"))
    warnings: list[str] = []
    warn = warn_once(warnings.append)
    for _ in range(2):  # two rounds of one `alwork run`
        _track(engine, "pg-mi-s0", cfg, warn)
    assert len(warnings) == 1 and str(tmp_path / "taken") in warnings[0] and "the round is done" in warnings[0]
    told: list[str] = []
    assert sync_study(engine, "pg", cfg, warn=told.append) == []
    assert len(told) == 1 and "the study goes on" in told[0]
    engine.dispose()


def test_a_lone_experiment_defaults_to_a_folder_beside_its_checkpoints(tmp_path, monkeypatch):
    engine = build_study(tmp_path, seeds={"mi": (0,)}, rounds=2, per_round=3, full=False)
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    folder = sync_experiment(engine, "pg-mi-s0", TrackingConfig(backend="tensorboard"))
    assert folder == str(tmp_path / "runs" / "pg-mi-s0" / "tensorboard" / "pg-mi-s0")
    assert [s for s, _ in _series(_read(folder), F1)] == [0, 3, 6]
    engine.dispose()


def test_both_trackers_at_once_each_get_every_round(study, tmp_path):
    pytest.importorskip("mlflow", reason="pip install -e '.[tracking]' for the tracking tests")
    from mlflow.tracking import MlflowClient

    engine, cfg = study
    both = replace(cfg, backend=("mlflow", "tensorboard"), tracking_uri=str(tmp_path / "mlruns"), experiment="t")
    written = sync_study(engine, "pg", both)
    assert written[3:] == [str(tmp_path / "tb" / n) for n in ("pg-random-s0", "pg-mi-s0", "pg-full-s0")]
    client = MlflowClient(tracking_uri=(tmp_path / "mlruns").resolve().as_uri())
    mlflow_f1 = {m.step: m.value for m in client.get_metric_history(written[1], F1)}
    tb_f1 = dict(_series(_read(tmp_path / "tb" / "pg-mi-s0"), F1))
    assert sorted(mlflow_f1) == sorted(tb_f1) == [0, 3, 6]
    assert tb_f1 == {step: float(np.float32(v)) for step, v in mlflow_f1.items()}


def test_the_section_takes_a_list_and_is_kept_for_the_later_rounds(tmp_path, monkeypatch):
    path = tmp_path / "c.toml"
    path.write_text('[tracking]\nbackend = ["mlflow", "tensorboard"]\nlogdir = "tb"\n')
    pytest.importorskip("mlflow", reason="pip install -e '.[tracking]' for the tracking tests")
    cfg = load_tracking(path)
    assert cfg.backends == ("mlflow", "tensorboard") and cfg.logdir == "tb"
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(tmp_path)
    save_experiment_tracking(cfg, tmp_path / "runs" / "e")
    kept = _tracking("e")  # what `alwork round e` reads, whatever directory it runs in
    assert kept.backends == ("mlflow", "tensorboard") and kept.logdir == str(tmp_path / "tb")
    path.write_text('[tracking]\nbackend = ["tensorboard", "wandb"]\n')
    with pytest.raises(ConfigError, match="tracking"):
        load_tracking(path)


def test_tensorboard_missing_is_refused_when_the_config_is_read(tmp_path, monkeypatch):
    import sys

    path = tmp_path / "c.toml"
    path.write_text('[tracking]\nbackend = "tensorboard"\n')
    monkeypatch.setitem(sys.modules, "tensorboard.summary.writer.record_writer", None)
    with pytest.raises(ConfigError, match=r"c.toml: tracking.backend = 'tensorboard' needs TensorBoard: pip"):
        load_tracking(path)


def _doc_backend() -> str:
    """docs/backends.md's complete minimal backend: rounds in well under a second."""
    import re

    text = (Path(__file__).parents[2] / "docs" / "backends.md").read_text()
    section = text.split("## A complete minimal backend", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_init_round_and_run_write_each_round_they_commit(tmp_path, monkeypatch, capsys):
    import shutil

    site = tmp_path / "site"
    site.mkdir()
    (site / "minimal_backend.py").write_text(_doc_backend())
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    config = tiny_config(tmp_path, '\n[backend]\nfactory = "minimal_backend:make_backend"\n'
                                   '[tracking]\nbackend = "tensorboard"\n')
    db = f"sqlite:///{tmp_path}/e.sqlite"
    run = tmp_path / "runs" / "e" / "tensorboard" / "e"
    assert cli("init", "e", "--config", config, "--db", db) == 0
    assert [s for s, _ in _series(_read(run), "labeled_frames")] == [0]
    shutil.rmtree(run.parent)
    run.parent.write_text("a file where the folder should be\n")
    capsys.readouterr()
    assert cli("round", "e", "--db", db) == 0  # the round is done whatever the tracker does
    (warning,) = [line for line in capsys.readouterr().err.splitlines() if line.startswith("tracking:")]
    assert str(run.parent) in warning and "the round is done" in warning
    run.parent.unlink()
    assert cli("run", "e", "--rounds", "2", "--db", db) == 0
    acc = _read(run)  # round 1, missed then, is rebuilt from the database with the others
    assert [s for s, _ in _series(acc, "labeled_frames")] == [0, 2, 4, 6]  # rounds 0 to 3, two frames each
    from alwork.pool import open_db

    engine = open_db(db)
    with transaction(engine, read_only=True) as s:
        table = rounds_table(s, "e", exps=experiment_row(s, "e"))
    assert _series(acc, "labeled_frames") == [(int(r.acquired_frames), float(r.labeled_frames))
                                              for _, r in table.iterrows()]
    engine.dispose()


def test_a_study_refused_before_its_database_shows_its_own_error_not_the_trackers(tmp_path, capsys):
    config = tiny_config(tmp_path, '[study]\nname = "big"\nstrategies = ["random"]\nseeds = [0]\nrounds = 9\n'
                                   '[tracking]\nbackend = "tensorboard"\n')
    assert cli("study", config, "--db", f"sqlite:///{tmp_path}/none.sqlite") == 1
    err = capsys.readouterr().err
    assert "need" in err and "pool frames" in err and "no alwork database" not in err
