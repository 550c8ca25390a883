"""The ``alwork`` command line: composes the sub-commands in ``alwork.commands``.

Errors a user can act on (:class:`alwork.errors.AlworkError`) print one line on stderr
and exit with status 1, never a traceback.
"""

from __future__ import annotations

import sys

import typer

from alwork import __version__
from alwork.commands import db as db_cmd
from alwork.commands import plan as plan_cmd
from alwork.commands import pool as pool_cmd
from alwork.commands import sim as sim_cmd
from alwork.commands import study as study_cmd
from alwork.commands import train as train_cmd
from alwork.errors import AlworkError
from alwork.process_setup import set_up_process
from alwork.stopping import handling_signals, interrupted_line

app = typer.Typer(
    name="alwork",
    help="Active-learning workbench for LiDAR 3D vehicle detection (MC-dropout uncertainty).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.command("sim")(sim_cmd.sim)
app.command("train")(train_cmd.train)
app.command("eval")(train_cmd.evaluate)
app.command("init")(pool_cmd.init)
app.command("round")(pool_cmd.round_)
app.command("run")(pool_cmd.run)
app.command("status")(pool_cmd.status)
app.command("export")(pool_cmd.export)
app.command("import-labels")(pool_cmd.import_labels)
app.command("study")(study_cmd.study)
app.command("report")(study_cmd.report)
app.command("plan")(plan_cmd.plan)
app.add_typer(db_cmd.app, name="db")

# Commands that never build a model skip torch's import (seconds); ``status`` builds one
# for ``--html`` only (its picks' detections), and sets the process up itself then.
TORCH_FREE_COMMANDS = frozenset({"status", "import-labels", "plan", "db"})


def _print_version(value: bool) -> None:
    # Eager: handled while the options are parsed, before Click asks for a command.
    if value:
        typer.echo(f"alwork {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Active-learning workbench for LiDAR 3D vehicle detection (MC-dropout uncertainty)."""
    # The process edge: the torch settings every computing command runs under.
    if ctx.invoked_subcommand not in TORCH_FREE_COMMANDS:
        set_up_process()


def main(argv: list[str] | None = None) -> int:
    """Run the CLI on ``argv`` (default: ``sys.argv[1:]``) and return the exit status.

    SIGTERM is handled as Ctrl-C (:mod:`alwork.stopping`): one line on what was kept and
    how to resume, exit 130 (SIGINT) or 143 (SIGTERM). An operating-system error no
    command mapped still gives one line naming the path, exit 1.
    """
    try:
        with handling_signals():
            app(args=argv, prog_name="alwork")
    except SystemExit as exc:  # Typer ends every run with SystemExit
        if _from_interrupt(exc):  # Typer turns KeyboardInterrupt into a silent exit 130
            return _interrupted()
        code = exc.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except AlworkError as exc:
        typer.echo(f"error: {exc}", err=True)
        return 1
    except KeyboardInterrupt:
        return _interrupted()
    except OSError as exc:
        typer.echo(f"error: {exc.filename or 'a file'}: {exc.strerror or exc}", err=True)
        return 1
    return 0


def _from_interrupt(exc: BaseException) -> bool:
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _interrupted() -> int:
    line, code = interrupted_line()
    typer.echo(line, err=True)
    return code


def entry() -> None:
    """Console-script entry point."""
    sys.exit(main())
