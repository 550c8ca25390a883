"""Experiment set-up: seeded splits on disk, frames in the database, no half-created state."""

import errno
import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from alwork.config.load import to_dict
from alwork.data.kitti import default_calib, write_labels
from alwork.errors import AlworkError, NoSpaceError
from alwork.experiment import _simulate, experiment_settings, init_experiment
from alwork.pool import create_experiment, open_db, split_counts, transaction
from alwork.sim import write_dataset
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


# ------------------------------------------------- splits linked from a sibling experiment

def _small(tmp_path, **data) -> Settings:
    """The smallest experiment: one labeled frame, one pool frame, no test frame (and ``data``)."""
    s = _settings(tmp_path)
    return replace(s, data=replace(s.data, **{"labeled_highway": 1, "pool_urban": 1, "test_highway": 0,
                                              "test_urban": 0, **data}))


def _files(folder: Path) -> dict[str, Path]:
    """Every file under ``folder``, by its path relative to it."""
    return {str(p.relative_to(folder)): p for p in sorted(folder.rglob("*")) if p.is_file()}


def _same_bytes(a: Path, b: Path) -> None:
    """``a`` and ``b`` hold the same files with the same bytes; the manifests may differ
    only in when they were written."""
    fa, fb = _files(a), _files(b)
    assert fa.keys() == fb.keys()
    for rel, path in fa.items():
        if rel == "manifest.json":
            ma, mb = json.loads(path.read_text()), json.loads(fb[rel].read_text())
            assert {**ma, "created": None} == {**mb, "created": None}
        else:
            assert path.read_bytes() == fb[rel].read_bytes(), rel


class Stages:
    """A progress stand-in: records each stage and how far it got."""

    def __init__(self) -> None:
        self.done: dict[str, int] = {}

    def __call__(self, stage: str, total: int):
        self.done[stage] = 0

        def advance(n: int = 1, info: str = "") -> None:
            self.done[stage] += n

        return advance


def test_a_siblings_split_is_hard_linked_byte_for_byte_and_outlives_its_source(tmp_path):
    s = _settings(tmp_path)
    first = dict((spec.name, folder) for spec, folder in _simulate(s, "e1"))
    seen = Stages()
    second = dict((spec.name, folder) for spec, folder in _simulate(s, "e2", seen))
    # One line per split saying where it came from, no simulation.
    assert seen.done == {"linked labeled_highway from e1": 2, "linked pool_urban from e1": 3,
                         "linked test_highway from e1": 1, "linked test_urban from e1": 1}
    for name, folder in second.items():
        assert folder == tmp_path / "data" / "e2" / name
        mine, theirs = _files(folder), _files(first[name])
        assert mine.keys() == theirs.keys() and len(mine) == 1 + 4 * getattr(s.data, name)
        for rel, path in mine.items():
            same = path.stat().st_ino == theirs[rel].stat().st_ino
            assert same == (rel != "manifest.json"), rel  # the manifest is each folder's own
    # What a fresh simulation writes, somewhere with no sibling to link from.
    fresh = replace(s, data=replace(s.data, root=str(tmp_path / "alone")))
    alone = dict((spec.name, folder) for spec, folder in _simulate(fresh, "e3"))
    shutil.rmtree(tmp_path / "data" / "e1")
    for name, folder in second.items():
        _same_bytes(folder, alone[name])
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    assert init_experiment(engine, "e2", s) == {"labeled": 2, "pool": 3, "test_highway": 1, "test_urban": 1}


def test_a_file_rewritten_in_one_experiment_does_not_reach_its_sibling(tmp_path):
    s = _small(tmp_path)
    _simulate(s, "e1")
    _simulate(s, "e2")
    label = "labeled_highway/training/label_2/000000.txt"
    mine, theirs = tmp_path / "data" / "e2" / label, tmp_path / "data" / "e1" / label
    before = theirs.read_bytes()
    write_labels(mine, np.zeros((0, 7)), [], default_calib())  # as a correction would
    assert mine.read_text() == "" and theirs.read_bytes() == before


@pytest.mark.parametrize("change", [{"seed": 5}, {"pool_urban": 2}])
def test_a_sibling_of_another_seed_or_size_is_not_linked_from(tmp_path, change):
    s = _settings(tmp_path)
    _simulate(s, "e1")
    other = replace(s, seed=change.get("seed", s.seed),
                    data=replace(s.data, pool_urban=change.get("pool_urban", s.data.pool_urban)))
    seen = Stages()
    _simulate(other, "e2", seen)
    pool = "pool_urban/training/velodyne/000000.bin"
    assert seen.done["sim pool_urban"] == other.data.pool_urban
    assert ((tmp_path / "data" / "e1" / pool).stat().st_ino
            != (tmp_path / "data" / "e2" / pool).stat().st_ino)
    # Of another size, the other splits are still the same frames: those are linked.
    linked = "linked test_urban from e1" in seen.done
    assert linked == ("seed" not in change)


