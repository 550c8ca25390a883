"""The uncertainty-quality report of ``alwork eval --uncertainty``: tables, figures, text.

Reads the per-detection records of :func:`alwork.eval.records.uncertainty_records` (one
frame set for fitting the temperature, one for everything else) and turns them into

- the calibration table: per source (``deterministic``, ``mc``), the fitted temperature
  and NLL / ECE before and after scaling (:mod:`alwork.eval.calibration`);
- reliability-diagram data of the test detections, before and after;
- the error-detection table: per source and score, AUROC of telling false from true
  positives, and the sparsification areas (:mod:`alwork.eval.errordet`): AUSE of the
  false-positive share and of the true positives' mean corner error (m), with a
  ``random`` row (AUROC 0.5, a flat curve) to read them against;
- the sparsification curves themselves (long table), and two figures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from alwork.eval import calibration as cal
from alwork.eval import errordet as ed
from alwork.eval.records import SOURCES

__all__ = [
    "SCORES",
    "calibration_table",
    "reliability_table",
    "error_detection_table",
    "sparsification_table",
    "plot_reliability",
    "plot_sparsification",
    "summary_text",
    "write_report",
]

# The uncertainty scores each source carries (records columns), with display names.
SCORES: dict[str, dict[str, str]] = {
    "deterministic": {"se": "softmax entropy", "ale": "aleatoric"},
    "mc": {"se": "SE", "mi": "MI", "tv": "TV", "ale": "aleatoric"},
}
SOURCE_LABELS = {"deterministic": "deterministic pass", "mc": "MC-dropout fused"}
ORACLE, RANDOM = "oracle", "random"


def _of(records: pd.DataFrame, source: str) -> pd.DataFrame:
    return records[records["source"] == source]


def calibration_table(val: pd.DataFrame, test: pd.DataFrame) -> pd.DataFrame:
    """Per source, T fitted on ``val``'s records and NLL / ECE before and after on both
    (columns of :class:`alwork.eval.calibration.TemperatureFit` plus ``source``)."""
    rows = []
    for source in SOURCES:
        v, t = _of(val, source), _of(test, source)
        fit = cal.temperature_fit(v["logit"], v["tp"], t["logit"], t["tp"])
        rows.append({"source": source, **fit._asdict()})
    return pd.DataFrame(rows)


def reliability_table(test: pd.DataFrame, temperatures: dict[str, float]) -> pd.DataFrame:
    """Reliability-diagram data of ``test``'s records per source, before (T = 1) and after
    scaling by ``temperatures[source]``: ``source, stage, lo, hi, count, confidence, accuracy``."""
    parts = []
    for source in SOURCES:
        t = _of(test, source)
        for stage, temp in (("before", 1.0), ("after", temperatures.get(source, 1.0))):
            conf = cal.sigmoid(t["logit"].to_numpy(dtype=np.float64) / temp)
            r = cal.reliability(conf, t["tp"].to_numpy(dtype=bool))
            parts.append(pd.DataFrame({"source": source, "stage": stage, **r._asdict()}))
    return pd.concat(parts, ignore_index=True)


def _usable(t: pd.DataFrame, column: str) -> pd.DataFrame:
    """Records with a finite score: a model without a log-variance head has NaN ``ale``."""
    return t[np.isfinite(t[column].to_numpy(dtype=np.float64))]


def sparsification_table(test: pd.DataFrame, n_gt: int | None = None, steps: int = ed.STEPS) -> pd.DataFrame:
    """Sparsification curves of ``test``'s records, long: ``source, ordering, metric,
    fraction, value``. ``ordering`` is a score column or ``oracle``; ``metric`` is
    ``fp_share`` and ``f1`` (all detections; F1 against ``n_gt`` vehicles, if given) or
    ``corner_error`` (true positives only, metres)."""
    rows: list[pd.DataFrame] = []

    def add(source: str, ordering: str, metric: str, frac: np.ndarray, value: np.ndarray) -> None:
        rows.append(pd.DataFrame({"source": source, "ordering": ordering, "metric": metric,
                                  "fraction": frac, "value": value}))

    for source, names in SCORES.items():
        t = _of(test, source)
        for ordering in [*names, ORACLE]:
            if ordering != ORACLE and not len(_usable(t, ordering)):
                continue
            u = t if ordering == ORACLE else _usable(t, ordering)
            fp = ~u["tp"].to_numpy(dtype=bool)
            score = fp.astype(np.float64) if ordering == ORACLE else u[ordering].to_numpy(dtype=np.float64)
            curve = ed.sparsify_fp(score, fp, n_gt, steps)
            add(source, ordering, "fp_share", curve.fraction, curve.fp_share)
            if n_gt is not None:
                add(source, ordering, "f1", curve.fraction, curve.f1)
            tps = u[~fp]
            err = tps["corner_error"].to_numpy(dtype=np.float64)
            s_tp = err if ordering == ORACLE else tps[ordering].to_numpy(dtype=np.float64)
            frac, mean_err = ed.sparsify_error(s_tp, err, steps)
            add(source, ordering, "corner_error", frac, mean_err)
    cols = ["source", "ordering", "metric", "fraction", "value"]
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=cols)


def _curve(table: pd.DataFrame, source: str, ordering: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    c = table[(table["source"] == source) & (table["ordering"] == ordering) & (table["metric"] == metric)]
    return c["fraction"].to_numpy(dtype=np.float64), c["value"].to_numpy(dtype=np.float64)


def _vs_oracle(curves: pd.DataFrame, source: str, ordering: str, metric: str, flat: bool = False) -> float:
    """AUSE of one curve against the oracle's; ``flat``: of random removal instead, whose
    expected curve stays at the oracle's (shared) fraction-0 value. NaN without curves."""
    frac, best = _curve(curves, source, ORACLE, metric)
    if not len(best):
        return float("nan")
    value = np.full_like(best, best[0]) if flat else _curve(curves, source, ordering, metric)[1]
    return ed.ause(frac, value, best)


