"""The round-1 gallery (alwork.study.gallery): on a tiny study of drives run end to end
(random, mi and mi_cap2, one seed, one round), the PNGs are images with one panel per
top pick, the table and captions name exactly the top-ranked picks of round 1 with their
stored scores, scenarios and drives, the recomputed detections are the ones the round's
scoring counted, and a study without round 1 or without its checkpoint is one clear line.

The session's tiny study (``finished_tiny_study``) has neither drives nor mi_cap2 and runs
two seeds with an A/A control and a reference, so this module runs a smaller one of its
own, in-process with the study's own code (``plan_runs`` / ``run_one``).
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.pool import open_db, transaction
from alwork.study.gallery import (
    MI_CMAP,
    TABLE_COLUMNS,
    bev_corners,
    draw_frame,
    load_panels,
    plot_strategy,
    round_picks,
    top_picks,
    write_gallery,
)

import plain_sql
from tiny import DROP, tiny, write_tiny
from tiny import STUDY as TINY_STUDY

STUDY = "gal"
SEED = 3
# 3 drives of 3 frames, batches of 4: mi_cap2 can take at most 2 frames of a drive.
# prob_floor 0 lets the 3-step model's weak boxes count as detections, so that panels
# have some and the MI of each is checked against the stored frame score.
GALLERY = tiny(TINY_STUDY, study={"name": STUDY, "strategies": ["random", "mi", "mi_cap2"], "seeds": [SEED],
                                   "rounds": 1, "random_rounds": 1, "aa_control": DROP, "full_reference": False},
               scoring={"prob_floor": 0.0},
               data={"pool_urban": DROP, "pool_drives": 3, "frames_per_drive": 3, "test_highway": 0, "test_urban": 0},
               al={"batch_frames": 4, "epochs": 0.25, "min_steps": 1})


@pytest.fixture(scope="module")
def study_db(tmp_path_factory) -> Path:
    """The tiny study run to its end; returns its SQLite file."""
    from alwork.study.design import load_study, plan_runs
    from alwork.study.run import run_one

    root = tmp_path_factory.mktemp("gallery")
    cfg = write_tiny(root / "study.toml", GALLERY)
    path = root / "alwork.sqlite"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ALWORK_RUNS", str(root / "runs"))
        study, base = load_study(cfg)
        for run in plan_runs(study, base):  # the first run trains round 0, the rest copy it
            run_one(run, f"sqlite:///{path}")
    return path


def _sql(path: Path, query: str, *args) -> list[tuple]:
    with sqlite3.connect(path) as con:
        return con.execute(query, args).fetchall()


def _round1(path: Path) -> pd.DataFrame:
    """Round 1's selections from the raw rows, by experiment and rank."""
    rows = _sql(path, """
        SELECT e.name, q.rank, f.key, q.round_id, q.frame_id, q.score, s.mi, s.n_detections, f.scenario, f.drive_id
        FROM queries q JOIN rounds r ON r.id = q.round_id JOIN experiments e ON e.id = r.experiment_id
        JOIN frames f ON f.id = q.frame_id JOIN scores s ON s.round_id = q.round_id AND s.frame_id = q.frame_id
        WHERE r.round_index = 1 ORDER BY e.name, q.rank""")
    # The frame score the round ranked by, from its blobs where it stored them (the array
    # path), else the query's own score (the SQL top-k's heuristic value).
    stored = {r: dict(pairs) for r, pairs in plain_sql.frame_scores(path).items()}

    def ranked_by(round_id: int, frame_id: int, query_score: float | None) -> float | None:
        value = stored.get(round_id, {}).get(frame_id)
        return query_score if value is None else value

    rows = [(*r[:3], ranked_by(*r[3:6]), *r[6:]) for r in rows]
    df = pd.DataFrame(rows, columns=["experiment", "rank", "frame_key", "score", "mi", "n_detections",
                                     "scenario", "drive_id"])
    df["strategy"] = df["experiment"].str.split("-").str[1]
    return df


