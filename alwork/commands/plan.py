"""``alwork plan``: the acquired frames (or boxes, for a study budgeted in boxes) each
strategy of a study needs to reach a target.

Reads the study through :func:`alwork.study.tables.rounds_table` only; the maths is
:mod:`alwork.study.planner`.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from alwork.commands.pool import DbOption

# alwork.study.* loads pandas, scipy and matplotlib (not torch: the reading side needs
# only the design, alwork.study.design), so those imports wait inside the command:
# `alwork --help` stays fast.


def plan(
    study: Annotated[str, typer.Argument(help="Study name (the name in its config's study table).")],
    target: Annotated[Optional[float], typer.Option(
        help="Fraction of each seed's full-pool reference value to reach, in (0, 1].")] = None,
    target_f1: Annotated[Optional[float], typer.Option(
        "--target-f1", help="Absolute metric value to reach, in (0, 1].")] = None,
    metric: Annotated[Optional[str], typer.Option(
        help="Rounds-table column, or a metric name on the urban test split "
             "(default: the report's, test_urban f1@0.5).")] = None,
    anchor: Annotated[bool, typer.Option(
        help="Fit each curve through its seed's full-pool reference (the whole pool labeled).")] = True,
    validate: Annotated[bool, typer.Option(
        "--validate", help="Fit each seed of random on its first rounds and show the error on the rest.")] = False,
    axis: Annotated[Optional[str], typer.Option(
        help="Count labels in frames, boxes or hours (of annotation, by each experiment's [cost]) "
             "(default: the unit the study's rounds were budgeted in).")] = None,
    db: DbOption = None,
) -> None:
    """Fit f(n) = a - b n^-c per seed (n = acquired pool frames, or boxes for a study
    budgeted in boxes) and print the labels each strategy needs to reach the target:
    median, mean and min-max over seeds, each marked interpolated, extrapolated or
    unreachable. With --validate, the hold-out error of the fit on random (a target is
    then optional)."""
    from alwork.markdown import markdown_table
    from alwork.pool import open_db, transaction
    from alwork.study import plan_report, planner
    from alwork.study.tables import TARGET_METRIC, axis_unit, check_axis, rounds_table

    # Arguments first, so a mistyped target is refused before the database is opened.
    if not (validate and target is None and target_f1 is None):
        planner.check_target(target, target_f1)
    if axis is not None:
        axis = check_axis(f"acquired_{axis}")
    with transaction(open_db(db), read_only=True) as s:
        table = rounds_table(s, study)
    metric = planner.resolve_metric(table, metric or TARGET_METRIC)
    # The study's own unless --axis: refuses one that mixes frame and box budgets.
    axis = planner.resolve_axis(table, axis)
    unit = axis_unit(axis)
    if target is not None or target_f1 is not None:
        result = planner.plan_table(table, target, target_f1, metric, anchor, axis)
        goal = (f"{target:g} x each seed's full-pool {metric}" if target is not None
                else f"{metric} = {target_f1:g}")
        typer.echo(f"Acquired pool {unit} each strategy of study {study} needs to reach {goal}.")
        typer.echo(plan_report.method_line(anchor, unit))
        typer.echo(markdown_table(plan_report.plan_markdown(result)))
    if validate:
        errors = planner.validate(table, metric, anchor=anchor, axis=axis)
        shown = errors.drop(columns=["strategy"])
        typer.echo(f"Validation on random, {metric}: each seed fitted on its first rounds "
                   "(fitted_rounds), predicting the later ones.")
        typer.echo(markdown_table(shown))
        typer.echo(plan_report.validation_summary(errors))
