"""The study diagnostics: frame errors, score/error correlations and batch spread, on
hand-computed cases and a hand-built study database."""

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import select

from alwork.eval.metrics import FrameResult
from alwork.pool import add_frames, create_experiment, open_db, transaction
from alwork.pool.schema import SCORE_COLUMNS, Acquisition, Feature, Frame, Round, Score, utcnow
from alwork.study.diagnose import (
    domain_separation,
    domain_table,
    frame_errors,
    redundancy_table,
    round1_scores,
    score_correlations,
    spread_ratio,
)

CAR = [3.9, 1.6, 1.56, 0.0]  # l, w, h, yaw


def box(x: float, y: float) -> list[float]:
    return [x, y, -1.0, *CAR]


def test_frame_errors_counts_fp_misses_and_skips_low_scores_and_ignored():
    gt = np.array([box(10, 0), box(20, 5), box(30, -5)])
    det = np.array([box(10, 0), box(40, 10), box(20, 5), box(30, -5)])
    scores = np.array([0.9, 0.8, 0.3, 0.7])  # the 0.3 detection of GT 1 is below 0.5
    ignore = np.array([False, False, True])  # GT 2 is ignored: its detection is neither
    table = frame_errors([FrameResult(det, scores, gt, ignore, "pool/000001"),
                          FrameResult(np.zeros((0, 7)), np.zeros(0), np.zeros((0, 7)), None, "pool/000002")])
    first, empty = table.iloc[0], table.iloc[1]
    assert first.frame_key == "pool/000001"
    assert (first.n_gt, first.tp, first.fp, first.fn, first.errors) == (2, 1, 1, 1, 2)
    assert first.one_minus_f1 == pytest.approx(2 / 4)  # F1 = 2 * 1 / (2 * 1 + 1 + 1)
    assert (empty.n_gt, empty.errors, empty.one_minus_f1) == (0, 0, 0.0)


def test_frame_errors_threshold_is_inclusive_and_f1_counts_every_hit():
    gt = np.array([box(10, 0), box(20, 5), box(30, -5)])
    det = np.array([box(10, 0), box(20, 5), box(45, 10)])
    # Score exactly 0.5 counts; two hits, one false positive, one miss: 1 - F1 = 2 / (4 + 2).
    table = frame_errors([FrameResult(det, np.array([0.5, 0.9, 0.6]), gt, None, "f")])
    row = table.iloc[0]
    assert (row.n_gt, row.tp, row.fp, row.fn, row.errors) == (3, 2, 1, 1, 2)
    assert row.one_minus_f1 == pytest.approx(2 / 6)
    assert list(frame_errors([]).columns) == ["frame_key", "n_gt", "tp", "fp", "fn", "errors", "one_minus_f1"]


def test_score_correlations_rank_agreement_and_missing_columns():
    table = pd.DataFrame({
        "mi": [0.1, 0.2, 0.3, 0.4],
        "tv": [4.0, 3.0, 2.0, 1.0],
        "se": [0.5, np.nan, 0.7, 0.6],
        "errors": [0, 1, 5, 9],
        "one_minus_f1": [0.0, 0.1, 0.2, 0.3],
        "n_gt": [3, 3, 3, 3],
    })
    out = score_correlations(table).set_index("heuristic")
    assert list(out.index) == ["se", "mi", "tv"]  # aleatoric, softmax_entropy absent
    assert out.loc["mi", "rho_errors"] == pytest.approx(1.0)
    assert out.loc["tv", "rho_errors"] == pytest.approx(-1.0)
    # se over its three finite rows: ranks (1, 3, 2) against errors' (1, 2, 3); centred
    # (-1, 1, 0) . (-1, 0, 1) = 1 over sqrt(2 * 2) -> 0.5
    assert out.loc["se", "rho_errors"] == pytest.approx(0.5)
    assert np.isnan(out.loc["mi", "rho_n_gt"])  # a constant column has no rank order
    # A heuristic missing early in the list does not hide the ones after it.
    assert score_correlations(table.drop(columns="se"))["heuristic"].tolist() == ["mi", "tv"]


