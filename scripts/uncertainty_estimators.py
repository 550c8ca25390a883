"""The estimator table: every epistemic estimator and design on the same round-0 detectors.

    PYTHONPATH=. python scripts/uncertainty_estimators.py [--train] [--out docs/results/uncertainty]
    PYTHONPATH=. python scripts/uncertainty_estimators.py --config STUDY.toml \
        --checkpoint 'runs/STUDY-random-s{m}/round_000.pt' --test-urban 'data/.../test_urban' ...

Without ``--checkpoint`` it reads docs/results/uncertainty/config.toml (the scale),
simulates its data if missing, and with ``--train`` trains what is missing: base
detectors ``runs/uncertainty/base_s{m}.pt`` for model seeds ``--seeds`` and multi-head
ensembles (``--heads`` heads) ``runs/uncertainty/multihead{K}_s{m}.pt`` for
``--multihead-seeds``; every seed is tested on the one simulated test set. With
``--checkpoint`` and ``--test-urban`` (patterns in ``{m}``, the model seed; ``--config``
may be a study's) nothing is simulated or trained: seed m's detector (refused unless it
trained the config's ``train.steps``) is tested on seed m's own urban test frames and
scores with seed m, as the study's runs do.

Then, on the urban test drives, for every (estimator, setting, score) it writes one row
of ``estimators.csv`` (columns of :data:`COLUMNS`; measures of
:func:`alwork.eval.estimator_table.estimator_row`), the per-distance view
``estimators_by_distance.csv`` (:func:`alwork.eval.estimator_table.distance_aurocs`) and
``auroc_cost.png``. The paper's MC-dropout design runs on every seed, the other
proposal-aligned designs on ``--design-seeds`` and the cluster-fused ones on
``--cluster-seeds``. Each deep ensemble of ``--deep`` ('0,1,2': its member seeds; default: the
first three seeds) is scored on its first member's test frames. ``cost_ratio`` is the
estimator's scoring time per frame over one deterministic pass of the same seed's base
detector, both measured in the same process, on this machine. Each part (a seed's main
rows, its other designs, its cluster designs, a multi-head seed, a deep ensemble) is kept under ``--cache``
once computed, so a rerun measures only what is missing.
"""

from __future__ import annotations

import argparse
import ast
import functools
import json
import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from alwork.config.load import load_toml
from alwork.config.settings import Settings, load_settings
from alwork.errors import AlworkError
from alwork.eval.estimator_table import DISTANCE_COLUMNS, distance_aurocs, estimator_row
from alwork.fileio import atomic_write
from alwork.process_setup import set_up_process
from alwork.study.design import load_study
from alwork.data.dataset import KittiDataset
from alwork.uncertainty.ensemble import Clusters
from alwork.uncertainty.designs import CLUSTER_DESIGNS, MC_DESIGNS
from alwork.eval.records import label_detections
from alwork.eval.run import frame_counts, frame_results, predict
from alwork.model.detector import ScoredBoxes
from alwork.experiment import _simulate
from alwork.uncertainty.mc import LOW_FLOOR, mc_over_samples
from alwork.data.samples import load_samples
from alwork.uncertainty.sampling import clusters_over_samples, fused_clusters, member_detections
from alwork.uncertainty.frame_scores import cluster_score, frame_scores
from alwork.seeding import derive_seed
from alwork.model.train import load_detector, train
from alwork.uncertainty.scores import binary_entropy

COLUMNS = ["estimator", "setting", "score", "auroc_fp_tp", "auroc_ci_low", "auroc_ci_high",
           "spearman_frame_errors", "spearman_error_rate", "ece", "nll", "cost_ratio", "seeds"]
DET_COLUMNS = ["seed", "frame", "drive", "tp", "prob", "score", "range"]
RUNS = Path("runs/uncertainty")
PAPER = "paper (p model 0.5, fc1-fc3, 20 passes, frame masks)"



