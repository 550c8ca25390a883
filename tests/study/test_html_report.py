"""The report page (alwork.study.html_report): its embedded data equals the tables it
was made from, the viewer's queues and ranks are the stored ones, and studies of one
seed, a dropped seed, box budgets and a 1,000-frame pool all render."""

from __future__ import annotations

import math
import time

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from alwork.cli import app
from alwork.study import html_data as hd
from alwork.study.html_report import experiment_page, read_page_data, render
from alwork.study.report import write_report
from html_study import build_study


def _equal_table(payload: dict, csv: pd.DataFrame) -> None:
    assert payload["columns"] == list(csv.columns)
    assert len(payload["rows"]) == len(csv)
    for got, want in zip(payload["rows"], csv.itertuples(index=False)):
        for g, w in zip(got, want):
            if isinstance(w, float) and math.isnan(w):
                assert g is None
            elif isinstance(w, (float, np.floating)):
                assert g == pytest.approx(float(w), rel=1e-12, abs=1e-15)
            else:
                assert g == (w.item() if hasattr(w, "item") else w)


@pytest.fixture(scope="module")
def page_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("page")
    engine = build_study(tmp, seeds={"random": (0, 1, 2), "count": (0, 1, 2), "mi": (0, 1, 2)}, rounds=3)
    out = tmp / "out"
    write_report(engine, "pg", out, primary=("mi",), html=True)
    yield engine, out, read_page_data((out / "report.html").read_text())
    engine.dispose()


def test_embedded_tables_equal_the_csv_files(page_study):
    _, out, data = page_study
    for name in ("paired", "labels_saved", "gate", "paired_count", "paired_boxes", "paired_ap"):
        csv = pd.read_csv(out / f"{name}.csv")
        assert len(csv), name
        _equal_table(data["tables"][name], csv)
    # The curves are the rounds table's rows and columns.
    rounds = pd.read_csv(out / "rounds.csv")
    curves = pd.DataFrame(data["curves"]["rows"], columns=data["curves"]["columns"])
    assert len(curves) == len(rounds)
    for col in ("acquired_frames", "test_urban f1@0.5", "test_urban ap"):
        assert np.allclose(curves[col].astype(float), rounds[col].astype(float), equal_nan=True), col


def test_tables_show_the_markdown_reports_strings(page_study):
    _, out, data = page_study
    md = (out / "report.md").read_text()
    for table in ("paired", "labels_saved", "gate", "paired_count", "paired_boxes", "paired_ap"):
        for row in data["tables"][table]["display"]:
            assert "| " + " | ".join(row) + " |" in md, (table, row)
    # The seed-level tables' verdicts are the Markdown's sentences, named by their table.
    per_box = [v for v in data["verdicts"] if v.startswith("paired_boxes f1@0.5: ")]
    assert per_box and all(f"- {v.split(': ', 1)[1]}" in md for v in per_box)
    # Against counting: the primary paired with count alone, its verdict on the page as in the Markdown.
    counted = [v for v in data["verdicts"] if v.startswith("paired_count f1@0.5: ")]
    assert [v.split(": ", 1)[1].split(":")[0] for v in counted] == ["mi vs count (primary)"]
    assert f"- {counted[0].split(': ', 1)[1]}" in md and "## Against counting (pre-registered)" in md
    # The plan's page table leads with its target; the rest of each row is the Markdown's.
    assert data["tables"]["plan"]["display"]
    for row in data["tables"]["plan"]["display"]:
        assert "| " + " | ".join(row[1:]) + " |" in md, ("plan", row)


