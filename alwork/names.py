"""Names that become folder names, and the check that a written path stays under its root.

An experiment's name becomes ``data.root/<name>`` and ``<runs>/<name>``; a study's name
becomes ``<out>/<name>`` and the prefix of its experiments' names. So a name must be one
plain path part: :data:`NAME_RULE` (letters, digits, ``.``, ``_``, ``-``; a letter or
digit first, so never ``.``, ``..`` or a hidden file; no separator). The length cap keeps
every file alwork derives from a name (``round_012.pt``, ``<name>.tmp-XXXXXXXX``) far
below the 255 bytes of a file-system name.

:func:`path_under` is the one check that a path alwork is about to write lies under the
root it belongs to (``data.root``, the runs folder, the memo, a study's report folder),
symbolic links resolved.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from alwork.errors import ConfigError

EXPERIMENT_MAX = 100  # characters of an experiment name
STUDY_MAX = 64  # a study's name plus "-<strategy>-s<seed>" stays an experiment name
NAME_RULE = "letters, digits, '.', '_' or '-', starting with a letter or digit"
_PLAIN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def check_name(name: str, what: str = "experiment name", max_len: int = EXPERIMENT_MAX) -> str:
    """``name`` if it is a plain name of at most ``max_len`` characters; else a one-line
    :class:`ConfigError` naming ``what`` and the rule."""
    if not isinstance(name, str) or not _PLAIN.fullmatch(name):
        raise ConfigError(f"{what}: must be {NAME_RULE} (one folder name), got {name!r}")
    if len(name) > max_len:
        raise ConfigError(f"{what}: at most {max_len} characters, got {len(name)} ({name[:20]}...)")
    return name


def path_under(root: str | Path, path: str | Path, what: str) -> Path:
    """``path`` resolved, after checking that it lies inside ``root`` (resolved too);
    else a one-line :class:`ConfigError` naming ``what``, both paths and nothing written."""
    base = Path(root).resolve()
    target = Path(path).resolve()
    if target != base and base not in target.parents:
        raise ConfigError(f"{what}: {target} is not inside {base}; refusing to write there")
    return target


def runs_root() -> Path:
    """Where checkpoints go: ``$ALWORK_RUNS`` or ``runs/`` under the working directory."""
    return Path(os.environ.get("ALWORK_RUNS", "runs")).resolve()


def runs_dir(name: str) -> Path:
    """One experiment's checkpoint folder (``name`` checked to be a plain name, the
    folder to lie inside :func:`runs_root`)."""
    root = runs_root()
    return path_under(root, root / check_name(name), "runs folder")
