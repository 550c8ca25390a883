"""Reproduce the analyses of Feng et al. (ITSC 2018, Sec. V) on a test set: a Markdown
report with CSV tables and PNG figures.

    python scripts/reproduce_paper.py \\
        --checkpoints epistemic=runs/epi.pt aleatoric=runs/ale.pt \\
                      epistemic_aleatoric=runs/both.pt [baseline=runs/base.pt] \\
        --data data/sim_test --out reports/paper [--samples 40] [--frames N]

    # 3 training seeds of scripts/reproduce_table1.py --seeds 3: Table II as mean +- std
    python scripts/reproduce_paper.py --seeds 0 1 2 --data data/table1/highway_test \\
        --checkpoints epistemic=reports/table1/seed{seed}/epistemic.pt \\
                      aleatoric=reports/table1/seed{seed}/aleatoric.pt \\
                      epistemic_aleatoric=reports/table1/seed{seed}/epistemic_aleatoric.pt

Which model feeds what:

- epistemic scores (SE, MI, TV; Fig. 4, Fig. 5, Table II's epistemic row) come from the
  ``epistemic`` checkpoint with ``--samples`` MC-dropout passes, or from
  ``epistemic_aleatoric`` when no ``epistemic`` one is given;
- aleatoric variances (Fig. 7, Table II's aleatoric row, Fig. 9) come from the
  ``aleatoric`` checkpoint with one deterministic pass (the paper's aleatoric variant; set
  ``--aleatoric-passes`` for MC), or from ``epistemic_aleatoric`` (its MC passes, the
  variances averaged over them);
- ``baseline`` (optional) adds the plain softmax entropy of one deterministic pass to
  Fig. 4, the non-Bayesian reference;
- a given ``epistemic_aleatoric`` model that is not a main source above gets its own
  Table II rows.

IoU is each detection's best 3D IoU (``--iou bev`` for BEV) with any vehicle box of its
frame, ignored ones included (see ``alwork.eval.analysis``). Table II and Fig. 9 are reported
for all detections (the headline, used for the goals) and for detections of a vehicle
(IoU >= ``--matched-iou``).

Goals (the paper's findings, measured here, reported whether met or not):

- mean MI and mean TV fall as IoU rises: Spearman's rho of the interval means against the
  interval centres (intervals holding >= ``--min-count`` detections) at most -0.5;
- aleatoric Pearson r of distance with the total variance at least 0.4;
- epistemic |r| of distance with TV at most 0.2;
- occluded corners carry more aleatoric variance than the sensor-facing ones in at least
  80 % of the detections.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402

from alwork.process_setup import set_up_process
from alwork.eval.analysis import (  # noqa: E402
    by_iou_interval,
    corner_variance_means,
    detection_records,
    detection_sigma2,
    distance_correlation_table,
    facing_side,
    markdown_table,
    occluded_corner_share,
    pearson,
    split_by_iou,
    trend,
)
from alwork.config.load import from_dict  # noqa: E402
from alwork.data.dataset import KittiDataset  # noqa: E402
from alwork.uncertainty.mc import mc_predict  # noqa: E402
from alwork.progress import progress_bar  # noqa: E402
from alwork.data.samples import LabelRules, load_sample  # noqa: E402
from alwork.model.train import load_detector  # noqa: E402
from paper_figures import fig4, fig5, fig7, fig9, fig_distance  # noqa: E402  (this folder)

KEYS = ("epistemic", "aleatoric", "epistemic_aleatoric", "baseline")
BOX_COLUMNS = ["x", "y", "z", "l", "w", "h", "yaw"]
TREND_GOAL = -0.5
ALEATORIC_PCC_GOAL = 0.4
EPISTEMIC_PCC_GOAL = 0.2
OCCLUDED_SHARE_GOAL = 0.8


@dataclass
class Scored:
    """One checkpoint's detections over the test set."""

    key: str
    path: Path
    payload: dict[str, Any]
    passes: int
    records: list[pd.DataFrame] = field(default_factory=list)
    sigma2: list[np.ndarray] = field(default_factory=list)
    seconds: float = 0.0

    def table(self) -> pd.DataFrame:
        return pd.concat(self.records, ignore_index=True)

    def sigma(self) -> np.ndarray:
        return np.concatenate(self.sigma2) if self.sigma2 else np.zeros((0, 8, 3))


