"""``python -m alwork`` runs the CLI."""

from alwork.cli import entry

entry()
