"""``alwork db upgrade / current``: where the database's schema stands (its Alembic
revision and schema version), and migrating it in place (:mod:`alwork.pool.migrate`)."""

from __future__ import annotations

import typer

from alwork.commands.pool import DbOption

app = typer.Typer(help="The pool database's schema: show its revision, migrate it in place.",
                  no_args_is_help=True)


@app.command("current")
def current(db: DbOption = None) -> None:
    """Print the database's Alembic revision and schema version, and this alwork's."""
    from alwork.pool.db import stored_schema

    typer.echo(stored_schema(db).describe())


@app.command("upgrade")
def upgrade(db: DbOption = None) -> None:
    """Migrate the database to this alwork's head revision, in place, in one transaction
    (a database from before Alembic is first stamped with the revision of its schema)."""
    from alwork.pool.db import upgrade_db
    from alwork.pool.migrate import history
    from alwork.pool.schema import SCHEMA_VERSION

    steps = upgrade_db(db)
    for step in steps:
        typer.echo(step)
    if not steps:
        typer.echo(f"already at revision {history().head} = schema {SCHEMA_VERSION}; nothing to do")
