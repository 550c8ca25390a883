"""The ``external`` backend (score files, the team's train and evaluate commands) and
``alwork round --scores FILE``: selections follow the file; a missing frame, a frame
listed twice, a NaN score, a failing command are one line each, and nothing is stored."""

import json
import shutil
import sqlite3
import sys

import pandas as pd
import pytest
from plugin_helpers import cli, tiny_config
from sqlalchemy import func, select

from alwork.errors import DataError
from alwork.backends.external import read_score_file, scores_for
from alwork.pool import FrameRef, export_queries, open_db, status_table, transaction
from alwork.pool.schema import Score

TRAIN = """
import sys
labeled, ckpt, rnd = sys.argv[1:4]
n = sum(1 for _ in open(labeled))
if n == 0:
    sys.exit("train.py: empty labeled list")
open(ckpt, "w").write(f"{rnd} {n}\\n")
"""

EVALUATE = """
import json, sys
ckpt, split, frames, out = sys.argv[1:5]
n = int(open(ckpt).read().split()[1])
json.dump({"f1@0.5": n / (n + 10), "n_frames": sum(1 for _ in open(frames))}, open(out, "w"))
"""


def _config(tmp_path, train: str = TRAIN) -> str:
    (tmp_path / "train.py").write_text(train)
    (tmp_path / "eval.py").write_text(EVALUATE)
    py = sys.executable
    return tiny_config(tmp_path, f"""
[backend]
factory = "external"
options = {{ scores = "{tmp_path}/farm/round{{round}}.csv", train = "{py} {tmp_path}/train.py {{labeled_list}} {{checkpoint}} {{round}}", evaluate = "{py} {tmp_path}/eval.py {{checkpoint}} {{split}} {{frame_list}} {{metrics}}" }}
""")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """An external-backend experiment after round 0, made once: (folder, database file)."""
    root = tmp_path_factory.mktemp("external")
    mp = pytest.MonkeyPatch()
    mp.setenv("ALWORK_RUNS", str(root / "runs"))
    try:
        assert cli("init", "e", "--config", _config(root), "--db", f"sqlite:///{root}/a.sqlite") == 0
    finally:
        mp.undo()
    (root / "farm").mkdir()
    return root, root / "a.sqlite"


@pytest.fixture
def exp(made, tmp_path, monkeypatch):
    """A copy of ``made``'s database (frames, round 0) for one test; its folder is
    ``tmp_path`` (score files in ``tmp_path/farm``). Returns (db url, pool keys)."""
    root, db_file = made
    shutil.rmtree(root / "farm")
    (root / "farm").mkdir()
    with sqlite3.connect(db_file) as src, sqlite3.connect(tmp_path / "a.sqlite") as dst:
        src.backup(dst)  # the WAL's pages too, which a file copy would miss
    (tmp_path / "farm").symlink_to(root / "farm")
    monkeypatch.setenv("ALWORK_RUNS", str(root / "runs"))
    db = f"sqlite:///{tmp_path}/a.sqlite"
    return db, export_pool(db)


def export_pool(db: str) -> list[str]:
    from alwork.pool import get_experiment, transaction
    from alwork.pool.store import frame_refs

    with transaction(open_db(db), read_only=True) as s:
        return [f.key for f in frame_refs(s, get_experiment(s, "e").id, "pool")]


def _scores(keys, mi) -> pd.DataFrame:
    return pd.DataFrame({"frame_key": keys, "mi": mi})


def _n_scores(db: str) -> int:
    with open_db(db).connect() as c:
        return c.execute(select(func.count()).select_from(Score)).scalar_one()


def _rounds(db: str) -> int:
    """The experiment's rounds, as ``alwork status`` lists them."""
    with transaction(open_db(db), read_only=True) as s:
        return len(status_table(s, "e"))


def test_round_zero_runs_the_teams_commands_and_reads_their_metrics(exp):
    db, pool = exp
    with transaction(open_db(db), read_only=True) as s:
        table = status_table(s, "e", metrics={"f1@0.5": "f1@0.5"})
    assert list(table["frames"]) == [3] and list(table["status"]) == ["done"]
    # eval.py: f1 = n / (n + 10) for the n = 3 frames train.py was given.
    assert table["test_urban f1@0.5"].iloc[0] == pytest.approx(3 / 13)


