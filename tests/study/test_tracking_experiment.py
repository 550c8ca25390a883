"""MLflow tracking of a lone experiment (alwork.study.tracking.sync_experiment, called by
``alwork init / round / run`` after each round) against MLflow's local file store: one run
per experiment with its config as parameters, each round's metrics as steps on the labels
axis and its selection table as an artifact; a round resumed after a crash, or a sync cut
short before its parameters, still gives one run; a tracker that is down warns once."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from alwork.commands.common import experiment_config
from alwork.commands.pool import _track, _tracking
from alwork.errors import ConfigError
from alwork.study.tracking import (
    EXPERIMENT_TAG,
    TrackingConfig,
    experiment_tracking,
    metric_key,
    save_experiment_tracking,
    sync_experiment,
    warn_once,
)
from html_study import build_study
from plugin_helpers import cli, tiny_config

mlflow = pytest.importorskip("mlflow", reason="pip install -e '.[tracking]' for the tracking tests")

NAME = "pg-mi-s0"  # a lone experiment: tracked alone, whatever its name looks like


@pytest.fixture
def lone(tmp_path):
    engine = build_study(tmp_path, seeds={"mi": (0,)}, rounds=2, per_round=3, full=False)
    cfg = TrackingConfig(backend="mlflow", tracking_uri=str(tmp_path / "mlruns"), experiment="lone")
    yield engine, cfg
    engine.dispose()


def _client(cfg: TrackingConfig):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=Path(cfg.tracking_uri).resolve().as_uri())


def _runs(cfg: TrackingConfig) -> list:
    client = _client(cfg)
    return client.search_runs([client.get_experiment_by_name(cfg.experiment).experiment_id])


def _set_status(engine, round_index: int, status: str) -> None:
    from sqlalchemy import select

    from alwork.pool import transaction
    from alwork.pool.schema import Round

    with transaction(engine) as s:
        s.execute(select(Round).where(Round.round_index == round_index)).scalar_one().status = status


def test_a_lone_experiment_is_one_run_with_every_round_as_a_step(lone):
    engine, cfg = lone
    run_id = sync_experiment(engine, NAME, cfg)
    (run,) = _runs(cfg)
    assert run.info.run_id == run_id and run.data.tags[EXPERIMENT_TAG] == NAME
    assert "mlflow.parentRunId" not in run.data.tags  # no study above it
    assert run.data.params["al.strategy"] == "mi" and run.data.params["seed"] == "0"
    client = _client(cfg)
    # Rounds 0, 1, 2 at 0, 3, 6 acquired frames; tp = min(2, 2 * labels // 4) of 2 vehicles, fp 1.
    f1 = {m.step: m.value for m in client.get_metric_history(run_id, metric_key("test_urban f1@0.5"))}
    assert sorted(f1) == [0, 3, 6]
    assert f1[0] == pytest.approx(0.0) and f1[3] == pytest.approx(2 * 1 / (2 * 1 + 1 + 1))
    assert [a.path for a in client.list_artifacts(run_id, "selections")] == ["selections/round_1.csv",
                                                                              "selections/round_2.csv"]
    local = client.download_artifacts(run_id, "selections/round_2.csv")
    # mi scores pool frame i as i: round 1 took 11, 10, 9, so round 2 starts at 8.
    assert open(local).read().splitlines()[1].startswith("1,pool_urban/000008,8.0")


def test_each_round_is_mirrored_once_and_a_resumed_round_lands_in_the_same_run(lone):
    engine, cfg = lone
    _set_status(engine, 2, "trained")  # the round was cut short after training
    first = sync_experiment(engine, NAME, cfg)
    client = _client(cfg)
    assert [m.step for m in client.get_metric_history(first, "labeled_frames")] == [0, 3]
    _set_status(engine, 2, "done")  # resumed and finished
    assert sync_experiment(engine, NAME, cfg) == first
    assert sync_experiment(engine, NAME, cfg) == first  # a second sync adds nothing
    assert len(_runs(cfg)) == 1
    assert sorted(m.step for m in client.get_metric_history(first, "labeled_frames")) == [0, 3, 6]


def test_a_run_created_by_a_sync_cut_short_gets_its_parameters_and_no_twin(lone):
    engine, cfg = lone
    client = _client(cfg)
    exp_id = client.create_experiment(cfg.experiment)
    bare = client.create_run(exp_id, tags={EXPERIMENT_TAG: NAME, "alwork.last_round": "-1"}).info.run_id
    assert sync_experiment(engine, NAME, cfg) == bare
    (run,) = _runs(cfg)
    assert run.data.params["al.strategy"] == "mi"


def test_a_tracker_that_is_down_warns_once_and_the_rounds_go_on(lone, monkeypatch):
    engine, _ = lone
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "2")
    warnings: list[str] = []
    warn = warn_once(warnings.append)
    down = TrackingConfig(backend="mlflow", tracking_uri="http://127.0.0.1:9")
    for _ in range(2):  # two rounds of one `alwork run`
        _track(engine, NAME, down, warn)
    assert len(warnings) == 1 and "http://127.0.0.1:9" in warnings[0] and "the round is done" in warnings[0]


def test_init_keeps_the_section_where_the_later_rounds_find_it(lone, tmp_path, monkeypatch):
    engine, cfg = lone
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    assert _tracking(NAME) == TrackingConfig()  # an experiment begun without [tracking]: off
    save_experiment_tracking(cfg, tmp_path / "runs" / NAME)
    # The folder kept as its absolute URI, whatever directory the next round runs in.
    assert _tracking(NAME) == replace(cfg, tracking_uri=Path(cfg.tracking_uri).resolve().as_uri())
    _track(engine, NAME, _tracking(NAME))  # what `alwork round` does once the round committed
    assert len(_runs(cfg)) == 1
    save_experiment_tracking(TrackingConfig(), tmp_path / "runs" / NAME)
    assert _tracking(NAME) == TrackingConfig()
    (tmp_path / "runs" / NAME / "tracking.json").write_text('{"backend": "wandb"}')
    with pytest.raises(ConfigError, match="tracking.json: tracking: backend"):
        experiment_tracking(tmp_path / "runs" / NAME)


def test_an_experiment_config_may_carry_a_tracking_section(tmp_path):
    path = tmp_path / "e.toml"
    path.write_text('seed = 3\n\n[tracking]\nbackend = "mlflow"\ntracking_uri = "elsewhere"\n')
    assert experiment_config(path).seed == 3  # [tracking] is where rounds are mirrored, not a setting


def _doc_backend() -> str:
    """docs/backends.md's complete minimal backend: rounds in well under a second."""
    import re

    text = (Path(__file__).parents[2] / "docs" / "backends.md").read_text()
    section = text.split("## A complete minimal backend", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_init_round_and_run_mirror_each_round_they_commit(tmp_path, monkeypatch):
    site = tmp_path / "site"
    site.mkdir()
    (site / "minimal_backend.py").write_text(_doc_backend())
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(tmp_path)  # the relative tracking_uri is init's working directory's
    config = tiny_config(tmp_path, '\n[backend]\nfactory = "minimal_backend:make_backend"\n'
                                   '[tracking]\nbackend = "mlflow"\ntracking_uri = "mlruns"\nexperiment = "cli"\n')
    db = f"sqlite:///{tmp_path}/e.sqlite"
    cfg = TrackingConfig(backend="mlflow", tracking_uri=str(tmp_path / "mlruns"), experiment="cli")
    assert cli("init", "e", "--config", config, "--db", db) == 0
    (run,) = _runs(cfg)
    assert run.data.params["al.batch_frames"] == "2"
    monkeypatch.chdir(site)  # a later round run elsewhere writes to the same store
    assert cli("round", "e", "--db", db) == 0
    assert cli("run", "e", "--rounds", "2", "--db", db) == 0
    (again,) = _runs(cfg)
    history = _client(cfg).get_metric_history(again.info.run_id, "labeled_frames")
    assert sorted(m.step for m in history) == [0, 2, 4, 6]  # rounds 0 to 3, two frames each
    assert again.info.run_id == run.info.run_id
