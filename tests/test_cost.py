"""The [cost] model: seconds per frame and box, what a budget in hours buys, what
pre-labels save."""

import pytest

from alwork.cost import CostSettings, frames_within
from alwork.errors import ConfigError
from alwork.settings import load_settings


def test_a_budget_in_hours_buys_the_frames_the_cost_model_says():
    cost = CostSettings(seconds_per_frame=30, seconds_per_box=90, seconds_per_corrected_box=14)
    # 900 s: frame 0 costs 30 + 3 * 90 = 300 (600 left), frame 1 480 (120 left), frame 2
    # 30 (90 left); frame 3's 210 no longer fits and frame 4's 30 + 0 does.
    assert frames_within([3, 5, 0, 2, 0], 0.25, cost) == [0, 1, 2, 4]
    assert frames_within([3, 5, 0, 2, 0], 1.0, cost) == [0, 1, 2, 3, 4]  # 1050 s of 3600
    assert frames_within([40], 1.0, cost) == []  # 3630 s: more than an hour
    with pytest.raises(ValueError, match="hours must be > 0"):
        frames_within([1], 0.0, cost)


def test_seconds_saved_by_prelabels():
    cost = CostSettings()
    # One kept, moved, deleted, added: drawing the final 3 boxes costs 270 s; checking
    # the 3 pre-labels 42 s and drawing the added one 90 s.
    assert cost.corrected_seconds(1, 1, 1, 1) == 132.0
    assert cost.seconds_saved(1, 1, 1, 1) == 138.0
    # Pre-labels that are all wrong cost their checking time and save nothing.
    assert cost.seconds_saved(0, 0, 5, 2) == -70.0


def test_cost_section_is_read_and_checked(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[cost]\nseconds_per_frame = 12.5\nseconds_per_box = 60\n")
    cost = load_settings(path).cost
    assert (cost.seconds_per_frame, cost.seconds_per_box, cost.seconds_per_corrected_box) == (12.5, 60, 14.0)
    path.write_text("[cost]\nseconds_per_box = -1\n")
    with pytest.raises(ConfigError, match=r"cost\.seconds_per_box: must be >= 0, got -1"):
        load_settings(path)
    path.write_text("[cost]\nper_box = 1\n")
    with pytest.raises(ConfigError, match="per_box"):
        load_settings(path)
