"""A study's report: its tables, figures and ``report.md``, written from the database.

Everything is computed from the database (and, for the what-was-picked figure, the
simulator's ``sim_gt`` files the frames point at), so ``alwork report STUDY`` regenerates
the same files a finished ``alwork study`` wrote. The pipeline is one database read
(:mod:`alwork.study.tables`) and pure functions after it:

- :func:`~alwork.study.tables.rounds_table`: one row per (experiment, round), every metric
  on every test split as a ``'<split> <metric>'`` column, written as ``rounds.csv``;
- :func:`~alwork.study.budget.labels_saved`: the labels each strategy needs to reach 90 % /
  95 % of the full-pool urban F1 at IoU 0.5, and that as a share of random's;
- :mod:`alwork.study.figures`: the learning curves, forgetting, MI-before and picks figures;
- :mod:`alwork.study.picks`: what each strategy picked (class mix, distance, occlusion);
- :func:`write_report` (here): all of it, plus ``report.md`` with the config and versions.

The names below are re-exported so that ``from alwork.study.report import ...`` keeps
working for every public name of the study's outputs.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy import Engine
from sqlalchemy.orm import Session

import alwork
from alwork.errors import AlworkError
from alwork.fileio import atomic_write
from alwork.markdown import fence, markdown_table
from alwork.pool.db import transaction
from alwork.study.budget import (
    LABELS_SAVED_COLUMNS,
    MIN_SEEDS,
    curve_summary,
    final_table,
    goal_verdict,
    labels_saved,
    reference_values,
)
from alwork.study.figures import (
    Figures,
    plot_forgetting,
    plot_learning_curves,
    plot_mi_before,
    plot_picks,
)
from alwork.study.gate import Gate, gate_frame, study_gates
from alwork.study.gate_scores import GATE_SCORES
from alwork.study.paired import paired_table, versus_count
from alwork.study.gallery import write_gallery
from alwork.study.plan_report import plan_section
from alwork.study.report_sections import (
    AP_TEXT,
    PER_BOX_TEXT,
    aubc_span,
    count_section,
    curve_markdown,
    drive_lines,
    final_markdown,
    fractions,
    paired_section,
    rounds_paired_section,
    rounds_paired_table,
    saved_markdown,
    training_section,
)
from alwork.study.picks import picks_table, sim_objects
from alwork.study.roles import FULL
from alwork.study.rounds_aubc import BOX_AXIS, FRAME_AXIS
from alwork.study.tables import (
    BASE_COLUMNS,
    HIGHWAY_SPLIT,
    TARGET_METRIC,
    URBAN_SPLIT,
    BudgetAxis,
    acquired_frames,
    axis_unit,
    budget_axis,
    frame_counts,
    metric_columns,
    rounds_table,
    stage_seconds,
    stored_config,
    strategies_in,
    study_experiments,
    time_summary,
)
from alwork.versions import versions

__all__ = ["FULL", "TARGET_METRIC", "BASE_COLUMNS", "LABELS_SAVED_COLUMNS", "MIN_SEEDS", "study_experiments",
           "rounds_table", "budget_axis", "metric_columns", "reference_values", "labels_saved",
           "curve_summary", "final_table", "goal_verdict", "acquired_frames", "sim_objects", "picks_table",
           "plot_learning_curves", "plot_forgetting", "plot_mi_before", "plot_picks", "markdown_table",
           "versions", "write_report"]

# The metrics of the paired table: name -> 3D IoU of the stored per-frame counts.
PAIRED_METRICS = {"f1@0.5": 0.5, "f1@0.7": 0.7}
AP_TARGET = f"{URBAN_SPLIT} ap"  # labels saved are also read on urban AP@0.5
AP_METRICS = ("ap", "ap@0.7")  # paired on the rounds table (alwork.study.rounds_aubc)
BOOTSTRAP_REPLICATES = 2000


def _write_csv(path: Path, df: pd.DataFrame) -> None:
    atomic_write(path, df.to_csv(index=False))


@dataclass
class ReportData:
    """Everything ``report.md`` is rendered from (:func:`write_report` gathers it)."""

    study: str
    exps: pd.DataFrame
    table: pd.DataFrame
    saved: pd.DataFrame
    paired: pd.DataFrame
    span: str
    figures: Mapping[str, str]
    picks: pd.DataFrame
    drive_lines: list[str]
    mi_summary: pd.DataFrame | None
    notes: Sequence[str]
    config_text: str | None
    source: str  # the database's URL, its password hidden
    times: pd.DataFrame
    plan_lines: Sequence[str] = ()
    gallery_lines: Sequence[str] = ()
    axis: BudgetAxis = "acquired_frames"
    gates: Sequence[Gate] = ()
    stored_config: Mapping[str, Any] | None = None  # the first experiment's, shown without config_text
    per_box: pd.DataFrame = field(default_factory=pd.DataFrame)  # alwork.study.rounds_aubc, frame budgets only
    on_ap: pd.DataFrame = field(default_factory=pd.DataFrame)  # the same on AP, on the study's axis
    vs_count: pd.DataFrame = field(default_factory=pd.DataFrame)  # each primary against count


def write_report(
    engine: Engine,
    study: str,
    out_dir: str | Path,
    config_text: str | None = None,
    mi_before_csv: str | Path | None = None,
    primary: Sequence[str] = (),
    html: bool = False,
    detect_top: int | None = None,
) -> Path:
    """Write a study's tables, figures and ``report.md`` to ``out_dir``; return the report.

    Files: ``rounds.csv`` (:func:`rounds_table`), ``labels_saved.csv``
    (:func:`labels_saved`), ``picks.csv`` (:func:`picks_table`, simulated data only),
    ``curves_frames.png`` / ``curves_boxes.png`` (urban F1@0.5, F1@0.7, AP against
    acquired frames / boxes), ``urban_f1.png`` (urban F1@0.5 alone against the study's
    budget axis, for the README),
    ``forgetting.png`` (highway test F1@0.5 over rounds), ``mi_before.png`` (from
    ``mi_before_csv``, default ``out_dir/mi_before.csv``; skipped with a note when absent),
    ``picks.png``, ``gate.csv`` (the gates, measured from ``out_dir/gate_scores.csv`` when
    present: :mod:`alwork.study.gate_scores`), ``timings.csv`` (minutes per round stage and strategy), ``plan.csv`` and
    ``plan_validation.csv`` (:mod:`alwork.study.plan_report`), ``gallery_<strategy>.png``
    (:func:`~alwork.study.gallery.write_gallery`); then
    ``report.md`` linking them by relative path.

    ``primary``: the pre-registered rules, Holm-corrected in the paired table on its
    headline metric (the first of :data:`PAIRED_METRICS`); every other rule is exploratory.

    With ``html``, also ``report.html`` (:mod:`alwork.study.html_report`: the same tables,
    interactive curves and a viewer of the picks; ``detect_top`` picks per queue get their
    detections recomputed, default :data:`~alwork.study.html_report.DETECT_TOP`).

    ``config_text`` (the study TOML) is embedded as given; without it the report embeds
    the resolved config stored with the study's first experiment.

    The paired AUBC, the plan and the goal are over the study's budget axis
    (:func:`~alwork.study.tables.budget_axis`): acquired boxes for a study whose rounds
    are budgeted in boxes, else acquired frames.

    Every table is read in one read-only transaction, so the report is one snapshot of
    the database even while a study is committing rounds.

    Raises:
        AlworkError: an unknown study, or one whose AL rounds mix frame and box budgets
            (before any file is written).
    """
    with transaction(engine, read_only=True) as s:
        return _write_report(s, study, Path(out_dir), config_text, mi_before_csv, primary, html, detect_top)


def _write_report(s: Session, study: str, out: Path, config_text: str | None, mi_before_csv: str | Path | None,
                  primary: Sequence[str], html: bool, detect_top: int | None) -> Path:
    """:func:`write_report` in the session ``s``."""
    exps = study_experiments(s, study)  # an unknown study fails before any file is written
    table = rounds_table(s, study)
    # So does one mixing frame and box budgets: its AUBC and plan would have no one x-axis.
    axis = budget_axis(table)
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / "rounds.csv", table)
    times = time_summary(stage_seconds(s, study))
    _write_csv(out / "timings.csv", times)
    notes: list[str] = []
    if not len(table):
        notes.append("no experiment of the study has started a round yet")
    figures = Figures(out, notes)
    saved = _labels_saved(table, notes)
    _write_csv(out / "labels_saved.csv", saved)
    paired, span, vs_count = _paired(s, study, table, axis, primary, notes)
    _write_csv(out / "paired.csv", paired)
    # Per box (a frame-budgeted study; a box-budgeted one is per box already) and on AP.
    per_box = (rounds_paired_table(table, list(PAIRED_METRICS), BOX_AXIS, notes, "per-box comparison")
               if axis == FRAME_AXIS else pd.DataFrame())
    on_ap = rounds_paired_table(table, list(AP_METRICS), axis, notes, "paired AUBC on AP")
    for name, part in (("paired_boxes.csv", per_box), ("paired_ap.csv", on_ap), ("paired_count.csv", vs_count)):
        if len(part):
            _write_csv(out / name, part)
    gates = study_gates(s, exps, scores_csv=out / GATE_SCORES)
    _write_csv(out / "gate.csv", gate_frame(gates))
    _draw_curves(figures, table, axis)
    mi_summary = _mi_before(figures, Path(mi_before_csv) if mi_before_csv is not None else out / "mi_before.csv")
    picked = acquired_frames(s, study)
    picks = _picks(figures, picked)
    plan_lines = plan_section(table, out, notes) if TARGET_METRIC in table.columns else []
    gallery_lines = _gallery_lines(s, study, out, notes)
    source = s.get_bind().engine.url.render_as_string(hide_password=True)
    stored = stored_config(s, str(exps["experiment"].iloc[0])) if config_text is None else None
    report = _render(ReportData(study, exps, table, saved, paired, span, figures.drawn, picks, drive_lines(picked),
                                mi_summary, notes, config_text, source, times, plan_lines, gallery_lines, axis, gates,
                                stored, per_box, on_ap, vs_count))
    path = out / "report.md"
    atomic_write(path, report)
    if html:
        from alwork.study.html_report import DETECT_TOP, study_page, write_html

        top = DETECT_TOP if detect_top is None else detect_top
        write_html(study_page(s, study, table, paired, saved, list(notes), top, exps=exps, gates=gates,
                              extra_paired={"paired_count": vs_count, "paired_boxes": per_box, "paired_ap": on_ap}),
                   out)
    return path


def _labels_saved(table: pd.DataFrame, notes: list[str]) -> pd.DataFrame:
    """:func:`labels_saved` of ``table`` on urban F1@0.5 and then, where the rounds have it, on
    urban AP@0.5 (:data:`AP_TARGET`); empty (with a note) before any round has the target metric."""
    if TARGET_METRIC not in table.columns:
        notes.append(f"no round has {TARGET_METRIC!r} yet: no labels-saved table, no urban curves")
        return pd.DataFrame(columns=LABELS_SAVED_COLUMNS)
    saved = labels_saved(table)
    if AP_TARGET in table.columns:  # the same on urban AP@0.5, after the F1 the goal is registered on
        saved = pd.concat([saved, labels_saved(table, AP_TARGET)], ignore_index=True)
    if not len(reference_values(table, TARGET_METRIC)):
        notes.append("no evaluated full-pool reference run with an urban F1@0.5 above 0: no ceiling, "
                     "so no target to reach")
    return saved


def _paired(s: Session, study: str, table: pd.DataFrame, axis: BudgetAxis, primary: Sequence[str],
            notes: list[str]) -> tuple[pd.DataFrame, str, pd.DataFrame]:
    """The paired AUBC table of :data:`PAIRED_METRICS` on the urban test split over
    ``axis``, the AUBC's label span and the primaries against count; empty (with a note)
    when there is nothing to pair."""
    counts = {}
    for metric, iou in PAIRED_METRICS.items():
        c = frame_counts(s, study, URBAN_SPLIT, iou, axis)
        counts[metric] = c[c["strategy"] != FULL]
    try:
        paired = paired_table(counts, primary=primary, n_boot=BOOTSTRAP_REPLICATES, seed=0)
        span = aubc_span(counts["f1@0.5"], axis_unit(axis))
    except AlworkError as exc:
        paired, span = paired_table({}), ""
        notes.append(f"no paired comparison: {exc}")
    if not len(paired) and len(table):
        notes.append("no per-frame test results stored (rounds migrated without them?): no paired table")
    vs_count = pd.DataFrame()
    if len(paired):  # the same counts: where they gave no paired table, they would fail again
        try:
            vs_count = versus_count(counts, primary, n_boot=BOOTSTRAP_REPLICATES, seed=0)
        except AlworkError as exc:
            notes.append(f"no comparison with count: {exc}")
    return paired, span, vs_count


def _draw_curves(figures: Figures, table: pd.DataFrame, axis: BudgetAxis) -> None:
    """The urban learning curves (when a round has the target metric) and the highway
    forgetting figure (when a round has the highway F1, else a note)."""
    if TARGET_METRIC in table.columns:
        figures.draw("curves_frames.png", "Urban test F1 @ 0.5, F1 @ 0.7 and AP against the pool frames labeled",
                     lambda: plot_learning_curves(table, "acquired_frames"))
        figures.draw("curves_boxes.png", "The same against the boxes labeled",
                     lambda: plot_learning_curves(table, "acquired_boxes"))
        # The README's figure: on the study's budget axis, as its AUBC.
        figures.draw("urban_f1.png", f"Urban test F1 @ IoU 0.5 against the pool {axis_unit(axis)} labeled",
                     lambda: plot_learning_curves(table, axis, [TARGET_METRIC]))
    highway = f"{HIGHWAY_SPLIT} f1@0.5"
    if highway in table.columns:
        figures.draw("forgetting.png", "Highway test F1 @ IoU 0.5 over rounds",
                     lambda: plot_forgetting(table, highway))
    else:
        figures.notes.append(f"no round has {highway!r}: no forgetting figure")


def _mi_before(figures: Figures, mi_path: Path) -> pd.DataFrame | None:
    """The before-adaptation MI figure from ``mi_path`` and its per-split summary (count,
    mean, median of ``mi`` and ``tv``); None, with a note, when the file is absent or lacks
    the columns."""
    if not mi_path.is_file():
        figures.notes.append(f"no {mi_path.name} beside the report (the study run writes it): "
                             "no before-adaptation MI figure")
        return None
    mi = pd.read_csv(mi_path)
    if not {"split", "mi"} <= set(mi.columns):
        figures.notes.append(f"{mi_path} lacks the columns split and mi: no MI figure")
        return None
    figures.draw("mi_before.png", "Frame MI under the round-0 model: highway test vs urban pool",
                 lambda: plot_mi_before(mi))
    stats = [c for c in ("mi", "tv") if c in mi.columns]
    mi_summary = mi.groupby("split")[stats].agg(["count", "mean", "median"])
    mi_summary.columns = [f"{a} {b}" for a, b in mi_summary.columns]
    return mi_summary.reset_index()


def _picks(figures: Figures, picked: pd.DataFrame) -> pd.DataFrame:
    """What the strategies picked (``picks.csv`` and ``picks.png`` from the frames' sim_gt
    files); the picks table, empty for data that is not simulated."""
    objects = sim_objects(picked)
    picks = picks_table(picked, objects)
    if len(picks):
        _write_csv(figures.out / "picks.csv", picks)
    if len(objects):
        figures.draw("picks.png", "Class mix, distance and occlusion of the objects in the acquired frames",
                     lambda: plot_picks(objects))
    elif len(picked):
        figures.notes.append("the acquired frames have no sim_gt files (not simulated data): no picks figure")
    return picks


def _gallery_lines(s: Session, study: str, out: Path, notes: list[str]) -> list[str]:
    """The gallery's markdown lines (:func:`~alwork.study.gallery.write_gallery`), none with a note when it fails."""
    try:
        gallery = write_gallery(s, study, out)
        return gallery.markdown_lines(relative_to=out)
    except AlworkError as exc:
        notes.append(f"no gallery: {exc}")
        return []


