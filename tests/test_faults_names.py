"""Hostile names: an experiment or study name is one plain folder name, checked where it
enters; every folder alwork writes an experiment's files to lies under its root."""

from __future__ import annotations

import os

import pytest
from faults import cli, one_line, table_rows, tiny_config

from alwork.errors import ConfigError
from alwork.names import EXPERIMENT_MAX, check_name, path_under

HOSTILE = ["../escape", "a/b", "/tmp/abs", ".", "..", ".hidden", "_under", "a b", "a\\b", "",
           "x" * (EXPERIMENT_MAX + 1), "x" * 300, "é"]


@pytest.mark.parametrize("name", HOSTILE)
def test_init_refuses_a_name_that_is_no_plain_name_and_writes_nothing(tmp_path, capsys, monkeypatch, name):
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(tmp_path)
    cfg = tiny_config(tmp_path)
    code, _, err = cli(capsys, "init", name, "--config", cfg, "--db", f"sqlite:///{tmp_path}/a.sqlite")
    assert code == 1
    one_line(err, "error: experiment name:")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.toml"]  # no database, data, runs
    assert not (tmp_path.parent / "escape").exists()


def test_every_command_taking_an_experiment_refuses_a_hostile_name(tmp_path, capsys):
    from alwork.pool import open_db

    url = f"sqlite:///{tmp_path}/a.sqlite"
    open_db(url, create=True).dispose()
    before = table_rows(tmp_path / "a.sqlite")
    labels = tmp_path / "labels"
    labels.mkdir()
    for argv in (["round", "../x"], ["run", "a/b"], ["status", ".."], ["export", "../x"],
                 ["import-labels", "../x", labels]):
        code, _, err = cli(capsys, *argv, "--db", url)
        assert code == 1, argv
        one_line(err, "experiment name: must be letters, digits")
    assert table_rows(tmp_path / "a.sqlite") == before


def test_the_library_refuses_it_too(tmp_path):
    from dataclasses import replace

    from alwork.experiment import init_experiment
    from alwork.names import runs_dir
    from alwork.pool import create_experiment, open_db, transaction
    from alwork.config.settings import Settings

    def create(name: str) -> None:
        with transaction(engine) as session:
            create_experiment(session, name, 0, {})

    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    s = Settings(seed=1)
    s = replace(s, data=replace(s.data, root=str(tmp_path / "data")))
    for call in (lambda: init_experiment(engine, "../up", s), lambda: create("a/b"),
                 lambda: runs_dir("..")):
        with pytest.raises(ConfigError, match="must be letters"):
            call()
    assert not (tmp_path / "data").exists() and not (tmp_path / "up").exists()


def test_a_folder_that_links_out_of_its_root_is_refused(tmp_path, monkeypatch):
    from alwork.names import runs_dir

    outside = tmp_path / "elsewhere"
    outside.mkdir()
    runs = tmp_path / "runs"
    runs.mkdir()
    os.symlink(outside, runs / "e")
    monkeypatch.setenv("ALWORK_RUNS", str(runs))
    with pytest.raises(ConfigError, match="runs folder: .*elsewhere is not inside .*runs"):
        runs_dir("e")
    assert runs_dir("f") == runs.resolve() / "f"


def test_path_under_and_check_name_by_hand(tmp_path):
    assert check_name("study-mi-s0.v2_b") == "study-mi-s0.v2_b"
    with pytest.raises(ConfigError, match="got .-flag."):
        check_name("-flag")
    assert path_under(tmp_path, tmp_path / "a" / "b", "x") == tmp_path.resolve() / "a" / "b"
    assert path_under(tmp_path, tmp_path, "x") == tmp_path.resolve()
    for bad in (tmp_path / ".." / "sibling", tmp_path.parent, "/"):
        with pytest.raises(ConfigError, match="x: .* is not inside"):
            path_under(tmp_path, bad, "x")


@pytest.mark.parametrize("name", ["../up", "a/b", "x" * 65, ".."])
def test_a_study_name_is_a_plain_name_of_at_most_64_characters(name):
    from alwork.study.design import StudyConfig

    with pytest.raises(ConfigError, match="study.name: "):
        StudyConfig(name=name)


def test_a_path_too_long_for_the_file_system_is_one_line(tmp_path, capsys):
    out = tmp_path / ("x" * 300) / "data"
    code, _, err = cli(capsys, "sim", "--frames", "1", "--out", out)
    assert code == 1
    one_line(err, f"{out}", "File name too long")
    assert list(tmp_path.iterdir()) == []
