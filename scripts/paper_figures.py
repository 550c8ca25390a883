"""Figures of scripts/reproduce_paper.py (Feng et al., ITSC 2018, Figs. 4, 5, 7, 9 and
Table II's scatter), one PNG each; imported from the script's folder."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from alwork.eval.analysis import AXES, pearson  # noqa: E402


def grouped_bars(ax, table: pd.DataFrame, columns: list[str], labels: list[str]) -> None:
    x = np.arange(len(table))
    width = 0.8 / len(columns)
    for i, (col, lab) in enumerate(zip(columns, labels)):
        ax.bar(x + (i - (len(columns) - 1) / 2) * width, table[col].to_numpy(dtype=float), width, label=lab)
    ax.set_xticks(x, table["interval"], rotation=45, ha="right", fontsize=7)
    ax.set_xlabel("IoU interval")
    ax.grid(axis="y", alpha=0.3)


def fig4(table: pd.DataFrame, has_baseline: bool, path: Path, iou: str) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    cols, labs = ["se"], ["SE (MC)"]
    if has_baseline:
        cols, labs = cols + ["se_baseline"], labs + ["SE (baseline softmax)"]
    grouped_bars(axes[0], table, cols, labs)
    axes[0].set_title("Shannon entropy")
    axes[0].set_ylabel("nats")
    axes[0].legend(fontsize=7)
    grouped_bars(axes[1], table, ["mi"], ["MI"])
    axes[1].set_title("Mutual information")
    axes[1].set_ylabel("nats")
    grouped_bars(axes[2], table, [f"tv_{a}" for a in AXES], [f"TV {a}" for a in AXES])
    axes[2].set_title("Epistemic total variance per axis")
    axes[2].set_ylabel("m$^2$")
    axes[2].legend(fontsize=7)
    fig.suptitle(f"Fig. 4: epistemic uncertainty per {iou} IoU interval")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig5(high: pd.DataFrame, low: pd.DataFrame, path: Path, iou: str) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, col, lab in ((axes[0], "mi", "MI (nats)"), (axes[1], "tv", "TV (m$^2$)")):
        for grp, name, colour in ((high, f"{iou} IoU > 0.8", "tab:green"), (low, f"{iou} IoU < 0.1", "tab:red")):
            ax.scatter(grp["se"], grp[col], s=6, alpha=0.5, c=colour, label=f"{name} (n={len(grp)})")
        ax.set_xlabel("SE (nats)")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[1].set_yscale("symlog", linthresh=1e-3)
    fig.suptitle("Fig. 5: SE against MI and TV, good and wrong detections")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig7(table: pd.DataFrame, path: Path, iou: str) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    grouped_bars(ax, table, [f"ale_{a}" for a in AXES], [f"aleatoric {a}" for a in AXES])
    ax.set_ylabel("variance summed over corners (m$^2$)")
    ax.legend(fontsize=7)
    ax.set_title(f"Fig. 7: aleatoric total variance per {iou} IoU interval")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig_distance(epi: pd.DataFrame | None, ale: pd.DataFrame | None, path: Path) -> None:
    panels = [(r, c, t) for r, c, t in ((epi, "tv", "epistemic TV"), (ale, "ale", "aleatoric TV")) if r is not None]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    for ax, (rec, col, title) in zip(axes[0], panels):
        ax.scatter(rec["distance"], rec[col], s=5, alpha=0.4)
        ax.set_xlabel("distance (m)")
        ax.set_ylabel(f"{title} (m$^2$)")
        ax.set_title(f"{title}: r = {pearson(rec['distance'], rec[col]):.3f}")
        ax.grid(alpha=0.3)
    fig.suptitle("Table II: variance against distance (all detections)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fig9(f: np.ndarray, o: np.ndarray, share: float, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ok = np.isfinite(f) & np.isfinite(o)
    axes[0].bar(["facing the sensor", "occluded"], [f[ok].mean() if ok.any() else np.nan,
                                                    o[ok].mean() if ok.any() else np.nan],
                color=["tab:blue", "tab:orange"])
    axes[0].set_ylabel("mean aleatoric variance per corner (m$^2$)")
    axes[0].set_title("mean over detections")
    ratio = np.log10(o[ok & (f > 0) & (o > 0)] / f[ok & (f > 0) & (o > 0)])
    axes[1].hist(ratio, bins=40, color="tab:gray")
    axes[1].axvline(0.0, color="k", lw=1)
    axes[1].set_xlabel("log10(occluded / facing)")
    axes[1].set_ylabel("detections")
    axes[1].set_title(f"occluded higher in {100 * share:.1f} % of {int(ok.sum())}")
    fig.suptitle("Fig. 9: aleatoric variance of sensor-facing and occluded corners")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- goals --------------------------------------------------------------------------------
