"""What each rule picked, as the study command prints it: domain and scenario shares,
distinct drives and boxes per frame, hand-counted; and the one-seed note."""

from __future__ import annotations

import pandas as pd
import pytest

from alwork.study.picks import one_seed_note, pick_summary


def _frames():
    rows = [
        # strategy, seed, round, frame_key, domain, n_boxes, drive_id, scenario
        ("random", 0, 1, "pool/1", "urban", 4, "d1", "queue"),
        ("random", 0, 1, "pool/2", "urban", 2, "d1", "queue"),
        ("random", 0, 2, "pool/3", "highway", 6, None, None),
        ("random", 1, 1, "pool/4", "urban", 0, "d2", "intersection"),
        ("mi", 0, 1, "pool/5", "urban", 10, "d3", "parking"),
        ("mi", 0, 1, "pool/6", "urban", 8, "d4", "parking"),
    ]
    cols = ["strategy", "seed", "round", "frame_key", "domain", "n_boxes", "drive_id", "scenario"]
    return pd.DataFrame(rows, columns=cols).assign(path="/x", experiment="e")


def test_pick_summary_counts_by_hand():
    table = pick_summary(_frames()).set_index("strategy")
    assert list(table.index) == ["random", "mi"]
    r, m = table.loc["random"], table.loc["mi"]
    assert (r["seeds"], r["frames"], m["seeds"], m["frames"]) == (2, 4, 1, 2)
    assert r["boxes_per_frame"] == pytest.approx(3.0) and m["boxes_per_frame"] == pytest.approx(9.0)
    # random: seed 0 took drive d1 twice and one frame without a drive (2 drives), seed 1
    # one drive: mean 1.5. mi: two drives.
    assert r["distinct drives"] == pytest.approx(1.5) and m["distinct drives"] == 2
    assert r["urban share"] == pytest.approx(0.75) and r["highway share"] == pytest.approx(0.25)
    # Scenario shares among frames with a scenario: random 2 queue, 1 intersection.
    assert r["queue"] == pytest.approx(2 / 3) and r["intersection"] == pytest.approx(1 / 3)
    assert m["parking"] == 1.0 and m["queue"] == 0.0
    assert pick_summary(_frames().iloc[0:0]).empty


def test_one_seed_says_what_it_can_and_cannot_show():
    note = " ".join(one_seed_note(1))
    assert "what each rule chose" in note and "cannot" in note and "no interval" in note
    assert one_seed_note(4) == []
