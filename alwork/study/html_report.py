"""``report.html``: a study's (or one experiment's) report as one page a person opens.

The page is self-contained: its script, style and data are inside the one file, so it
opens from disk with no network. The data is one JSON object (:func:`study_page`,
:func:`experiment_page`) in a ``<script type="application/json" id="alwork-data">``
element; ``alwork/study/html/report.js`` draws it with the browser's canvas (the curves,
the bird's-eye views, the coverage and mix charts) and builds the tables from it.

Why plain canvas and no plotting library: a page of a 1,000-frame pool holds about a
thousand scans, and the scans are most of its bytes; plotly's offline bundle alone is
4.8 MB (``plotly.min.js`` of plotly 7.2.0) and bokeh's 1.3 MB (``bokeh.min.js`` of bokeh
3.9.2, 2.0 MB with its widgets and tables) before any data, and both keep one object per
drawn mark, where the viewer redraws one frame's 1,000 points and its boxes on a click.
The script here is 20 kB (docs/report.md).

The tables are the Markdown report's, from the same functions: the paired table
(:func:`~alwork.study.paired.paired_table`, shown by
:func:`~alwork.study.report_sections.paired_markdown`), labels saved
(:func:`~alwork.study.budget.labels_saved`, :func:`~alwork.study.report_sections.saved_markdown`)
and the label budget plan (:func:`~alwork.study.planner.plan_table`,
:func:`~alwork.study.plan_report.plan_markdown`). Each table carries its stored values
(``rows``, what the CSV files hold) and the strings the Markdown shows (``display``); a
table cell shows the string and keeps the value in its ``data-value`` attribute.
"""

from __future__ import annotations

import html
import json
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy.orm import Session

import alwork
from alwork.errors import AlworkError
from alwork.fileio import atomic_write
from alwork.study import html_data as hd
from alwork.study.budget import goal_verdict
from alwork.study.gate import Gate, gate_frame
from alwork.study.picks import sim_objects
from alwork.study.tables import (
    BudgetAxis,
    acquired_frames,
    axis_unit,
    budget_axis,
    metric_columns,
    rounds_table,
)

DETECT_TOP = 4  # picks per queue whose detections are recomputed for the viewer
CURVE_COLUMNS = ["strategy", "seed", "round", "acquired_frames", "acquired_boxes", "labeled_frames"]
DATA_ID = "alwork-data"


def _curves(table: pd.DataFrame) -> dict[str, Any]:
    """The learning curves' points: one row per (strategy, seed, round) with its labels and
    every metric (the rounds table's columns, NaN as None)."""
    cols = CURVE_COLUMNS + metric_columns(table)
    return hd.table_payload(table[cols] if len(table) else pd.DataFrame(columns=cols))


def _plans(table: pd.DataFrame) -> dict[str, Any] | None:
    from alwork.study import planner
    from alwork.study.plan_report import PLAN_TARGETS, plan_markdown

    try:
        plans = pd.concat([planner.plan_table(table, target=t).assign(target=t) for t in PLAN_TARGETS],
                          ignore_index=True)
    except AlworkError:
        return None  # the Markdown report notes why
    shown = plan_markdown(plans)
    shown.insert(0, "target", [f"{t:.0%}" for t in plans["target"]])
    return hd.table_payload(plans, shown)


def _viewer(s: Session, exps: pd.DataFrame, picked: pd.DataFrame, detect_top: int,
            notes: list[str]) -> dict[str, Any]:
    """The picks viewer, coverage and mix parts of a page (see :mod:`alwork.study.html_data`)."""
    queue = hd.queue_rows(s, exps)
    frames, dets = hd.frame_views(s, queue, detect_top, notes)
    pool = hd.pool_frames(s, exps)
    objects = sim_objects(picked) if len(picked) else pd.DataFrame(columns=["strategy", "name", "distance"])
    pool_objects = sim_objects(pool.assign(strategy="pool")) if len(pool) else objects.iloc[0:0]
    queues = []
    for (seed, rnd, strategy, experiment), rows in queue.groupby(["seed", "round", "strategy", "experiment"],
                                                               sort=True):
        queues.append({"seed": int(seed), "round": int(rnd), "strategy": str(strategy), "experiment": experiment,
                       "picks": [{"ref": hd.frame_ref(seed, k), "rank": int(r), "score": hd.plain_value(s)}
                                 for k, r, s in zip(rows["frame_key"], rows["rank"], rows["score"])]})
    grid = None
    if len(exps):
        from alwork.experiment import experiment_settings

        g = experiment_settings(s, str(exps["experiment"].iloc[0])).grid
        grid = {"x_range": list(g.x_range), "y_range": list(g.y_range)}
    return {"queues": queues, "ranks": hd.other_ranks(s, exps, queue), "frames": frames,
            "detections": dets, "detect_top": detect_top, "grid": grid, "point_scale": hd.POINT_SCALE,
            "coverage": hd.coverage(picked, pool), "mix": hd.mix(objects, pool_objects)}


