"""Experiment set-up: seeded splits on disk, frames in the database, no half-created state."""

from dataclasses import replace

import pytest

from alwork.config.load import to_dict
from alwork.errors import AlworkError
from alwork.experiment import experiment_settings, init_experiment
from alwork.pool import create_experiment, open_db, split_counts, transaction
from alwork.config.settings import Settings


def _settings(tmp_path) -> Settings:
    s = Settings(seed=4)
    return replace(s, data=replace(s.data, root=str(tmp_path / "data"), labeled_highway=2,
                                   pool_urban=3, test_highway=1, test_urban=1))


def test_init_writes_splits_and_stores_the_resolved_config(tmp_path):
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    s = _settings(tmp_path)
    counts = init_experiment(engine, "e", s)
    assert counts == {"labeled": 2, "pool": 3, "test_highway": 1, "test_urban": 1}
    with transaction(engine, read_only=True) as session:
        table = split_counts(session, "e").set_index("split")
    assert table.loc["pool", "frames"] == 3 and table.loc["pool", "boxes"] > 0
    with transaction(engine, read_only=True) as session:
        assert experiment_settings(session, "e") == s
    assert (tmp_path / "data" / "e" / "pool_urban" / "manifest.json").exists()
    # No round 0 yet: an init interrupted there continues, adding no frame twice.
    assert init_experiment(engine, "e", s) == counts
    with transaction(engine, read_only=True) as session:
        assert split_counts(session, "e").set_index("split").loc["pool", "frames"] == 3
    with pytest.raises(AlworkError, match=r"begun with another config \(seed: 4 there, 5 now\)"):
        init_experiment(engine, "e", replace(s, seed=5))


def test_an_experiment_interrupted_before_its_frames_is_completed(tmp_path):
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    s = _settings(tmp_path)
    with transaction(engine) as session:
        create_experiment(session, "half", s.seed, to_dict(s))  # as if killed right after this
    assert init_experiment(engine, "half", s)["pool"] == 3
