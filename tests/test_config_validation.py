"""Bad input is refused early: one line naming the file and key, exit status 1, nothing
left behind (no database, no simulated data, no checkpoint, no half-made experiment).

Each setting's range is checked where the setting is declared, and the whole config when
its file is read, so a command fails before it simulates, trains or writes anything.
"""

import re
import sqlite3
import tomllib
from dataclasses import replace

import pytest

from alwork.cli import main
from alwork.errors import ConfigError, DataError
from alwork.config.settings import ALSettings, DataSettings, Settings, load_settings, settings_from_dict
from alwork.model.train import TrainConfig
from tiny import EXPERIMENT, tiny, write_tiny

# The tiny experiment, trained 2 steps: the refusals below are about the value, not the config.
VALID = tiny(EXPERIMENT, train={"steps": 2})


def _config(tmp_path, section: str, line: str, name: str = "bad.toml"):
    """VALID with the TOML ``line`` set in ``[section]`` (replacing that key if VALID has it)."""
    return write_tiny(tmp_path / name, VALID, tmp_path, **{section: tomllib.loads(line)})


def _cli(capsys, *argv) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    return code, err


def _one_line(err: str, message: str) -> None:
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert message in err, err


# Every out-of-range value a user may type, with the line that refuses it.
BAD_VALUES = [
    ("train", "steps = -5", "train.steps: must be >= 1, got -5"),
    ("train", "steps = 0", "train.steps: must be >= 1, got 0"),
    ("train", "batch_size = -2", "train.batch_size: must be >= 1, got -2"),
    ("train", "lr = -1e-3", "train.lr: must be > 0, got -0.001"),
    ("train", "lr = 0.0", "train.lr: must be > 0, got 0.0"),
    ("train", "lr = nan", "train.lr: must be > 0, got nan"),
    ("train", "grad_clip = 0.0", "train.grad_clip: must be > 0, got 0.0"),
    ("train", "weight_decay = -1e-4", "train.weight_decay: must be >= 0, got -0.0001"),
    ("train", "lr_drop_at = 1.5", "train.lr_drop_at: must be in [0, 1], got 1.5"),
    ("train", "lr_drop_factor = 0.0", "train.lr_drop_factor: must be in (0, 1], got 0.0"),
    ("train", "checkpoint_every = 0", "train.checkpoint_every: must be >= 1, got 0"),
    ("scoring", "mc_samples = 0", "scoring.mc_samples: must be >= 1, got 0"),
    ("scoring", "topk = 0", "scoring.topk: must be >= 1, got 0"),
    ("scoring", "batch_size = 0", "scoring.batch_size: must be >= 1, got 0"),
    ("scoring", "prob_floor = 1.5", "scoring.prob_floor: must be in [0, 1], got 1.5"),
    ("al", "batch_frames = 0", "al.batch_frames: must be >= 1, got 0"),
    ("al", "batch_boxes = -1", "al.batch_boxes: must be >= 0, got -1"),
    ("al", "rounds = 0", "al.rounds: must be >= 1, got 0"),
    ("labels", "min_points = -1", "labels.min_points: must be >= 0, got -1"),
    ("labels", "vehicle_classes = []", "labels.vehicle_classes: must list at least one class, got []"),
    ("al", "finetune_steps = 0", "al.finetune_steps: must be >= 1, got 0"),
    ("al", "finetune_lr = -5e-4", "al.finetune_lr: must be > 0, got -0.0005"),
    ("al", 'strategy = "bogus"', "al.strategy: unknown strategy 'bogus' (known: random,"),
    ("al", "strategy_options = { k = 3 }", "al.strategy_options: strategy 'mi': unknown option 'k'"),
    ("data", "pool_urban = 0", "data.pool_urban: the pool is empty (pool_urban + pool_highway = 0)"),
    ("data", "labeled_highway = 0", "data.labeled_highway: must be >= 1, got 0"),
    ("data", "test_urban = -1", "data.test_urban: must be >= 0, got -1"),
    ("data", 'source = "kitti"', "data.kitti_labeled: source = 'kitti' needs this folder"),
    ("grid", "resolution = 0.3", "grid.x_range: extent 16.0 m is not a whole number of 0.3 m cells"),
    ("grid", "x_range = [0.0, 15.0]", "grid: BEV size 60 x 64 cells is not divisible by the backbone's total stride 8"),
]