def _train_missing(s, seeds, mh_seeds, heads) -> None:
    samples = load_samples(KittiDataset(str(_data(s) / "labeled_highway")), s.grid, s.labels)
    jobs = [(m, s.model, RUNS / f"base_s{m}.pt") for m in seeds]
    jobs += [(m, replace(s.model, heads=heads), RUNS / f"multihead{heads}_s{m}.pt") for m in mh_seeds]
    for m, cfg, path in jobs:
        t0 = time.perf_counter()
        train(samples, s.grid, cfg, s.train, s.labels, derive_seed(m, "round", 0), path)
        print(f"trained {path} in {time.perf_counter() - t0:.0f} s", flush=True)


def _data(s) -> Path:
    return Path(s.data.root).resolve() / "estimators"


def _drives(folder: Path) -> dict[str, int]:
    info = json.loads(folder.joinpath("manifest.json").read_text())["frame_info"]
    rows = info if isinstance(info, list) else ast.literal_eval(info)  # the manifest holds it as text
    return {r["frame_id"]: int(r["drive_id"]) for r in rows}


class Collector:
    """Per (estimator, setting, score): detection rows and frame rows over seeds, and
    cost ratios. ``test(seed)`` gives the ``(samples, drives)`` a seed's model is scored
    on; finished parts are kept under ``cache``."""

    def __init__(self, test, cache: Path) -> None:
        self.test, self.cache = test, cache
        self.dets: dict[tuple, list] = {}
        self.frames: dict[tuple, list] = {}
        self.cost: dict[tuple, list] = {}
        self._recording: list | None = None

    def part(self, name: str, fn) -> None:
        """Run ``fn()`` (which calls :meth:`add`) once: the rows it adds are kept under
        ``cache/<name>.pkl`` and read back by a later run."""
        path = self.cache / f"{name}.pkl"
        if path.exists():
            for rows in pickle.loads(path.read_bytes()):
                self._keep(*rows)
            return
        self._recording = []
        fn()
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, pickle.dumps(self._recording))
        self._recording = None

    def add(self, key3, seed, frame_dets, frame_scores_, seconds, det_seconds) -> None:
        """``frame_dets``: per test frame of ``seed`` ``(boxes, probs, per-detection score
        or None)``; ``frame_scores_``: per frame the frame score."""
        samples, drives = self.test(seed)
        frames, dets = [], []
        for s, (boxes, probs, score), fs in zip(samples, frame_dets, frame_scores_, strict=True):
            boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
            probs = np.asarray(probs, dtype=np.float64).reshape(-1)
            keep = probs >= 0.5
            boxes, probs = boxes[keep], probs[keep]
            c = frame_counts(frame_results([s], [ScoredBoxes(boxes, probs)]), (0.5,), 0.5).iloc[0]
            drive = drives[s.frame_id]
            frames.append({"seed": seed, "frame": s.frame_id, "drive": drive, "score": float(fs),
                           "errors": int(c.fp + c.fn), "n_gt": int(c.tp + c.fn)})
            if score is None:
                continue
            lab = label_detections(s, boxes, probs)
            vals = np.asarray(score, dtype=np.float64).reshape(-1)[keep]
            ranges = np.hypot(boxes[:, 0], boxes[:, 1])
            for p, tp, v, r in zip(probs[lab.kept], lab.tp[lab.kept], vals[lab.kept], ranges[lab.kept]):
                dets.append({"seed": seed, "frame": s.frame_id, "drive": drive, "tp": bool(tp), "prob": p,
                             "score": v, "range": r})
        self._keep(key3, frames, None if all(d[2] is None for d in frame_dets) else dets, seconds / det_seconds)

    def _keep(self, key3, frames, dets, cost) -> None:
        if self._recording is not None:
            self._recording.append((key3, frames, dets, cost))
        self.frames.setdefault(key3, []).extend(frames)
        if dets is not None:
            self.dets.setdefault(key3, []).extend(dets)
        self.cost.setdefault(key3, []).append(cost)

    def _dets(self, key3) -> pd.DataFrame:
        rows = self.dets.get(key3)
        return pd.DataFrame(rows) if rows else pd.DataFrame(columns=DET_COLUMNS)

    def table(self) -> pd.DataFrame:
        rows = []
        for key3, frames in self.frames.items():
            m = estimator_row(self._dets(key3), pd.DataFrame(frames))
            rows.append({"estimator": key3[0], "setting": key3[1], "score": key3[2], **m,
                         "cost_ratio": float(np.mean(self.cost[key3]))})
        return pd.DataFrame(rows, columns=COLUMNS)

    def by_distance(self) -> pd.DataFrame:
        """:func:`distance_aurocs` of every row with per-detection scores."""
        parts = [distance_aurocs(self._dets(key3)).assign(estimator=key3[0], setting=key3[1], score=key3[2])
                 for key3 in self.frames if key3 in self.dets]
        cols = ["estimator", "setting", "score", *DISTANCE_COLUMNS]
        return pd.concat(parts, ignore_index=True)[cols] if parts else pd.DataFrame(columns=cols)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _numpy(t) -> np.ndarray:
    return t.detach().double().cpu().numpy()