def _render(d: ReportData) -> str:
    """``report.md`` of ``d``, top to bottom."""
    return "\n".join([*_intro_lines(d), *_results_lines(d), *_figure_lines(d), *_closing_lines(d)])


def _intro_lines(d: ReportData) -> list[str]:
    unit = axis_unit(d.axis)
    seeds = sorted(d.exps["seed"].unique())
    strategies = strategies_in(d.exps)
    initial = d.table[d.table["round"] == 0]["labeled_frames"]
    lines = [
        f"# Study `{d.study}`",
        "",
        f"Generated {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC from "
        f"`{d.source}` by alwork {alwork.__version__}.",
        "",
        f"{len(d.exps)} experiment{'s' if len(d.exps) != 1 else ''}: strategies {', '.join(strategies)}; seeds "
        f"{', '.join(str(s) for s in seeds)}."
        + (f" Initial labeled (highway) set: {initial.mean():.0f} frames." if len(initial) else ""),
        "",
        "Labels are counted as **pool frames (and their boxes) acquired by rounds >= 1**; the "
        "initial highway set, the same for every strategy, is not counted. Curves are the mean "
        "over seeds at each round; bands span the min to the max over seeds; the dashed line "
        "is the full-pool reference (every pool frame labeled), the mean over seeds.",
        "",
    ]
    if unit != "frames":
        lines += [f"The study budgets its rounds in **{unit}**: the paired AUBC, the label budget "
                  f"plan and the goal are taken over acquired {unit}.", ""]
    return lines