@pytest.mark.parametrize("damage", ["manifest", "file", "temp"])
def test_a_damaged_incomplete_or_temporary_sibling_is_not_linked_from(tmp_path, damage):
    s = _small(tmp_path, pool_urban=3)
    _simulate(s, "e1")
    src = tmp_path / "data" / "e1" / "pool_urban"
    if damage == "manifest":
        (src / "manifest.json").unlink()
    elif damage == "file":
        (src / "training" / "sim_gt" / "000002.json").unlink()
    else:  # a writer's unfinished folder (pid 999999999: no such process)
        src.parent.rename(tmp_path / "data" / "e1.tmp-999999999-x1")
    seen = Stages()
    _simulate(s, "e2", seen)
    whole = "sim labeled_highway" if damage == "temp" else "linked labeled_highway from e1"
    assert seen.done == {whole: 1, "sim pool_urban": 3}
    assert len(_files(tmp_path / "data" / "e2" / "pool_urban")) == 1 + 4 * 3


def test_where_links_are_refused_the_files_are_copied(tmp_path, monkeypatch):
    s = _small(tmp_path)
    _simulate(s, "e1")

    def refuse(src, dst, **kw):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(os, "link", refuse)
    seen = Stages()
    _simulate(s, "e2", seen)
    assert seen.done == {"copied labeled_highway from e1": 1, "copied pool_urban from e1": 1}
    for split in ("labeled_highway", "pool_urban"):
        mine, theirs = tmp_path / "data" / "e2" / split, tmp_path / "data" / "e1" / split
        assert all(p.stat().st_nlink == 1 for p in _files(mine).values())
        _same_bytes(mine, theirs)


@pytest.mark.parametrize("code", [errno.EACCES, errno.ENOSPC])
def test_a_sibling_that_cannot_be_read_is_passed_over_but_a_full_disk_is_said(tmp_path, monkeypatch, code):
    s = _small(tmp_path)
    _simulate(s, "e1")

    def fail(*args, **kw):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "link", fail)
    monkeypatch.setattr(shutil, "copy2", fail)
    seen = Stages()
    if code == errno.ENOSPC:
        with pytest.raises(NoSpaceError, match="while writing the data set .*e2/labeled_highway"):
            _simulate(s, "e2", seen)
        assert list((tmp_path / "data" / "e2").iterdir()) == []
    else:
        _simulate(s, "e2", seen)
        assert seen.done == {"sim labeled_highway": 1, "sim pool_urban": 1}


def test_linking_stopped_halfway_leaves_no_split_and_a_sibling_replaced_meanwhile_is_given_up(
        tmp_path, monkeypatch):
    s = _small(tmp_path, labeled_highway=2)
    _simulate(s, "e1")
    link, calls = os.link, []

    def stop_at_the_third(src, dst, **kw):
        calls.append(dst)
        if len(calls) == 3:
            raise KeyboardInterrupt
        link(src, dst, **kw)

    monkeypatch.setattr(os, "link", stop_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        _simulate(s, "e2")
    assert list((tmp_path / "data" / "e2").iterdir()) == []  # no half split, no temporary folder
    src = tmp_path / "data" / "e1" / "labeled_highway"

    def replace_the_source_first(src_file, dst, **kw):
        if not calls:  # the sibling is re-simulated as a whole: a new folder, same files
            shutil.copytree(src, src.with_name("again"))
            shutil.rmtree(src)
            src.with_name("again").rename(src)
        calls.append(dst)
        link(src_file, dst, **kw)

    calls.clear()
    monkeypatch.setattr(os, "link", replace_the_source_first)
    seen = Stages()
    _simulate(s, "e2", seen)
    assert seen.done == {"sim labeled_highway": 2, "linked pool_urban from e1": 1}


def test_a_sibling_re_simulated_after_it_was_chosen_is_given_up(tmp_path, monkeypatch):
    import alwork.sim.share as share

    s = _small(tmp_path)
    _simulate(s, "e1")
    whole = share.complete_files

    def then_resimulated(folder, manifest):
        files = whole(folder, manifest)
        if folder.name == "pool_urban":  # another seed's frame, put in place as init would
            write_dataset(folder, "urban", 1, 99, None, None, overwrite=True)
        return files

    monkeypatch.setattr(share, "complete_files", then_resimulated)
    seen = Stages()
    _simulate(s, "e2", seen)
    assert seen.done == {"linked labeled_highway from e1": 1, "sim pool_urban": 1}
