"""Ray: a study's runs as Ray tasks (``alwork study --executor ray``) and the pool scored in
shards (``alwork round --score-workers K``), each compared with the one-process path.

One local Ray of 2 CPUs serves the module (starting one costs seconds); the tasks get
the driver's database, runs folder and working directory from the executor, not from
the environment Ray was started in.
"""

import math
import os
import sqlite3
import sys
from pathlib import Path

import pandas as pd
import pytest

ray = pytest.importorskip("ray")

from alwork.cli import main  # noqa: E402
from alwork.pool.schema import SCORE_COLUMNS, unpack_frame_scores  # noqa: E402
from tiny import DROP, STUDY, _selections, tiny, write_tiny  # noqa: E402

# The tiny study cut to two runs of one round each (random and mi of seed 0): phase 1
# trains the seed's round 0, phase 2 runs both at once.
SMALL = tiny(STUDY, study={"seeds": [0], "rounds": 1, "random_rounds": 1, "aa_control": DROP,
                           "full_reference": False, "workers": 2},
             data={"test_highway": 1, "test_urban": 1})

RUNS = ("tiny-mi-s0", "tiny-random-s0")


@pytest.fixture(scope="module")
def local_ray():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    # Ray's workers cannot import this module (tests/ is not on their path): send its
    # functions and classes by value, as the nested ones are.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def _study_dir(root: Path, table: dict = SMALL) -> tuple[Path, str]:
    root.mkdir(parents=True)
    cfg = write_tiny(root / "study.toml", table)
    return cfg, f"sqlite:///{root}/alwork.sqlite"


def _study(root: Path, monkeypatch, *args: str) -> str:
    """``alwork study`` of SMALL under ``root`` in this process; returns its db URL."""
    cfg, db = _study_dir(root)
    monkeypatch.setenv("ALWORK_RUNS", str(root / "runs"))
    monkeypatch.chdir(root)
    assert main(["study", str(cfg), "--db", db, *args]) == 0
    return db


@pytest.fixture(scope="module")
def local_study(tmp_path_factory):
    """SMALL run by the local executor with one worker: the reference."""
    with pytest.MonkeyPatch.context() as mp:
        root = tmp_path_factory.mktemp("local") / "s"
        return root, _study(root, mp, "--executor", "local", "--workers", "1")


def _rounds_csv(root: Path) -> pd.DataFrame:
    return pd.read_csv(root / "reports" / "tiny" / "rounds.csv")


def test_a_study_as_ray_tasks_gives_the_local_executors_results(local_ray, local_study, tmp_path, monkeypatch):
    import alwork.study.executor as study_executor

    def no_local_pool(*args, **kwargs):
        raise AssertionError("--executor ray ran a batch on the local process pool")

    monkeypatch.setattr(study_executor, "run_local", no_local_pool)
    ref_root, ref_db = local_study
    root = tmp_path / "s"
    db = _study(root, monkeypatch, "--executor", "ray", "--workers", "2")
    assert local_ray.is_initialized()  # the session this process opened is left open
    results = _rounds_csv(root)
    assert sorted(results["experiment"].unique()) == list(RUNS)
    assert (results["status"] == "done").all() and len(results) == 4  # round 0 and 1 of each
    pd.testing.assert_frame_equal(results, _rounds_csv(ref_root))
    sel = _selections(db)
    assert len(sel[sel.round_index > 0]) == 2 * 2  # batch_frames 2 per run
    pd.testing.assert_frame_equal(sel, _selections(ref_db))
    # The tasks wrote their checkpoints in the driver's runs folder ($ALWORK_RUNS was set
    # after Ray started, so the workers' environment does not have it).
    assert (root / "runs" / "tiny-mi-s0" / "round_001.pt").is_file()


