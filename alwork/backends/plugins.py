"""Plug-ins: backends and acquisition strategies that live outside alwork.

A backend is named by ``[backend] factory`` (or ``--backend``) in one of two ways:

- a registered name: an entry point of the group ``alwork.backends`` (a package's
  ``pyproject.toml``: ``[project.entry-points."alwork.backends"] mine = "pkg.mod:make"``).
  alwork's own ``detector`` and ``external`` are registered the same way, and also known
  without the package metadata (an editable install made before they were added);
- ``"package.module:callable"``: imported directly, nothing to register.

The factory is called with a :class:`BackendContext` and returns the backend. (Rules
registered by entry point: :mod:`alwork.acquire.plugins`.)

Every failure (no such module, no such name, a factory that raises, an object without
``score``, ``train``, ``planned_steps`` or ``evaluate``) is one :class:`alwork.errors.PluginError` line
naming what is missing.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from alwork.entry_points import import_path, load_entry_point, registered
from alwork.errors import AlworkError, PluginError

if TYPE_CHECKING:
    from alwork.pool.backend import Backend
    from alwork.config.settings import Settings

BACKEND_GROUP = "alwork.backends"
BACKEND_METHODS = ("score", "train", "planned_steps", "evaluate")

# alwork's own backends, as its pyproject registers them: found even when the installed
# metadata predates them.
BUILTIN_BACKENDS = {
    "detector": "alwork.backends.detector:make_detector_backend",
    "external": "alwork.backends.external:make_external_backend",
}


@dataclass(frozen=True)
class BackendContext:
    """What a backend factory is given.

    Attributes:
        settings: the experiment's stored config (:class:`alwork.config.settings.Settings`).
        run_dir: the experiment's own folder for checkpoints (``$ALWORK_RUNS/<name>``).
        options: ``[backend] options`` as written in the config.
        device: ``"cpu"`` / ``"cuda"`` when the command resolved one, else None.
        progress: ``progress(stage, total) -> advance(n=1, info="")`` for long stages,
            or None (draw nothing).
    """

    settings: Settings
    run_dir: Path
    options: Mapping[str, Any] = field(default_factory=dict)
    device: str | None = None
    progress: Callable[[str, int], Callable[..., None]] | None = None

    @property
    def seed(self) -> int:
        """The experiment seed; derive every stream from it (``alwork.seeding``)."""
        return int(self.settings.seed)


def backend_names() -> list[str]:
    """Registered backend names, alwork's first."""
    return list(dict.fromkeys([*BUILTIN_BACKENDS, *sorted(registered(BACKEND_GROUP))]))


def backend_factory(spec: str) -> Callable[[BackendContext], Any]:
    """The factory ``spec`` names (a registered name or ``package.module:callable``)."""
    what = "backend factory"
    if ":" in spec:
        factory = import_path(spec, what)
    else:
        found = registered(BACKEND_GROUP)
        if spec in found:
            factory = load_entry_point(found[spec], what)
        elif spec in BUILTIN_BACKENDS:
            factory = import_path(BUILTIN_BACKENDS[spec], what)
        else:
            raise PluginError(
                f"unknown backend {spec!r} (registered: {', '.join(backend_names())}; "
                "or give package.module:callable)"
            )
    if not callable(factory):
        raise PluginError(f"{what} {spec!r} is a {type(factory).__name__}, not a callable")
    return factory


def check_backend(obj: Any, where: str) -> Backend:
    """``obj`` if it has the :class:`alwork.api.Backend` methods, else a PluginError
    naming the missing ones."""
    missing = [m for m in BACKEND_METHODS if not callable(getattr(obj, m, None))]
    if missing:
        raise PluginError(
            f"backend {where!r} returned a {type(obj).__name__} without "
            f"{' and '.join(missing)} (a backend needs score, train, planned_steps and evaluate; "
            "see docs/backends.md)"
        )
    return obj


def make_backend(settings: Settings, run_dir: Path, *, spec: str | None = None, progress=None,
                 device: str | None = None) -> Backend:
    """The backend of ``settings`` (``spec`` overrides ``[backend] factory``), checked.

    A module-level function, so that ``functools.partial(make_backend, ...)`` pickles into
    a scoring worker.
    """
    spec = spec or settings.backend.factory
    factory = backend_factory(spec)
    context = BackendContext(settings, Path(run_dir), dict(settings.backend.options), device, progress)
    try:
        backend = factory(context)
    except AlworkError:
        raise
    except Exception as exc:
        raise PluginError(f"backend factory {spec!r} raised {type(exc).__name__}: {exc}") from None
    return check_backend(backend, spec)


def with_backend(settings: Settings, spec: str | None) -> Settings:
    """``settings`` with ``[backend] factory = spec`` (None: unchanged), checked now."""
    if spec is None:
        return settings
    backend_factory(spec)  # a wrong name fails before anything is written
    return replace(settings, backend=replace(settings.backend, factory=spec))
