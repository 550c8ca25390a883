"""Shared pieces of the fault-injection tests (``tests/test_faults_*.py``): the tiny
experiment config (``tiny.EXPERIMENT``), the CLI run in this process, and the checks every
fault test makes."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from alwork.cli import main
from tiny import EXPERIMENT, tiny_toml


def tiny_config(tmp_path: Path, extra: str = "", **changes) -> Path:
    """``tmp_path/tiny.toml``: :data:`tiny.EXPERIMENT` with ``changes`` (see
    :func:`tiny.tiny`), then the raw TOML ``extra`` (sections the base lacks)."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(tiny_toml(EXPERIMENT, tmp_path, **changes) + extra)
    return cfg


def cli(capsys, *argv) -> tuple[int, str, str]:
    """``alwork ARGV`` in this process: exit status, stdout, stderr."""
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def one_line(err: str, *parts: str) -> None:
    """``err`` ends with one line holding every one of ``parts``, after nothing but
    progress lines: no traceback, no second message."""
    lines = err.rstrip("\n").split("\n")
    assert "Traceback" not in err and err.endswith("\n"), err
    assert all(" (" in line and "/" in line for line in lines[:-1]), err  # "stage: i/n (t s)"
    for p in parts:
        assert p in lines[-1], err


def temp_files(*roots: Path) -> list[Path]:
    """Every temporary file or folder alwork's writers leave on a failure, under ``roots``."""
    found = []
    for root in roots:
        if root.exists():
            found += [p for p in root.rglob("*") if ".tmp" in p.name]
    return found


def table_rows(db_file: Path) -> dict[str, int]:
    """Rows per table of a SQLite database (the 'nothing changed' check)."""
    with sqlite3.connect(db_file) as con:
        names = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        return {n: con.execute(f'SELECT COUNT(*) FROM "{n}"').fetchone()[0] for n in names}


def pool_invariants(db_file: Path) -> None:
    """Each frame acquired at most once, rounds numbered 0..n without a gap, and every
    stored checkpoint's file matching its stored hash."""
    from alwork.fileio import sha256_file

    with sqlite3.connect(db_file) as con:
        twice = con.execute("SELECT frame_id FROM acquisitions GROUP BY frame_id HAVING COUNT(*) > 1").fetchall()
        assert not twice, f"frames queried twice: {twice}"
        for (exp,) in con.execute("SELECT id FROM experiments"):
            idx = [r[0] for r in con.execute("SELECT round_index FROM rounds WHERE experiment_id=? "
                                             "ORDER BY round_index", (exp,))]
            assert idx == list(range(len(idx))), idx
        for path, digest in con.execute("SELECT checkpoint_path, checkpoint_sha256 FROM rounds "
                                        "WHERE checkpoint_path IS NOT NULL"):
            assert sha256_file(path) == digest, path


class SmallDisk:
    """tmpfs file systems of a given size, mounted for one test (root only; the test is
    skipped where mounting is not allowed) and unmounted after it."""

    def __init__(self, base: Path) -> None:
        self.base = base
        self.mounted: list[Path] = []

    def mount(self, name: str, size: str) -> Path:
        import subprocess

        import pytest

        where = self.base / name
        where.mkdir()
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or done.returncode})")
        self.mounted.append(where)
        return where

    @staticmethod
    def fill(where: Path, leave: int = 0) -> Path:
        """Fill ``where`` up to ``leave`` bytes of free space; returns the filler file."""
        import os

        filler = where / "filler"
        free = os.statvfs(where).f_bavail * os.statvfs(where).f_frsize
        with filler.open("wb") as fh:
            fh.write(b"\0" * max(0, free - leave))
        return filler

    def unmount_all(self) -> None:
        import subprocess

        for where in reversed(self.mounted):
            subprocess.run(["umount", "-l", str(where)], capture_output=True)