def parse_checkpoints(items: list[str]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for item in items:
        key, sep, path = item.partition("=")
        if not sep or key not in KEYS or not path:
            sys.exit(f"--checkpoints: expected KEY=PATH with KEY one of {', '.join(KEYS)}, got {item!r}")
        if key in out:
            sys.exit(f"--checkpoints: {key} given twice")
        if not Path(path).is_file():
            sys.exit(f"--checkpoints: {path}: no such file")
        out[key] = Path(path)
    if not ({"epistemic", "epistemic_aleatoric", "aleatoric"} & set(out)):
        sys.exit("--checkpoints: give at least one of epistemic, aleatoric, epistemic_aleatoric")
    return out


@contextmanager
def no_dropout(model) -> Iterator[None]:
    """The deterministic pass through mc_predict: with p = 0 every keep-mask is 1 and the
    inverted-dropout scale 1 / (1 - p) is 1, so the one "sample" is the eval pass."""
    p = model.head.p
    model.head.p = 0.0
    try:
        yield
    finally:
        model.head.p = p


def score_all(
    models: dict[str, tuple[Any, Scored]],
    dataset: KittiDataset,
    ids: list[str],
    sim_gt: list | None,
    args: argparse.Namespace,
) -> None:
    """Every model over every frame, batch by batch, so only one batch of BEVs is held."""
    groups: dict[tuple, list[str]] = {}
    for key, (model, scored) in models.items():
        rules = from_dict(LabelRules, scored.payload["config"]["labels"], "labels")
        groups.setdefault((model.grid, rules), []).append(key)
    device = torch.device(args.device)
    with progress_bar(len(ids), f"score {len(models)} model(s)") as advance:
        for start in range(0, len(ids), args.batch_size):
            chunk = ids[start : start + args.batch_size]
            gt_chunk = sim_gt[start : start + len(chunk)] if sim_gt is not None else None
            for (grid, rules), keys in groups.items():
                samples = [load_sample(dataset, fid, grid, rules) for fid in chunk]
                bev = torch.from_numpy(np.stack([s.bev for s in samples])).to(device)
                for key in keys:
                    model, scored = models[key]
                    t0 = time.perf_counter()
                    if scored.passes == 0:
                        with no_dropout(model):
                            frames = mc_predict(model, bev, 1, args.seed, chunk, args.score_threshold)
                    else:
                        frames = mc_predict(model, bev, scored.passes, args.seed, chunk, args.score_threshold)
                    if device.type == "cuda":
                        torch.cuda.synchronize()
                    scored.seconds += time.perf_counter() - t0
                    scored.records.append(detection_records(frames, samples, gt_chunk))
                    scored.sigma2.append(detection_sigma2(frames))
            advance(len(chunk))


# --- figures ------------------------------------------------------------------------------


def goal(name: str, measured: float, target: str, ok: bool | None) -> dict[str, Any]:
    status = "n/a" if ok is None or not math.isfinite(measured) else ("pass" if ok else "miss")
    return {"goal": name, "measured": measured, "target": target, "status": status}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoints", nargs="+", required=True, metavar="KEY=PATH",
                    help=f"KEY one of {', '.join(KEYS)}")
    ap.add_argument("--data", type=Path, required=True, help="KITTI-layout test set (simulated: sim_gt gives occlusion)")
    ap.add_argument("--out", type=Path, default=Path("reports/paper"))
    ap.add_argument("--samples", type=int, default=40, help="MC-dropout passes (paper: 40)")
    ap.add_argument("--aleatoric-passes", type=int, default=0,
                    help="passes for the aleatoric model; 0: one deterministic pass (the paper's)")
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--seed", type=int, default=0, help="seed of the MC-dropout masks")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--score-threshold", type=float, default=None, help="detection floor (default: each model's)")
    ap.add_argument("--iou", choices=("3d", "bev"), default="3d")
    ap.add_argument("--matched-iou", type=float, default=0.5, help="IoU from which a detection is of a vehicle")
    ap.add_argument("--min-count", type=int, default=5, help="detections an IoU interval needs for the trend")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, metavar="K",
                    help="training seeds: each checkpoint PATH holds '{seed}'; one report per "
                         "seed under OUT/seed<K>/ and Table II as mean and std in OUT/table2.csv")
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.samples < 1 or args.aleatoric_passes < 0:
        sys.exit("--samples must be >= 1 and --aleatoric-passes >= 0")
    if not args.seeds:
        report(parse_checkpoints(args.checkpoints), args, args.out)
        return
    if not all("{seed}" in item for item in args.checkpoints):
        sys.exit("--seeds: every --checkpoints PATH must hold {seed}, e.g. epistemic=runs/seed{seed}/epistemic.pt")
    per_seed = []
    for seed in args.seeds:
        paths = parse_checkpoints([item.replace("{seed}", str(seed)) for item in args.checkpoints])
        print(f"\n== training seed {seed} ==", file=sys.stderr)
        table2, _ = report(paths, args, args.out / f"seed{seed}")
        per_seed.append(table2.assign(seed=seed))
    summary = table2_over_seeds(pd.concat(per_seed, ignore_index=True))
    summary.to_csv(args.out / "table2.csv", index=False)
    print(f"\nTable II over seeds {', '.join(map(str, args.seeds))} (all detections, {args.iou} IoU; "
          f"Pearson r of distance with the variance, mean and sample std):")
    print(summary.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"wrote {args.out / 'table2.csv'}")


