"""Resource limits: a config whose values are each in range but whose whole cannot fit
in memory is refused in one line naming the settings, before anything is written."""

from __future__ import annotations

from dataclasses import replace

import pytest
from faults import cli, one_line, table_rows, tiny_config

from alwork.footprint import GIB, check_fits, device_memory, scoring_footprint, training_footprint


@pytest.mark.parametrize("change, message", [
    ({"scoring": {"mc_samples": 10000000}}, "MC scoring would need about"),
    ({"train": {"batch_size": 100000}}, "training would need about"),
    ({"grid": {"resolution": 0.001}}, "of 16000 x 16000 cells"),
])
def test_init_refuses_a_config_that_cannot_fit_before_writing_anything(tmp_path, capsys, monkeypatch, change, message):
    cfg = tiny_config(tmp_path, **change)
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    code, _, err = cli(capsys, "init", "e", "--config", cfg, "--db", f"sqlite:///{tmp_path}/a.sqlite",
                       "--device", "cpu")
    assert code == 1
    one_line(err, f"error: {cfg}: ", message, "GiB of memory on cpu; lower one of them")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.toml"]


def test_a_round_of_a_stored_config_that_cannot_fit_here_changes_nothing(tmp_path, capsys):
    from alwork.config.load import to_dict
    from alwork.pool import create_experiment, open_db, transaction
    from alwork.config.settings import Settings

    s = Settings()
    s = replace(s, scoring=replace(s.scoring, mc_samples=10**8))
    engine = open_db(f"sqlite:///{tmp_path}/a.sqlite", create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 0, to_dict(s))
    engine.dispose()
    before = table_rows(tmp_path / "a.sqlite")
    code, _, err = cli(capsys, "round", "e", "--db", f"sqlite:///{tmp_path}/a.sqlite", "--device", "cpu")
    assert code == 1
    one_line(err, "error: experiment e: MC scoring would need about", "scoring.mc_samples 100000000")
    assert table_rows(tmp_path / "a.sqlite") == before


def test_the_estimate_by_hand_for_a_small_grid():
    """16 m x 16 m at 0.25 m: 64 x 64 cells, 6 input channels; widths 16, 32, 64, 128 at
    cumulative strides 2, 4, 8, 8, four tensors each: 6 * 4096 + 4 * (16 * 1024 + 32 * 256
    + 64 * 64 + 128 * 64) = 172,032 floats a frame, 688,128 bytes; training doubles it
    (gradients) for each of 2 frames."""
    from alwork.data.bev import BevGrid
    from alwork.config.settings import Settings

    s = replace(Settings(), grid=BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0)))
    assert training_footprint(s).bytes == 2 * 2 * 688_128
    # Scoring: the backbone of 4 frames, the MC head's two [20, 100, 512] hidden layers
    # and [20, 100, 50] outputs (twice: the head's intermediates), the kept [R, N, 26].
    head = 4 * 20 * 100 * (2 * 512 + 50)
    assert scoring_footprint(s).bytes == 4 * 688_128 + 2 * head + 4 * 4 * 20 * 100 * 26


def test_every_shipped_config_fits_a_small_laptop():
    """The configs in configs/ estimate well under 8 GiB (the paper's grid included)."""
    from pathlib import Path

    from alwork.study.design import load_study

    for path in sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml")):
        _, s = load_study(path)
        assert max(scoring_footprint(s).bytes, training_footprint(s).bytes) < 8 * GIB, path
        if device_memory("cpu") >= 8 * GIB:
            check_fits(s, "cpu")