def error_detection_table(test: pd.DataFrame, curves: pd.DataFrame) -> pd.DataFrame:
    """Per source and score of ``test``'s records: ``n``, ``n_fp``, ``auroc`` (FP against
    TP), ``ause_fp`` (AUSE of the false-positive share) and ``ause_corner`` (of the true
    positives' mean corner error, m), from the sparsification ``curves``
    (:func:`sparsification_table`); a ``random`` row per source gives the flat curve's AUSE."""
    rows = []
    for source, names in SCORES.items():
        t = _of(test, source)
        for name in names:
            u = _usable(t, name)
            if not len(u):
                continue
            fp = ~u["tp"].to_numpy(dtype=bool)
            rows.append({
                "source": source, "score": name, "n": len(u), "n_fp": int(fp.sum()),
                "auroc": ed.auroc(u[name].to_numpy(dtype=np.float64), fp),
                "ause_fp": _vs_oracle(curves, source, name, "fp_share"),
                "ause_corner": _vs_oracle(curves, source, name, "corner_error"),
            })
        if len(t):
            rows.append({
                "source": source, "score": RANDOM, "n": len(t), "n_fp": int((~t["tp"].to_numpy(dtype=bool)).sum()),
                "auroc": 0.5,
                "ause_fp": _vs_oracle(curves, source, RANDOM, "fp_share", flat=True),
                "ause_corner": _vs_oracle(curves, source, RANDOM, "corner_error", flat=True),
            })
    cols = ["source", "score", "n", "n_fp", "auroc", "ause_fp", "ause_corner"]
    return pd.DataFrame(rows, columns=cols)


# --- figures --------------------------------------------------------------------------------


def _figure(nrows: int, ncols: int, width: float = 4.8, height: float = 3.8) -> tuple[Figure, np.ndarray]:
    # A bare Figure on an Agg canvas (as alwork.study.figures): no pyplot state, no display.
    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.array([[fig.add_subplot(nrows, ncols, r * ncols + c + 1) for c in range(ncols)]
                     for r in range(nrows)])
    return fig, axes


def plot_reliability(rel: pd.DataFrame, calib: pd.DataFrame) -> Figure:
    """Reliability diagrams, one panel per source: accuracy per confidence bin before and
    after temperature scaling against the diagonal, the ECE of each in the legend."""
    fig, axes = _figure(1, len(SOURCES))
    for ax, source in zip(axes[0], SOURCES):
        c = calib[calib["source"] == source].iloc[0]
        for stage, colour, offset in (("before", "tab:red", -0.25), ("after", "tab:blue", 0.25)):
            r = rel[(rel["source"] == source) & (rel["stage"] == stage)]
            width = (r["hi"] - r["lo"]).to_numpy()
            centre = ((r["lo"] + r["hi"]) / 2).to_numpy()
            ece = c["ece_test_before"] if stage == "before" else c["ece_test_after"]
            label = f"{stage} (T = {c['temperature'] if stage == 'after' else 1.0:.2f}, ECE {ece:.3f})"
            ax.bar(centre + offset * width / 2, r["accuracy"].fillna(0.0), width / 2, color=colour,
                   alpha=0.75, label=label)
        ax.plot([0, 1], [0, 1], color="black", linestyle="--", linewidth=1, label="perfect calibration")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("confidence (vehicle probability)")
        ax.set_ylabel("accuracy (share matched at 3D IoU 0.5)")
        ax.set_title(f"{SOURCE_LABELS[source]} (n = {int(c['n_test'])})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", loc="upper left")
    fig.suptitle("Reliability diagrams, test detections, 15 bins")
    return fig