def _results_lines(d: ReportData) -> list[str]:
    """The paired comparison, training, labels saved, the plan, the last round and the
    target metric by round."""
    lines: list[str] = []
    if len(d.paired):
        lines += paired_section(d.paired, d.span, axis_unit(d.axis), d.gates)
    lines += count_section(d.vs_count, d.gates)
    lines += rounds_paired_section(d.per_box, "Per acquired box", PER_BOX_TEXT, d.gates)
    lines += rounds_paired_section(d.on_ap, "AUBC on AP", AP_TEXT, d.gates, axis_unit(d.axis))
    lines += training_section(d.table)
    if len(d.saved):
        lines += [
            "## Labels saved",
            "",
            f"Pool labels needed to reach {fractions(d.saved)} of the full-pool "
            + " and of the full-pool ".join(f"`{m}`" for m in dict.fromkeys(d.saved["metric"])) + ". "
            "Each run is held to its own seed's full-pool value; the frames where its curve, made "
            "monotone by a running maximum, first reaches the threshold are interpolated on log "
            "frames (boxes read off the run's frames-to-boxes line there). A "
            "strategy's number is the mean over its seeds, and 'not reached' unless every seed got "
            "there within the rounds run; '(> n)' is then the lower bound (a seed short of it "
            "counts its last round's labels), and '< p%' the share of random's need it bounds.",
            "",
            markdown_table(saved_markdown(d.saved)),
            "",
        ]
        for metric, part in d.saved.groupby("metric", sort=False):
            if metric == AP_TARGET:
                lines += [f"On `{AP_TARGET}` (AP (R40) at 3D IoU 0.5) the paired table has no interval "
                          "(it pairs F1), so a target reached there reads as not settled:", ""]
            lines += [goal_verdict(part, d.paired, unit=axis_unit(d.axis)), ""]
    lines += d.plan_lines
    final = final_table(d.table)
    if len(final):
        lines += ["## Last round", "", "Mean ± std over seeds at the last round every seed of the "
                  "strategy has evaluated.", "", markdown_table(final_markdown(final)), ""]
    if TARGET_METRIC in d.table.columns:
        curve = curve_markdown(d.table, TARGET_METRIC, d.axis)
        if len(curve):
            lines += [f"### `{TARGET_METRIC}` by round (mean over seeds)", "",
                      markdown_table(curve), ""]
    return lines


