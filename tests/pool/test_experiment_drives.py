"""Experiments whose urban pool is drives: the config keys, test drives disjoint from the
pool's, drive ids and scenarios in the database, split reuse that never mistakes a drive
data set for an i.i.d. one, and drive ids for KITTI frames from a CSV."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from sqlalchemy import select

from alwork.errors import ConfigError
from alwork.experiment import _simulate, apply_drive_ids, init_experiment
from alwork.pool import open_db, transaction
from alwork.pool.schema import Experiment, Frame
from alwork.config.settings import Settings, settings_from_dict
from alwork.sim import SCENARIOS, write_dataset


def _settings(tmp_path, **data) -> Settings:
    s = Settings(seed=4)
    fields = dict(root=str(tmp_path / "data"), labeled_highway=1, pool_urban=3, test_highway=0,
                  test_urban=3, pool_drives=2, frames_per_drive=2)
    return replace(s, data=replace(s.data, **{**fields, **data}))


def _frames(engine, name: str) -> list[tuple[str, str, str | None, str | None]]:
    with transaction(engine, read_only=True) as s:
        rows = s.execute(
            select(Frame.key, Frame.split, Frame.drive_id, Frame.scenario)
            .join(Experiment, Experiment.id == Frame.experiment_id)
            .where(Experiment.name == name).order_by(Frame.key)).all()
    return [tuple(r) for r in rows]


# -- config ------------------------------------------------------------------------------


@pytest.mark.parametrize(("data", "message"), [
    ({"pool_drives": -1}, "data.pool_drives: must be >= 0, got -1"),
    ({"frames_per_drive": 0}, "data.frames_per_drive: must be >= 1, got 0"),
    ({"kitti_drive_ids": "d.csv"}, "data.kitti_drive_ids: only for source = 'kitti'"),
    ({"pool_urban": 0, "pool_drives": 0}, "data.pool_urban: the pool is empty"),
])
def test_bad_drive_settings_are_one_line_naming_the_key(data, message):
    with pytest.raises(ConfigError) as info:
        settings_from_dict({"data": data}, "x.toml")
    assert str(info.value).startswith("x.toml: ") and message in str(info.value)
    assert "\n" not in str(info.value)


def test_drive_settings_sizes_and_the_frames_per_drive_that_counts():
    s = settings_from_dict({"data": {"pool_drives": 5, "frames_per_drive": 4, "pool_urban": 0,
                                     "test_urban": 9},
                            "sim": {"drives": {"frame_interval": 0.2}}})
    # 5 drives of 4 frames; the test set rounds 9 frames up to whole drives: 3 of 4.
    assert (s.data.urban_pool_frames(), s.data.test_urban_drives()) == (20, 3)
    assert (s.drive_config().frames_per_drive, s.drive_config().frame_interval) == (4, 0.2)
    assert Settings().data.pool_drives == 0 and Settings().data.test_urban_drives() == 0
    assert Settings().data.urban_pool_frames() == Settings().data.pool_urban  # i.i.d.: as before
    with pytest.raises(ConfigError, match=r"sim.drives.frames_per_drive: experiments take it from "
                                          r"data.frames_per_drive \(4\), got 7"):
        settings_from_dict({"data": {"pool_drives": 5, "frames_per_drive": 4},
                            "sim": {"drives": {"frames_per_drive": 7}}})


# -- simulated drives ----------------------------------------------------------------------


def test_the_pool_is_drives_and_the_test_drives_are_other_drives(tmp_path):
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    counts = init_experiment(engine, "d", _settings(tmp_path))
    # 2 pool drives of 2 frames; test_urban 3 frames -> 2 drives of 2 (drives 2 and 3).
    assert counts == {"labeled": 1, "pool": 4, "test_urban": 4}
    rows = _frames(engine, "d")
    by_split: dict[str, set] = {}
    for _key, split, drive, scenario in rows:
        by_split.setdefault(split, set()).add(drive)
        if split == "labeled":
            assert (drive, scenario) == (None, "highway")  # i.i.d.: its own drive
        else:
            assert scenario in SCENARIOS["urban"]
    assert by_split == {"labeled": {None}, "pool": {"0", "1"}, "test_urban": {"2", "3"}}
    pool = [(k, d) for k, split, d, _ in rows if split == "pool"]
    assert pool == [("pool_urban/000000", "0"), ("pool_urban/000001", "0"),
                    ("pool_urban/000002", "1"), ("pool_urban/000003", "1")]
    m = json.loads((tmp_path / "data" / "d" / "test_urban" / "manifest.json").read_text())
    assert (m["drives"], m["first_drive"], m["frames_per_drive"]) == (2, 2, 2)
    # The pool's and the test drives come from one seed, so the ids name distinct worlds.
    p = json.loads((tmp_path / "data" / "d" / "pool_urban" / "manifest.json").read_text())
    assert p["seed"] == m["seed"] and p["first_drive"] == 0


def test_a_split_is_reused_only_when_its_drive_settings_match(tmp_path):
    s = _settings(tmp_path, test_urban=0)
    manifest = tmp_path / "data" / "e" / "pool_urban" / "manifest.json"
    _simulate(s, "e")
    first = manifest.read_text()
    _simulate(s, "e")
    assert manifest.read_text() == first  # same settings: reused, not rewritten

    # i.i.d. with the same number of frames (4) and the same folder: rewritten as i.i.d.
    iid = replace(s, data=replace(s.data, pool_drives=0, pool_urban=4))
    _simulate(iid, "e")
    m = json.loads(manifest.read_text())
    assert "drives" not in m and m["frames"] == 4
    # ... and back: drives again, not the i.i.d. frames.
    _simulate(s, "e")
    assert json.loads(manifest.read_text())["drives"] == 2
    # Another frame interval is another data set.
    slower = replace(s, sim=replace(s.sim, drives=replace(s.sim.drives, frame_interval=1.0)))
    _simulate(slower, "e")
    m = json.loads(manifest.read_text())
    assert m["frame_interval"] == 1.0 and [e["time"] for e in m["frame_info"][:2]] == [0.0, 1.0]
    # Another sensor is another data set too (scans of the old sensor were reused before).
    s = slower
    noisier = replace(s, sim=replace(s.sim, lidar=replace(s.sim.lidar, range_noise_slope=0.01)))
    _simulate(noisier, "e")
    m = json.loads(manifest.read_text())
    assert m["lidar_config"]["range_noise_slope"] == 0.01
    # A manifest from before a sensor setting existed matches at that setting's default.
    del m["lidar_config"]["range_noise_slope"]
    manifest.write_text(json.dumps(m))
    before = manifest.read_text()
    _simulate(slower, "e")
    assert manifest.read_text() == before  # reused: the missing key is the default, 0


def test_a_siblings_drives_are_linked_only_for_the_same_drives_and_drive_settings(tmp_path):
    s = _settings(tmp_path, test_urban=0)
    scan = "pool_urban/training/velodyne/000003.bin"
    data = tmp_path / "data"
    for name, settings in [("a", s), ("b", s),
                           ("iid", replace(s, data=replace(s.data, pool_drives=0, pool_urban=4))),
                           ("slower", replace(s, sim=replace(s.sim, drives=replace(s.sim.drives,
                                                                                   frame_interval=1.0))))]:
        _simulate(settings, name)
    inode = {name: (data / name / scan).stat().st_ino for name in ("a", "b", "iid", "slower")}
    assert inode["b"] == inode["a"] and len({inode["a"], inode["iid"], inode["slower"]}) == 3
    assert ((data / "b" / "pool_urban" / "manifest.json").read_text()
            == (data / "a" / "pool_urban" / "manifest.json").read_text())


def test_iid_experiments_store_no_drive(tmp_path):
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    init_experiment(engine, "i", _settings(tmp_path, pool_drives=0, test_urban=1))
    rows = _frames(engine, "i")
    assert len(rows) == 1 + 3 + 1
    assert {d for _, _, d, _ in rows} == {None}
    assert {(split, sc) for _, split, _, sc in rows} == {
        ("labeled", "highway"), ("pool", "urban_street"), ("test_urban", "urban_street")}


# -- KITTI drive ids ---------------------------------------------------------------------


def _kitti(tmp_path, csv_text: str | None) -> Settings:
    write_dataset(tmp_path / "k_lab", "highway", 1, 1)
    write_dataset(tmp_path / "k_pool", "urban", 3, 2)
    (tmp_path / "k_pool" / "manifest.json").unlink()  # real KITTI data has none
    data = {"source": "kitti", "kitti_labeled": str(tmp_path / "k_lab"),
            "kitti_pool": str(tmp_path / "k_pool"), "labeled_highway": 0}
    if csv_text is not None:
        (tmp_path / "drives.csv").write_text(csv_text)
        data["kitti_drive_ids"] = str(tmp_path / "drives.csv")
    return settings_from_dict({"data": data})


def test_kitti_drive_ids_from_a_csv(tmp_path):
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    s = _kitti(tmp_path, "frame_key,drive_id\npool/000000,2011_09_26_drive_0001\n"
                         "pool/000002,2011_09_26_drive_0001\npool/000001,seq_b\n")
    init_experiment(engine, "k", s)
    assert [(k, d) for k, _, d, _ in _frames(engine, "k")] == [
        ("labeled/000000", None), ("pool/000000", "2011_09_26_drive_0001"),
        ("pool/000001", "seq_b"), ("pool/000002", "2011_09_26_drive_0001")]


def test_a_drive_csv_naming_unknown_frames_writes_nothing(tmp_path):
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    s = _kitti(tmp_path, "frame_key,drive_id\npool/000000,a\npool/000099,a\n")
    with pytest.raises(ConfigError) as info:
        init_experiment(engine, "k", s)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"data.kitti_drive_ids: {tmp_path / 'drives.csv'}: 1 rows name frames "
                              "the experiment does not have (first: 'pool/000099'")
    with transaction(engine, read_only=True) as t:
        assert t.execute(select(Experiment)).first() is None  # no experiment, no frames


def test_apply_drive_ids_by_frame_id_and_its_refusals(tmp_path):
    def rows():
        return [{"key": k} for k in ("labeled/000000", "pool/000000", "pool/000001")]

    csv = Path(tmp_path / "ids.csv")
    csv.write_text("frame_id,drive_id\n000001,s1\n")
    got = rows()
    assert apply_drive_ids(got, csv) == 1
    assert got == [{"key": "labeled/000000"}, {"key": "pool/000000"},
                   {"key": "pool/000001", "drive_id": "s1"}]
    for text, why in [
        ("frame_id,drive_id\n000000,s1\n", "line 2: frame_id '000000' is in several splits"),
        ("frame_id,drive_id\n000001,\n", "line 2: drive_id must be 1 to 64 characters, got ''"),
        ("frame_id,drive_id\n000001,a\n000001,b\n", "line 3: frame '000001' given two drives ('a' and 'b')"),
        ("frame,drive\n000001,a\n", "needs the columns frame_key (or frame_id) and drive_id"),
    ]:
        csv.write_text(text)
        untouched = rows()
        with pytest.raises(ConfigError, match=why.replace("(", r"\(").replace(")", r"\)")):
            apply_drive_ids(untouched, csv)
        assert untouched == rows()
    with pytest.raises(ConfigError, match="cannot read it"):
        apply_drive_ids(rows(), tmp_path / "missing.csv")
