"""``scoring.frame_scores``: from one frame's MC-dropout result to the numbers a round
stores, on hand-made :class:`McFrame` objects with hand-computed expectations.

The frame used throughout has six proposals; NMS kept proposals 2, 0, 1 and 3 as
detections (``index``). With the default floor 0.5 the detections that count are
proposals 0, 1, 2 (MC p 0.875, 0.75, 0.625); detection 3 (p 0.375) is below the floor;
proposal 4 (p 0.8125) is above the floor but was not a detection (suppressed by NMS), so
it must only ever enter through the fallback; proposal 5 is neither.
"""

import math

import numpy as np
import pytest
import torch

from alwork.errors import ConfigError
from alwork.uncertainty.mc import McFrame
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.uncertainty.frame_scores import ScoringConfig, frame_scores

P = [0.875, 0.75, 0.625, 0.375, 0.8125, 0.25]  # exact in binary: the floor compares exactly
INDEX = [2, 0, 1, 3]
SE = [0.2, 0.6, 0.1, 0.9, 0.7, 0.3]
# The other heuristics are SE times a distinct factor, so a heuristic read from the wrong
# array, or aggregated over the wrong proposals, gives a visibly wrong number.
FACTOR = {"se": 1.0, "mi": 0.1, "tv": 10.0, "aleatoric": 100.0}
# The deterministic pass has its own probabilities: floor 0.5 keeps proposals 2, 3, 4.
DET_P = [0.25, 0.125, 0.5, 0.875, 0.75, 0.0625]
DET_SE = [0.11, 0.22, 0.33, 0.44, 0.55, 0.66]


def t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def make_frame(p=P, index=INDEX, se=SE, ale=None, det_p=DET_P, det_se=DET_SE, aleatoric_head=True) -> McFrame:
    """An McFrame with the given per-proposal values; fields frame_scores does not read
    are zeros of the right shape. ``ale`` defaults to ``100 * se``; without an aleatoric
    head it is NaN and ``sigma2`` is None, as :func:`alwork.uncertainty.mc.mc_predict` builds it."""
    r, d = len(p), len(index)
    se_t = t(se).reshape(r)
    if aleatoric_head:
        ale_t = FACTOR["aleatoric"] * se_t if ale is None else t(ale).reshape(r)
        sigma2 = torch.zeros(r, 8, 3, dtype=torch.float64)
    else:
        ale_t, sigma2 = torch.full((r,), math.nan, dtype=torch.float64), None
    return McFrame(
        proposals=torch.zeros(r, 4), probs=t(p).reshape(r, 1), corners=torch.zeros(r, 1, 8, 3),
        p=t(p).reshape(r), se=se_t, mi=FACTOR["mi"] * se_t, tv=FACTOR["tv"] * se_t,
        tv_axis=torch.zeros(r, 3), ale=ale_t, sigma2=sigma2,
        det_p=t(det_p).reshape(r), det_se=t(det_se).reshape(r),
        boxes=torch.zeros(d, 7), scores=t(p).reshape(r)[torch.tensor(index, dtype=torch.long)],
        det_corners=torch.zeros(d, 8, 3), index=torch.tensor(index, dtype=torch.long),
        pooled=torch.zeros(4),
    )


def expect_epistemic(se_value: float) -> dict[str, float]:
    return {h: FACTOR[h] * se_value for h in ("se", "mi", "tv", "aleatoric")}


def check(out: dict, expected: dict) -> None:
    for key, value in expected.items():
        assert out[key] == pytest.approx(value, rel=1e-12), key


def test_returns_every_heuristic_and_the_detection_count():
    """A round stores every heuristic for every frame, whichever one selects."""
    out = frame_scores(make_frame(), ScoringConfig())
    assert set(out) == {*SCORE_COLUMNS, "n_detections"}  # every column the pool stores
    assert isinstance(out["n_detections"], int)
    assert all(isinstance(out[h], float) for h in SCORE_COLUMNS)


