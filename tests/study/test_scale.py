"""Scale-out without Ray itself: the one-line refusals when Ray is missing, how shards are
cut and put back together, the resources each Ray task asks for, and the wait for a lock
left by a worker on another node. (tests/study/test_ray.py runs the Ray paths.)"""

import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from sqlalchemy import update

from alwork.cli import main
from alwork.pool import acquire_lock, create_experiment, open_db, transaction
from alwork.pool.schema import Lock, utcnow
from alwork.pool.shards import _in_order, shard_groups, task_resources
from alwork.pool.store import FrameRef
from alwork.study.design import Run
from alwork.study.executor import run_local, wait_for_foreign_lock

INSTALL = "pip install -e '.[ray]'"


@pytest.fixture
def no_ray(monkeypatch):
    """``import ray`` fails, as where the extra is not installed."""
    monkeypatch.setitem(sys.modules, "ray", None)


def test_without_ray_the_ray_executor_is_one_line_naming_the_extra_and_writes_nothing(no_ray, tmp_path, capsys,
                                                                                       tiny_study):
    cfg = tiny_study()
    db = tmp_path / "alwork.sqlite"
    assert main(["study", str(cfg), "--db", f"sqlite:///{db}", "--executor", "ray"]) == 1
    captured = capsys.readouterr()
    assert captured.err == f"error: --executor ray needs Ray, which is not installed: {INSTALL}\n"
    assert captured.out == ""
    assert not db.exists() and not (tmp_path / "data").exists()


def test_without_ray_score_workers_is_one_line_before_the_database_is_opened(no_ray, tmp_path, capsys):
    db = tmp_path / "none.sqlite"
    assert main(["round", "exp", "--db", f"sqlite:///{db}", "--score-workers", "2"]) == 1
    assert capsys.readouterr().err == f"error: --score-workers 2 needs Ray, which is not installed: {INSTALL}\n"
    assert not db.exists()


@pytest.mark.parametrize("argv, message", [
    (["--executor", "dask"], "error: --executor: 'dask' is not one of 'local', 'ray'"),
    (["--address", "auto"], "error: --address names a Ray cluster: use it with --executor ray"),
])
def test_a_wrong_executor_option_is_one_line(tmp_path, capsys, argv, message, tiny_study):
    cfg = tiny_study()
    assert main(["study", str(cfg), "--db", f"sqlite:///{tmp_path / 'a.sqlite'}", *argv]) == 1
    assert capsys.readouterr().err.splitlines() == [message]


def test_address_without_score_workers_is_one_line(tmp_path, capsys):
    assert main(["round", "exp", "--db", f"sqlite:///{tmp_path / 'a.sqlite'}", "--address", "auto"]) == 1
    assert capsys.readouterr().err.splitlines() == [
        "error: --address names a Ray cluster for the scoring shards: use it with --score-workers 2 or more"]