def test_a_task_killed_mid_round_is_rerun_by_ray_and_resumes(local_ray, local_study, tmp_path, monkeypatch):
    """The mi run's worker SIGKILLs itself inside its first labeling transaction (the
    round engine's crash point) on its first try only; Ray re-runs the task in a new
    worker, which takes over the dead worker's lock and finishes the round."""
    from alwork.study.executor import RayExecutor
    from alwork.study.design import load_study
    from alwork.study.run import run_study_config

    _, ref_db = local_study
    cfg, db = _study_dir(tmp_path / "k")
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "k" / "runs"))
    monkeypatch.chdir(tmp_path / "k")
    tries = tmp_path / "tries"
    tries.mkdir()

    def dies_once(run, db, only_round0, device):
        # Runs in a Ray worker (pickled by value, as a nested function).
        import os as _os

        from alwork.study.run import run_one

        mark = tries / run.name
        first = not mark.exists()
        with open(mark, "a") as fh:
            fh.write(f"{_os.getpid()} {'round0' if only_round0 else 'all'}\n")
        if first and run.name == "tiny-mi-s0" and not only_round0:
            _os.environ["ALWORK_CRASH_AT"] = "label:inside"
        return run_one(run, db, only_round0, device)

    study, base = load_study(cfg)
    lines = run_study_config(study, base, db, workers=2, executor=RayExecutor(task=dies_once))
    assert [line.split(":")[0] for line in lines] == sorted(RUNS)
    attempts = {p.name: p.read_text().splitlines() for p in tries.iterdir()}
    # The leader (random) ran once for round 0 and once for the rest; mi twice: killed, then
    # re-run by Ray in another worker process.
    assert len(attempts["tiny-random-s0"]) == 2
    mi = attempts["tiny-mi-s0"]
    assert len(mi) == 2 and mi[0].split()[0] != mi[1].split()[0], mi
    with sqlite3.connect(tmp_path / "k" / "alwork.sqlite") as con:
        assert con.execute("SELECT COUNT(*) FROM rounds WHERE status != 'done'").fetchone() == (0,)
        assert con.execute("SELECT COUNT(*) FROM locks").fetchone() == (0,)
    # The resumed round selected and labeled what the uninterrupted one did.
    pd.testing.assert_frame_equal(_selections(db), _selections(ref_db))


def test_a_run_that_raises_is_one_line_and_the_batch_says_how_to_resume(local_ray, tmp_path, monkeypatch, capsys):
    from alwork.errors import AlworkError
    from alwork.study.executor import RayExecutor
    from alwork.study.design import load_study, plan_runs

    from alwork.pool import open_db

    cfg, db = _study_dir(tmp_path / "f")
    open_db(db, create=True).dispose()
    study, base = load_study(cfg)
    runs = plan_runs(study, base)

    def fails(run, db, only_round0, device):
        import torch

        if run.strategy == "mi":
            raise AlworkError(f"no model for {run.name}\nsecond line")
        # The worker's own settings, made by the executor at its edge (a denormal reads 0).
        flushed = torch.tensor([1e-323], dtype=torch.float64).mul(1.0).item() == 0.0
        return f"{run.name}: fine with {torch.get_num_threads()} thread(s), flushed {flushed}"

    with RayExecutor(task=fails) as executor, pytest.raises(AlworkError) as err:
        executor.run_batch(runs, db, 2, False, "cpu", fails)
    assert str(err.value) == "1 of 2 runs failed (tiny-mi-s0); run the same study command again to resume them"
    assert capsys.readouterr().err.splitlines() == ["error: tiny-mi-s0 failed: no model for tiny-mi-s0"]
    random = [r for r in runs if r.strategy == "random"]
    with RayExecutor(task=fails) as executor:
        # One torch thread whatever the batch: a task alone reserves the local Ray's 2 CPUs
        # but computes as a run among two does, so the results do not depend on --workers.
        assert executor.run_batch(random, db, 1, False, "cpu", fails) == ["tiny-random-s0: fine with 1 thread(s), flushed True"]
        assert executor.run_batch(random * 2, db, 2, False, "cpu", fails) == ["tiny-random-s0: fine with 1 thread(s), flushed True"] * 2


# -- scoring in shards ------------------------------------------------------------------


class _IdBackend:
    """Scores from the frame id alone, and the pid that computed them."""

    def score(self, checkpoint, frames):
        return pd.DataFrame({"frame_id": [f.id for f in frames], "mi": [f.id / 100 for f in frames],
                             "n_detections": [f.id % 3 for f in frames], "pid": os.getpid(),
                             "first": frames[0].id if frames else -1})


def test_shards_are_scored_in_workers_and_come_back_in_the_frames_order(local_ray):
    from alwork.pool.shards import ShardedScorer
    from alwork.pool.store import FrameRef

    frames = [FrameRef(i, f"pool/{i:06d}", "/data", "sim", "urban", "pool", 1, None) for i in range(30, 40)]
    scorer = ShardedScorer(_IdBackend(), _IdBackend, 3, align=2, resources={"num_cpus": 0.5})
    table = scorer.score(Path("model.pt"), frames[::-1])
    assert list(table["frame_id"]) == list(range(39, 29, -1))
    assert list(table["mi"]) == [i / 100 for i in range(39, 29, -1)]
    assert os.getpid() not in set(table["pid"])
    # 10 frames in runs of 2 (align) dealt to 3 tasks: runs 0 and 3, runs 1 and 4, run 2.
    tasks = table.groupby("first")["frame_id"].apply(list).to_dict()
    assert tasks == {39: [39, 38, 33, 32], 37: [37, 36, 31, 30], 35: [35, 34]}


