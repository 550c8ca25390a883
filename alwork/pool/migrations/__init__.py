"""Alembic's script directory for alwork's tables: ``env.py``, ``versions/`` (one
revision per schema version) and ``script.py.mako`` (the template of new revisions).

It is package data, so an installed alwork can migrate a database; nothing here reads an
``alembic.ini``. :mod:`alwork.pool.migrate` builds the Alembic configuration in code and
runs every revision through it (``alwork db upgrade``).
"""
