"""``alwork db upgrade / current``: the database's schema version, and migrating it."""

from __future__ import annotations

import typer

from alwork.commands.pool import DbOption

app = typer.Typer(help="The pool database's schema: show its version, migrate it in place.",
                  no_args_is_help=True)


@app.command("current")
def current(db: DbOption = None) -> None:
    """Print the database's schema version and the one this alwork writes."""
    from alwork.pool.db import stored_schema_version
    from alwork.pool.schema import SCHEMA_VERSION

    version = stored_schema_version(db)
    state = "current" if version == SCHEMA_VERSION else (
        "older: run `alwork db upgrade`" if version < SCHEMA_VERSION else "newer than this alwork")
    typer.echo(f"schema {version} ({state}; this alwork writes schema {SCHEMA_VERSION})")


@app.command("upgrade")
def upgrade(db: DbOption = None) -> None:
    """Migrate the database to this alwork's schema, in place (one transaction per step)."""
    from alwork.pool.db import upgrade_db
    from alwork.pool.schema import SCHEMA_VERSION

    steps = upgrade_db(db)
    for step in steps:
        typer.echo(f"upgraded: {step}")
    if not steps:
        typer.echo(f"already at schema {SCHEMA_VERSION}; nothing to do")
