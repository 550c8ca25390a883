"""Plug-ins by name: Python entry points and ``package.module:attr`` paths, loaded with
one-line errors (:class:`alwork.errors.PluginError`) instead of import tracebacks."""

from __future__ import annotations

import importlib
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from alwork.errors import PluginError


def registered(group: str) -> dict[str, EntryPoint]:
    """The installed entry points of ``group``, by name."""
    return {ep.name: ep for ep in entry_points(group=group)}


def import_path(spec: str, what: str) -> Any:
    """The object ``"package.module:attr.sub"`` names."""
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise PluginError(f"{what} {spec!r}: write it as package.module:callable")
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = exc.name or module_name
        raise PluginError(f"{what} {spec!r}: no module named {missing!r} (is its package installed?)") from None
    except Exception as exc:  # an import-time failure is the plug-in's, stated in one line
        raise PluginError(f"{what} {spec!r}: importing {module_name!r} raised {type(exc).__name__}: {exc}") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise PluginError(f"{what} {spec!r}: module {module_name!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def load_entry_point(ep: EntryPoint, what: str) -> Any:
    """What ``ep`` names; a failure is one :class:`PluginError` line."""
    try:
        return ep.load()
    except (ImportError, AttributeError):
        # The same wording as a path written out: the entry point's value is one.
        return import_path(ep.value, f"{what} (entry point {ep.name!r})")
    except Exception as exc:
        raise PluginError(f"{what} {ep.name!r}: loading {ep.value!r} raised {type(exc).__name__}: {exc}") from None
