"""The estimator table: every epistemic estimator and design on the same round-0 detectors.

    PYTHONPATH=. python scripts/uncertainty_estimators.py [--train] [--out docs/results/uncertainty]

Reads docs/results/uncertainty/config.toml (the scale), simulates its data if missing,
and with ``--train`` trains what is missing: base detectors ``runs/uncertainty/base_s{m}.pt``
for model seeds ``--seeds`` and multi-head ensembles (``--heads`` heads)
``runs/uncertainty/multihead{K}_s{m}.pt`` for ``--multihead-seeds``. Then, on the urban
test drives, for every (estimator, setting, score) it writes one row of
``estimators.csv`` (columns of :data:`COLUMNS`; measures of
:func:`alwork.eval.estimator_table.estimator_row`) and ``auroc_cost.png``. The deep
ensemble's members are the base detectors of ``--deep`` (default: the first three seeds). ``cost_ratio`` is
the estimator's scoring time per frame over one deterministic pass of the same seed's
base detector, both measured in the same process, on this machine. Each part (a base
seed's rows, a multi-head seed's, the deep ensemble's) is kept under
``runs/uncertainty/table/`` once computed, so a rerun measures only what is missing.
"""

from __future__ import annotations

import argparse
import ast
import json
import pickle
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from alwork.process_setup import set_up_process
from alwork.data.dataset import KittiDataset
from alwork.uncertainty.ensemble import Clusters
from alwork.uncertainty.designs import CLUSTER_DESIGNS, MC_DESIGNS
from alwork.eval.estimator_table import estimator_row
from alwork.eval.records import label_detections
from alwork.eval.run import frame_counts, frame_results, predict
from alwork.model.detector import ScoredBoxes
from alwork.experiment import _simulate
from alwork.uncertainty.mc import LOW_FLOOR, mc_over_samples
from alwork.data.samples import load_samples
from alwork.uncertainty.sampling import clusters_over_samples, fused_clusters, member_detections
from alwork.uncertainty.frame_scores import cluster_score, frame_scores
from alwork.seeding import derive_seed
from alwork.config.settings import load_settings
from alwork.model.train import load_detector, train
from alwork.uncertainty.scores import binary_entropy

COLUMNS = ["estimator", "setting", "score", "auroc_fp_tp", "auroc_ci_low", "auroc_ci_high",
           "spearman_frame_errors", "spearman_error_rate", "ece", "nll", "cost_ratio", "seeds"]
RUNS = Path("runs/uncertainty")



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
    """Per (estimator, setting, score): detection rows and frame rows over seeds."""

    def __init__(self, samples, drives) -> None:
        self.samples, self.drives = samples, drives
        self.dets: dict[tuple, list] = {}
        self.frames: dict[tuple, list] = {}
        self.cost: dict[tuple, list] = {}

    def part(self, name: str, fn) -> None:
        """Run ``fn()`` (which calls :meth:`add`) once: its rows are kept under
        ``runs/uncertainty/table/<name>.pkl`` and replayed by a later run."""
        path = RUNS / "table" / f"{name}.pkl"
        if path.exists():
            for args in pickle.loads(path.read_bytes()):
                self.add(*args)
            return
        self.calls: list = []
        fn()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(self.calls))
        self.calls = None

    def add(self, key3, seed, frame_dets, frame_scores_, seconds, det_seconds) -> None:
        """``frame_dets``: per frame ``(boxes, probs, per-detection score or None)``;
        ``frame_scores_``: per frame the frame score."""
        if getattr(self, "calls", None) is not None:
            self.calls.append((key3, seed, frame_dets, frame_scores_, seconds, det_seconds))
        for s, (boxes, probs, score), fs in zip(self.samples, frame_dets, frame_scores_):
            boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
            probs = np.asarray(probs, dtype=np.float64).reshape(-1)
            keep = probs >= 0.5
            boxes, probs = boxes[keep], probs[keep]
            c = frame_counts(frame_results([s], [ScoredBoxes(boxes, probs)]), (0.5,), 0.5).iloc[0]
            drive = self.drives[s.frame_id]
            self.frames.setdefault(key3, []).append(
                {"seed": seed, "frame": s.frame_id, "drive": drive, "score": float(fs),
                 "errors": int(c.fp + c.fn), "n_gt": int(c.tp + c.fn)})
            if score is None:
                continue
            lab = label_detections(s, boxes, probs)
            vals = np.asarray(score, dtype=np.float64).reshape(-1)[keep]
            for p, tp, v in zip(probs[lab.kept], lab.tp[lab.kept], vals[lab.kept]):
                self.dets.setdefault(key3, []).append(
                    {"seed": seed, "frame": s.frame_id, "drive": drive, "tp": bool(tp), "prob": p, "score": v})
        self.cost.setdefault(key3, []).append(seconds / det_seconds)

    def table(self) -> pd.DataFrame:
        rows = []
        empty = pd.DataFrame(columns=["seed", "frame", "drive", "tp", "prob", "score"])
        for key3, frames in self.frames.items():
            dets = pd.DataFrame(self.dets.get(key3, [])) if key3 in self.dets else empty
            m = estimator_row(dets, pd.DataFrame(frames))
            rows.append({"estimator": key3[0], "setting": key3[1], "score": key3[2], **m,
                         "cost_ratio": float(np.mean(self.cost[key3]))})
        return pd.DataFrame(rows, columns=COLUMNS)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _numpy(t) -> np.ndarray:
    return t.detach().double().cpu().numpy()


