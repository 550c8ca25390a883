"""The revisions, base first: ``0001_base`` (schema 1), ``0002_frame_results`` (schema 2),
``0003_frame_drives`` (schema 3), ``0004_frame_scores`` (schema 4). Each names the
``schema_version`` it brings a database to. (Alembic loads these files by path and skips
this one; it exists so that setuptools ships the folder with the package.)
"""