def test_spread_ratio_on_a_line():
    x = np.array([[0.0], [1.0], [2.0], [3.0]])
    # pool: pairs 1, 2, 3, 1, 2, 1 -> mean 10 / 6
    assert spread_ratio(x, np.array([True, True, False, False])) == pytest.approx(1 / (10 / 6))
    assert spread_ratio(x, np.array([True, False, False, True])) == pytest.approx(3 / (10 / 6))
    assert np.isnan(spread_ratio(x, np.array([True, False, False, False])))
    # The ratio does not depend on the feature scale (distances below 1 included), and a
    # 0/1 mask reads like a bool one.
    assert spread_ratio(x / 10, np.array([True, True, False, False])) == pytest.approx(1 / (10 / 6))
    assert spread_ratio(x, [0, 1, 1, 1]) == pytest.approx((1 + 2 + 1) / 3 / (10 / 6))
    with pytest.raises(ValueError, match=r"features must be \[N, D\] and picked \[N\]; got \(4, 1\), \(2,\)"):
        spread_ratio(x, np.array([True, False]))


def test_spread_ratio_of_identical_picks_is_zero_not_nan():
    # |a|^2 + |b|^2 - 2 a.b rounds to -4e-16 for these equal rows: clipped, not sqrt'ed.
    v = np.array([0.18, 0.86, 0.54])
    x = np.stack([v, v, v + 1])
    assert spread_ratio(x, np.array([True, True, False])) == 0.0


# --- on a hand-built study database -----------------------------------------------------------

# Pool frames P1..P5 with 1-D features at these positions, and the initial labeled frame L0.
POSITIONS = {"P1": 0.0, "P2": 1.0, "P3": 2.0, "P4": 3.0, "P5": 5.0, "L0": 10.0}


def _round(s, exp_id: int, index: int) -> Round:
    rnd = Round(experiment_id=exp_id, round_index=index, strategy="initial" if index == 0 else "mi",
                status="done", budget_unit=None, budget=None, label_source="oracle", finetune=False,
                strategy_options={}, pool_size=None, pool_mi_mean=None, timings={}, started=utcnow())
    s.add(rnd)
    s.flush()
    return rnd


def _experiment(engine, name: str, seed: int, strategy: str, picks: list[list[str]], mi_offset: float) -> None:
    """Round 0 labels L0; round r >= 1 stores features and scores of every frame (the
    labeled ones too, which the diagnostics must leave out) and acquires ``picks[r - 1]``."""
    with transaction(engine) as session:
        exp_id = create_experiment(session, name, seed, {"seed": seed, "al": {"strategy": strategy}})
        add_frames(session, name, [dict(key=k, path="/nowhere", source="sim", domain="urban",
                                        split="labeled" if k == "L0" else "pool", n_boxes=1) for k in POSITIONS])
    with transaction(engine) as s:
        frames = {f.key: f for f in s.execute(select(Frame).where(Frame.experiment_id == exp_id)).scalars()}
        frames["L0"].labeled_round = 0
        _round(s, exp_id, 0)
        for index, keys in enumerate(picks, start=1):
            rnd = _round(s, exp_id, index)
            for key, f in frames.items():
                x = np.array([POSITIONS[key]], "<f4")
                s.add(Feature(round_id=rnd.id, frame_id=f.id, dim=1, vector=x.tobytes()))
                # MI of a frame: its position plus the round (the scoring model changes).
                s.add(Score(round_id=rnd.id, frame_id=f.id, se=1.0, mi=POSITIONS[key] + index + mi_offset,
                            tv=None, aleatoric=None, softmax_entropy=0.5, n_detections=len(key)))
            for rank, key in enumerate(keys, start=1):
                s.add(Acquisition(experiment_id=exp_id, round_id=rnd.id, frame_id=frames[key].id, rank=rank,
                                  score=None, n_boxes=1, labeled_at=utcnow()))
                frames[key].split, frames[key].labeled_round = "labeled", index


@pytest.fixture(scope="module")
def study_db(tmp_path_factory):
    return tmp_path_factory.mktemp("diag") / "d.sqlite"


@pytest.fixture(scope="module")
def study_engine(study_db):
    engine = open_db(f"sqlite:///{study_db}", create=True)
    _experiment(engine, "d-mi-s0", 0, "mi", [["P1", "P2"], ["P3", "P4"]], mi_offset=0.0)
    _experiment(engine, "d-random-s1", 1, "random", [["P1", "P5"], ["P3"], ["P2", "P4"]], mi_offset=100.0)
    _experiment(engine, "d-full-s0", 0, "full", [["P1", "P2", "P3", "P4", "P5"]], mi_offset=200.0)
    with transaction(engine) as session:
        create_experiment(session, "other-mi-s0", 0, {"seed": 0, "al": {"strategy": "mi"}})
    yield engine
    engine.dispose()


@pytest.fixture
def study_session(study_engine):
    """A read-only session of the study, as a report or the diagnose script holds one."""
    with transaction(study_engine, read_only=True) as s:
        yield s