def plot_sparsification(curves: pd.DataFrame) -> Figure:
    """Sparsification curves: rows false-positive share and TP corner error, columns the
    sources; one line per score, the oracle dashed black."""
    metrics = (("fp_share", "false-positive share of the rest"), ("corner_error", "mean TP corner error (m)"))
    fig, axes = _figure(len(metrics), len(SOURCES))
    for row, (metric, ylabel) in enumerate(metrics):
        for col, source in enumerate(SOURCES):
            ax = axes[row, col]
            for ordering in [*SCORES[source], ORACLE]:
                frac, value = _curve(curves, source, ordering, metric)
                if not len(frac):
                    continue
                style = dict(color="black", linestyle="--") if ordering == ORACLE else dict(marker="o", markersize=3)
                label = ordering if ordering == ORACLE else SCORES[source][ordering]
                ax.plot(frac, value, label=label, **style)
            ax.set_xlabel("fraction of the most uncertain removed")
            ax.set_ylabel(ylabel)
            ax.set_title(SOURCE_LABELS[source])
            ax.grid(alpha=0.3)
            ax.legend(fontsize="small")
    fig.suptitle("Sparsification: remove the most uncertain detections first")
    return fig


# --- text and files -------------------------------------------------------------------------


def _fmt(table: pd.DataFrame) -> str:
    return table.to_string(index=False, float_format=lambda v: f"{v:.4f}")


def _bound_notes(calib: pd.DataFrame) -> list[str]:
    """A line per source whose temperature ended on a search bound: there the NLL kept
    falling, which temperature scaling alone cannot fix (e.g. every logit > 0 but most
    detections wrong: p_T tends to 1/2 from above and never reaches the accuracy)."""
    lo, hi = cal.T_BOUNDS
    notes = []
    for row in calib.itertuples():
        if not row.n_val:
            continue
        if row.temperature >= hi * 0.999:
            notes.append(f"note: {row.source}: T is at the search bound {hi:g}, the NLL still falling (e.g. every "
                         "confidence >= 1/2 while most detections are wrong: p_T can only tend to 1/2; a lower "
                         "--score-floor gives the fit detections below 1/2)")
        elif row.temperature <= lo * 1.001:
            notes.append(f"note: {row.source}: T is at the search bound {lo:g}, the NLL still falling (e.g. "
                         "every validation detection correct)")
    return notes


def summary_text(calib: pd.DataFrame, errors: pd.DataFrame, val_note: str) -> str:
    """What ``alwork eval --uncertainty`` prints: calibration, then error detection."""
    c = calib[["source", "temperature", "n_val", "n_test", "nll_val_before", "nll_val_after",
               "nll_test_before", "nll_test_after", "ece_test_before", "ece_test_after"]]
    lines = [
        f"Calibration (ECE, 15 bins; correct = matched at 3D IoU 0.5; temperature fitted on {val_note}):",
        _fmt(c), *_bound_notes(calib), "",
        "Error detection on the test detections (AUROC: FP vs TP, 1 = every FP more uncertain; "
        "AUSE: area between the sparsification curve and the oracle's over removed fractions "
        "0..0.9, 0 = oracle, compare with the random row):",
        _fmt(errors),
    ]
    return "\n".join(lines)


def write_report(
    out: Path,
    val: pd.DataFrame,
    test: pd.DataFrame,
    n_gt_test: int | None,
) -> tuple[dict[str, pd.DataFrame], list[Path]]:
    """Compute every table from the records, write CSVs and PNGs under ``out`` (created),
    all named ``uncertainty_*`` so they sit beside other reports. Returns the tables (keys
    ``calibration``, ``reliability``, ``error_detection``, ``sparsification``) and the
    paths written."""
    out.mkdir(parents=True, exist_ok=True)
    calib = calibration_table(val, test)
    temps = dict(zip(calib["source"], calib["temperature"]))
    rel = reliability_table(test, temps)
    curves = sparsification_table(test, n_gt_test)
    errors = error_detection_table(test, curves)
    tables = {"calibration": calib, "reliability": rel, "error_detection": errors, "sparsification": curves}
    paths = []
    for name, table in tables.items():
        paths.append(out / f"uncertainty_{name}.csv")
        table.to_csv(paths[-1], index=False)
    records = pd.concat([val.assign(split="val"), test.assign(split="test")], ignore_index=True)
    paths.append(out / "uncertainty_records.csv")
    records.to_csv(paths[-1], index=False)
    for name, fig in (("reliability", plot_reliability(rel, calib)), ("sparsification", plot_sparsification(curves))):
        paths.append(out / f"uncertainty_{name}.png")
        fig.savefig(paths[-1], dpi=120)
    return tables, paths