def test_viewer_queues_are_the_stored_ranks_and_scores(page_study):
    _, _, data = page_study
    q = {(x["seed"], x["round"], x["strategy"]): x for x in data["queues"]}
    # mi scores pool frame i as i: round 1 queues 11, 10, 9, round 2 the next three.
    mi1 = q[(0, 1, "mi")]["picks"]
    assert [data["frames"][p["ref"]]["key"] for p in mi1] == [f"pool_urban/{i:06d}" for i in (11, 10, 9)]
    assert [p["score"] for p in mi1] == [11.0, 10.0, 9.0]
    assert [p["rank"] for p in q[(1, 2, "mi")]["picks"]] == [1, 2, 3]
    assert [data["frames"][p["ref"]]["key"][-2:] for p in q[(1, 2, "mi")]["picks"]] == ["08", "07", "06"]
    # random scores frame i as (7 i mod 12) / 12: round 1 takes 5 (11/12), 10 (10/12), 3 (9/12).
    rnd1 = q[(0, 1, "random")]["picks"]
    assert [data["frames"][p["ref"]]["key"][-2:] for p in rnd1] == ["05", "10", "03"]
    ranks = data["ranks"]["0|1"]
    ref10 = mi1[1]["ref"]
    assert ranks[ref10]["mi"] == {"rank": 2, "score_rank": 2, "of": 12}
    assert ranks[ref10]["random"] == {"rank": 2, "score_rank": 2, "of": 12}
    ref11 = mi1[0]["ref"]  # 7 * 11 mod 12 = 5: random's 7th highest score (11..5 of 12ths)
    assert ranks[ref11]["random"] == {"rank": None, "score_rank": 7, "of": 12}


def test_frames_carry_thinned_points_and_the_labeled_car(page_study):
    _, _, data = page_study
    frame = next(f for f in data["frames"].values() if f["key"] == "pool_urban/000003")
    pts = hd.decode_points(frame["points"])
    radius = np.hypot(pts[:, 0], pts[:, 1])
    assert np.allclose(radius, 8.0, atol=0.1)  # the ring of radius 5 + 3 m
    assert 0 < len(pts) <= 400
    assert frame["gt"] == [pytest.approx([13.0, 2.0, 4.0, 1.8, 0.1], abs=1e-6)]
    assert (frame["drive"], frame["scenario"], frame["n_boxes"]) == ("d0", "urban_street", 1)


def test_coverage_and_mix_against_the_pool(page_study):
    _, _, data = page_study
    cov = data["coverage"]
    assert cov["drives"] == ["d0", "d1", "d2"] and cov["pool"]["0"] == {"d0": 4, "d1": 4, "d2": 4}
    mi1 = next(r for r in cov["runs"] if (r["strategy"], r["seed"], r["round"]) == ("mi", 0, 1))
    assert mi1["drives"] == {"d0": 1, "d1": 1, "d2": 1}  # frames 11, 10, 9: drives 2, 1, 0
    rows = {r["strategy"]: r for r in data["mix"]["rows"]}
    assert list(rows) == ["pool", "random", "count", "mi"]
    assert rows["pool"]["class_share"] == [1.0] and rows["pool"]["vehicles"] == 36
    # mi's picks in 3 rounds: frames 3..11, their cars at 13..21 m: 7 in 10-20 m, 2 in 20-30 m.
    assert rows["mi"]["distance_share"] == pytest.approx([0, 7 / 9, 2 / 9, 0, 0, 0, 0, 0])


def test_encode_points_keeps_one_point_per_cell_inside_the_grid():
    pts = np.array([[1.01, 1.01], [1.02, 1.03], [3.0, -2.0], [80.0, 0.0], [5.0, -50.0]])
    back = hd.decode_points(hd.encode_points(pts, (0.0, 70.0), (-40.0, 40.0)))
    assert back.tolist() == [[1.0, 1.0], [3.0, -2.0]]  # 5 cm steps; two outside dropped
    many = np.stack([np.arange(5000) * 0.01, np.zeros(5000)], axis=1)  # 250 cells of 0.2 m
    assert len(hd.decode_points(hd.encode_points(many, (0.0, 70.0), (-1.0, 1.0), max_points=100))) == 100