def study_page(
    s: Session,
    study: str,
    table: pd.DataFrame,
    paired: pd.DataFrame,
    saved: pd.DataFrame,
    notes: list[str],
    detect_top: int = DETECT_TOP,
    exps: pd.DataFrame | None = None,
    gates: Sequence[Gate] = (),
    extra_paired: Mapping[str, pd.DataFrame] | None = None,
) -> dict[str, Any]:
    """The page's data for ``study``: ``table`` its :func:`rounds_table`, ``paired`` and
    ``saved`` the paired and labels-saved tables the Markdown report wrote, ``extra_paired``
    its other paired tables by name (``paired_count``, ``paired_boxes``, ``paired_ap``: shown
    with their verdicts after the paired table's); ``notes``
    gathers what could not be shown. ``exps`` restricts the page to those experiments
    (one experiment's page). ``gates``: the score-ranked rules' gates
    (:func:`alwork.study.gate.study_gates`), beside their verdicts and as a table."""
    from alwork.study.report_sections import (
        gate_markdown,
        metric_verdicts,
        paired_markdown,
        saved_markdown,
        extra_paired_markdown,
    )
    from alwork.study.tables import study_experiments

    exps = study_experiments(s, study) if exps is None else exps
    axis: BudgetAxis = budget_axis(table)
    extra_paired = {name: t for name, t in (extra_paired or {}).items() if len(t)}
    verdicts = [f"{metric}: {line}" for metric, lines in metric_verdicts(paired, gates).items()
                for line in lines]
    for name, t in extra_paired.items():
        verdicts += [f"{name} {metric}: {line}" for metric, lines in metric_verdicts(t, gates).items()
                     for line in lines]
    for _, part in saved.groupby("metric", sort=False) if len(saved) else ():  # F1's goal, then AP's
        verdicts.append(goal_verdict(part, paired, unit=axis_unit(axis)))
    picked = acquired_frames(s, study, exps=exps)
    own_notes: list[str] = []
    page = {
        "title": study, "kind": "study", "alwork": alwork.__version__,
        "generated": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC",
        "axis": axis, "unit": axis_unit(axis),
        "seeds": sorted(int(x) for x in exps["seed"].unique()),
        "strategies": [str(x) for x in dict.fromkeys(table["strategy"])] if len(table) else [],
        "verdicts": verdicts,
        "tables": {
            "paired": hd.table_payload(paired, paired_markdown(paired) if len(paired) else None),
            "labels_saved": hd.table_payload(saved, saved_markdown(saved) if len(saved) else None),
            "gate": hd.table_payload(gate_frame(gates), gate_markdown(gates) if gates else None),
            **{name: hd.table_payload(t, extra_paired_markdown(t)) for name, t in extra_paired.items()},
        },
        "curves": _curves(table),
        **_viewer(s, exps, picked, detect_top, own_notes),
    }
    plans = _plans(table) if len(saved) else None
    if plans is not None:
        page["tables"]["plan"] = plans
    notes.extend(own_notes)
    page["notes"] = list(notes)
    return page


def experiment_page(s: Session, experiment: str, detect_top: int = DETECT_TOP) -> dict[str, Any]:
    """The page's data for one experiment: its rounds, curve and each round's picks (no
    paired or labels-saved tables: they compare rules).

    Raises:
        AlworkError: no experiment of that name.
    """
    from alwork.study.tables import experiment_row

    exps = experiment_row(s, experiment)
    table = rounds_table(s, experiment, exps=exps)
    empty = pd.DataFrame(columns=["strategy", "metric"])
    notes: list[str] = [] if len(table) else ["no round has started yet"]
    page = study_page(s, experiment, table, empty, empty, notes, detect_top, exps=exps)
    page["kind"] = "experiment"
    return page


def _asset(name: str) -> str:
    return (resources.files("alwork.study") / "html" / name).read_text(encoding="utf-8")


def render(page: dict[str, Any]) -> str:
    """The page as one HTML document: the data as JSON (``</`` escaped so that no string
    in it can end the script element), then the style and the script inline."""
    data = json.dumps(page, allow_nan=False, separators=(",", ":")).replace("</", "<\\/")
    title = html.escape(f"{page['kind'].capitalize()} {page['title']}")
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{title}</title>\n<style>\n{_asset('report.css')}\n</style></head>\n"
        f"<body><h1>{title}</h1><div id=\"app\"></div>\n"
        f"<script type=\"application/json\" id=\"{DATA_ID}\">{data}</script>\n"
        f"<script>\n{_asset('report.js')}\n</script>\n</body></html>\n"
    )


def read_page_data(text: str) -> dict[str, Any]:
    """The JSON data embedded in a page :func:`render` wrote (the tests' way back)."""
    start = text.index(f'id="{DATA_ID}">') + len(f'id="{DATA_ID}">')
    end = text.index("</script>", start)
    return json.loads(text[start:end])  # JSON reads the escape "<\\/" back as "</"


def write_html(page: dict[str, Any], out_dir: str | Path) -> Path:
    """Write ``out_dir/report.html`` (atomically) and return its path."""
    path = Path(out_dir) / "report.html"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, render(page))
    return path