def test_an_error_in_a_shard_is_raised_as_the_backends_own(local_ray):
    from alwork.pool.shards import ShardedScorer
    from alwork.pool.store import FrameRef

    class Refuses(_IdBackend):
        def score(self, checkpoint, frames):
            raise ValueError(f"backend.score: frame {frames[0].id} is bad")

    frames = [FrameRef(i, f"pool/{i}", "/data", "sim", "urban", "pool", 1, None) for i in range(4)]
    scorer = ShardedScorer(_IdBackend(), Refuses, 2, align=1, resources={"num_cpus": 1})
    with pytest.raises(ValueError, match=r"backend.score: frame [0-3] is bad"):
        scorer.score(Path("model.pt"), frames)


SCORED = tiny(STUDY, scoring={"batch_size": 2}, data={"pool_urban": 10, "test_highway": 1, "test_urban": 1})


def _stored(db_file: Path) -> tuple[list[tuple], pd.DataFrame, pd.DataFrame]:
    """``(queries and rounds, scores, features)`` as stored, by frame key."""
    with sqlite3.connect(db_file) as con:
        queries = con.execute("""SELECT f.key, q.rank, q.score FROM queries q JOIN frames f ON f.id = q.frame_id
                                 ORDER BY q.rank""").fetchall()
        queries += con.execute("""SELECT round_index, status, pool_size, pool_mi_mean, frames_labeled,
                                  train_steps FROM rounds ORDER BY round_index""").fetchall()
        scores = pd.read_sql(f"""SELECT s.round_id, s.frame_id, f.key, {', '.join(f's.{c}' for c in SCORE_COLUMNS)},
                                 s.n_detections FROM scores s JOIN frames f ON f.id = s.frame_id ORDER BY f.key""", con)
        # The strategy's frame score of each, from its round's blobs (NaN where none is stored).
        stored = {int(r): dict(zip(*(a.tolist() for a in unpack_frame_scores(ids, values))))
                  for r, ids, values in con.execute("SELECT round_id, frame_ids, scores FROM frame_scores")}
        scores["frame_score"] = [stored.get(r, {}).get(f, math.nan)
                                 for r, f in zip(scores.pop("round_id").tolist(), scores.pop("frame_id").tolist())]
        features = pd.read_sql("""SELECT f.key, x.dim, x.vector FROM features x JOIN frames f ON f.id = x.frame_id
                                  ORDER BY f.key""", con)
    return queries, scores, features


def test_score_workers_2_stores_and_selects_what_one_process_does(local_ray, tmp_path, monkeypatch, capsys,
                                                                   request):
    """One experiment, its database copied after round 0: round 1 scored in this process
    and in 2 shards of Ray tasks stores the same scores and features, bit for bit, and
    selects the same frames in the same order. Bit for bit needs the same number of torch
    threads (another count rounds float32 sums otherwise): one here, as in each shard."""
    import torch

    from alwork.backends.detector import DetectorBackend

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    request.addfinalizer(lambda: torch.set_num_threads(threads))

    root = tmp_path / "e"
    root.mkdir()
    # The experiment config: the study's without its [study] table.
    cfg = write_tiny(root / "exp.toml", SCORED, study=DROP)
    monkeypatch.setenv("ALWORK_RUNS", str(root / "runs"))
    monkeypatch.chdir(root)
    one, two = root / "one.sqlite", root / "two.sqlite"
    assert main(["init", "exp", "--config", str(cfg), "--db", f"sqlite:///{one}"]) == 0
    # SQLite's backup, not a file copy: the database runs in WAL mode, and a commit may
    # still be in the -wal file.
    with sqlite3.connect(one) as src, sqlite3.connect(two) as dst:
        src.backup(dst)
    round1 = ["round", "exp", "--strategy", "mi", "--batch", "3"]
    assert main([*round1, "--db", f"sqlite:///{one}"]) == 0

    # The copy writes its round-1 checkpoint elsewhere; its round 0 is the shared file.
    monkeypatch.setenv("ALWORK_RUNS", str(root / "runs2"))

    def not_here(self, checkpoint, frames):
        raise AssertionError("with --score-workers 2 the driver must not score")

    monkeypatch.setattr(DetectorBackend, "score", not_here)
    capsys.readouterr()
    assert main([*round1, "--db", f"sqlite:///{two}", "--score-workers", "2"]) == 0
    assert "exp round 1 [mi] done" in capsys.readouterr().out

    q1, s1, f1 = _stored(one)
    q2, s2, f2 = _stored(two)
    assert len(q1) == 3 + 2 and q1[-1][:2] == (1, "done") and len(s1) == 10 and s1["mi"].notna().all()
    assert s1["mi"].nunique() > 1  # real scores, not a constant
    assert q2 == q1
    pd.testing.assert_frame_equal(s2, s1)
    pd.testing.assert_frame_equal(f2, f1)
