"""Shared pieces of the fault-injection tests (``tests/test_faults_*.py``): a tiny
experiment config, the CLI run in this process, and the checks every fault test makes."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from alwork.cli import main

# Two highway frames to learn from, two urban pool frames, one test frame each; one
# training step on a 16 m grid: round 0 of `alwork init` takes a few seconds on a CPU.
TINY = """
seed = 0
[grid]
x_range = [0.0, 16.0]
y_range = [-8.0, 8.0]
[model]
rpn_pre_nms_top_n_test = 100
rpn_post_nms_top_n_test = 10
[train]
steps = 1
checkpoint_every = 1
[scoring]
mc_samples = 2
[data]
root = "{root}/data"
labeled_highway = 2
pool_urban = 2
test_highway = 1
test_urban = 1
[al]
batch_frames = 1
epochs = 1
min_steps = 1
"""


def tiny_config(tmp_path: Path, extra: str = "") -> Path:
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY.format(root=tmp_path) + extra)
    return cfg


def cli(capsys, *argv) -> tuple[int, str, str]:
    """``alwork ARGV`` in this process: exit status, stdout, stderr."""
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def one_line(err: str, *parts: str) -> None:
    """``err`` is one line, no traceback, holding every one of ``parts``."""
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for p in parts:
        assert p in err, err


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
