"""The candidates diagnostic at tiny scale: a second study that changes only its name, its
[study] runs and ``[al] candidates`` reuses the first's round-0 checkpoint (copied, not
retrained), meets the same frames, and scripts/candidates_diagnostic.py sets the two
studies' AUBC side by side."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch
from sqlalchemy import select

from alwork.errors import AlworkError
from alwork.fileio import sha256_file
from alwork.model.checkpoint import load_checkpoint, save_checkpoint
from alwork.pool import open_db, transaction
from alwork.pool.schema import Experiment, Round
from tiny import STUDY, write_tiny

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"
ONE_RULE = {"strategies": ["mi"], "seeds": [0], "aa_control": False, "full_reference": False}


def _study(root: Path, cfg: Path, db: str) -> None:
    env = dict(os.environ, ALWORK_RUNS=str(root / "runs"))
    out = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                         capture_output=True, text=True, env=env, cwd=root)
    assert out.returncode == 0, out.stderr[-2000:]


def _round0(db: str, experiment: str) -> tuple[str, str]:
    with transaction(open_db(db), read_only=True) as s:
        rnd = s.execute(select(Round).join(Experiment).where(
            Experiment.name == experiment, Round.round_index == 0)).scalar_one()
        return rnd.checkpoint_path, rnd.checkpoint_sha256


@pytest.mark.slow
def test_an_all_candidates_study_reuses_round0_and_is_set_beside_the_subset_one(tmp_path, monkeypatch, capsys):
    db = f"sqlite:///{tmp_path}/alwork.sqlite"
    subset = write_tiny(tmp_path / "subset.toml", STUDY, study={**ONE_RULE, "name": "sub"}, al={"candidates": 3})
    full = write_tiny(tmp_path / "full.toml", STUDY, study={**ONE_RULE, "name": "sub_all"}, al={"candidates": 0})
    _study(tmp_path, subset, db)
    (shared,) = (tmp_path / "runs").glob("_round0-s0-*.pt")
    monkeypatch.syspath_prepend(str(SCRIPTS))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    import candidates_diagnostic

    # Before the second study runs, the check names the file it will copy ...
    candidates_diagnostic.main([str(subset), str(full), "--db", db, "--check-round0"])
    assert capsys.readouterr().out == f"sub_all-mi-s0: round 0 copied from {shared} (sub-mi-s0's)\n"
    # ... and refuses a config whose round 0 would differ (another training schedule).
    other = write_tiny(tmp_path / "other.toml", STUDY, study={**ONE_RULE, "name": "sub_all"},
                       al={"candidates": 0}, train={"steps": 4})
    with pytest.raises(AlworkError, match="differs, so it would be trained again"):
        candidates_diagnostic.main([str(subset), str(other), "--db", db, "--check-round0"])
    # Retraining would write the same weights (same seed), so mark the shared copy: one
    # weight changed. A second study that copies it has the mark; one that trains has not.
    payload = load_checkpoint(shared)
    first = next(iter(payload["model_state"]))
    payload["model_state"][first] = payload["model_state"][first] + 1.0
    save_checkpoint(shared, payload)
    _study(tmp_path, full, db)
    assert list((tmp_path / "runs").glob("_round0-s0-*.pt")) == [shared]  # one round-0 key for both
    path, digest = _round0(db, "sub_all-mi-s0")
    assert digest == sha256_file(shared)
    marked = load_checkpoint(path)["model_state"][first]
    assert torch.equal(marked, payload["model_state"][first])
    # Same frames, file for file: the data are simulated from the seed, not the study's name.
    for split in ("labeled_highway", "pool_urban", "test_urban"):
        a = sorted((tmp_path / "data" / "sub-s0" / "sub-mi-s0" / split).rglob("*.bin"))
        b = sorted((tmp_path / "data" / "sub_all-s0" / "sub_all-mi-s0" / split).rglob("*.bin"))
        assert a and [p.read_bytes() for p in a] == [p.read_bytes() for p in b], split

    candidates_diagnostic.main([str(subset), str(full), "--db", db])
    printed = capsys.readouterr().out
    table = pd.read_csv(tmp_path / "reports" / "sub_all" / "candidates_diagnostic.csv")
    assert table["metric"].tolist() == ["f1@0.5", "f1@0.7", "ap", "ap@0.7"]
    assert (table["strategy"] == "mi").all() and (table["rounds"] == 3).all()  # rounds 0, 1, 2
    assert (table["acquired_frames"] == 4).all() and (table["candidates_subset"] == 3).all()
    assert (table["aubc_all_minus_subset"] == table["aubc_all"] - table["aubc_subset"]).all()
    assert "| mi | 0 | f1@0.5 | 3 | 4 | 3 |" in printed
    with pytest.raises(AlworkError, match="al.candidates is 3, expected 0"):
        candidates_diagnostic.main([str(full), str(subset), "--db", db])
