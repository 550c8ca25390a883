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