def test_a_round_selects_by_the_files_scores(exp, tmp_path, capsys):
    db, pool = exp
    mi = [0.1, 0.9, 0.3, 0.8, 0.2, 0.05]
    _scores(pool, mi).to_csv(tmp_path / "farm" / "round1.csv", index=False)
    assert cli("round", "e", "--db", db, "--strategy", "mi", "--batch", "2") == 0
    queries = export_queries(open_db(db), "e", 1, None)
    assert list(queries["key"]) == [pool[1], pool[3]]  # the two largest MI, in rank order
    assert list(queries["score"]) == [0.9, 0.8]
    assert (tmp_path / "farm").resolve().parent.joinpath("runs", "e", "round_001.ckpt").read_text() == "1 5\n"


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda df: df.iloc[1:], "no scores for pool frame {first}"),
        (lambda df: pd.concat([df, df.iloc[[2]]]), "frame '{third}' is listed twice"),
        (lambda df: df.assign(mi=[0.1, float("nan"), 0.3, 0.8, 0.2, 0.05]), "mi of frame '{second}' is nan"),
        (lambda df: df.assign(mi=["0.1", "high", "0.3", "0.8", "0.2", "0.05"]), "mi of frame '{second}' is 'high'"),
    ],
    ids=["missing", "duplicated", "nan", "text"],
)
def test_a_bad_score_file_is_refused_and_nothing_is_stored(exp, tmp_path, capsys, edit, message):
    db, pool = exp
    df = edit(_scores(pool, [0.1, 0.9, 0.3, 0.8, 0.2, 0.05]))
    df.to_csv(tmp_path / "farm" / "round1.csv", index=False)
    capsys.readouterr()
    assert cli("round", "e", "--db", db, "--strategy", "mi", "--batch", "2") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert message.format(first=pool[0], second=pool[1], third=pool[2]) in err[0]
    assert _rounds(db) == 1 and _n_scores(db) == 0
    # The same file given with --scores is refused the same way.
    assert cli("round", "e", "--db", db, "--scores", tmp_path / "farm" / "round1.csv") == 1
    assert _rounds(db) == 1 and _n_scores(db) == 0


def test_round_scores_file_selects_without_the_backends_scoring(exp, tmp_path):
    db, pool = exp
    # Parquet, frames by the data set's id; extra frames are ignored. The backend's own
    # file for round 1 does not exist: only --scores is read.
    ids = [k.rsplit("/", 1)[1] for k in pool]
    pd.DataFrame({"frame_id": ids + ["999999"], "tv": [3.0, 1.0, 2.0, 6.0, 5.0, 4.0, 9.0],
                  "n_detections": [1, 2, 3, 4, 5, 6, 7]}).to_parquet(tmp_path / "s.parquet")
    assert cli("round", "e", "--db", db, "--scores", tmp_path / "s.parquet", "--strategy", "tv", "--batch", "3") == 0
    queries = export_queries(open_db(db), "e", 1, None)
    assert list(queries["key"]) == [pool[3], pool[4], pool[5]]
    assert _n_scores(db) == 6


def test_a_failing_train_command_stops_the_round_with_its_last_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    db = f"sqlite:///{tmp_path}/a.sqlite"
    config = _config(tmp_path, train="import sys\nsys.exit('train.py: out of GPU memory')\n")
    assert cli("init", "e", "--config", config, "--db", db) == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "error: train command exited with status 1: train.py: out of GPU memory")
    (tmp_path / "train.py").write_text("pass\n")  # exits 0, writes nothing
    assert cli("round", "e", "--db", db) == 1
    assert "train command exited 0 but wrote no checkpoint" in capsys.readouterr().err


def test_score_file_checks_by_hand(tmp_path):
    path = tmp_path / "s.csv"
    path.write_text("frame_id,mi,n_detections\n000007,0.5,2\n000008,0.25,0\n")
    table = read_score_file(path)
    refs = [FrameRef(40, "pool_urban/000008", "/d", "sim", "urban", "pool", 1, None),
            FrameRef(41, "pool_urban/000007", "/d", "sim", "urban", "pool", 1, None)]
    got = scores_for(table, refs)
    assert got.to_dict("list") == {"frame_id": [40, 41], "mi": [0.25, 0.5], "n_detections": [0, 2]}
    twin = refs + [FrameRef(42, "pool_highway/000007", "/d", "sim", "highway", "pool", 1, None)]
    with pytest.raises(DataError, match="frame_id '000007' names both pool_urban/000007 and pool_highway/000007"):
        scores_for(table, twin)
    path.write_text("frame_id,n_detections\n000007,2\n")
    with pytest.raises(DataError, match="no score column"):
        read_score_file(path)
    path.write_text(json.dumps({"a": 1}))
    with pytest.raises(DataError, match="frame_key or frame_id"):
        read_score_file(path)


def test_the_external_backends_options_are_checked(tmp_path):
    from alwork.errors import ConfigError
    from alwork.backends.plugins import make_backend
    from alwork.config.settings import BackendSettings, Settings

    def build(**options):
        return make_backend(Settings(backend=BackendSettings("external", options)), tmp_path)

    with pytest.raises(ConfigError, match="backend.options.train: the external backend needs a train command"):
        build(evaluate="eval")
    with pytest.raises(ConfigError, match="unknown option 'score' of the external backend"):
        build(train="t", evaluate="e", score="x")
    backend = build(train="t", evaluate="e")
    with pytest.raises(ConfigError, match="needs a score file template"):
        backend.score_file(1)