def _copy(path: Path, dst: Path, *statements: str) -> str:
    """A copy of the study database (the backup API: the WAL's pages included) with
    ``statements`` applied, foreign keys on so that deletes cascade; returns its URL."""
    with sqlite3.connect(path) as src, sqlite3.connect(dst) as out:
        src.backup(out)
        out.execute("PRAGMA foreign_keys = ON")
        for sql in statements:
            out.execute(sql)
    return f"sqlite:///{dst}"


@contextmanager
def _session(url: str) -> Iterator[Session]:
    """A read-only session of the database at ``url``, as the report holds one."""
    engine = open_db(url)
    try:
        with transaction(engine, read_only=True) as s:
            yield s
    finally:
        engine.dispose()


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_gallery_shows_the_top_picks_of_round_one(study_db, tmp_path):
    with _session(f"sqlite:///{study_db}") as s:
        result = write_gallery(s, STUDY, tmp_path / "out")
    picks = _round1(study_db)
    assert result.seed == SEED and result.round_index == 1 and result.notes == []
    assert list(result.paths) == ["random", "mi", "mi_cap2"]
    for strategy, path in result.paths.items():
        assert path == tmp_path / "out" / f"gallery_{strategy}.png"
        width, height = _png_size(path)
        assert width > 4 * 150 and height > 150  # a row of 4 panels
    table = result.table
    assert list(table.columns) == TABLE_COLUMNS
    for strategy in ("random", "mi", "mi_cap2"):
        ours = table[table["strategy"] == strategy].reset_index(drop=True)
        theirs = picks[picks["strategy"] == strategy].reset_index(drop=True)
        assert len(ours) == min(4, len(theirs)) == 4
        top = theirs.head(4)
        assert ours["rank"].tolist() == [1, 2, 3, 4] == top["rank"].tolist()
        assert ours["frame_key"].tolist() == top["frame_key"].tolist()
        np.testing.assert_allclose(ours["score"], top["score"], rtol=1e-12)
        assert ours["scenario"].tolist() == top["scenario"].tolist()
        assert ours["drive_id"].tolist() == top["drive_id"].tolist()
        assert ours["drive_id"].notna().all() and ours["scenario"].notna().all()  # a pool of drives
        # The recomputed MC detections are those the round's scoring counted: with the
        # frame score the mean over detections at the floor (0), their MI averages to it.
        assert ours["n_det"].tolist() == top["n_detections"].tolist()
        has = ours["n_det"] > 0
        assert has.any()
        # atol: the gallery scores one frame at a time and the round a batch of them; the
        # convolutions' rounding then differs, and the MI of a near-certain detection (1e-5)
        # moves by 1e-8 while its relative error grows.
        np.testing.assert_allclose(ours.loc[has, "mean_mi"], top.loc[has, "mi"], rtol=1e-4, atol=1e-7)
    # mi ranks by the MI it stores: its table scores are its frames' MI, best first.
    mi = table[table["strategy"] == "mi"]
    assert mi["score"].is_monotonic_decreasing
    cap = table[table["strategy"] == "mi_cap2"]
    assert cap["drive_id"].value_counts().max() <= 2
    lines = result.markdown_lines(tmp_path / "out")
    assert "![Round 1 picks of mi (seed 3)](gallery_mi.png)" in lines


