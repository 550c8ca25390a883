"""The command line: results on stdout, one clear error line and exit 1 on bad input."""

import json
import subprocess
import sys

import pytest

from alwork.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_sim_writes_a_kitti_data_set_and_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "hw"
    code, stdout, _ = run(capsys, "sim", "--domain", "highway", "--frames", "2", "--seed", "3", "--out", str(out))
    assert code == 0
    assert "highway: 2 frames" in stdout and "Car" in stdout
    assert sorted(p.name for p in (out / "training" / "velodyne").iterdir()) == ["000000.bin", "000001.bin"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["frames"] == 2 and manifest["seed"] == 3


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sim", "--domain", "desert", "--frames", "1", "--out", "{tmp}/x"], "unknown domain 'desert'"),
        (["sim", "--frames", "1", "--out", "{tmp}/x", "--config", "{tmp}/bad.toml"], "model.dropoutt: unknown key"),
        (["train", "--data", "{tmp}/nowhere", "--out", "{tmp}/a.pt"], "nowhere"),
        (["eval", "--checkpoint", "{tmp}/missing.pt", "--data", "{tmp}"], "checkpoint not found"),
    ],
)
def test_bad_input_gives_one_line_and_exit_1(tmp_path, capsys, argv, message):
    (tmp_path / "bad.toml").write_text("[model]\ndropoutt = 0.5\n")
    code, _, err = run(capsys, *[a.format(tmp=tmp_path) for a in argv])
    assert code == 1
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_console_script_exit_code_and_help():
    exe = [sys.executable, "-c", "from alwork.cli import entry; entry()"]
    bad = subprocess.run(exe + ["sim", "--domain", "desert", "--out", "/tmp/never"], capture_output=True, text=True)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr
    helped = subprocess.run(exe + ["--help"], capture_output=True, text=True)
    assert helped.returncode == 0 and "sim" in helped.stdout and "train" in helped.stdout


def test_pool_commands_refuse_bad_input_with_one_line(tmp_path, capsys):
    from alwork.pool import open_db

    from alwork.config.load import to_dict
    from alwork.pool import create_experiment, transaction
    from alwork.config.settings import Settings

    db = f"sqlite:///{tmp_path}/a.sqlite"
    with transaction(open_db(db, create=True)) as session:
        create_experiment(session, "e", 0, to_dict(Settings()))
    not_alwork = tmp_path / "other.sqlite"
    import sqlite3

    with sqlite3.connect(not_alwork) as con:
        con.execute("CREATE TABLE t (x INTEGER)")
    cases = [
        (["status", "nosuch", "--db", db], "nosuch"),
        (["round", "nosuch", "--db", db], "nosuch"),
        (["round", "e", "--strategy", "bogus", "--db", db], "bogus"),
        (["round", "e", "--batch", "2", "--boxes", "3", "--db", db], "not both"),
        (["status", "x", "--db", f"sqlite:///{not_alwork}"], "not an alwork database"),
        (["init", "x", "--config", str(tmp_path / "missing.toml"), "--db", db], "not found"),
    ]
    before = not_alwork.read_bytes()
    for argv, message in cases:
        code, _, err = run(capsys, *argv)
        assert code == 1, argv
        assert message in err, (argv, err)
        assert err.count("\n") == 1 and "Traceback" not in err
    assert not_alwork.read_bytes() == before


def test_computing_commands_set_the_process_up_and_torch_free_ones_do_not(monkeypatch, capsys):
    import alwork.cli

    calls = []
    monkeypatch.setattr(alwork.cli, "set_up_process", lambda threads=None: calls.append(threads))
    for command in ("plan", "status", "import-labels", "db"):
        assert main([command, "--help"]) == 0
    assert calls == []
    for command in ("sim", "init", "round", "study", "train", "eval", "report"):
        assert main([command, "--help"]) == 0
    assert calls == [None] * 7  # once per command, torch's own thread count
    capsys.readouterr()