def _mc_rows(col, seed, model, s, samples, det_t, designs: dict, cluster_designs: dict) -> None:
    cfg = s.scoring
    for name, design in designs.items():
        frames, t = _timed(lambda d=design: mc_over_samples(
            model, samples, d.n_passes(cfg.mc_samples), s.seed, cfg.batch_size, 0.5, design=d))
        rows = [frame_scores(f, cfg) for f in frames]
        names = ("mi", "se", "tv", "aleatoric") if name == PAPER else ("mi",)
        for score in names:
            per_det = "ale" if score == "aleatoric" else score
            dets = [(_numpy(f.boxes), _numpy(f.scores), _numpy(f.detection(per_det))) for f in frames]
            col.add(("mc_dropout", name, score), seed, dets, [r[score] for r in rows], t, det_t)
        if name == PAPER:
            dets = [(_numpy(f.boxes), _numpy(f.scores), None) for f in frames]
            col.add(("miss_aware", "fused boxes 0.05 <= p < 0.5", "miss_mass"), seed, dets,
                    [r["miss_mass"] for r in rows], t, det_t)
    for name, design in cluster_designs.items():
        clusters, t = _timed(lambda d=design: clusters_over_samples(
            model, samples, d.n_passes(cfg.mc_samples), s.seed, d, LOW_FLOOR, cfg.batch_size))
        _cluster_rows(col, ("mc_dropout", name), seed, clusters, cfg, t, det_t)


def _cluster_rows(col, key2, seed, clusters: list[Clusters], cfg, t, det_t) -> None:
    for score, attr in (("mi_fused", "mi"), ("entropy_fused", "entropy")):
        dets = [(c.boxes, c.p, getattr(c, attr)) for c in clusters]
        col.add((*key2, score), seed, dets, [cluster_score(c, cfg, getattr(c, attr)) for c in clusters], t, det_t)


def _det_rows(col, seed, model, s, samples) -> float:
    dets, det_t = _timed(lambda: predict(model, samples, s.scoring.batch_size, score_floor=0.5))
    frames = mc_over_samples(model, samples, 2, s.seed, s.scoring.batch_size, 0.5)
    rows = [frame_scores(f, s.scoring) for f in frames]
    per = [(d.boxes, d.scores, np.asarray(binary_entropy(d.scores.astype(np.float64)))) for d in dets]
    col.add(("deterministic", "one pass", "softmax_entropy"), seed, per, [r["softmax_entropy"] for r in rows],
            det_t, det_t)
    col.add(("baseline", "count of fused detections", "n_detections"), seed,
            [(b, p, None) for b, p, _ in per], [r["n_detections"] for r in rows], det_t, det_t)
    return det_t


def _multihead_rows(col, seed, path, s, det_t) -> None:
    model, _ = load_detector(path)
    samples = col.test(seed)[0]
    frames, t = _timed(lambda: mc_over_samples(model, samples, 1, s.seed, s.scoring.batch_size, 0.5,
                                               members=True))
    k = len(model.members)
    for score, attr in (("ens_mi", "mi"), ("ens_entropy", "se")):
        dets = [(_numpy(f.boxes), _numpy(f.scores), _numpy(f.detection(attr))) for f in frames]
        col.add(("multihead", f"K = {k}, proposal fusion", score), seed, dets,
                [frame_scores(f, s.scoring, members=f)[score] for f in frames], t, det_t)