def test_panels_and_captions_follow_the_ranks_and_absent_strategies_are_noted(study_db, tmp_path):
    # mi_cap2's round 1 removed: as if that run had not got there yet.
    url = _copy(study_db, tmp_path / "copy.sqlite", f"DELETE FROM rounds WHERE round_index = 1 AND experiment_id = "
                                    f"(SELECT id FROM experiments WHERE name = '{STUDY}-mi_cap2-s{SEED}')")
    with _session(url) as s:
        picks, notes, seed = round_picks(s, STUDY, None, ("mi", "mi_cap2", "softmax_entropy"))
        assert seed == SEED and set(picks["strategy"]) == {"mi"}
        assert notes == [f"strategy 'softmax_entropy' is not in study '{STUDY}' (seed {SEED}): not drawn",
                         f"{STUDY}-mi_cap2-s{SEED} has not selected round 1 yet: 'mi_cap2' not drawn"]
        panels = load_panels(s, top_picks(picks, 3))
        result = write_gallery(s, STUDY, tmp_path / "out", strategies=("mi", "mi_cap2", "softmax_entropy"),
                               top=3)
    expected = _round1(study_db).query("strategy == 'mi'").head(3)
    assert list(panels) == ["mi"] and list(result.paths) == ["mi"]
    assert result.notes == notes and len(result.table) == 3
    fig = plot_strategy(panels["mi"])
    drawn = [ax for ax in fig.axes if ax.images]  # the colorbar's axes hold no image
    assert len(drawn) == 3
    titles = [ax.get_title() for ax in drawn]
    for title, (_, row) in zip(titles, expected.iterrows()):
        first, second, third = title.split("\n")
        assert first == f"#{row['rank']} {row['frame_key']}"
        assert second.startswith(f"score {row['score']:.4g} | {row['scenario']} | drive {row['drive_id']}")
        assert third.startswith("GT ")


def test_a_study_without_round_one_or_its_checkpoint_is_one_clear_line(study_db, tmp_path):
    with _session(f"sqlite:///{study_db}") as s:
        with pytest.raises(AlworkError, match=r"no experiments of study 'nope'"):
            write_gallery(s, "nope", tmp_path / "a")
        with pytest.raises(AlworkError, match=rf"study '{STUDY}' has no seed 7 \(seeds: {SEED}\)"):
            write_gallery(s, STUDY, tmp_path / "a", seed=7)
        with pytest.raises(AlworkError, match=r"has none of the strategies coreset \(it has mi, mi_cap2, random\)"):
            write_gallery(s, STUDY, tmp_path / "a", strategies=("coreset",))
    url = _copy(study_db, tmp_path / "no_round1.sqlite", "DELETE FROM rounds WHERE round_index >= 1")
    with _session(url) as s:
        with pytest.raises(AlworkError) as info:
            write_gallery(s, STUDY, tmp_path / "a")
    message = str(info.value)
    assert message.startswith(f"study '{STUDY}', seed {SEED}: no round 1 has selected frames yet")
    assert "\n" not in message
    url = _copy(study_db, tmp_path / "no_checkpoint.sqlite",
                f"UPDATE rounds SET checkpoint_path = '{tmp_path}/gone.pt' WHERE round_index = 0")
    with _session(url) as s:
        with pytest.raises(AlworkError, match=rf"^{STUDY}-random-s{SEED}: checkpoint .*gone.pt of round 0 is missing$"):
            write_gallery(s, STUDY, tmp_path / "a")
    assert not (tmp_path / "a").exists()  # refused before anything was written


def test_top_picks_keeps_strategy_order_and_the_best_ranks():
    picks = pd.DataFrame({"strategy": ["mi", "mi", "mi", "random", "random", "mi", "mi"],
                          "rank": [3, 1, 5, 2, 1, 2, 4], "frame_key": list("abcdefg")})
    top = top_picks(picks, 4)
    assert top["strategy"].tolist() == ["mi"] * 4 + ["random"] * 2
    assert top["rank"].tolist() == [1, 2, 3, 4, 1, 2]
    assert top["frame_key"].tolist() == ["b", "f", "a", "g", "e", "d"]
    assert top_picks(picks, 1)["frame_key"].tolist() == ["b", "e"]
    with pytest.raises(AlworkError, match="top must be >= 1"):
        top_picks(picks, 0)


def test_bev_corners_are_the_bottom_face_of_box_corners():
    from alwork.geometry import box_corners

    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(-20, 20, (6, 3)), rng.uniform(0.5, 5, (6, 3)), rng.uniform(-3, 3, 6)])
    np.testing.assert_allclose(bev_corners(boxes), box_corners(boxes)[:, :4, :2], atol=1e-9)