@pytest.mark.parametrize("section, line, message", BAD_VALUES)
def test_loader_refuses_each_out_of_range_value_naming_file_and_key(tmp_path, section, line, message):
    path = _config(tmp_path, section, line)
    with pytest.raises(ConfigError) as err:
        load_settings(path)
    assert str(err.value).startswith(f"{path}: ")
    assert message in str(err.value)


def test_the_tiny_config_itself_is_valid_and_the_bounds_are_inclusive(tmp_path):
    """The edges of each range are allowed: the refusals above are about the range, not
    about the test config."""
    s = load_settings(_config(tmp_path, "train", "lr_drop_at = 1.0"))
    assert (s.train.steps, s.train.lr_drop_at) == (2, 1.0)
    assert TrainConfig(steps=1, batch_size=1, weight_decay=0.0, lr_drop_at=0.0, lr_drop_factor=1.0,
                       checkpoint_every=1).lr_drop_factor == 1.0
    assert ALSettings(batch_boxes=0, finetune_steps=1).finetune_steps == 1
    assert DataSettings(pool_urban=0, pool_highway=1, test_highway=0, test_urban=0).pool_highway == 1
    assert DataSettings(source="kitti", kitti_labeled="a", kitti_pool="b", labeled_highway=0,
                        pool_urban=0).kitti_pool == "b"


def test_values_are_checked_where_declared_too_not_only_in_files():
    """Building a section in code (or with dataclasses.replace) runs the same checks."""
    with pytest.raises(ConfigError, match=r"^train\.steps: must be >= 1, got -5$"):
        TrainConfig(steps=-5)
    with pytest.raises(ConfigError, match=r"^train\.lr: must be > 0, got inf$"):
        replace(TrainConfig(), lr=float("inf"))
    with pytest.raises(ConfigError, match=r"^al\.batch_frames: must be >= 1, got 0$"):
        replace(Settings().al, batch_frames=0)


def test_stored_configs_name_their_experiment(tmp_path):
    with pytest.raises(ConfigError, match=r"^experiment e1: train\.steps: must be >= 1, got -5$"):
        settings_from_dict({"train": {"steps": -5}}, "experiment e1")
    with pytest.raises(ConfigError, match=r"^experiment e1: train\.stepz: unknown key"):
        settings_from_dict({"train": {"stepz": 5}}, "experiment e1")


def test_train_with_negative_steps_exits_1_before_reading_data(tmp_path, capsys):
    """Before: `[train] steps = -5` trained nothing and exited 0."""
    path = _config(tmp_path, "train", "steps = -5")
    code, err = _cli(capsys, "train", "--config", path, "--data", tmp_path / "nowhere",
                     "--out", tmp_path / "a.pt")
    assert code == 1
    _one_line(err, f"{path}: train.steps: must be >= 1, got -5")
    assert not (tmp_path / "a.pt").exists()


@pytest.mark.parametrize("section, line, message", [
    ("al", 'strategy = "bogus"', "al.strategy: unknown strategy 'bogus'"),
    ("al", "batch_frames = 0", "al.batch_frames: must be >= 1, got 0"),
    ("scoring", "mc_samples = 0", "scoring.mc_samples: must be >= 1, got 0"),
    ("train", "batch_size = -2", "train.batch_size: must be >= 1, got -2"),
    ("train", "lr = -0.001", "train.lr: must be > 0, got -0.001"),
    ("data", "pool_urban = 0", "data.pool_urban: the pool is empty"),
])
def test_init_with_a_bad_value_leaves_database_and_disk_untouched(tmp_path, capsys, section, line, message):
    """Before: data were simulated and round 0 trained, then the bad [al] / [scoring]
    value failed (or a traceback came), leaving a half-made experiment behind."""
    from alwork.pool import open_db

    url = f"sqlite:///{tmp_path}/pool.sqlite"
    open_db(url, create=True).dispose()
    before = (tmp_path / "pool.sqlite").read_bytes()
    path = _config(tmp_path, section, line)
    code, err = _cli(capsys, "init", "e1", "--config", path, "--db", url)
    assert code == 1
    _one_line(err, f"{path}: {message}")
    assert (tmp_path / "pool.sqlite").read_bytes() == before
    with sqlite3.connect(tmp_path / "pool.sqlite") as con:
        assert con.execute("SELECT COUNT(*) FROM experiments").fetchone() == (0,)
    assert not (tmp_path / "data").exists()


