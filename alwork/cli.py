"""The ``alwork`` command line: composes the sub-commands in ``alwork.commands``.

Errors a user can act on (:class:`alwork.errors.AlworkError`) print one line on stderr
and exit with status 1, never a traceback.
"""

from __future__ import annotations

import sys

import click
import typer

from alwork import __version__
from alwork.commands import sim as sim_cmd
from alwork.errors import AlworkError

app = typer.Typer(
    name="alwork",
    help="Active-learning workbench for LiDAR 3D vehicle detection (MC-dropout uncertainty).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.command("sim")(sim_cmd.sim)


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", help="Print the version and exit."),
) -> None:
    if version:
        typer.echo(__version__)
        raise typer.Exit()


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point; returns the exit status."""
    try:
        result = app(args=argv, standalone_mode=False)
    except AlworkError as exc:
        typer.echo(f"error: {exc}", err=True)
        return 1
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Abort:
        typer.echo("aborted", err=True)
        return 130
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        return 130
    return result if isinstance(result, int) else 0


def entry() -> None:
    sys.exit(main())
