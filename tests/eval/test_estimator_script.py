"""scripts/uncertainty_estimators.py on given detectors and test folders: each seed scored
on its own frames, nothing simulated or trained, parts read back on a rerun, an unfinished
detector refused."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import torch

from alwork.config.settings import load_settings
from alwork.data.dataset import KittiDataset
from alwork.data.samples import load_samples
from alwork.experiment import _simulate
from alwork.model.train import train
from tiny import DROP, EXPERIMENT, write_tiny

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "uncertainty_estimators.py"
# Two drives of two urban test frames; the pool is not read.
DATA = {"labeled_highway": 2, "pool_urban": DROP, "pool_drives": 1, "frames_per_drive": 2,
        "test_highway": 0, "test_urban": 4}
MODEL = {"variant": "epistemic_aleatoric"}  # every score of the table, the aleatoric one included


@pytest.fixture(scope="module")
def given(tmp_path_factory):
    """Two one-step detectors (seeds 0, 1), each with its own simulated test folder, and a
    config whose data root is empty."""
    tmp = tmp_path_factory.mktemp("given")
    for m in (0, 1):
        cfg = write_tiny(tmp / f"sim{m}.toml", EXPERIMENT, root=tmp, seed=m, model=MODEL,
                         data={**DATA, "root": f"{{root}}/data{m}"})
        s = load_settings(cfg)
        _simulate(s, "estimators")
        samples = load_samples(KittiDataset(str(tmp / f"data{m}" / "estimators" / "labeled_highway")),
                               s.grid, s.labels)
        with torch.enable_grad():
            train(samples, s.grid, s.model, s.train, s.labels, m, tmp / f"ck_s{m}.pt")
    cfg = write_tiny(tmp / "table.toml", EXPERIMENT, root=tmp, model=MODEL, data={**DATA, "root": "{root}/empty"})
    return tmp, cfg


def _run(tmp: Path, cfg: Path, out: str, *extra: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, str(SCRIPT), "--config", str(cfg), "--checkpoint", str(tmp / "ck_s{m}.pt"),
         "--test-urban", str(tmp / "data{m}" / "estimators" / "test_urban"), "--seeds", "0", "1",
         "--design-seeds", "--cluster-seeds", "--deep", "0,1", "--cache", str(tmp / "cache"), "--out", str(tmp / out), *extra],
        capture_output=True, text=True, env=env, cwd=tmp)


def test_given_detectors_are_scored_on_their_own_frames_and_read_back(given):
    tmp, cfg = given
    first = _run(tmp, cfg, "out")
    assert first.returncode == 0, first.stderr[-3000:]
    assert not (tmp / "empty").exists()  # nothing simulated
    table = pd.read_csv(tmp / "out" / "estimators.csv")
    rows = {(r.estimator, r.score): r for r in table.itertuples()}
    # --design-seeds and --cluster-seeds empty: the paper's MC design only, besides the deterministic pass.
    assert set(table["setting"]) == {"one pass", "count of fused detections", "fused boxes 0.05 <= p < 0.5",
                                     "paper (p model 0.5, fc1-fc3, 20 passes, frame masks)",
                                     "K = 2, cluster fusion"}
    assert rows[("mc_dropout", "mi")].seeds == 2 and rows[("deterministic", "softmax_entropy")].seeds == 2
    assert rows[("deep_ensemble", "mi_fused")].seeds == 1  # one ensemble, on seed 0's frames
    dist = pd.read_csv(tmp / "out" / "estimators_by_distance.csv")
    per_score = dist.groupby(["estimator", "setting", "score"])["range_m"].apply(list)
    assert all(v == ["0-20", "20-40", "40+"] for v in per_score)
    assert ("baseline", "count of fused detections", "n_detections") not in per_score.index
    # A rerun reads every part back: the same table, cost ratios included.
    second = _run(tmp, cfg, "again")
    assert second.returncode == 0, second.stderr[-3000:]
    assert "seed 0:" not in second.stdout
    pd.testing.assert_frame_equal(pd.read_csv(tmp / "again" / "estimators.csv"), table)


def test_a_detector_short_of_the_configs_steps_is_refused(given, tmp_path):
    tmp, _ = given
    cfg = write_tiny(tmp_path / "longer.toml", EXPERIMENT, root=tmp_path, model=MODEL, train={"steps": 2})
    out = _run(tmp, cfg, "refused", "--cache", str(tmp_path / "cache"))
    assert out.returncode != 0
    assert "trained 1 steps, the config 2" in out.stderr
