"""The versions a result depends on, as reports and tracking record them."""

from __future__ import annotations

import platform
from importlib import metadata

import alwork

__all__ = ["versions"]

LIBRARIES = ("torch", "numpy", "pandas", "matplotlib", "sqlalchemy")


def versions() -> dict[str, str]:
    """Versions of alwork, python and the libraries the results depend on. Read from the
    installed package metadata, so torch is not imported just to name its version."""
    out = {"alwork": alwork.__version__, "python": platform.python_version()}
    for dist in LIBRARIES:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out
