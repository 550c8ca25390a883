"""``python -m alwork`` runs the CLI."""

from alwork.cli import entry

# Guarded: a study's worker processes are spawned, and spawn imports the parent's main
# module again (as ``__mp_main__``) in every child.
if __name__ == "__main__":
    entry()