def _figure_lines(d: ReportData) -> list[str]:
    """The figure sections, with the MI summary and the picks table beside their figures."""
    lines: list[str] = []
    sections = [
        ("Learning curves", ("urban_f1.png", "curves_frames.png", "curves_boxes.png")),
        ("Highway forgetting", ("forgetting.png",)),
        ("Domain shift before adaptation", ("mi_before.png",)),
        ("What each strategy picked", ("picks.png",)),
    ]
    for title, names in sections:
        present = [n for n in names if n in d.figures]
        if not present and not (title.startswith("Domain") and d.mi_summary is not None) and not (
            title.startswith("What") and len(d.picks)
        ):
            continue
        lines += [f"## {title}", ""]
        for name in present:
            lines += [f"![{d.figures[name]}]({name})", "", f"*{d.figures[name]}.*", ""]
        if title.startswith("Domain") and d.mi_summary is not None:
            lines += [markdown_table(d.mi_summary), ""]
        if title.startswith("What") and len(d.picks):
            lines += ["Pooled over seeds; the `full` row is the whole pool. Shares of the "
                      "objects in the acquired frames; distance and occlusion over vehicles.", "",
                      markdown_table(d.picks), ""]
            lines += d.drive_lines
    if d.gallery_lines:
        lines += ["## Gallery: what the first round picked", "", *d.gallery_lines, ""]
    return lines