@pytest.mark.parametrize("case", ["one_seed", "dropped_seed", "boxes"])
def test_studies_of_one_seed_a_dropped_seed_and_box_budgets_render(tmp_path, case):
    seeds = {"one_seed": {"random": (0,), "mi": (0,)}, "dropped_seed": {"random": (0, 1, 2), "mi": (0, 2)},
             "boxes": {"random": (0, 1), "mi": (0, 1)}}[case]
    engine = build_study(tmp_path, seeds=seeds, unit="boxes" if case == "boxes" else "frames")
    write_report(engine, "pg", tmp_path / "out", html=True, detect_top=0)
    data = read_page_data((tmp_path / "out" / "report.html").read_text())
    assert data["unit"] == ("boxes" if case == "boxes" else "frames")
    assert data["seeds"] == sorted({s for v in seeds.values() for s in v})
    assert {(q["strategy"], q["seed"]) for q in data["queues"] if q["strategy"] != "full"} == {
        (k, s) for k, v in seeds.items() for s in v}
    if case == "one_seed":
        assert any("one seed" in v or "verdict needs" in v for v in data["verdicts"])
    engine.dispose()


def test_a_1000_frame_pool_renders_under_8_mb_and_60_s(tmp_path):
    # Every scan holds more occupied cells than the page keeps: each frame at its cap.
    engine = build_study(tmp_path, seeds={"random": (0,), "mi": (0,)}, n=1000, rounds=2, per_round=100,
                         clutter=3000)
    from alwork.pool import transaction
    from alwork.study.html_report import study_page
    from alwork.study.tables import rounds_table

    empty = pd.DataFrame(columns=["strategy", "metric"])
    with transaction(engine, read_only=True) as s:
        table = rounds_table(s, "pg")
        start = time.perf_counter()
        text = render(study_page(s, "pg", table, empty, empty, [], detect_top=0))
        seconds = time.perf_counter() - start
    data = read_page_data(text)
    assert len(data["frames"]) == 1000  # the full reference queues the whole pool
    assert {len(hd.decode_points(f["points"])) for f in data["frames"].values()} == {hd.MAX_POINTS}
    print(f"1,000-frame pool page: {len(text.encode()) / 1e6:.2f} MB, built in {seconds:.1f} s")  # pytest -s
    assert len(text.encode()) < 8_000_000, len(text)
    assert seconds < 60.0, seconds
    engine.dispose()


def test_cli_report_html_and_experiment_page(tmp_path):
    build_study(tmp_path, seeds={"random": (0,), "mi": (0,)}).dispose()
    db = f"sqlite:///{tmp_path}/pg.sqlite"
    runner = CliRunner()
    res = runner.invoke(app, ["report", "pg", "--out", str(tmp_path / "rep"), "--db", db, "--html",
                              "--detections", "0"])
    assert res.exit_code == 0, res.output
    assert f"page: {tmp_path / 'rep' / 'report.html'}" in res.output
    res = runner.invoke(app, ["status", "pg-mi-s0", "--db", db, "--html", "--out", str(tmp_path / "exp")])
    assert res.exit_code == 0, res.output
    data = read_page_data((tmp_path / "exp" / "report.html").read_text())
    assert data["kind"] == "experiment" and [q["round"] for q in data["queues"]] == [1, 2]
    res = runner.invoke(app, ["status", "nope", "--db", db, "--html", "--out", str(tmp_path / "x")])
    assert res.exit_code == 1 and not (tmp_path / "x").exists()


def test_a_string_that_would_end_the_script_stays_inside_it():
    page = {"title": "</script><b>x", "kind": "study", "notes": ["</script>"]}
    text = render(page)
    assert text.count("</script>") == 2  # the data element's and the script's own
    assert read_page_data(text)["title"] == "</script><b>x"


def test_experiment_page_of_an_unknown_experiment_is_refused(tmp_path):
    from alwork.errors import AlworkError
    from alwork.pool import open_db, transaction

    with transaction(open_db(f"sqlite:///{tmp_path}/e.sqlite", create=True), read_only=True) as s:
        with pytest.raises(AlworkError, match="no experiment 'nope'"):
            experiment_page(s, "nope")
