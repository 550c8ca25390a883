"""A full disk: one line "no space left on DEVICE while writing WHAT", no half-written
file under its final name, no temporary file left, and the same command finishing once
space is back. Real full disks (a small tmpfs, root only, else skipped) for sim, init's
data, round 0's checkpoint and the database; a fault-injecting write for the rest."""

from __future__ import annotations

import errno
import sqlite3
from pathlib import Path

import pytest
from faults import SmallDisk, cli, one_line, pool_invariants, temp_files, tiny_config

from alwork.errors import NoSpaceError


@pytest.fixture
def disks(tmp_path):
    d = SmallDisk(tmp_path)
    yield d
    d.unmount_all()


def test_sim_on_a_full_disk_stops_with_one_line_and_finishes_once_space_is_back(disks, capsys):
    disk = disks.mount("disk", "4m")
    filler = disks.fill(disk, leave=300_000)  # a frame is about 0.25 MB: room for one
    out = disk / "urban"
    code, _, err = cli(capsys, "sim", "--frames", "4", "--out", out)
    assert code == 1
    one_line(err, f"error: no space left on {disk} while writing the data set {out}",
             "free some space and run the command again")
    assert not out.exists() and temp_files(disk) == []
    filler.unlink()
    code, _, err = cli(capsys, "sim", "--frames", "4", "--out", out)
    assert code == 0, err
    assert len(list((out / "training" / "velodyne").iterdir())) == 4


def _init(capsys, tmp: Path, db: Path) -> tuple[int, str]:
    code, _, err = cli(capsys, "init", "e", "--config", tmp / "tiny.toml", "--db", f"sqlite:///{db}")
    return code, err


def test_init_on_a_full_disk_resumes_once_space_is_back(disks, capsys, monkeypatch):
    """The data's disk full, then the checkpoint's: each time one line and exit 1; the
    same init then finishes, the pool's invariants intact and no temporary file left."""
    data_disk, runs_disk = disks.mount("d", "8m"), disks.mount("r", "64m")
    tiny_config(disks.base, data={"root": f"{data_disk}/data"})
    monkeypatch.setenv("ALWORK_RUNS", str(runs_disk / "runs"))
    db = disks.base / "a.sqlite"

    filler = disks.fill(data_disk, leave=400_000)
    code, err = _init(capsys, disks.base, db)
    assert code == 1
    one_line(err, f"error: no space left on {data_disk} while writing the data set {data_disk}/data/e/")
    assert temp_files(data_disk) == []
    filler.unlink()

    filler = disks.fill(runs_disk, leave=100_000)  # less than a round-0 checkpoint
    code, err = _init(capsys, disks.base, db)
    assert code == 1
    one_line(err, f"error: no space left on {runs_disk} while writing {runs_disk}/runs/e/round_000.pt")
    assert temp_files(runs_disk) == [] and not (runs_disk / "runs" / "e" / "round_000.pt").exists()
    filler.unlink()

    code, err = _init(capsys, disks.base, db)
    assert code == 0, err
    pool_invariants(db)
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT status FROM rounds").fetchall() == [("done",)]
        assert con.execute("SELECT COUNT(*) FROM frames").fetchone() == (6,)
    assert temp_files(data_disk, runs_disk) == []


def test_a_database_on_a_full_disk_rolls_back_and_the_round_finishes_later(disks, capsys, monkeypatch):
    runs = disks.base / "runs"
    monkeypatch.setenv("ALWORK_RUNS", str(runs))
    tiny_config(disks.base)
    db_disk = disks.mount("db", "4m")
    db = db_disk / "a.sqlite"
    code, err = _init(capsys, disks.base, db)
    assert code == 0, err
    with sqlite3.connect(db) as con:
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        before = con.execute("SELECT COUNT(*) FROM scores").fetchone()
    filler = disks.fill(db_disk, leave=0)
    code, _, err = cli(capsys, "round", "e", "--db", f"sqlite:///{db}")
    assert code == 1
    one_line(err, f"error: no space left on {db_disk} while writing the database",
             "the transaction was rolled back")
    filler.unlink()
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT COUNT(*) FROM scores").fetchone() == before
    code, out, err = cli(capsys, "round", "e", "--db", f"sqlite:///{db}")
    assert code == 0, err
    assert "e round 1 [mi] done" in out
    pool_invariants(db)
    assert temp_files(runs) == []


# -- a fault-injecting write: the disk fills after N bytes -----------------------------

def fills_after(room: int):
    """Stands in for ``Path.write_bytes``: writes the first ``room`` bytes, then fails as
    a full disk does (ENOSPC), leaving the partial file there."""
    real = Path.write_bytes
    left = [room]

    def write_bytes(path: Path, data) -> int:
        data = bytes(data)
        if len(data) <= left[0]:
            left[0] -= len(data)
            return real(path, data)
        real(path, data[: left[0]])
        left[0] = 0
        raise OSError(errno.ENOSPC, "No space left on device")

    return write_bytes


@pytest.mark.parametrize("room", [0, 10, 1000])
def test_an_atomic_write_that_meets_a_full_disk_leaves_the_old_file_whole(tmp_path, monkeypatch, room):
    from alwork.fileio import atomic_write

    target = tmp_path / "table.csv"
    target.write_text("old contents\n")
    monkeypatch.setattr(Path, "write_bytes", fills_after(room))
    with pytest.raises(NoSpaceError, match=f"no space left on .* while writing {target}"):
        atomic_write(target, "x" * 5000)
    assert target.read_text() == "old contents\n" and temp_files(tmp_path) == []


def test_a_checkpoint_that_meets_a_full_disk_is_not_kept(tmp_path, monkeypatch):
    import torch

    from alwork.model.checkpoint import load_checkpoint, save_checkpoint

    path = tmp_path / "round_000.pt"
    payload = {"config": {"a": 1}, "model_state": {"w": torch.ones(1000)}}
    monkeypatch.setattr(Path, "write_bytes", fills_after(2000))
    with pytest.raises(NoSpaceError, match=f"while writing {path}"):
        save_checkpoint(path, payload)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    save_checkpoint(path, payload)
    assert torch.equal(load_checkpoint(path)["model_state"]["w"], torch.ones(1000))


def test_a_quota_is_a_full_disk_too(tmp_path):
    from alwork.fileio import writing

    with pytest.raises(NoSpaceError, match=f"no space left on .* while writing the report {tmp_path}"):
        with writing(f"the report {tmp_path}", tmp_path):
            raise OSError(errno.EDQUOT, "Disk quota exceeded")
