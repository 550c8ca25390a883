"""Protocol v2: how long each round trains and on what batches, the A/A control, a
study's plan (rounds per strategy, pool budget, which splits each round evaluates), and
the per-frame test counts behind every stored F1. No model is trained here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from alwork.errors import AlworkError, ConfigError
from alwork.eval.metrics import FrameResult, table_i
from alwork.eval.run import frame_counts
from alwork.pool import RoundPlan
from alwork.seeding import numpy_rng
from alwork.config.settings import ALSettings, settings_from_dict, stored_settings
from alwork.acquire.candidates import Candidates
from alwork.acquire.strategies import get_strategy, select
from alwork.acquire.budget import Budget
from alwork.study.design import expected_steps, load_study, longest_first, plan_runs, rounds_of, strategies_of
from alwork.study.roles import FULL
from alwork.study.run import _eval_plan
from alwork.model.train import Mix, batch_indices, mixed_batch_indices

# -- [al]: where a round starts and how many steps it takes ------------------------------


@pytest.mark.parametrize(
    "al, args, k, steps",
    [
        # 8 epochs of 20 acquired frames, 1 of them per batch of 2: 8 * 20 / 1.
        (dict(epochs=8, target_share=0.5), (20, 60, 2), 1, 160),
        # ... two of them per batch with share 1.0: half the steps.
        (dict(epochs=8, target_share=1.0), (20, 60, 2), 2, 80),
        # 8 * 2 / 1 = 16 steps is under the floor of 50.
        (dict(epochs=8, target_share=0.5, min_steps=50), (2, 60, 2), 1, 50),
        (dict(epochs=8, target_share=0.5, min_steps=1), (2, 60, 2), 1, 16),
        # No initial set: the whole batch is acquired frames, whatever the share.
        (dict(epochs=8, target_share=0.5, min_steps=1), (20, 0, 2), 2, 80),
        # round(8 * 0.25) = 2 of a batch of 8; ceil(2.5 * 7 / 2) = ceil(8.75) = 9.
        (dict(epochs=2.5, target_share=0.25, min_steps=1), (7, 30, 8), 2, 9),
        # A tiny share still puts one acquired frame in each batch: round(0.2) = 0 -> 1.
        (dict(epochs=1, target_share=0.1, min_steps=1), (5, 30, 2), 1, 5),
    ],
)
def test_round_steps_by_hand(al, args, k, steps):
    s = ALSettings(**al)
    n_acquired, n_initial, batch = args
    assert s.target_per_batch(batch, n_initial) == k
    assert s.round_steps(n_acquired, n_initial, batch) == steps
    # Every acquired frame is seen at least `epochs` times over the round's batches.
    assert steps * k >= s.epochs * n_acquired


def test_epochs_0_is_version_1s_rule_of_fixed_steps_and_finetune():
    old = ALSettings(epochs=0, finetune_steps=123, init="round0")
    assert old.round_steps(20, 60, 2) == old.round_steps(500, 0, 8) == 123
    assert old.round_init() == "previous"
    scratch = ALSettings(epochs=0, finetune=False, finetune_steps=7)
    assert (scratch.round_init(), scratch.round_steps(1, 1, 2)) == ("scratch", 7)
    # With epochs > 0, init decides (and the default is round 0's weights).
    assert ALSettings().round_init() == "round0"
    assert [ALSettings(init=i).round_init() for i in ("previous", "scratch")] == ["previous", "scratch"]


@pytest.mark.parametrize(
    "al, message",
    [
        ({"target_share": 0}, "config: al.target_share: must be in (0, 1], got 0.0"),
        ({"target_share": 1.5}, "config: al.target_share: must be in (0, 1], got 1.5"),
        ({"min_steps": 0}, "config: al.min_steps: must be >= 1, got 0"),
        ({"epochs": -1}, "config: al.epochs: must be >= 0, got -1.0"),
        ({"init": "bogus"}, "config: al.init: 'bogus' is not one of 'round0', 'previous', 'scratch'"),
        ({"finetune": False}, "config: al.finetune: false is the fixed-steps rule's spelling of init = 'scratch' "
                              "and only applies with epochs = 0; set al.init instead"),
        ({"finetune": False, "epochs": 2}, "al.finetune: false is the fixed-steps rule's spelling"),
    ],
)
def test_bad_al_values_are_refused_by_name(al, message):
    with pytest.raises(ConfigError) as info:
        settings_from_dict({"al": al})
    assert message in str(info.value)


def test_boundary_al_values_are_accepted():
    s = settings_from_dict({"al": {"target_share": 1.0, "min_steps": 1, "epochs": 0, "finetune": False}}).al
    assert (s.target_share, s.min_steps, s.epochs, s.round_init()) == (1.0, 1, 0, "scratch")


def test_stored_configs_without_epochs_keep_version_1s_rule():
    for finetune, init in ((True, "previous"), (False, "scratch")):
        config = {"seed": 3, "al": {"strategy": "mi", "finetune": finetune, "finetune_steps": 40}}
        s = stored_settings(config, "experiment e1")
        assert (s.al.epochs, s.al.round_init(), s.al.round_steps(20, 60, 2)) == (0, init, 40)
        assert "epochs" not in config["al"]  # the caller's dict is left alone
    # A config that has epochs keeps them.
    s = stored_settings({"al": {"epochs": 4, "init": "scratch"}}, "experiment e2")
    assert (s.al.epochs, s.al.round_init()) == (4, "scratch")
    with pytest.raises(ConfigError, match=r"^experiment e3: al.min_steps: must be >= 1, got 0$"):
        stored_settings({"al": {"min_steps": 0}}, "experiment e3")


# -- batches -----------------------------------------------------------------------------


def _epochs(seed: int, purpose: str, n: int, count: int) -> np.ndarray:
    """``count`` seeded permutations of range(n), concatenated (the stream batches read)."""
    return np.concatenate([numpy_rng(seed, "train", purpose, e).permutation(n) for e in range(count)])


@pytest.mark.parametrize("n, batch", [(5, 3), (7, 2), (1, 4), (6, 6)])
def test_batch_indices_read_one_seeded_permutation_per_epoch(n, batch):
    steps = 8
    stream = _epochs(11, "epoch", n, math.ceil(steps * batch / n))
    for step in range(steps):
        idx = batch_indices(n, batch, step, 11)
        assert idx.dtype.kind == "i" and idx.shape == (batch,)
        np.testing.assert_array_equal(idx, stream[step * batch:(step + 1) * batch])


def test_mixed_batches_put_k_acquired_frames_first_each_once_per_epoch():
    n_initial, n_target, k, batch, steps = 4, 6, 2, 3, 15  # 30 acquired slots: 5 epochs
    mix = Mix(n_initial, k)
    batches = np.stack([mixed_batch_indices(n_initial + n_target, mix, batch, s, 5) for s in range(steps)])
    assert batches.shape == (steps, batch)
    assert (batches[:, :k] >= n_initial).all() and (batches[:, :k] < n_initial + n_target).all()
    assert (batches[:, k:] < n_initial).all() and (batches[:, k:] >= 0).all()
    acquired = batches[:, :k].reshape(-1)
    for e in range(len(acquired) // n_target):
        chunk = acquired[e * n_target:(e + 1) * n_target]
        assert sorted(chunk) == list(range(n_initial, n_initial + n_target))  # each once
    # Each set is its own stream of seeded permutations.
    np.testing.assert_array_equal(acquired, n_initial + _epochs(5, "target", n_target, 5))
    np.testing.assert_array_equal(batches[:, k:].reshape(-1), _epochs(5, "initial", n_initial, 4)[:steps])


def test_the_step_rule_and_the_mix_see_every_acquired_frame_epochs_times():
    s = ALSettings(epochs=3, target_share=0.5, min_steps=1)
    n_initial, n_acquired, batch = 5, 4, 2
    k = s.target_per_batch(batch, n_initial)
    steps = s.round_steps(n_acquired, n_initial, batch)
    assert (k, steps) == (1, 12)
    seen = np.concatenate([mixed_batch_indices(n_initial + n_acquired, Mix(n_initial, k), batch, t, 0)[:k]
                           for t in range(steps)])
    assert np.bincount(seen, minlength=n_initial + n_acquired).tolist() == [0] * n_initial + [3] * n_acquired


def test_a_batch_of_acquired_frames_only():
    # No initial set: every slot is an acquired frame.
    for step in range(4):
        idx = mixed_batch_indices(3, Mix(0, 2), 2, step, 9)
        np.testing.assert_array_equal(idx, _epochs(9, "target", 3, 3)[2 * step:2 * step + 2])
    # An initial set but k = batch size: none of it is drawn.
    assert all((mixed_batch_indices(8, Mix(5, 3), 3, t, 9) >= 5).all() for t in range(6))


def test_mixed_batches_are_a_function_of_the_seed():
    def run(seed):
        return [mixed_batch_indices(30, Mix(10, 2), 4, t, seed).tolist() for t in range(10)]

    assert run(1) == run(1)
    assert run(1) != run(2)


@pytest.mark.parametrize(
    "n_samples, mix, batch, message",
    [
        (10, Mix(4, 0), 3, "cannot draw 0 of 3 batch slots from 6 acquired and 4 initial frames"),
        (10, Mix(4, 4), 3, "cannot draw 4 of 3 batch slots from 6 acquired and 4 initial frames"),
        (4, Mix(4, 1), 3, "cannot draw 1 of 3 batch slots from 0 acquired and 4 initial frames"),
        (3, Mix(5, 1), 3, "cannot draw 1 of 3 batch slots from -2 acquired and 5 initial frames"),
        (6, Mix(0, 1), 3, "cannot draw 1 of 3 batch slots from 6 acquired and 0 initial frames"),
    ],
)
def test_impossible_mixes_are_refused(n_samples, mix, batch, message):
    with pytest.raises(AlworkError) as info:
        mixed_batch_indices(n_samples, mix, batch, 0, 0)
    assert str(info.value) == message


# -- the A/A control ---------------------------------------------------------------------


IDS = [107, 103, 111, 101, 119, 113, 105, 117, 109, 115, 102, 118, 104, 112, 106, 110, 114, 108, 116, 100]
BOXES = [(i * 7) % 5 for i in IDS]


def _by_hand(seed: int, round_index: int, budget: Budget, purpose: tuple) -> list[int]:
    """What the docs say random_aa does, written out: one key per frame in frame-id order,
    largest key first (ties: lower id), greedy under the budget."""
    ids = sorted(IDS)
    boxes = dict(zip(IDS, BOXES))
    keys = numpy_rng(seed, "select", *purpose, round_index).random(len(ids))
    ranked = sorted(range(len(ids)), key=lambda i: (-keys[i], ids[i]))
    chosen, left = [], budget.amount
    for i in ranked:
        if budget.unit == "frames":
            if len(chosen) == budget.amount:
                break
            chosen.append(ids[i])
        elif boxes[ids[i]] <= left:
            chosen.append(ids[i])
            left -= boxes[ids[i]]
            if left == 0:
                break
    return chosen


@pytest.mark.parametrize("budget", [Budget("frames", 5), Budget("boxes", 9)])
def test_random_aa_is_its_own_seeded_draw(budget):
    cands = Candidates.build(IDS, BOXES)
    aa = select("random_aa", cands, budget, seed=4, round_index=2)
    assert aa.frame_id.tolist() == _by_hand(4, 2, budget, ("aa",))
    keys = numpy_rng(4, "select", "aa", 2).random(len(IDS))
    np.testing.assert_array_equal(aa.frame_score, keys)  # in frame-id order
    np.testing.assert_array_equal(aa.score, keys[np.searchsorted(sorted(IDS), aa.frame_id)])
    # Within the budget.
    cost = sum(dict(zip(IDS, BOXES))[f] for f in aa.frame_id)
    assert (len(aa.frame_id) if budget.unit == "frames" else cost) <= budget.amount
    # Another draw than random's on the same candidates, seed and round ...
    plain = select("random", cands, budget, seed=4, round_index=2)
    assert plain.frame_id.tolist() == _by_hand(4, 2, budget, ())
    assert aa.frame_id.tolist() != plain.frame_id.tolist()
    # ... and a function of its inputs alone: same again, whatever the row order.
    order = np.random.default_rng(0).permutation(len(IDS))
    shuffled = Candidates.build(np.asarray(IDS)[order], np.asarray(BOXES)[order])
    assert select("random_aa", shuffled, budget, seed=4, round_index=2).frame_id.tolist() == aa.frame_id.tolist()
    assert select("random_aa", cands, budget, seed=4, round_index=3).frame_id.tolist() != aa.frame_id.tolist()


def test_random_aa_is_registered_without_scores():
    strategy = get_strategy("random_aa")
    assert (strategy.column, strategy.needs, strategy.needs_features, strategy.options) == (None, (), False, ())


# -- a study's plan ----------------------------------------------------------------------


def _study(tmp_path, study: str, rest: str = ""):
    path = tmp_path / "study.toml"
    path.write_text(f'[study]\nname = "t"\n{study}\n{rest}')
    return path


def _plan(tmp_path, study: str, rest: str = ""):
    cfg, base = load_study(_study(tmp_path, study, rest))
    return cfg, base, plan_runs(cfg, base)


def test_default_plan_random_twice_as_long_and_a_one_round_full_reference(tmp_path):
    cfg, base, runs = _plan(tmp_path, 'strategies = ["random", "mi"]\nseeds = [0, 1]\nrounds = 3')
    assert strategies_of(cfg) == ("random", "mi")
    assert [(r.name, r.strategy, r.seed, r.rounds) for r in runs] == [
        ("t-random-s0", "random", 0, 6), ("t-mi-s0", "mi", 0, 3), ("t-full-s0", FULL, 0, 1),
        ("t-random-s1", "random", 1, 6), ("t-mi-s1", "mi", 1, 3), ("t-full-s1", FULL, 1, 1),
    ]
    for r in runs:
        assert r.settings.seed == r.seed and r.settings.al.strategy == r.strategy
        assert r.settings.data.root == f"data/experiments/t-s{r.seed}"
        assert r.eval_every_round == ("test_urban",)
    # epochs > 0: the full reference trains by the same rule as every round.
    assert {r.settings.al.finetune_steps for r in runs} == {base.al.finetune_steps}


def test_aa_control_adds_random_aa_with_the_other_strategies_rounds(tmp_path):
    cfg, _, runs = _plan(tmp_path, 'strategies = ["random", "mi"]\nrounds = 2\nrandom_rounds = 5\n'
                                   'aa_control = true\nfull_reference = false')
    assert strategies_of(cfg) == ("random", "mi", "random_aa")
    assert [(r.strategy, r.rounds) for r in runs] == [("random", 5), ("mi", 2), ("random_aa", 2)]
    assert (rounds_of(cfg, FULL), rounds_of(cfg, "coreset")) == (1, 2)
    # random_aa listed by hand, without aa_control, runs once.
    cfg, _, runs = _plan(tmp_path, 'strategies = ["random", "random_aa"]\nrounds = 2\nfull_reference = false')
    assert [(r.strategy, r.rounds) for r in runs] == [("random", 4), ("random_aa", 2)]


def test_runs_go_longest_first_by_their_steps_by_hand(tmp_path):
    # Batches of 20 frames, 8 epochs, 1 acquired frame per batch of 2: a round with n
    # acquired frames takes 8 n steps. random: 4 rounds, 8 x (20 + 40 + 60 + 80) = 1600;
    # mi: 8 x (20 + 40) = 480; full: 8 x 100 pool frames = 800.
    _, _, runs = _plan(tmp_path, 'strategies = ["random", "mi"]\nseeds = [0, 1]\nrounds = 2\nrandom_rounds = 4',
                       "[al]\nbatch_frames = 20\nepochs = 8\ntarget_share = 0.5\n"
                       "[train]\nbatch_size = 2\n[data]\npool_urban = 100")
    assert {r.strategy: expected_steps(r) for r in runs} == {"random": 1600, "mi": 480, FULL: 800}
    assert [r.name for r in longest_first(runs)] == [
        "t-random-s0", "t-random-s1", "t-full-s0", "t-full-s1", "t-mi-s0", "t-mi-s1"]
    # A deep ensemble of 3 trains each member for those steps.
    _, _, runs = _plan(tmp_path, 'strategies = ["random", "mi"]\nseeds = [0, 1]\nrounds = 2\nrandom_rounds = 4',
                       "[al]\nbatch_frames = 20\nepochs = 8\ntarget_share = 0.5\n"
                       "[train]\nbatch_size = 2\n[data]\npool_urban = 100\n"
                       '[uncertainty]\nestimator = "deep_ensemble"\nmembers = 3')
    assert {r.strategy: expected_steps(r) for r in runs} == {"random": 4800, "mi": 1440, FULL: 2400}


def test_version_1_full_reference_gets_a_whole_runs_steps(tmp_path):
    _, _, runs = _plan(tmp_path, "rounds = 4", "[al]\nepochs = 0\nfinetune_steps = 25")
    steps = {r.strategy: r.settings.al.finetune_steps for r in runs}
    assert steps == {"random": 25, "mi": 25, FULL: 100}


@pytest.mark.parametrize(
    "study, message",
    [
        ("rounds = 3\nrandom_rounds = 1", "study.random_rounds: must be 0 (twice rounds) or >= rounds (3), got 1"),
        ("rounds = 3\nrandom_rounds = 2", "study.random_rounds: must be 0 (twice rounds) or >= rounds (3), got 2"),
        ("random_rounds = -1", "study.random_rounds: must be >= 0, got -1"),
        ('strategies = ["random", "random_aa"]\naa_control = true',
         "study.strategies: list 'random_aa' or set aa_control = true, not both"),
    ],
)
def test_bad_study_sections_are_refused(tmp_path, study, message):
    path = _study(tmp_path, study)
    with pytest.raises(ConfigError) as info:
        load_study(path)
    assert str(path) in str(info.value) and message in str(info.value)


def test_random_rounds_equal_to_rounds_is_allowed(tmp_path):
    cfg, _, runs = _plan(tmp_path, "rounds = 3\nrandom_rounds = 3")
    assert [(r.strategy, r.rounds) for r in runs] == [("random", 3), ("mi", 3), (FULL, 1)]


def test_a_study_needing_more_frames_than_the_pool_is_refused_before_it_runs(tmp_path):
    # Default pool 200 urban frames, 20 a round: random's 2 x 6 = 12 rounds need 240.
    with pytest.raises(ConfigError) as info:
        _plan(tmp_path, "rounds = 6")
    assert str(info.value) == (
        "study: 12 rounds of 20 frames need 240 pool frames and data.pool_urban + pool_highway "
        "is 200; lower study.random_rounds / rounds or al.batch_frames")
    # random_rounds makes random the longest even when rounds alone would fit (3 x 20).
    with pytest.raises(ConfigError, match=r"study: 11 rounds of 20 frames need 220 pool frames .* is 200"):
        _plan(tmp_path, "rounds = 3\nrandom_rounds = 11")
    with pytest.raises(ConfigError, match=r"study: 7 rounds of 5 frames need 35 pool frames .* is 34"):
        _plan(tmp_path, 'strategies = ["mi"]\nrounds = 7', "[al]\nbatch_frames = 5\n[data]\npool_urban = 30\npool_highway = 4")
    # Exactly the pool is enough (the last round takes the last frames); highway frames count.
    assert max(r.rounds for r in _plan(tmp_path, "rounds = 5")[2]) == 10
    assert max(r.rounds for r in _plan(tmp_path, "rounds = 6", "[data]\npool_highway = 40")[2]) == 12
    # A box budget depends on the frames drawn: not checked here.
    assert max(r.rounds for r in _plan(tmp_path, "rounds = 6", "[al]\nbatch_boxes = 50")[2]) == 12


def test_every_split_is_evaluated_at_round_0_and_the_last_round_only(tmp_path):
    _, _, runs = _plan(tmp_path, 'rounds = 3\neval_every_round = ["test_urban", "test_mixed"]')
    random, mi, full = runs
    plan = RoundPlan("random", Budget("frames", 20), init="round0")
    splits = {r.strategy: [_eval_plan(plan, r, i).eval_splits for i in range(r.rounds + 1)] for r in runs}
    every = ("test_urban", "test_mixed")
    assert splits["random"] == [None, every, every, every, every, every, None]
    assert splits["mi"] == [None, every, every, None]
    assert splits[FULL] == [None, None]
    # The rest of the plan is untouched.
    assert _eval_plan(plan, mi, 1) == RoundPlan("random", Budget("frames", 20), init="round0", eval_splits=every)
    # A run without the rule evaluates everything every round.
    from dataclasses import replace

    assert _eval_plan(plan, replace(mi, eval_every_round=None), 1).eval_splits is None


# -- per-frame test counts ---------------------------------------------------------------


def _box(x: float) -> list[float]:
    # 4 m x 2 m x 1.5 m: the same box overlaps itself with IoU 1; shifted 1 m along its
    # length, (4 - 1) / (4 + 1) = 0.6; 20 m away, 0.
    return [x, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]


def _results() -> list[FrameResult]:
    return [
        # A hit, its duplicate (FP), a far detection (FP), and a detection on the second
        # GT scoring under 0.5 (not counted: that GT is missed).
        FrameResult([_box(0), _box(0), _box(60), _box(30)], [0.9, 0.8, 0.7, 0.3], [_box(0), _box(30)]),
        # Two detections on an ignored GT (neither TP nor FP) and one shifted 1 m on a
        # valid GT: a hit at IoU 0.5, a FP (and a miss) at 0.7.
        FrameResult([_box(20), _box(1), _box(20)], [0.9, 0.6, 0.55], [_box(0), _box(20)], [False, True]),
        # No GT: a FP.
        FrameResult([_box(0)], [0.95], np.zeros((0, 7))),
        # No detection: a miss.
        FrameResult(np.zeros((0, 7)), [], [_box(0)]),
    ]


def test_frame_counts_by_hand():
    counts = frame_counts(_results())
    assert list(counts.columns) == ["frame", "iou", "tp", "fp", "fn"]
    assert [tuple(r) for r in counts.itertuples(index=False)] == [
        (0, 0.5, 1, 2, 1), (0, 0.7, 1, 2, 1),
        (1, 0.5, 1, 0, 0), (1, 0.7, 0, 1, 1),
        (2, 0.5, 0, 1, 0), (2, 0.7, 0, 1, 0),
        (3, 0.5, 0, 0, 1), (3, 0.7, 0, 0, 1),
    ]
    # A lower score threshold counts frame 0's weak detection: its GT is found.
    low = frame_counts(_results(), score_threshold=0.2)
    assert [tuple(r) for r in low[low.frame == 0].itertuples(index=False)] == [(0, 0.5, 2, 2, 0), (0, 0.7, 2, 2, 0)]
    # Without the ignore flag that GT counts: the first detection on it is a hit, the
    # second a duplicate (FP).
    plain = FrameResult([_box(20), _box(1), _box(20)], [0.9, 0.6, 0.55], [_box(0), _box(20)])
    assert [tuple(r) for r in frame_counts([plain]).itertuples(index=False)] == [(0, 0.5, 2, 1, 0), (0, 0.7, 1, 2, 1)]


@pytest.mark.parametrize("score_threshold", [0.5, 0.2, 0.85])
def test_frame_counts_sum_to_table_i(score_threshold):
    results = _results()
    counts = frame_counts(results, score_threshold=score_threshold)
    table = table_i(results, score_threshold=score_threshold)
    for t in (0.5, 0.7):
        row = table[(table.iou_kind == "3d") & np.isclose(table.threshold, t)].iloc[0]
        sums = counts[np.isclose(counts.iou, t)][["tp", "fp", "fn"]].sum()
        assert sums.tolist() == [row.tp, row.fp, row.fn], t
    if score_threshold == 0.5:
        # 0.5: tp 1+1, fp 2+1, fn 1+1; 0.7: tp 1, fp 2+1+1, fn 1+1+1.
        assert [(row.tp, row.fp, row.fn) for row in table[table.iou_kind == "3d"].itertuples()
                if math.isclose(row.threshold, 0.5) or math.isclose(row.threshold, 0.7)] == [(2, 3, 2), (1, 4, 3)]


def test_round_0_is_shared_across_pools_but_not_across_initial_sets_or_training(tmp_path):
    from pathlib import Path

    from alwork.study.run import _round0_paths

    def shared(study: str, rest: str = "") -> Path:
        return _round0_paths(_plan(tmp_path, study, rest)[2][0], tmp_path)[1]

    base = shared('strategies = ["mi"]\nrounds = 2')
    # Another study, another pool (drives, another size), another AL protocol: same round 0.
    assert shared('strategies = ["mi"]\nrounds = 2',
                  "[data]\npool_drives = 10\nframes_per_drive = 4\ntest_urban = 8\n"
                  "[al]\nepochs = 3\n[sim.drives]\nframe_interval = 1.0") == base
    # The initial set or the round-0 training decide the weights: not shared.
    assert shared('strategies = ["mi"]\nrounds = 2', "[data]\nlabeled_highway = 61") != base
    assert shared('strategies = ["mi"]\nrounds = 2', "[train]\nsteps = 7") != base
    # A deep ensemble's round 0 is K detectors; another MC design scores the same one.
    assert shared('strategies = ["mi"]\nrounds = 2', '[uncertainty]\nestimator = "deep_ensemble"') != base
    assert shared('strategies = ["mi"]\nrounds = 2', "[uncertainty]\npasses = 40") == base
    assert base.name.startswith("_round0-s0-")