def _mc_rows(col, seed, model, s, samples, det_t) -> None:
    cfg = s.scoring
    for name, design in MC_DESIGNS.items():
        frames, t = _timed(lambda d=design: mc_over_samples(
            model, samples, d.n_passes(cfg.mc_samples), s.seed, cfg.batch_size, 0.5, design=d))
        rows = [frame_scores(f, cfg) for f in frames]
        names = ("mi", "se", "tv", "aleatoric") if name.startswith("paper") else ("mi",)
        for score in names:
            per_det = "ale" if score == "aleatoric" else score
            dets = [(_numpy(f.boxes), _numpy(f.scores), _numpy(f.detection(per_det))) for f in frames]
            col.add(("mc_dropout", name, score), seed, dets, [r[score] for r in rows], t, det_t)
        if name.startswith("paper"):
            dets = [(_numpy(f.boxes), _numpy(f.scores), None) for f in frames]
            col.add(("miss_aware", "fused boxes 0.05 <= p < 0.5", "miss_mass"), seed, dets,
                    [r["miss_mass"] for r in rows], t, det_t)
    for name, design in CLUSTER_DESIGNS.items():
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


def _multihead_rows(col, seed, path, s, samples, det_t) -> None:
    model, _ = load_detector(path)
    torch.set_grad_enabled(False)
    frames, t = _timed(lambda: mc_over_samples(model, samples, 1, s.seed, s.scoring.batch_size, 0.5,
                                               members=True))
    k = len(model.members)
    for score, attr in (("ens_mi", "mi"), ("ens_entropy", "se")):
        dets = [(_numpy(f.boxes), _numpy(f.scores), _numpy(f.detection(attr))) for f in frames]
        col.add(("multihead", f"K = {k}, proposal fusion", score), seed, dets,
                [frame_scores(f, s.scoring, members=f)[score] for f in frames], t, det_t)


def _deep_rows(col, seed, paths, s, samples, det_t) -> None:
    models = [load_detector(p)[0] for p in paths]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="docs/results/uncertainty/config.toml")
    ap.add_argument("--out", default="docs/results/uncertainty")
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--multihead-seeds", type=int, nargs="*", default=[0])
    ap.add_argument("--heads", type=int, default=5)
    ap.add_argument("--deep", type=int, nargs="*", default=None,
                    help="the deep ensemble's member seeds (default: the first three --seeds)")
    ap.add_argument("--train", action="store_true")
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    torch.set_grad_enabled(False)
    s = load_settings(args.config)
    _simulate(s, "estimators")
    if args.train:
        with torch.enable_grad():
            _train_missing(s, args.seeds, args.multihead_seeds, args.heads)
    folder = _data(s) / "test_urban"
    samples = load_samples(KittiDataset(str(folder)), s.grid, s.labels)
    col = Collector(samples, _drives(folder))
    det_times = {}

    def seed_part(m: int) -> None:
        model, _ = load_detector(RUNS / f"base_s{m}.pt")
        t0 = time.perf_counter()
        det_times[m] = _det_rows(col, m, model, s, samples)
        _mc_rows(col, m, model, s, samples, det_times[m])
        print(f"seed {m}: {time.perf_counter() - t0:.0f} s", flush=True)

    def det_time(m: int) -> float:
        # One deterministic pass of base seed m, timed again when its part was replayed.
        if m not in det_times:
            model, _ = load_detector(RUNS / f"base_s{m}.pt")
            det_times[m] = _timed(lambda: predict(model, samples, s.scoring.batch_size, score_floor=0.5))[1]
        return det_times[m]

    for m in args.seeds:
        col.part(f"base_s{m}", lambda m=m: seed_part(m))
    for m in args.multihead_seeds:
        col.part(f"multihead{args.heads}_s{m}", lambda m=m: _multihead_rows(
            col, m, RUNS / f"multihead{args.heads}_s{m}.pt", s, samples, det_time(m)))
    deep = args.seeds[:3] if args.deep is None else args.deep
    if len(deep) >= 2:
        paths = [RUNS / f"base_s{m}.pt" for m in deep]
        name = "deep_" + "_".join(map(str, deep))
        col.part(name, lambda: _deep_rows(col, deep[0], paths, s, samples, det_time(deep[0])))
    table = col.table()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "estimators.csv", index=False, float_format="%.4f")
    _figure(table, out / "auroc_cost.png")
    with pd.option_context("display.width", 250, "display.max_columns", 20, "display.max_colwidth", 40):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))


if __name__ == "__main__":
    main()