def _deep_rows(col, seed, paths, s, det_t) -> None:
    """The deep ensemble of the detectors at ``paths`` on the test frames of ``seed``
    (its first member's)."""
    models = [load_detector(p)[0] for p in paths]
    samples = col.test(seed)[0]
    bs = s.scoring.batch_size

    def run():
        out = []
        for start in range(0, len(samples), bs):
            bev = torch.from_numpy(np.stack([x.bev for x in samples[start:start + bs]]))
            out += [fused_clusters(f, 0.5) for f in member_detections(models, bev, LOW_FLOOR)]
        return out

    clusters, t = _timed(run)
    _cluster_rows(col, ("deep_ensemble", f"K = {len(models)}, cluster fusion"), seed, clusters, s.scoring, t, det_t)


def _figure(table: pd.DataFrame, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    t = table[np.isfinite(table["auroc_fp_tp"])]
    for est, g in t.groupby("estimator"):
        ax.scatter(g["cost_ratio"], g["auroc_fp_tp"], label=est)
        for _, r in g.iterrows():
            ax.annotate(f"{r['score']} ({r['setting'][:18]})", (r["cost_ratio"], r["auroc_fp_tp"]), fontsize=6)
    ax.axhline(0.8, color="grey", linestyle="--", linewidth=1)
    ax.set_xscale("log")
    ax.set_xlabel("scoring cost per frame / one deterministic pass (log)")
    ax.set_ylabel("AUROC, false vs true positives (urban test)")
    ax.set_title("Estimators: error detection against cost")
    ax.legend(fontsize="small")
    fig.savefig(path, dpi=120)


def _settings(path: str) -> Settings:
    """The settings of an experiment config, or of a study config's experiment part."""
    return load_study(path)[1] if "study" in load_toml(path) else load_settings(path)


def _groups(texts: list[str] | None, seeds: list[int]) -> list[list[int]]:
    """``--deep`` as member seed lists: each text "0,1,2"; None gives the first three seeds."""
    groups = [seeds[:3]] if texts is None else [[int(m) for m in g.split(",")] for g in texts]
    return [g for g in groups if len(g) >= 2]


class Inputs:
    """Where model seed m's detector and urban test frames are, and the settings it is
    scored with: the script's own (``runs/uncertainty/base_s{m}.pt``, the config's
    simulated test drives, the config's seed), or given patterns (``{m}``: the seed),
    each model scoring with its own seed as a study's run does."""

    def __init__(self, args, s: Settings) -> None:
        self.given = args.checkpoint is not None
        self.s = s
        self.checkpoint_pattern = args.checkpoint or str(RUNS / "base_s{m}.pt")
        self.test_pattern = args.test_urban or str(_data(s) / "test_urban")
        # Two seeds' frames at most in memory (a deep ensemble's first member and the next seed).
        self.test = functools.lru_cache(maxsize=2)(self._test)

    def checkpoint(self, m: int) -> Path:
        return Path(self.checkpoint_pattern.format(m=m))

    def settings(self, m: int) -> Settings:
        return replace(self.s, seed=m) if self.given else self.s

    def _test(self, m: int) -> tuple[list, dict[str, int]]:
        folder = Path(self.test_pattern.format(m=m))
        return load_samples(KittiDataset(str(folder)), self.s.grid, self.s.labels), _drives(folder)

    def base(self, m: int):
        """Seed m's detector, refused unless trained for the config's ``train.steps``."""
        model, payload = load_detector(self.checkpoint(m))
        if payload["step"] != self.s.train.steps:
            raise AlworkError(f"{self.checkpoint(m)}: trained {payload['step']} steps, the config "
                              f"{self.s.train.steps}: not the config's round-0 detector (still training?)")
        return model


def _parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="docs/results/uncertainty/config.toml")
    ap.add_argument("--out", default="docs/results/uncertainty")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--design-seeds", type=int, nargs="*", default=None,
                    help="the seeds that also measure the MC-dropout designs besides the paper's, "
                         "proposal-aligned (default: all --seeds)")
    ap.add_argument("--cluster-seeds", type=int, nargs="*", default=None,
                    help="the seeds that also measure the cluster-fused MC-dropout designs "
                         "(default: all --seeds)")
    ap.add_argument("--multihead-seeds", type=int, nargs="*", default=None,
                    help="default: 0, or none with --checkpoint")
    ap.add_argument("--heads", type=int, default=5)
    ap.add_argument("--deep", nargs="*", default=None,
                    help="deep ensembles, each its member seeds as '0,1,2' (default: the first three --seeds)")
    ap.add_argument("--checkpoint", help="the base detectors, a pattern in {m} (the seed): no training")
    ap.add_argument("--test-urban", help="each seed's urban test folder, a pattern in {m}: no simulation")
    ap.add_argument("--cache", default=str(RUNS / "parts"), help="where finished parts are kept")
    ap.add_argument("--train", action="store_true")
    args = ap.parse_args()
    if (args.checkpoint is None) != (args.test_urban is None):
        ap.error("--checkpoint and --test-urban go together")
    if args.checkpoint is not None and args.train:
        ap.error("--train trains the script's own detectors, not given ones")
    if args.multihead_seeds is None:
        args.multihead_seeds = [] if args.checkpoint else [0]
    args.design_seeds = args.seeds if args.design_seeds is None else args.design_seeds
    args.cluster_seeds = args.seeds if args.cluster_seeds is None else args.cluster_seeds
    return args


