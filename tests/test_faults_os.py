"""Operating-system and numeric errors: a path of the wrong kind, a read-only file
system, a damaged or wrongly encoded file (the workbench's own included), a matrix that
cannot be inverted, an integer beyond what the database stores: each is one line naming
the path or value, exit 1, with nothing written."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from faults import SmallDisk, cli, one_line, table_rows, temp_files, tiny_config

from alwork.errors import AlworkError, DataError


def _db(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path}/a.sqlite"


# -- a path of the wrong kind -----------------------------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["init", "e", "--config", "{dir}"], "{dir}: a folder where a config file should be"),
    (["sim", "--frames", "1", "--out", "{file}"], "{file}: exists and is not a folder"),
    (["sim", "--frames", "1", "--out", "{file}/x"], "cannot write the data set {file}/x"),
    (["train", "--data", "{file}", "--out", "{tmp}/a.pt"], "{file}: no velodyne/ folder"),
    (["eval", "--checkpoint", "{dir}", "--data", "{tmp}"], "{dir}: a folder where a checkpoint should be"),
    (["status", "e", "--db", "sqlite:///{dir}"], "{dir} is a directory, not an alwork database file"),
])
def test_a_folder_where_a_file_should_be_and_the_reverse(tmp_path, capsys, argv, message):
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("not a folder\n")
    names = {"dir": tmp_path / "adir", "file": tmp_path / "afile", "tmp": tmp_path}
    before = sorted(p.name for p in tmp_path.rglob("*"))
    code, _, err = cli(capsys, *[a.format(**names) for a in argv])
    assert code == 1
    one_line(err, message.format(**names))
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    assert (tmp_path / "afile").read_text() == "not a folder\n"


def test_export_to_a_folder_is_one_line_and_writes_nothing(tmp_path, capsys):
    from alwork.config.load import to_dict
    from alwork.pool import add_frames, create_experiment, open_db, transaction
    from alwork.config.settings import Settings

    engine = open_db(_db(tmp_path), create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 0, to_dict(Settings()))
    with transaction(engine) as session:
        add_frames(session, "e", [])
    (tmp_path / "q.csv").mkdir()
    code, _, err = cli(capsys, "export", "e", "--out", tmp_path / "q.csv", "--db", _db(tmp_path))
    assert code == 1 and "Traceback" not in err and err.count("\n") == 1
    assert list((tmp_path / "q.csv").iterdir()) == []


# -- a read-only file system --------------------------------------------------------------

@pytest.fixture
def read_only(tmp_path):
    disks = SmallDisk(tmp_path)
    where = disks.mount("ro", "1m")
    (where / "config.toml").write_text(tiny_config(tmp_path).read_text())
    done = subprocess.run(["mount", "-o", "remount,ro", str(where)], capture_output=True, text=True)
    if done.returncode != 0:
        disks.unmount_all()
        pytest.skip(f"cannot remount read-only ({done.stderr.strip()})")
    yield where
    disks.unmount_all()


def test_a_read_only_file_system_is_one_line_for_sim_and_the_database(read_only, capsys, tmp_path):
    code, _, err = cli(capsys, "sim", "--frames", "1", "--out", read_only / "x")
    assert code == 1
    one_line(err, f"cannot write the data set {read_only}/x", "Read-only file system")
    code, _, err = cli(capsys, "init", "e", "--config", read_only / "config.toml", "--db",
                       f"sqlite:///{read_only}/a.sqlite")
    assert code == 1
    one_line(err, "error: ")
    assert sorted(p.name for p in read_only.iterdir()) == ["config.toml"]


# -- wrong encodings and damaged files ------------------------------------------------------

def test_a_config_in_another_encoding_names_the_file(tmp_path, capsys):
    cfg = tmp_path / "latin.toml"
    cfg.write_bytes('seed = 1\n[data]\nroot = "d\xe9"\n'.encode("latin-1"))
    code, _, err = cli(capsys, "init", "e", "--config", cfg, "--db", _db(tmp_path))
    assert code == 1
    one_line(err, f"error: {cfg}: not a UTF-8 text file (byte 25)")
    assert not (tmp_path / "a.sqlite").exists()


def test_a_label_or_calibration_file_in_another_encoding_or_a_folder(tmp_path):
    from alwork.data.calib import read_calib
    from alwork.data.kitti_text import parse_label_text

    latin = tmp_path / "l.txt"
    latin.write_bytes("Car\xe9 0 0 0".encode("latin-1"))
    with pytest.raises(DataError, match=f"{latin}: a label file is not UTF-8 text \\(byte 3\\)"):
        parse_label_text(latin)
    with pytest.raises(DataError, match=f"{tmp_path}: a folder where a calibration file should be"):
        read_calib(tmp_path)


def test_a_calibration_that_cannot_be_inverted_is_refused_naming_the_file(tmp_path):
    from alwork.data.calib import default_calib, read_calib, write_calib

    calib = default_calib()
    calib.R0_rect = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 0.0]])  # flattens z: singular
    path = tmp_path / "c.txt"
    write_calib(path, calib)
    with pytest.raises(DataError, match=f"{path}: R0_rect @ Tr_velo_to_cam cannot be inverted"):
        read_calib(path)
    write_calib(path, default_calib())
    assert read_calib(path).R0_rect.shape == (3, 3)


def test_the_workbenchs_own_damaged_manifest_is_simulated_anew(tmp_path):
    from dataclasses import replace

    from alwork.experiment import frame_tags, init_experiment
    from alwork.pool import open_db
    from alwork.config.settings import Settings

    s = Settings(seed=4)
    s = replace(s, data=replace(s.data, root=str(tmp_path / "data"), labeled_highway=1,
                                pool_urban=1, test_highway=1, test_urban=1))
    manifest = tmp_path / "data" / "e" / "pool_urban" / "manifest.json"
    manifest.parent.mkdir(parents=True)
    manifest.write_bytes(b"\x00\xffdamaged")
    with pytest.raises(DataError, match=f"{manifest}: a data set's manifest is not UTF-8 text"):
        frame_tags(manifest.parent)
    engine = open_db(_db(tmp_path), create=True)
    assert init_experiment(engine, "e", s)["pool"] == 1
    assert manifest.read_text().startswith("{")
    manifest.write_text('{"frames": 1,')
    with pytest.raises(DataError, match=f"{manifest}:1: a data set's manifest is damaged"):
        frame_tags(manifest.parent)


def test_a_damaged_memo_entry_is_computed_again(tmp_path):
    from alwork.memo import Memo

    memo = Memo(tmp_path)
    memo._path("k").write_bytes(b"\x80\x04damaged")
    assert memo.get_or_compute("k", lambda: 42) == 42
    assert memo.get("k") == 42


# -- numbers beyond what the database stores --------------------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["init", "e", "--config", "{cfg}", "--seed", str(2**64)],
     f"seed: {2**64} is beyond what the database stores (a 64-bit integer)"),
    (["round", "e", "--batch", str(2**63)], f"--batch: {2**63} is beyond what the database stores"),
    (["run", "e", "--boxes", str(10**30)], f"--boxes: {10**30} is beyond what the database stores"),
])
def test_an_integer_beyond_64_bits_is_one_line_and_writes_nothing(tmp_path, capsys, argv, message):
    from alwork.config.load import to_dict
    from alwork.pool import create_experiment, open_db, transaction
    from alwork.config.settings import Settings

    cfg = tiny_config(tmp_path)
    engine = open_db(_db(tmp_path), create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 0, to_dict(Settings()))
    engine.dispose()
    before = table_rows(tmp_path / "a.sqlite")
    code, _, err = cli(capsys, *[a.format(cfg=cfg) for a in argv], "--db", _db(tmp_path))
    assert code == 1
    one_line(err, message)
    assert table_rows(tmp_path / "a.sqlite") == before
    assert not (tmp_path / "data").exists() and temp_files(tmp_path) == []


def test_a_config_integer_beyond_64_bits_names_its_key(tmp_path):
    from alwork.errors import ConfigError
    from alwork.config.settings import load_settings

    cfg = tiny_config(tmp_path, train={"steps": 2**70})
    with pytest.raises(ConfigError, match=f"train.steps: {2**70} is beyond what the database stores"):
        load_settings(cfg)


def test_the_database_refuses_an_oversized_integer_in_one_line(tmp_path):
    from alwork.pool import create_experiment, open_db, transaction

    engine = open_db(_db(tmp_path), create=True)
    with pytest.raises(AlworkError, match="beyond what the database stores .*nothing was written"):
        with transaction(engine) as session:
            create_experiment(session, "e", 2**64, {})
    assert table_rows(tmp_path / "a.sqlite")["experiments"] == 0