# Counted detections 0, 1, 2 have SE 0.2, 0.6, 0.1; softmax entropy counts proposals
# 2, 3, 4 of the deterministic pass, with det_se 0.33, 0.44, 0.55.
@pytest.mark.parametrize(
    "aggregate, topk, se, softmax",
    [
        ("mean", 3, 0.3, 0.44),
        ("max", 3, 0.6, 0.55),
        ("sum", 3, 0.9, 1.32),
        ("topk_mean", 2, 0.4, 0.495),  # (0.6 + 0.2) / 2 and (0.55 + 0.44) / 2
        ("topk_mean", 1, 0.6, 0.55),
        ("topk_mean", 5, 0.3, 0.44),  # fewer detections than k: the mean of all
    ],
)
def test_each_aggregation_over_the_counted_detections(aggregate, topk, se, softmax):
    """The configured aggregation runs over exactly the detections at the floor, for
    every heuristic, and over the deterministic pass's own proposals for softmax entropy."""
    out = frame_scores(make_frame(), ScoringConfig(aggregate=aggregate, topk=topk))
    check(out, expect_epistemic(se) | {"softmax_entropy": softmax, "n_detections": 3})


def test_defaults_are_the_documented_ones():
    """README: the mean over detections with probability >= 0.5, and a frame without
    one scored from its three most probable proposals."""
    check(frame_scores(make_frame(), ScoringConfig()), {"se": 0.3, "n_detections": 3})
    blank = make_frame(p=[0.375, 0.3125, 0.125, 0.0625, 0.4375, 0.25])
    # Most probable proposals 4, 0, 1: SE 0.7, 0.2, 0.6.
    check(frame_scores(blank, ScoringConfig()), {"se": 0.5, "n_detections": 0})


@pytest.mark.parametrize(
    "floor, se, n, softmax",
    [
        (0.75, 0.4, 2, 0.495),  # inclusive: p = 0.75 counts (det_p 0.875, 0.75 for softmax)
        (0.8, 0.2, 1, 0.44),  # proposal 4 (p 0.8125) passes but is no detection
        (0.3, 0.45, 4, 0.44),  # detection 3 joins: (0.2 + 0.6 + 0.1 + 0.9) / 4
    ],
)
def test_probability_floor_decides_which_detections_count(floor, se, n, softmax):
    """Only detections with MC p >= floor count (proposals with det_p >= floor for softmax)."""
    out = frame_scores(make_frame(), ScoringConfig(prob_floor=floor))
    check(out, expect_epistemic(se) | {"softmax_entropy": softmax, "n_detections": n})


def test_frame_without_a_detection_at_the_floor_uses_its_most_probable_proposals():
    """A frame where the detector finds nothing must not score zero (it would never be
    chosen): it is scored from the k most probable proposals, detections or not."""
    cfg = ScoringConfig(prob_floor=0.9, aggregate="mean", topk=3)
    out = frame_scores(make_frame(), cfg)
    # MC p ranks proposals 0 (0.875), 4 (0.8125), 1 (0.75): SE 0.2, 0.7, 0.6.
    # det_p ranks 3 (0.875), 4 (0.75), 2 (0.5): det_se 0.44, 0.55, 0.33.
    check(out, expect_epistemic(0.5) | {"softmax_entropy": 0.44, "n_detections": 0})
    # k is the number of proposals kept, and the aggregation still applies.
    out = frame_scores(make_frame(), ScoringConfig(prob_floor=0.9, aggregate="sum", topk=2))
    check(out, expect_epistemic(0.9) | {"softmax_entropy": 0.99, "n_detections": 0})


def test_detections_only_below_the_floor_also_fall_back():
    """A frame whose only detections lie below the floor is scored like one without any:
    from proposals 0, 4, 1 (SE 0.2, 0.7, 0.6), not from its detection 3 (SE 0.9)."""
    frame = make_frame(index=[3])
    check(frame_scores(frame, ScoringConfig()), expect_epistemic(0.5) | {"n_detections": 0})


def test_softmax_entropy_uses_the_deterministic_pass_only():
    """The non-Bayesian baseline may not see the MC passes: changing MC p or SE leaves it
    unchanged, changing the deterministic pass changes it."""
    base = frame_scores(make_frame(), ScoringConfig())["softmax_entropy"]
    moved_mc = make_frame(p=[0.0625] * 6, se=[5.0] * 6)
    assert frame_scores(moved_mc, ScoringConfig())["softmax_entropy"] == pytest.approx(base)
    # det_p >= 0.5 now only at proposal 0.
    moved_det = make_frame(det_p=[0.5, 0.25, 0.25, 0.25, 0.25, 0.25])
    assert frame_scores(moved_det, ScoringConfig())["softmax_entropy"] == pytest.approx(0.11)