def _measure(col: Collector, inputs: Inputs, args) -> None:
    det_times: dict[int, float] = {}

    def det_time(m: int) -> float:
        # One deterministic pass of base seed m, timed again when its part was read back.
        if m not in det_times:
            s = inputs.settings(m)
            det_times[m] = _timed(lambda: predict(inputs.base(m), col.test(m)[0], s.scoring.batch_size,
                                                  score_floor=0.5))[1]
        return det_times[m]

    def seed_part(m: int, designs: dict, cluster_designs: dict, with_det: bool) -> None:
        model, s, samples = inputs.base(m), inputs.settings(m), col.test(m)[0]
        t0 = time.perf_counter()
        if with_det:
            det_times[m] = _det_rows(col, m, model, s, samples)
        _mc_rows(col, m, model, s, samples, det_time(m), designs, cluster_designs)
        print(f"seed {m}: {time.perf_counter() - t0:.0f} s", flush=True)

    others = {k: v for k, v in MC_DESIGNS.items() if k != PAPER}
    for m in args.seeds:
        col.part(f"main_s{m}", lambda m=m: seed_part(m, {PAPER: MC_DESIGNS[PAPER]}, {}, True))
    for m in args.design_seeds:
        col.part(f"designs_s{m}", lambda m=m: seed_part(m, others, {}, False))
    for m in args.cluster_seeds:
        col.part(f"clusters_s{m}", lambda m=m: seed_part(m, {}, CLUSTER_DESIGNS, False))
    for m in args.multihead_seeds:
        col.part(f"multihead{args.heads}_s{m}", lambda m=m: _multihead_rows(
            col, m, RUNS / f"multihead{args.heads}_s{m}.pt", inputs.settings(m), det_time(m)))
    for deep in _groups(args.deep, args.seeds):
        name = "deep_" + "_".join(map(str, deep))
        for m in deep:
            inputs.base(m)  # every member finished
        col.part(name, lambda deep=deep: _deep_rows(col, deep[0], [inputs.checkpoint(m) for m in deep],
                                                    inputs.settings(deep[0]), det_time(deep[0])))


def main() -> None:
    args = _parse()
    set_up_process()  # this script is a process edge: compute as the CLI does
    torch.set_grad_enabled(False)
    s = _settings(args.config)
    if args.checkpoint is None:
        _simulate(s, "estimators")
    if args.train:
        with torch.enable_grad():
            _train_missing(s, args.seeds, args.multihead_seeds, args.heads)
    inputs = Inputs(args, s)
    col = Collector(inputs.test, Path(args.cache))
    _measure(col, inputs, args)
    table = col.table()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "estimators.csv", index=False, float_format="%.4f")
    col.by_distance().to_csv(out / "estimators_by_distance.csv", index=False, float_format="%.4f")
    _figure(table, out / "auroc_cost.png")
    with pd.option_context("display.width", 250, "display.max_columns", 20, "display.max_colwidth", 40):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))


if __name__ == "__main__":
    main()