def test_draw_frame_puts_x_up_y_left_and_colours_detections_by_mi():
    from alwork.data.bev import BevGrid

    grid = BevGrid(x_range=(0.0, 8.0), y_range=(-4.0, 4.0), resolution=0.5)
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    points = np.array([[6.2, 3.1, -1.0, 0.5], [6.3, 3.2, -1.0, 0.5], [1.0, -3.0, 5.0, 0.5]])  # last: above z
    gt = np.array([[6.0, 3.0, -1.0, 4.0, 2.0, 1.5, 0.0]])
    dets = np.array([[2.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0], [5.0, -2.0, -1.0, 4.0, 2.0, 1.5, np.pi / 2]])
    norm = Normalize(0.0, 0.2)
    mappable = draw_frame(ax, points, gt, dets, np.array([0.2, 0.05]), grid=grid, norm=norm)
    assert ax.get_xlim() == (4.0, -4.0) and ax.get_ylim() == (0.0, 8.0)  # +y on the left, x up
    (image,) = ax.images
    cells = np.asarray(image.get_array())
    assert cells.shape == (16, 16) and np.count_nonzero(cells) == 1  # 2 points, 1 cell; z > z_max dropped
    assert cells[12, 14] > 0  # row: x 6.2 / 0.5; column: (y 3.1 + 4) / 0.5
    outlines = list(ax.patches)
    assert len(outlines) == 3
    gt_xy = outlines[0].get_xy()[:4]  # plot coordinates are (y, x)
    np.testing.assert_allclose(gt_xy, bev_corners(gt)[0][:, ::-1])
    # Detections drawn lowest MI first; each outline has its MI's colour.
    np.testing.assert_allclose(outlines[1].get_edgecolor(), MI_CMAP(norm(0.05)))
    np.testing.assert_allclose(outlines[2].get_edgecolor(), MI_CMAP(norm(0.2)))
    assert mappable.norm is norm


def test_the_report_page_carries_the_galleries_detections(study_db, tmp_path):
    """The page's viewer recomputes the detections of its best-ranked picks as the gallery
    does: the same boxes, probabilities and MI, keyed by experiment, round and frame; a
    study copied without its checkpoints is drawn without them and says so once."""
    from alwork.study.html_data import bev_boxes, frame_ref
    from alwork.study.html_report import study_page
    from alwork.study.tables import rounds_table

    empty = pd.DataFrame(columns=["strategy", "metric"])
    with _session(f"sqlite:///{study_db}") as s:
        picks, _, _ = round_picks(s, STUDY, strategies=("random", "mi", "mi_cap2"))
        top = top_picks(picks, 2)
        panels = load_panels(s, top)
        page = study_page(s, STUDY, rounds_table(s, STUDY), empty, empty, [], detect_top=2)
    assert len(page["detections"]) == len(top) == 6
    for row, panel in zip(top.itertuples(index=False), [p for ps in panels.values() for p in ps]):
        det = page["detections"][f"{row.experiment}|1|{frame_ref(SEED, row.frame_key)}"]
        assert det["boxes"] == bev_boxes(panel.det_boxes)
        assert det["mi"] == pytest.approx(panel.det_mi, abs=1e-5)
        assert det["p"] == pytest.approx(panel.det_p, abs=1e-4)
    url = _copy(study_db, tmp_path / "no_checkpoint.sqlite",
                f"UPDATE rounds SET checkpoint_path = '{tmp_path}/gone.pt' WHERE round_index = 0")
    with _session(url) as s:
        notes: list[str] = []
        page = study_page(s, STUDY, rounds_table(s, STUDY), empty, empty, notes, detect_top=2)
    assert page["detections"] == {}
    assert set(page["frames"]) == {frame_ref(SEED, k) for k in picks["frame_key"]}
    assert [n for n in notes if "without detections" in n] == [n for n in notes if "queues" in n]
    assert sum("3 queues drawn without detections" in n for n in notes) == 1
