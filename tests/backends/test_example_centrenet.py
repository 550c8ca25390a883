"""examples/alwork_centrenet, a plug-in package alwork does not ship: its detector and
its rule, found by entry point, run init and two rounds through alwork's CLI; the slow
variant pip-installs the package first."""

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch
from plugin_helpers import cli, register, tiny_config
from sqlalchemy import select

from alwork.pool import export_queries, get_experiment, open_db, status_table, transaction
from alwork.pool.schema import Frame, Round, Score

EXAMPLE = Path(__file__).parents[2] / "examples" / "alwork_centrenet"
OPTIONS = '\n[backend]\nfactory = "centrenet"\noptions = { steps = 4, range_m = 24.0, resolution = 1.0, mc_samples = 3 }\n'


@pytest.fixture
def on_path(tmp_path, monkeypatch):
    """The package's source on sys.path, with the entry points of its own pyproject
    (what an install would register)."""
    meta = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    site = tmp_path / "site"
    register(site, "alwork_centrenet", meta["entry-points"])
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.syspath_prepend(str(EXAMPLE / "src"))
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    return site


def _scores(db: str, name: str, round_index: int) -> dict[str, tuple]:
    with transaction(open_db(db), read_only=True) as s:
        exp = get_experiment(s, name)
        rows = s.execute(
            select(Frame.key, Frame.n_boxes, Score.mi, Score.tv)
            .join(Score, Score.frame_id == Frame.id).join(Round, Round.id == Score.round_id)
            .where(Round.experiment_id == exp.id, Round.round_index == round_index)
        ).all()
    return {r.key: (r.n_boxes, r.mi, r.tv) for r in rows}


def test_the_example_detector_and_rule_run_two_rounds(on_path, tmp_path):
    db = f"sqlite:///{tmp_path}/a.sqlite"
    torch.set_num_threads(1)
    assert cli("init", "e", "--config", tiny_config(tmp_path, OPTIONS), "--db", db) == 0
    assert cli("round", "e", "--db", db, "--strategy", "mi_per_box", "--batch", "2") == 0
    assert cli("round", "e", "--db", db, "--strategy", "coreset", "--batch", "2") == 0
    with transaction(open_db(db), read_only=True) as s:
        table = status_table(s, "e", metrics={"f1_centre@2m": "f1_centre@2m"})
    assert list(table["status"]) == ["done"] * 3 and list(table["frames"]) == [3, 5, 7]
    assert "test_urban f1_centre@2m" in table.columns
    # Round 1 took the two frames of largest MI per box, computed here from what it stored.
    scores = _scores(db, "e", 1)
    assert len(scores) == 6 and all(tv is None and mi is not None for _, mi, tv in scores.values())
    ratio = {k: mi / max(1, n) for k, (n, mi, _) in scores.items()}
    expected = sorted(ratio, key=lambda k: (-ratio[k], k))[:2]
    assert list(export_queries(open_db(db), "e", 1, None)["key"]) == expected
    assert (tmp_path / "runs" / "e" / "centrenet_round_002.pt").is_file()


def test_the_example_trains_the_same_weights_again(on_path, tmp_path):
    from alwork.api import BackendContext, FrameRef
    from alwork.config.settings import Settings
    from alwork.sim import LidarConfig, write_dataset
    from alwork_centrenet.backend import make_backend

    write_dataset(tmp_path / "d", "urban", 2, seed=1, lidar_cfg=LidarConfig(max_range=24.0, azimuth_resolution_deg=0.8))
    refs = [FrameRef(i, f"d/{i:06d}", str(tmp_path / "d"), "sim", "urban", "labeled", None, None, 0) for i in range(2)]
    ctx = BackendContext(Settings(seed=5), tmp_path / "runs", {"steps": 3, "range_m": 24.0, "resolution": 1.0})
    a = torch.load(make_backend(ctx).train(refs, None, 1))
    b = torch.load(make_backend(ctx).train(refs, None, 1))
    c = torch.load(make_backend(ctx).train(refs, None, 2))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)  # another round, another seed
    s1 = make_backend(ctx).score(tmp_path / "runs" / "centrenet_round_002.pt", refs)
    s2 = make_backend(ctx).score(tmp_path / "runs" / "centrenet_round_002.pt", refs[1:])
    np.testing.assert_array_equal(s1["mi"].to_numpy()[1:], s2["mi"].to_numpy())  # chunking changes nothing


@pytest.mark.slow
def test_the_example_package_installs_and_runs(tmp_path):
    target = tmp_path / "site"
    # Built from a copy: a build leaves its egg-info beside the sources.
    shutil.copytree(EXAMPLE, tmp_path / "pkg")
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(target), str(tmp_path / "pkg")], check=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), str(Path(__file__).parents[2])]),
           "ALWORK_RUNS": str(tmp_path / "runs"), "OMP_NUM_THREADS": "1"}
    db = f"sqlite:///{tmp_path}/a.sqlite"
    config = tiny_config(tmp_path, OPTIONS)
    for args in (["init", "e", "--config", str(config)], ["round", "e", "--strategy", "mi_per_box", "--batch", "2"],
                 ["round", "e", "--strategy", "mi", "--batch", "2"]):
        subprocess.run([sys.executable, "-m", "alwork", *args, "--db", db], env=env, check=True,
                       capture_output=True, text=True)
    with transaction(open_db(db), read_only=True) as s:
        assert list(status_table(s, "e")["frames"]) == [3, 5, 7]


STUDY = """
[study]
name = "cn"
strategies = ["random", "mi_per_box"]
seeds = [0]
rounds = 2
out = "{out}"
"""


@pytest.mark.slow
def test_a_study_and_the_planner_run_on_the_example_detector(on_path, tmp_path, capsys):
    db = f"sqlite:///{tmp_path}/a.sqlite"
    config = tiny_config(tmp_path, OPTIONS + STUDY.format(out=tmp_path / "reports"))
    # Ten pool frames: random's four rounds of two fit in it.
    config.write_text(config.read_text().replace("pool_urban = 6", "pool_urban = 10"))
    assert cli("study", config, "--db", db) == 0
    assert (tmp_path / "reports" / "cn" / "report.md").is_file()
    capsys.readouterr()
    assert cli("plan", "cn", "--target", "0.9", "--metric", "f1_centre@2m", "--db", db) == 0
    out = capsys.readouterr().out
    assert "test_urban f1_centre@2m" in out and "| random | 1 |" in out