def table2_over_seeds(rows: pd.DataFrame) -> pd.DataFrame:
    """Table II's headline rows (all detections) as mean and sample std over the seeds:
    columns ``variant, all, x, y, z, all_std, x_std, y_std, z_std, seeds``. A variant is the
    model, with the uncertainty in brackets where the model has both kinds."""
    head = rows[rows["detections"] == "all"].copy()
    head["variant"] = [m if m == u else f"{m} ({u})" for m, u in zip(head["model"], head["uncertainty"])]
    g = head.groupby("variant", sort=False)[["all", "x", "y", "z"]]
    mean, std = g.mean(), g.std(ddof=1).add_suffix("_std")
    out = pd.concat([mean, std], axis=1).reset_index()
    out["seeds"] = head.groupby("variant", sort=False)["seed"].nunique().to_numpy()
    return out


def report(paths: dict[str, Path], args: argparse.Namespace, out: Path) -> tuple[pd.DataFrame, list[dict[str, Any]]]:
    """One set of checkpoints: the Markdown report, CSVs and figures under ``out``; returns
    Table II (all rows) and the goals."""
    iou_col = f"iou_{args.iou}"
    out.mkdir(parents=True, exist_ok=True)

    dataset = KittiDataset(args.data, require_labels=True)
    ids = dataset.frame_ids[: args.frames] if args.frames else list(dataset.frame_ids)
    gts = [dataset.sim_gt(fid) for fid in ids]
    sim_gt = gts if any(g is not None for g in gts) else None

    models: dict[str, tuple[Any, Scored]] = {}
    for key, path in paths.items():
        model, payload = load_detector(path)
        if key in ("aleatoric", "epistemic_aleatoric") and not model.config.aleatoric:
            sys.exit(f"{path}: variant {model.config.variant} has no log-variance head, cannot serve as {key}")
        if model.config.variant != key:
            print(f"note: {path} is variant {model.config.variant}, used as {key}", file=sys.stderr)
        passes = {"epistemic": args.samples, "epistemic_aleatoric": args.samples,
                  "aleatoric": args.aleatoric_passes, "baseline": 0}[key]
        models[key] = (model.to(torch.device(args.device)), Scored(key, path, payload, passes))
    print(f"{len(ids)} frames from {dataset.split_dir}; models: "
          + ", ".join(f"{k} ({s.passes or 'deterministic'} pass{'es' if s.passes > 1 else ''})"
                      for k, (_, s) in models.items()), file=sys.stderr)
    score_all(models, dataset, ids, sim_gt, args)

    rec = {k: s.table() for k, (_, s) in models.items()}
    sig = {k: s.sigma() for k, (_, s) in models.items()}
    for k, r in rec.items():
        r.to_csv(out / f"records_{k}.csv", index=False)
    epi_key = "epistemic" if "epistemic" in rec else ("epistemic_aleatoric" if "epistemic_aleatoric" in rec else None)
    ale_key = "aleatoric" if "aleatoric" in rec else ("epistemic_aleatoric" if "epistemic_aleatoric" in rec else None)
    epi = rec.get(epi_key) if epi_key else None
    ale = rec.get(ale_key) if ale_key else None

    md: list[str] = ["# Reproduction of Feng et al. (ITSC 2018), Sec. V", ""]
    md += [f"Test set: `{dataset.split_dir}`, {len(ids)} frames"
           + (" (simulated ground truth with occlusion)" if sim_gt is not None else "") + ".",
           f"IoU: {args.iou}, best match over all vehicle boxes (ignored ones included). "
           f"MC-dropout passes: {args.samples}; mask seed {args.seed}.", ""]
    ck = pd.DataFrame([{
        "role": k, "checkpoint": str(s.path), "variant": s.payload.get("variant"),
        "steps": s.payload.get("step"), "train frames": s.payload.get("n_train_frames"),
        "passes": s.passes or "1 (deterministic)", "detections": len(rec[k]),
        "ms / frame": 1000.0 * s.seconds / max(1, len(ids)),
    } for k, (_, s) in models.items()])
    md += ["## Models", "", markdown_table(ck, digits=1), "",
           f"Epistemic analyses use **{epi_key or 'none'}**, aleatoric ones **{ale_key or 'none'}**.", ""]
    goals: list[dict[str, Any]] = []

    # Fig. 4 and Fig. 5: epistemic.
    if epi is not None:
        t4 = by_iou_interval(epi, ["se", "mi", "tv", "tv_x", "tv_y", "tv_z"], iou_column=iou_col)
        if "baseline" in rec:
            tb = by_iou_interval(rec["baseline"], ["se"], iou_column=iou_col)
            t4["se_baseline"] = tb["se"]
            t4["n_baseline"] = tb["n"]
        t4.to_csv(out / "fig4_epistemic_by_iou.csv", index=False)
        fig4(t4, "baseline" in rec, out / "fig4_epistemic_by_iou.png", args.iou)
        rho = {c: trend(t4, c, args.min_count) for c in ("se", "mi", "tv")}
        goals.append(goal("mean MI falls as IoU rises (Spearman of interval means)", rho["mi"],
                          f"<= {TREND_GOAL}", rho["mi"] <= TREND_GOAL))
        goals.append(goal("mean TV falls as IoU rises (Spearman of interval means)", rho["tv"],
                          f"<= {TREND_GOAL}", rho["tv"] <= TREND_GOAL))
        md += [f"## Fig. 4: epistemic uncertainty per IoU interval ({epi_key})", "",
               "![Fig. 4](fig4_epistemic_by_iou.png)", "",
               markdown_table(t4.drop(columns=["lo", "hi", "centre"])), "",
               f"Spearman's rho of interval mean against interval centre (intervals with n >= "
               f"{args.min_count}): SE {rho['se']:.3f}, MI {rho['mi']:.3f}, TV {rho['tv']:.3f}.", ""]

        high, low = split_by_iou(epi, 0.1, 0.8, iou_col)
        fig5(high, low, out / "fig5_scatter.png", args.iou)
        t5 = pd.DataFrame([
            {"group": name, "n": len(g), "mean SE": g["se"].mean(), "mean MI": g["mi"].mean(),
             "mean TV": g["tv"].mean(), "r(SE, MI)": pearson(g["se"], g["mi"]),
             "r(SE, TV)": pearson(g["se"], g["tv"])}
            for name, g in (("IoU > 0.8", high), ("IoU < 0.1", low))
        ])
        t5.to_csv(out / "fig5_groups.csv", index=False)
        md += ["## Fig. 5: SE against MI and TV", "", "![Fig. 5](fig5_scatter.png)", "",
               markdown_table(t5), ""]

    # Fig. 7: aleatoric per IoU interval.
    if ale is not None:
        t7 = by_iou_interval(ale, ["ale", "ale_x", "ale_y", "ale_z"], iou_column=iou_col)
        t7.to_csv(out / "fig7_aleatoric_by_iou.csv", index=False)
        fig7(t7, out / "fig7_aleatoric_by_iou.png", args.iou)
        rho7 = trend(t7, "ale", args.min_count)
        md += [f"## Fig. 7: aleatoric total variance per IoU interval ({ale_key})", "",
               "![Fig. 7](fig7_aleatoric_by_iou.png)", "",
               markdown_table(t7.drop(columns=["lo", "hi", "centre"])), "",
               f"Spearman's rho of the interval mean against the centre: {rho7:.3f}.", ""]

    # Table II: distance correlation.
    rows = []
    for sel, min_iou in (("all", 0.0), (f"IoU >= {args.matched_iou:g}", args.matched_iou)):
        t2 = distance_correlation_table(epi, ale, min_iou=min_iou, iou_column=iou_col).reset_index()
        t2.insert(0, "model", [epi_key if u == "epistemic" else ale_key for u in t2["uncertainty"]])
        t2.insert(0, "detections", sel)
        rows.append(t2)
        # The combined model also gets the rows for which it is not the main source.
        both = rec.get("epistemic_aleatoric")
        if both is not None:
            extra = distance_correlation_table(
                both if epi_key != "epistemic_aleatoric" else None,
                both if ale_key != "epistemic_aleatoric" else None,
                min_iou=min_iou, iou_column=iou_col,
            ).reset_index()
            if len(extra):
                extra.insert(0, "model", "epistemic_aleatoric")
                extra.insert(0, "detections", sel)
                rows.append(extra)
    table2 = pd.concat(rows, ignore_index=True)
    table2.to_csv(out / "table2_distance_pcc.csv", index=False)
    fig_distance(epi, ale, out / "table2_distance.png")
    head = table2[(table2.detections == "all")]
    ale_r = head.loc[(head.uncertainty == "aleatoric") & (head.model == ale_key), "all"]
    epi_r = head.loc[(head.uncertainty == "epistemic") & (head.model == epi_key), "all"]
    if ale is not None:
        v = float(ale_r.iloc[0])
        goals.append(goal("aleatoric Pearson r(distance, total variance)", v, f">= {ALEATORIC_PCC_GOAL}",
                          v >= ALEATORIC_PCC_GOAL))
    if epi is not None:
        v = float(epi_r.iloc[0])
        goals.append(goal("epistemic |Pearson r(distance, TV)|", abs(v), f"<= {EPISTEMIC_PCC_GOAL}",
                          abs(v) <= EPISTEMIC_PCC_GOAL))
    md += ["## Table II: Pearson correlation of distance with the variance", "",
           "Paper: aleatoric 0.569 (x) / 0.412 (y) / 0.497 (z) / 0.537 (all); epistemic about 0.", "",
           "![Table II](table2_distance.png)", "", markdown_table(table2), ""]

    # Occlusion (simulated ground truth): an extra view of the same question.
    if sim_gt is not None:
        occ_rows = []
        for name, r, col in (("epistemic TV", epi, "tv"), ("aleatoric TV", ale, "ale"), ("MI", epi, "mi")):
            if r is None:
                continue
            m = r[r[iou_col] >= args.matched_iou]
            occ_rows.append({"score": name, "n": int(m["occlusion"].notna().sum()),
                             "r(occlusion, score)": pearson(m["occlusion"], m[col])})
        if occ_rows:
            t_occ = pd.DataFrame(occ_rows)
            t_occ.to_csv(out / "occlusion_pcc.csv", index=False)
            md += ["## Uncertainty against simulated occlusion", "",
                   f"Detections with IoU >= {args.matched_iou:g}; occlusion is the simulated "
                   "share of the vehicle hidden from the sensor.", "", markdown_table(t_occ), ""]

    # Fig. 9: facing vs occluded corners.
    if ale is not None:
        boxes = ale[BOX_COLUMNS].to_numpy(dtype=np.float64)
        s2 = sig[ale_key]
        matched = ale[iou_col].to_numpy(dtype=np.float64) >= args.matched_iou
        side = facing_side(boxes)
        groups = [("all", np.ones(len(ale), bool)), (f"IoU >= {args.matched_iou:g}", matched)]
        # Per facing side: tells "occluded" apart from "always the same corner indices".
        groups += [(f"all, {name} facing", side == name) for name in ("rear", "front", "left", "right")]
        t9 = pd.DataFrame([
            {"detections": name, **occluded_corner_share(s2[m], boxes[m])._asdict()} for name, m in groups
        ])
        t9.to_csv(out / "fig9_corners.csv", index=False)
        f, o = corner_variance_means(s2, boxes)
        fig9(f, o, float(t9.share.iloc[0]), out / "fig9_corners.png")
        v = float(t9.share.iloc[0])
        goals.append(goal("share of detections whose occluded corners have higher variance", v,
                          f">= {OCCLUDED_SHARE_GOAL}", v >= OCCLUDED_SHARE_GOAL))
        md += [f"## Fig. 9: sensor-facing against occluded corners ({ale_key})", "",
               "Facing: the two BEV corners nearest the sensor and their top twins; occluded: "
               "the other four. A corner's variance is the sum over x, y, z (m^2). The rows by "
               "facing side (in the box's own corner order) show whether the share holds whichever "
               "corners face the sensor; if one side dominates, a head that merely predicts more "
               "variance for fixed corner indices would score the same.", "",
               "![Fig. 9](fig9_corners.png)", "", markdown_table(t9), ""]

    tg = pd.DataFrame(goals)
    tg.to_csv(out / "goals.csv", index=False)
    md += ["## Goals (the paper's findings, as measured here)", "", markdown_table(tg), ""]
    (out / "report.md").write_text("\n".join(md))

    print(f"\nGoals ({len(ids)} frames; epistemic: {epi_key}, aleatoric: {ale_key}):")
    for g in goals:
        print(f"  [{g['status']:>4}] {g['goal']}: {g['measured']:.3f} (target {g['target']})")
    print(f"\nTable II ({args.iou} IoU):")
    print(table2.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"\nwrote {out / 'report.md'} and its CSV / PNG files")
    return table2, goals


if __name__ == "__main__":
    main()