def test_redundancy_table_reads_each_rounds_pool_and_picks(study_session):
    """Round 1 of d-mi-s0: pool positions 0, 1, 2, 3, 5 (mean pair distance 24 / 10), picks
    0 and 1. Round 2: pool 2, 3, 5 (mean 2; the frames labeled before left out), picks 2
    and 3. A round of one pick has no spread, the rounds after it do; a pool of two, both
    picked, spreads 1; the full reference is not a strategy."""
    table = redundancy_table(study_session, "d")
    assert list(table.columns) == ["strategy", "seed", "round", "spread"]
    rows = {(r.strategy, r.seed, r.round): r.spread for r in table.itertuples()}
    assert rows == {
        ("mi", 0, 1): pytest.approx(1 / 2.4),
        ("mi", 0, 2): pytest.approx(1 / 2),
        ("random", 1, 1): pytest.approx(5 / 2.4),
        ("random", 1, 3): pytest.approx(1.0),
    }
    never_ran = redundancy_table(study_session, "other")
    assert never_ran.empty and list(never_ran.columns) == ["strategy", "seed", "round", "spread"]


def test_diagnostics_read_while_a_study_holds_the_write_lock(study_db, study_engine, monkeypatch):
    """Diagnosing a study that is still running: the reads take no write lock, so they
    neither wait for nor block the writer."""
    import sqlite3

    from alwork.pool import db as pool_db

    monkeypatch.setattr(pool_db, "BUSY_TIMEOUT_MS", 200)
    engine = open_db(f"sqlite:///{study_db}")
    writer = sqlite3.connect(study_db, isolation_level=None)
    writer.execute("BEGIN IMMEDIATE")
    try:
        with transaction(engine, read_only=True) as s:
            assert len(redundancy_table(s, "d")) == 4
            assert len(round1_scores(s, "d", 0)[0]) == 5
    finally:
        writer.execute("ROLLBACK")
        writer.close()
        engine.dispose()


def test_round1_scores_are_the_pool_of_round_one_of_the_seeds_first_experiment(study_session):
    table, refs, experiment = round1_scores(study_session, "d", 0)
    assert experiment == "d-mi-s0"  # not the full reference of the same seed
    assert [r.key for r in refs] == ["P1", "P2", "P3", "P4", "P5"]  # L0 was labeled before
    assert table["frame_key"].tolist() == ["P1", "P2", "P3", "P4", "P5"]
    assert table["mi"].tolist() == [1.0, 2.0, 3.0, 4.0, 6.0]  # round 1's, not round 2's
    assert table["n_detections"].tolist() == [2] * 5 and table["softmax_entropy"].tolist() == [0.5] * 5
    assert table["aleatoric"].isna().all()
    assert list(table.columns) == ["frame_key", "n_detections", *SCORE_COLUMNS]
    other, _, name = round1_scores(study_session, "d", 1)
    assert name == "d-random-s1" and other["mi"].tolist() == [101.0, 102.0, 103.0, 104.0, 106.0]
    with pytest.raises(ValueError, match="study 'd' has no acquisition experiment for seed 5"):
        round1_scores(study_session, "d", 5)


def test_domain_separation_is_the_auroc_of_each_score_for_the_new_domain():
    scores = pd.DataFrame({"mi": [1.0, 2.0, 3.0, 4.0], "n_detections": [1, 1, 2, 2],
                           "tv": [np.nan] * 4, "se": [5.0, np.nan, 1.0, 2.0]})
    domains = ["highway", "urban", "highway", "urban"]
    out = domain_separation(scores, domains, "urban", heuristics=("n_detections", "mi", "tv", "se", "absent"))
    got = dict(zip(out["heuristic"], out["auroc"]))
    # mi: urban ranks 2 and 4, (6 - 3) / (2 x 2); counts tied in pairs: ranks 1.5 and 3.5, (5 - 3) / 4;
    # se gives nothing for frame 2: urban frame 4 (rank 2 of 3) against two highway frames, 1 / 2.
    assert got == {"n_detections": 0.5, "mi": 0.75, "se": 0.5}  # tv (all NaN) and absent left out
    with pytest.raises(ValueError, match="3 domains for 4 scored frames"):
        domain_separation(scores, domains[:3], "urban")


def test_domain_table_of_a_one_domain_pool_says_so(study_session):
    table = domain_table(study_session, "d", 0)
    assert table["seed"].tolist() == [0] * len(table) and (table["share"] == 1.0).all()
    assert {"mi", "n_detections"} <= set(table["heuristic"]) and table["auroc"].isna().all()