def test_model_without_aleatoric_head_has_nan_aleatoric_and_keeps_the_rest():
    out = frame_scores(make_frame(aleatoric_head=False), ScoringConfig())
    assert math.isnan(out["aleatoric"])
    check(out, {"se": 0.3, "mi": 0.03, "tv": 3.0, "softmax_entropy": 0.44, "n_detections": 3})


def test_nan_outside_the_counted_proposals_does_not_matter():
    ale = [20.0, 60.0, 10.0, math.nan, math.nan, math.nan]
    assert frame_scores(make_frame(ale=ale), ScoringConfig())["aleatoric"] == pytest.approx(30.0)


@pytest.mark.parametrize("aggregate", ["mean", "max", "sum", "topk_mean"])
def test_nan_in_a_counted_detection_gives_nan_not_a_silently_smaller_score(aggregate):
    """A partly undefined score is not ranked as if the NaN detection were absent: the
    frame's score is NaN, which the round engine stores as missing and refuses to rank."""
    ale = [20.0, math.nan, 10.0, 90.0, 70.0, 30.0]
    out = frame_scores(make_frame(ale=ale), ScoringConfig(aggregate=aggregate))
    assert math.isnan(out["aleatoric"])
    assert out["se"] == pytest.approx({"mean": 0.3, "max": 0.6, "sum": 0.9, "topk_mean": 0.3}[aggregate])


def test_epistemic_scores_of_a_diverged_model_are_nan():
    nan = [math.nan] * 6
    out = frame_scores(make_frame(se=nan), ScoringConfig())
    assert all(math.isnan(out[h]) for h in ("se", "mi", "tv", "aleatoric"))
    assert out["n_detections"] == 3


@pytest.mark.parametrize("aleatoric_head", [True, False])
def test_frame_without_any_proposal_scores_zero(aleatoric_head):
    """The RPN can leave a frame without proposals (every box under ``rpn_min_size``).
    Such a frame scores 0.0, like softmax entropy already did; before the fix its SE, MI
    and TV were NaN, so one such pool frame made every MC strategy refuse the round."""
    empty = make_frame(p=[], index=[], se=[], det_p=[], det_se=[], aleatoric_head=aleatoric_head)
    out = frame_scores(empty, ScoringConfig())
    check(out, {"se": 0.0, "mi": 0.0, "tv": 0.0, "softmax_entropy": 0.0, "n_detections": 0})
    if aleatoric_head:
        assert out["aleatoric"] == 0.0
    else:  # the model cannot give this score at all: still missing, not zero
        assert math.isnan(out["aleatoric"])


def test_float32_frames_as_the_model_gives_them():
    """Model output is float32; the result is the same numbers (floor on exact values)."""
    f = make_frame()
    for name in ("p", "se", "mi", "tv", "ale", "det_p", "det_se"):
        setattr(f, name, getattr(f, name).float())
    out = frame_scores(f, ScoringConfig())
    assert out["se"] == pytest.approx(0.3, rel=1e-6) and out["n_detections"] == 3
    assert np.isclose(out["softmax_entropy"], 0.44, rtol=1e-6)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("mc_samples", 0, "scoring.mc_samples: must be >= 1, got 0"),
        ("topk", 0, "scoring.topk: must be >= 1, got 0"),
        ("batch_size", 0, "scoring.batch_size: must be >= 1, got 0"),
        ("prob_floor", -0.1, r"scoring.prob_floor: must be in \[0, 1\], got -0.1"),
        ("prob_floor", 1.5, r"scoring.prob_floor: must be in \[0, 1\], got 1.5"),
    ],
)
def test_scoring_config_refuses_values_outside_their_range_by_name(field, value, message):
    """A ``[scoring]`` mistake is one ConfigError naming the key, not a NaN score later."""
    with pytest.raises(ConfigError, match=message):
        ScoringConfig(**{field: value})


def test_scoring_config_accepts_the_edges_of_each_range():
    ScoringConfig(mc_samples=1, topk=1, batch_size=1, prob_floor=0.0)
    ScoringConfig(prob_floor=1.0)