def test_init_with_a_bad_value_creates_no_database(tmp_path, capsys):
    path = _config(tmp_path, "al", "finetune_steps = 0")
    code, err = _cli(capsys, "init", "e1", "--config", path, "--db", f"sqlite:///{tmp_path}/new.sqlite")
    assert code == 1
    _one_line(err, "al.finetune_steps: must be >= 1, got 0")
    assert not (tmp_path / "new.sqlite").exists()




@pytest.mark.parametrize("line, message", [
    ("seeds = []", "study.seeds: must list at least one seed, got []"),
    ("seeds = [0, 1, 0]", "study.seeds: 0 is listed twice"),
    ("strategies = []", "study.strategies: must list at least one strategy, got []"),
    ('strategies = ["mi", "mi"]', "study.strategies: 'mi' is listed twice"),
    ("rounds = 0", "study.rounds: must be >= 1, got 0"),
    ("workers = 0", "study.workers: must be >= 1, got 0"),
    ('name = "a/b"', "study.name: must be letters, digits, '.', '_' or '-', starting with a letter or digit (one folder name), got 'a/b'"),
    ('name = ""', "study.name: must be letters"),
])
def test_study_with_a_bad_study_value_exits_1_before_any_run(tmp_path, capsys, line, message):
    """Before: `seeds = []` ended in ZeroDivisionError."""
    name = "" if line.startswith("name") else 'name = "s"\n'
    path = write_tiny(tmp_path / "study.toml", VALID, study={"out": "{root}/reports", **tomllib.loads(name + line)})
    code, err = _cli(capsys, "study", path, "--db", f"sqlite:///{tmp_path}/s.sqlite")
    assert code == 1
    _one_line(err, f"{path}: {message}")
    assert not (tmp_path / "s.sqlite").exists()
    assert not (tmp_path / "data").exists() and not (tmp_path / "reports").exists()


# ---------------------------------------------------------------------------- data files

CAR = "Car 0.00 0 -1.57 100.0 150.0 200.0 250.0 1.50 1.60 {length} 1.00 1.70 20.00 -1.57\n"
DONTCARE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n"


def test_kitti_label_with_a_negative_box_size_is_refused_naming_file_and_line(tmp_path):
    """Before: a negative length was read as a box. DontCare's -1 sentinels stay valid."""
    from alwork.data.kitti import default_calib, read_labels
    from alwork.pool import count_kitti_boxes

    good = tmp_path / "good.txt"
    good.write_text(CAR.format(length="3.90") + DONTCARE)
    boxes, names, _ = read_labels(good, default_calib())
    assert names == ["Car", "DontCare"] and boxes[0, 3] == pytest.approx(3.9)
    assert count_kitti_boxes(good) == 1

    bad = tmp_path / "bad.txt"
    bad.write_text(DONTCARE + CAR.format(length="-3.90"))
    with pytest.raises(DataError, match=rf"^{bad}:2: box length must be positive, got -3\.9$"):
        read_labels(bad, default_calib())
    with pytest.raises(DataError, match=rf"^{bad}:2: box length must be positive"):
        count_kitti_boxes(bad)
    bad.write_text(CAR.format(length="3.90").replace("1.50 1.60", "0.00 1.60"))
    with pytest.raises(DataError, match=rf"^{bad}:1: box height must be positive, got 0\.0$"):
        read_labels(bad, default_calib())


