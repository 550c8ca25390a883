"""The study's figures: each function returns a matplotlib ``Figure``, nothing is saved.

Bare ``Figure`` objects on an Agg canvas, never pyplot: no global figure list to leak
into and no display backend to pick.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from alwork.errors import AlworkError
from alwork.fileio import atomic_path
from alwork.study.budget import CURVE_METRICS, require_metric, curve_summary, reference_values
from alwork.study.picks import VEHICLE_CLASSES, class_order
from alwork.study.roles import FULL
from alwork.study.tables import HIGHWAY_SPLIT, URBAN_SPLIT, strategies_in

FIGURE_DPI = 120
METRIC_LABELS = {
    "f1@0.5": "F1 @ IoU 0.5",
    "f1@0.7": "F1 @ IoU 0.7",
    "ap": "3D AP (R40) @ IoU 0.5",
    "ap@0.7": "3D AP (R40) @ IoU 0.7",
    "f1_bev@0.5": "BEV F1 @ IoU 0.5",
    "ap_bev@0.7": "BEV AP @ IoU 0.7",
}


def _figure(ncols: int, width: float = 4.6, height: float = 3.6) -> tuple[Figure, list[Any]]:
    fig = Figure(figsize=(width * ncols, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _colors(strategies: Sequence[str]) -> dict[str, Any]:
    """One color per strategy; the reference is black. A registered strategy always gets
    the color of its place in the registry, so it looks the same in every figure and
    every study whichever strategies a figure shows."""
    from matplotlib import colormaps

    from alwork.acquire.strategies import STRATEGIES

    known = list(STRATEGIES)
    unknown = sorted(s for s in strategies if s not in known and s != FULL)

    def color(i: int) -> Any:
        # tab10, then the light shades of tab20 (odd entries), so 20 rules stay apart.
        return colormaps["tab10"](i) if i < 10 else colormaps["tab20"]((2 * (i - 10) + 1) % 20)

    colors: dict[str, Any] = {
        s: color((known.index(s) if s in known else len(known) + unknown.index(s)) % 20)
        for s in strategies if s != FULL
    }
    colors[FULL] = "black"
    return colors


def _label(metric_column: str) -> str:
    split, _, name = metric_column.partition(" ")
    return f"{split.replace('test_', '')} test {METRIC_LABELS.get(name, name)}"


def _ceiling(ax: Any, table: pd.DataFrame, metric: str, x_max_col: str | None = None) -> None:
    refs = reference_values(table, metric)
    if not len(refs):
        return
    label = f"full pool ({len(refs)} seed{'s' if len(refs) != 1 else ''})"
    if x_max_col is not None:
        full = table[(table["strategy"] == FULL) & table[metric].notna()]
        pool = full.groupby("seed")[x_max_col].max().mean()
        label = f"full pool, {pool:.0f} {'frames' if 'frames' in x_max_col else 'boxes'}"
    ax.axhline(float(refs.mean()), color="black", linestyle="--", linewidth=1.2, label=label)


def _plot_mean_band(ax: Any, summary: pd.DataFrame, colors: Mapping[str, Any]) -> None:
    for strategy, s in summary.groupby("strategy", sort=False):
        if strategy == FULL:
            continue
        ax.plot(s["x"], s["mean"], marker="o", markersize=3, color=colors[strategy],
                label=f"{strategy} (n={int(s['seeds'].max())})")
        if (s["seeds"] > 1).any():
            ax.fill_between(s["x"], s["min"], s["max"], color=colors[strategy], alpha=0.18, linewidth=0)


def plot_learning_curves(
    table: pd.DataFrame, x: str = "acquired_frames", metrics: Sequence[str] | None = None,
) -> Figure:
    """One panel per metric (default: urban F1@0.5, F1@0.7, AP), the mean over seeds of each
    strategy against ``x`` with a min-max band, the full-pool value dashed."""
    if metrics is None:
        metrics = [f"{URBAN_SPLIT} {m}" for m in CURVE_METRICS]
    metrics = [m for m in metrics if m in table.columns]
    if not metrics:
        raise AlworkError("no metric columns to plot (no round has been evaluated yet)")
    colors = _colors(strategies_in(table))
    fig, axes = _figure(len(metrics), width=4.6 if len(metrics) > 1 else 6.4)
    unit = "frames" if "frames" in x else "boxes"
    for ax, metric in zip(axes, metrics):
        _plot_mean_band(ax, curve_summary(table, metric, x), colors)
        _ceiling(ax, table, metric, x)
        ax.set_xlabel(f"pool {unit} labeled (initial highway set excluded)")
        ax.set_ylabel(_label(metric))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small", loc="lower right")
    fig.suptitle("Urban learning curves: mean over seeds, band = min-max" if metrics[0].startswith(URBAN_SPLIT)
                 else "Learning curves: mean over seeds, band = min-max")
    return fig


def plot_forgetting(table: pd.DataFrame, metric: str = f"{HIGHWAY_SPLIT} f1@0.5") -> Figure:
    """``metric`` (default the highway test F1@0.5) over rounds per strategy, mean with a
    min-max band; the highway-only model of round 0 dotted, the full-pool run dashed."""
    require_metric(table, metric)
    colors = _colors(strategies_in(table))
    fig, (ax,) = _figure(1, width=6.0)
    summary = curve_summary(table, metric, x="round")
    _plot_mean_band(ax, summary, colors)
    initial = table[(table["round"] == 0) & table[metric].notna()][metric]
    if len(initial):
        ax.axhline(float(initial.mean()), color="grey", linestyle=":", linewidth=1.2,
                   label="round 0 (highway only)")
    _ceiling(ax, table, metric)
    ax.set_xlabel("round")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel(_label(metric))
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title("Does adapting to urban forget the highway?")
    return fig


def plot_mi_before(mi: pd.DataFrame) -> Figure:
    """Histograms (density, shared bins) of the round-0 model's frame MI per split of
    ``mi`` (``split, mi`` and optionally ``tv``): the highway test set against the urban
    pool, the domain shift the epistemic score should see."""
    scores = [c for c in ("mi", "tv") if c in mi.columns and mi[c].notna().any()]
    if not scores:
        raise AlworkError("mi_before has no mi values")
    fig, axes = _figure(len(scores))
    splits = sorted(mi["split"].unique(), key=lambda s: (not str(s).startswith("test"), str(s)))
    for ax, score in zip(axes, scores):
        values = mi[score].dropna()
        bins = np.linspace(float(values.min()), float(values.max()) or 1.0, 31)
        if bins[0] == bins[-1]:
            bins = np.linspace(bins[0] - 0.5, bins[0] + 0.5, 31)
        for i, split in enumerate(splits):
            v = mi.loc[mi["split"] == split, score].dropna()
            if len(v):
                color = f"C{i}"
                ax.hist(v, bins=bins, density=True, histtype="stepfilled", alpha=0.35, color=color,
                        label=f"{split} (n={len(v)}, median {v.median():.3g})")
                ax.axvline(float(v.median()), color=color, linestyle="--", linewidth=1)
        ax.set_xlabel(f"frame {score.upper()} under the round-0 (highway) model")
        ax.set_ylabel("density")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.suptitle("Before adaptation: highway test vs urban pool")
    return fig


def plot_picks(objects: pd.DataFrame) -> Figure:
    """What each strategy picked: the class mix of the objects in its acquired frames, and
    the distance and occlusion of the vehicles among them (densities; the full-pool row,
    the whole pool, is the dashed black reference)."""
    if not len(objects):
        raise AlworkError("no sim_gt objects to plot")
    strategies = strategies_in(objects)
    colors = _colors(strategies)
    fig, (ax_c, ax_d, ax_o) = _figure(3)
    classes = class_order(objects["name"])
    width = 0.8 / len(strategies)
    for i, strategy in enumerate(strategies):
        o = objects[objects["strategy"] == strategy]
        shares = [(o["name"] == c).mean() for c in classes]
        label = "whole pool (full)" if strategy == FULL else strategy
        ax_c.bar(np.arange(len(classes)) + (i - (len(strategies) - 1) / 2) * width, shares, width,
                 color=colors[strategy], label=label,
                 **({"fill": False, "hatch": "//"} if strategy == FULL else {}))
    ax_c.set_xticks(np.arange(len(classes)), classes)
    ax_c.set_ylabel("share of the acquired objects")
    ax_c.legend(fontsize="x-small")
    vehicles = objects[objects["name"].isin(VEHICLE_CLASSES)]
    for ax, col, xlabel in ((ax_d, "distance", "vehicle distance from the sensor (m)"),
                            (ax_o, "occlusion", "vehicle occluded fraction")):
        values = vehicles[col].dropna()
        if not len(values):
            ax.set_axis_off()
            continue
        lo, hi = (0.0, 1.0) if col == "occlusion" else (0.0, float(values.max()) or 1.0)
        bins = np.linspace(lo, hi, 21)
        for strategy in strategies:
            v = vehicles.loc[vehicles["strategy"] == strategy, col].dropna()
            if len(v):
                ax.hist(v, bins=bins, density=True, histtype="step", linewidth=1.5,
                        color=colors[strategy], linestyle="--" if strategy == FULL else "-",
                        label="whole pool (full)" if strategy == FULL else strategy)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("density")
        ax.grid(alpha=0.3)
    fig.suptitle("What each strategy picked (all seeds pooled)")
    return fig


def save_png(fig: Figure, path: Path) -> None:
    """Write ``fig`` to ``path`` as a PNG at :data:`FIGURE_DPI`, replacing it whole (by rename)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=FIGURE_DPI, format="png")


@dataclass
class Figures:
    """The figures a report draws into ``out``: file -> caption, and a note for each one
    that could not be drawn."""

    out: Path
    notes: list[str]
    drawn: dict[str, str] = field(default_factory=dict)

    def draw(self, name: str, caption: str, make: Callable[[], Figure]) -> None:
        try:
            fig = make()
        except AlworkError as exc:
            self.notes.append(f"`{name}` not drawn: {exc}")
            return
        save_png(fig, self.out / name)
        self.drawn[name] = caption
