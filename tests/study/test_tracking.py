"""MLflow tracking (alwork.study.tracking) against MLflow's local file store, read back through
MLflow's own client: one parent run per study, one child per experiment, its config as
parameters and each round's metrics as steps on the labels axis; a second sync (a study
resumed after a crash) adds nothing; an unreachable tracker warns once."""

from __future__ import annotations

from pathlib import Path

import pytest

from alwork.errors import ConfigError
from alwork.study.tracking import TrackingConfig, load_tracking, metric_key, sync_study
from html_study import build_study

mlflow = pytest.importorskip("mlflow", reason="pip install -e '.[tracking]' for the tracking tests")


@pytest.fixture
def tracked(tmp_path):
    engine = build_study(tmp_path, seeds={"random": (0,), "mi": (0,)}, rounds=2, per_round=3)
    cfg = TrackingConfig(backend="mlflow", tracking_uri=str(tmp_path / "mlruns"), experiment="t")
    report = tmp_path / "rep"
    report.mkdir()
    (report / "report.md").write_text("# Study pg\n")
    yield engine, cfg, report
    engine.dispose()


def _client(cfg: TrackingConfig):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=Path(cfg.tracking_uri).resolve().as_uri())


def test_a_study_is_a_parent_run_with_one_child_per_experiment(tracked):
    engine, cfg, report = tracked
    ids = sync_study(engine, "pg", cfg, report)
    client = _client(cfg)
    exp = client.get_experiment_by_name("t")
    runs = client.search_runs([exp.experiment_id])
    parent = [r for r in runs if r.data.tags.get("alwork.study") == "pg"]
    children = {r.data.tags["alwork.experiment"]: r for r in runs if "alwork.experiment" in r.data.tags}
    assert len(parent) == 1 and sorted(children) == ["pg-full-s0", "pg-mi-s0", "pg-random-s0"]
    assert sorted(ids) == sorted(r.info.run_id for r in children.values())
    mi = children["pg-mi-s0"]
    assert mi.data.tags["mlflow.parentRunId"] == parent[0].info.run_id
    assert mi.data.params["seed"] == "0" and mi.data.params["al.strategy"] == "mi"
    # Rounds 0, 1, 2 at 0, 3, 6 acquired frames; mi's per-frame tp = min(2, 2 labels // 4).
    history = client.get_metric_history(mi.info.run_id, metric_key("test_urban f1@0.5"))
    assert [m.step for m in sorted(history, key=lambda m: m.step)] == [0, 3, 6]
    f1 = {m.step: m.value for m in history}
    assert f1[0] == pytest.approx(0.0) and f1[6] == pytest.approx(2 * 2 / (2 * 2 + 1 + 0))
    arts = [a.path for a in client.list_artifacts(mi.info.run_id, "selections")]
    assert arts == ["selections/round_1.csv", "selections/round_2.csv"]
    assert [a.path for a in client.list_artifacts(parent[0].info.run_id)] == ["report.md"]
    local = client.download_artifacts(mi.info.run_id, "selections/round_1.csv")
    assert open(local).read().splitlines()[1].startswith("1,pool_urban/000011,11.0")


def _set_status(engine, experiment: str, round_index: int, status: str) -> None:
    from sqlalchemy import select

    from alwork.pool import transaction
    from alwork.pool.schema import Experiment, Round

    with transaction(engine) as s:
        exp_id = s.execute(select(Experiment.id).where(Experiment.name == experiment)).scalar_one()
        s.execute(select(Round).where(Round.experiment_id == exp_id, Round.round_index == round_index)
                  ).scalar_one().status = status


def test_a_round_resumed_after_a_crash_is_logged_once_in_the_same_run(tracked):
    engine, cfg, report = tracked
    _set_status(engine, "pg-mi-s0", 2, "labeled")  # interrupted after labeling: not done yet
    first = sync_study(engine, "pg", cfg, report)
    client = _client(cfg)
    mi = dict(zip(["pg-random-s0", "pg-mi-s0", "pg-full-s0"], first))["pg-mi-s0"]
    assert [m.step for m in client.get_metric_history(mi, "labeled_frames")] == [0, 3]
    _set_status(engine, "pg-mi-s0", 2, "done")  # resumed: trained, evaluated, done
    second = sync_study(engine, "pg", cfg, report)
    third = sync_study(engine, "pg", cfg, report)  # and synced once more: nothing new
    assert first == second == third
    assert len(client.search_runs([client.get_experiment_by_name("t").experiment_id])) == 4
    assert sorted(m.step for m in client.get_metric_history(mi, "labeled_frames")) == [0, 3, 6]
    assert [a.path for a in client.list_artifacts(mi, "selections")] == ["selections/round_1.csv",
                                                                          "selections/round_2.csv"]


def test_an_unreachable_tracker_warns_once_and_the_study_goes_on(tracked, monkeypatch):
    engine, _, report = tracked
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "2")
    warnings = []
    cfg = TrackingConfig(backend="mlflow", tracking_uri="http://127.0.0.1:9")
    assert sync_study(engine, "pg", cfg, report, warn=warnings.append) == []
    assert len(warnings) == 1 and "http://127.0.0.1:9" in warnings[0]


def test_a_study_not_in_the_database_yet_mirrors_nothing_and_warns_nothing(tracked):
    engine, cfg, _ = tracked
    warnings = []
    assert sync_study(engine, "other", cfg, warn=warnings.append) == [] and warnings == []
    assert _client(cfg).get_experiment_by_name("t") is None


def test_tracking_off_does_nothing_and_the_section_is_checked(tmp_path):
    assert sync_study(None, "pg", TrackingConfig()) == []  # type: ignore[arg-type]
    path = tmp_path / "c.toml"
    path.write_text('[tracking]\nbackend = "mlflow"\n')
    assert load_tracking(path) == TrackingConfig(backend="mlflow")
    path.write_text('[tracking]\nbackend = "wandb"\n')
    with pytest.raises(ConfigError, match="tracking"):
        load_tracking(path)


def test_a_study_config_may_carry_a_tracking_section(tmp_path):
    from alwork.study.design import load_study

    path = tmp_path / "s.toml"
    demo = (Path(__file__).resolve().parents[2] / "configs" / "demo.toml").read_text()
    path.write_text(demo + '\n[tracking]\nbackend = "mlflow"\ntracking_uri = "elsewhere"\n')
    study, _ = load_study(path)
    assert study.name == "demo"
    assert load_tracking(path) == TrackingConfig(backend="mlflow", tracking_uri="elsewhere")


def test_mlflow_missing_is_refused_when_the_config_is_read(tmp_path, monkeypatch):
    import sys

    path = tmp_path / "c.toml"
    path.write_text('[tracking]\nbackend = "mlflow"\n')
    monkeypatch.setitem(sys.modules, "mlflow.tracking", None)  # import fails as if not installed
    with pytest.raises(ConfigError, match=r"c.toml: tracking.backend = 'mlflow' needs MLflow: pip install"):
        load_tracking(path)