def test_shards_are_whole_scoring_batches_dealt_in_turn():
    assert shard_groups(10, 2, 4) == [[0, 1, 2, 3, 8, 9], [4, 5, 6, 7]]
    assert shard_groups(10, 3, 2) == [[0, 1, 6, 7], [2, 3, 8, 9], [4, 5]]
    assert shard_groups(3, 4, 2) == [[0, 1], [2]]  # shards with nothing are left out
    assert shard_groups(5, 1, 4) == [[0, 1, 2, 3, 4]]
    assert shard_groups(0, 2, 4) == []
    for n, k, align in ((17, 3, 4), (64, 2, 4), (7, 5, 1)):
        parts = shard_groups(n, k, align)
        assert sorted(i for p in parts for i in p) == list(range(n))
        # every run of `align` stays in one shard, in order
        for p in parts:
            assert p == sorted(p)
            assert all(i // align == j // align or j % align == 0 for i, j in zip(p, p[1:]))
    with pytest.raises(ValueError):
        shard_groups(4, 0, 4)


def test_shard_tables_are_put_back_in_the_order_of_the_frames():
    frames = [FrameRef(i, f"pool/{i}", "/d", "sim", "urban", "pool", 0, None) for i in (7, 3, 9, 1)]
    parts = [pd.DataFrame({"frame_id": [9, 1], "mi": [0.9, 0.1]}), pd.DataFrame({"frame_id": [7, 3], "mi": [0.7, 0.3]})]
    table = _in_order(parts, frames)
    assert table["frame_id"].tolist() == [7, 3, 9, 1] and table["mi"].tolist() == [0.7, 0.3, 0.9, 0.1]
    assert table.index.tolist() == [0, 1, 2, 3]
    # a row no frame asked for goes last (score_rows then refuses the table)
    stray = [parts[0], pd.DataFrame({"frame_id": [5, 7, 3], "mi": [0.5, 0.7, 0.3]})]
    assert _in_order(stray, frames)["frame_id"].tolist() == [7, 3, 9, 1, 5]


class _FakeRay:
    """The two calls task_resources makes, for a cluster of two nodes."""

    def __init__(self, gpus_per_node: float, cpus_per_node: float = 8.0, dead: float = 0.0) -> None:
        node = {"CPU": cpus_per_node, **({"GPU": gpus_per_node} if gpus_per_node else {})}
        self._nodes = [{"Alive": True, "Resources": dict(node)}, {"Alive": True, "Resources": dict(node)}]
        if dead:
            self._nodes.append({"Alive": False, "Resources": {"CPU": dead}})

    def cluster_resources(self):
        out = {}
        for n in self._nodes:
            if n["Alive"]:
                for k, v in n["Resources"].items():
                    out[k] = out.get(k, 0.0) + v
        return out

    def nodes(self):
        return self._nodes


def test_each_task_gets_its_share_of_the_cluster_at_most_a_node_and_a_gpu():
    cpu_only = _FakeRay(0)
    assert task_resources(cpu_only, 4, "cpu") == {"num_cpus": 4.0, "num_gpus": 0.0}  # 16 CPUs / 4
    assert task_resources(cpu_only, 1, None) == {"num_cpus": 8.0, "num_gpus": 0.0}  # one node's 8, not 16
    assert task_resources(cpu_only, 32, "cuda") == {"num_cpus": 1.0, "num_gpus": 0.0}  # no GPU in the cluster
    assert task_resources(_FakeRay(0, dead=64), 1, "cpu")["num_cpus"] == 8.0  # a dead node does not count
    gpus = _FakeRay(1)  # 2 GPUs in all
    assert task_resources(gpus, 4, "cuda") == {"num_cpus": 4.0, "num_gpus": 0.5}
    assert task_resources(gpus, 1, "cuda")["num_gpus"] == 1.0  # a task uses at most one GPU
    assert task_resources(gpus, 3, None)["num_gpus"] == 0.6666  # 2/3, rounded down to Ray's 4 decimals
    assert task_resources(gpus, 4, "cpu")["num_gpus"] == 0.0


def test_a_retry_waits_for_a_lock_held_on_another_node_until_it_is_stale(tmp_path):
    db = f"sqlite:///{tmp_path / 'a.sqlite'}"
    engine = open_db(db, create=True)
    with transaction(engine) as session:
        create_experiment(session, "exp", 0, {})
    assert wait_for_foreign_lock(db, "exp", 0.5, 0.05) < 0.5  # unlocked
    assert wait_for_foreign_lock(db, "nobody", 0.5, 0.05) < 0.5  # no such experiment
    lock = acquire_lock(engine, "exp", heartbeat=False)
    assert wait_for_foreign_lock(db, "exp", 0.5, 0.05) < 0.5  # this host's: the lock's own rule
    beat = time.monotonic()  # the heartbeat is stale 0.5 s after this, however late the wait starts
    with engine.begin() as c:
        c.execute(update(Lock).values(host="node-b", heartbeat=utcnow()))
    waited = wait_for_foreign_lock(db, "exp", 0.5, 0.05)
    assert waited < 1.5 and time.monotonic() - beat >= 0.5
    lock.release()
    engine.dispose()


def test_the_ray_test_module_skips_cleanly_without_ray(no_ray, pytester):
    """tests/study/test_ray.py is skipped, not failed, where Ray is not installed."""
    pytester.makepyfile(test_r=(Path(__file__).parent / "test_ray.py").read_text().split("\nfrom alwork.cli")[0])
    result = pytester.runpytest_inprocess("-q", "-p", "no:cacheprovider")
    result.assert_outcomes(skipped=1)


def _worker_settings(run, db, only_round0, device):
    """A study task reporting the torch settings of the process it runs in."""
    import torch

    flushed = torch.tensor([1e-323], dtype=torch.float64).mul(1.0).item() == 0.0  # a denormal reads 0
    return f"{run.name}: {torch.get_num_threads()} thread(s), denormals flushed {flushed}"


def test_local_study_workers_compute_on_one_thread_with_denormals_flushed():
    import torch

    runs = [Run(f"w{i}", "random", 0, 1, settings=None) for i in range(2)]
    # Two spawned workers, each set up by the executor as it starts.
    assert sorted(run_local(runs, None, 2, 1, False, None, _worker_settings)) == [
        "w0: 1 thread(s), denormals flushed True", "w1: 1 thread(s), denormals flushed True"]
    before = torch.get_num_threads()
    try:  # one worker: this process is the worker, set up the same way
        assert run_local(runs[:1], None, 1, 1, False, None, _worker_settings) == [
            "w0: 1 thread(s), denormals flushed True"]
    finally:
        torch.set_num_threads(before)