def _closing_lines(d: ReportData) -> list[str]:
    """Where the time went, the notes, the files, the config and the versions."""
    lines: list[str] = []
    if len(d.times) > 1:
        lines += ["## Where the time went", "", "Minutes of each round stage (`rounds.timings`), "
                  "summed over each strategy's seeds and rounds; `share` is of the whole study. Each "
                  "seed's round-0 model is trained once, by its first run, and counted there; "
                  "simulating the data is not a round stage and is left out.", "",
                  markdown_table(d.times, digits=2), ""]
    if d.notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in d.notes] + [""]
    lines += [
        "## Files", "",
        "- `rounds.csv`: every round of every experiment (labels, every metric on every test split)",
        "- `paired.csv`: AUBC per strategy and metric, the paired difference to random, its drive-bootstrap "
        "and seed t intervals, t, sign-flip and Holm p-values, role and minimum detectable effect",
        "- `paired_count.csv`: the same with the count rule as the baseline, for the primaries",
        "- `paired_boxes.csv`: the same per acquired box, seed-level (a frame-budgeted study only)",
        "- `paired_ap.csv`: the paired AUBC of urban AP@0.5 and AP@0.7, seed-level",
        "- `labels_saved.csv`: the labels-saved table, unrounded",
        "- `gate.csv`: each score-ranked rule's Spearman with the round-0 model's errors, its source and gate",
        "- `gate_scores.csv`: every seed's round-0 model's scores of its urban test frames (what the gate ranks)",
        "- `plan.csv`, `plan_validation.csv`: the label budget planner's fits and its hold-out check",
        "- `timings.csv`: minutes per round stage and strategy",
    ]
    if len(d.picks):
        lines.append("- `picks.csv`: what each strategy picked")
    lines += ["", "## Config", ""]
    if d.config_text is not None:
        lines += [fence(d.config_text, "toml"), ""]
    else:
        first = str(d.exps["experiment"].iloc[0])
        lines += [f"The resolved config stored with `{first}` (strategy and seed differ per experiment):",
                  "", fence(json.dumps(d.stored_config, indent=2, sort_keys=True), "json"), ""]
    lines += ["## Versions", "", markdown_table(pd.DataFrame(list(versions().items()),
                                                            columns=["package", "version"])), ""]
    return lines