def test_a_label_without_its_point_cloud_is_an_error_naming_the_frame(tmp_path, capsys):
    """Before: the frame was silently left out of training and evaluation."""
    from alwork.data.dataset import KittiDataset
    from alwork.data.kitti import default_calib, write_calib, write_points
    import numpy as np

    split = tmp_path / "set" / "training"
    for folder in ("velodyne", "label_2", "calib"):
        (split / folder).mkdir(parents=True)
    write_points(split / "velodyne" / "000000.bin", np.zeros((3, 4), np.float32))
    for fid in ("000000", "000001"):
        (split / "label_2" / f"{fid}.txt").write_text(CAR.format(length="3.90"))
        write_calib(split / "calib" / f"{fid}.txt", default_calib())
    message = f"{split / 'label_2'}: frame 000001 has a label file but no point cloud velodyne/000001.bin"
    with pytest.raises(DataError, match=f"^{re.escape(message)}$"):
        KittiDataset(tmp_path / "set")
    with pytest.raises(DataError, match=f"^{re.escape(message)}$"):
        KittiDataset(tmp_path / "set", require_labels=False)
    (split / "label_2" / "000002.txt").write_text(CAR.format(length="3.90"))
    with pytest.raises(DataError, match=re.escape(f"{message} (2 such frames)")):
        KittiDataset(tmp_path / "set")
    (split / "label_2" / "000002.txt").unlink()

    code, err = _cli(capsys, "train", "--data", tmp_path / "set", "--out", tmp_path / "m.pt")
    assert code == 1
    _one_line(err, message)
    assert not (tmp_path / "m.pt").exists()

    (split / "label_2" / "000001.txt").unlink()
    assert KittiDataset(tmp_path / "set").frame_ids == ["000000"]


def _rows(db) -> dict[str, list[tuple]]:
    """Every row of every table but the lock table (taken and released by any command)."""
    with sqlite3.connect(db) as con:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        return {t: con.execute(f"SELECT * FROM {t} ORDER BY 1").fetchall() for t in tables if t != "locks"}


def test_import_labels_prints_a_sentence_and_refuses_a_negative_size(tmp_path, capsys, monkeypatch):
    """Before: a Python repr (`ImportResult(round_index=1, ...)`) was printed."""
    from alwork.pool import Budget, RoundPlan, export_queries, open_db, run_round

    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))  # where the copies go

    from pool_driver import DeterministicBackend, make_experiment

    url, work = f"sqlite:///{tmp_path}/pool.sqlite", tmp_path / "work"
    make_experiment(url, "e", work, seed=7)
    engine = open_db(url)
    run_round(engine, "e", DeterministicBackend(work), RoundPlan("mi", Budget("frames", 2), label_source="people"))
    keys = export_queries(engine, "e")["key"].tolist()
    engine.dispose()
    labels = tmp_path / "labels"
    labels.mkdir()

    (labels / f"{keys[0]}.txt").write_text(CAR.format(length="-3.90"))
    before = _rows(tmp_path / "pool.sqlite")
    code, err = _cli(capsys, "import-labels", "e", labels, "--db", url)
    assert code == 1
    _one_line(err, f"{keys[0]}.txt:1: box length must be positive, got -3.9")
    assert _rows(tmp_path / "pool.sqlite") == before

    (labels / f"{keys[0]}.txt").write_text(CAR.format(length="3.90") * 2)
    assert main(["import-labels", "e", str(labels), "--db", url]) == 0
    out = capsys.readouterr().out
    assert out == (f"e round 1: imported the labels of 1 frame; 1 frame still without a label file "
                   f"in {labels} (first: {keys[1]}.txt), so the round keeps waiting for them\n")

    (labels / f"{keys[1]}.txt").write_text(DONTCARE)
    assert main(["import-labels", "e", str(labels), "--db", url]) == 0
    out = capsys.readouterr().out
    assert out == ("e round 1: imported the labels of 1 frame; every query is labeled, finish the round with: "
                   f"alwork round e\n  not imported: 1 file already imported unchanged (first: {keys[0]}.txt)\n")
