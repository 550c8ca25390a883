"""The tiny study every study test shares: its config (a few frames on a 16 m grid, 3
training steps), a folder for it, its selections read back, and one run of it."""

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
from sqlalchemy import text

from alwork.pool import open_db

TINY = """
seed = 0
[study]
name = "tiny"
strategies = ["random", "mi"]
seeds = [0, 1]
rounds = 2
random_rounds = 3
aa_control = true
workers = 1
out = "{root}/reports"
[grid]
x_range = [0.0, 16.0]
y_range = [-8.0, 8.0]
[model]
variant = "epistemic"
rpn_pre_nms_top_n_test = 200
rpn_post_nms_top_n_test = 20
[train]
steps = 3
checkpoint_every = 3
lr = 1e-3
[scoring]
mc_samples = 3
[data]
root = "{root}/data"
labeled_highway = 3
pool_urban = 6
test_highway = 2
test_urban = 2
[al]
batch_frames = 2
epochs = 1
min_steps = 2
"""


def _setup(tmp_path: Path, name: str) -> tuple[Path, str]:
    root = tmp_path / name
    root.mkdir()
    cfg = root / "study.toml"
    cfg.write_text(TINY.format(root=root))
    return cfg, f"sqlite:///{root}/alwork.sqlite"


def _query(db: str, sql: str) -> pd.DataFrame:
    with open_db(db).connect() as c:
        return pd.read_sql(text(sql), c)


def _selections(db: str) -> pd.DataFrame:
    return _query(db, "SELECT e.name, r.round_index, f.key, a.rank FROM acquisitions a "
                      "JOIN rounds r ON r.id = a.round_id JOIN experiments e ON e.id = a.experiment_id "
                      "JOIN frames f ON f.id = a.frame_id ORDER BY e.name, r.round_index, a.rank")


def run_tiny_study(tmp: Path) -> tuple[Path, Path, str, str]:
    """The tiny study with one worker under ``tmp``: ``(tmp, config, db url, stdout)``."""
    cfg, db = _setup(tmp, "a")
    env = dict(os.environ, ALWORK_RUNS=str(tmp / "a" / "runs"))
    out = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                         capture_output=True, text=True, env=env, cwd=tmp)
    assert out.returncode == 0, out.stderr[-2000:]
    return tmp, cfg, db, out.stdout
