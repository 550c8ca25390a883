"""Plug-ins: backends and acquisition strategies that live outside alwork.

A backend is named by ``[backend] factory`` (or ``--backend``) in one of two ways:

- a registered name: an entry point of the group ``alwork.backends`` (a package's
  ``pyproject.toml``: ``[project.entry-points."alwork.backends"] mine = "pkg.mod:make"``).
  alwork's own ``detector`` and ``external`` are registered the same way, and also known
  without the package metadata (an editable install made before they were added);
- ``"package.module:callable"``: imported directly, nothing to register.

The factory is called with a :class:`BackendContext` and returns the backend. A strategy
is an entry point of the group ``alwork.strategies``: a :class:`alwork.strategies.Strategy`
or a bare selection function with the built-in rules' signature
``(candidates, budget, context) -> selection``; its entry point name is what
``--strategy`` and a study's ``strategies`` take.

Every failure (no such module, no such name, a factory that raises, an object without
``score``, ``train`` or ``evaluate``) is one :class:`alwork.errors.PluginError` line
naming what is missing.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any

from alwork.errors import AlworkError, PluginError

if TYPE_CHECKING:
    from alwork.pool.backend import Backend
    from alwork.settings import Settings
    from alwork.strategies import Strategy

BACKEND_GROUP = "alwork.backends"
STRATEGY_GROUP = "alwork.strategies"
BACKEND_METHODS = ("score", "train", "evaluate")

# alwork's own backends, as its pyproject registers them: found even when the installed
# metadata predates them.
BUILTIN_BACKENDS = {
    "detector": "alwork.backend:make_detector_backend",
    "external": "alwork.external:make_external_backend",
}


@dataclass(frozen=True)
class BackendContext:
    """What a backend factory is given.

    Attributes:
        settings: the experiment's stored config (:class:`alwork.settings.Settings`).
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


def _registered(group: str) -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=group)}


def _import_path(spec: str, what: str) -> Any:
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


def _load_entry_point(ep: EntryPoint, what: str) -> Any:
    try:
        return ep.load()
    except (ImportError, AttributeError):
        # The same wording as a path written out: the entry point's value is one.
        return _import_path(ep.value, f"{what} (entry point {ep.name!r})")
    except Exception as exc:
        raise PluginError(f"{what} {ep.name!r}: loading {ep.value!r} raised {type(exc).__name__}: {exc}") from None


def backend_names() -> list[str]:
    """Registered backend names, alwork's first."""
    return list(dict.fromkeys([*BUILTIN_BACKENDS, *sorted(_registered(BACKEND_GROUP))]))


def backend_factory(spec: str) -> Callable[[BackendContext], Any]:
    """The factory ``spec`` names (a registered name or ``package.module:callable``)."""
    what = "backend factory"
    if ":" in spec:
        factory = _import_path(spec, what)
    else:
        registered = _registered(BACKEND_GROUP)
        if spec in registered:
            factory = _load_entry_point(registered[spec], what)
        elif spec in BUILTIN_BACKENDS:
            factory = _import_path(BUILTIN_BACKENDS[spec], what)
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
            f"{' and '.join(missing)} (a backend needs score, train and evaluate; see docs/backends.md)"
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


# -- strategies ---------------------------------------------------------------------------


def plugin_strategy(name: str) -> Strategy | None:
    """The strategy registered as ``name`` in ``alwork.strategies``, or None."""
    ep = _registered(STRATEGY_GROUP).get(name)
    if ep is None:
        return None
    return as_strategy(_load_entry_point(ep, "strategy"), name)


def plugin_strategy_names() -> list[str]:
    return sorted(_registered(STRATEGY_GROUP))


def as_strategy(obj: Any, name: str) -> Strategy:
    """A :class:`Strategy` named ``name`` from what an entry point holds."""
    from alwork.pool.schema import SCORE_COLUMNS
    from alwork.strategies import Strategy

    if isinstance(obj, Strategy):
        if obj.column is not None and obj.column not in SCORE_COLUMNS:
            raise PluginError(f"strategy {name!r}: column {obj.column!r} is not a stored score "
                              f"({', '.join(SCORE_COLUMNS)})")
        return replace(obj, name=name)
    if callable(obj):
        doc = (getattr(obj, "__doc__", None) or "").strip().splitlines()
        return Strategy(name, obj, doc[0] if doc else "a plug-in rule")
    raise PluginError(f"strategy {name!r} is a {type(obj).__name__}, not a Strategy or a selection function")
