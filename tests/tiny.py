"""The tiny configs the end-to-end tests run, built in one place, and the tiny study
every study test shares (a folder for it, its selections read back, one run of it).

A config is a table (section -> key -> value); :func:`tiny` derives a variant from a
base by naming only what differs, and :func:`tiny_toml` / :func:`write_tiny` render it
as TOML, with ``{root}`` in a string replaced by the test's folder. Two bases:

- :data:`EXPERIMENT`, the smallest experiment ``alwork init`` runs: two highway frames
  to learn from, two urban pool frames, one test frame each; one training step on a
  16 m grid (round 0 takes a few seconds on a CPU).
- :data:`STUDY`, the tiny study: random and mi, two seeds, two rounds, an A/A control and
  a full-pool reference, on a few frames with 3 training steps.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy import text

from alwork.pool import open_db

Table = dict[str, Any]

# A change to this value removes the key (or the whole section) from the base.
DROP = object()

EXPERIMENT: Table = {
    "seed": 0,
    "grid": {"x_range": [0.0, 16.0], "y_range": [-8.0, 8.0]},
    "model": {"width_multiplier": 0.25, "rpn_pre_nms_top_n_test": 100, "rpn_post_nms_top_n_test": 10},
    "train": {"steps": 1, "checkpoint_every": 1},
    "scoring": {"mc_samples": 2},
    "data": {"root": "{root}/data", "labeled_highway": 2, "pool_urban": 2, "test_highway": 1, "test_urban": 1},
    "al": {"batch_frames": 1, "epochs": 1, "min_steps": 1},
}

STUDY: Table = {
    "seed": 0,
    "study": {"name": "tiny", "strategies": ["random", "mi"], "seeds": [0, 1], "rounds": 2,
              "random_rounds": 3, "aa_control": True, "workers": 1, "out": "{root}/reports"},
    "grid": {"x_range": [0.0, 16.0], "y_range": [-8.0, 8.0]},
    "model": {"variant": "epistemic", "rpn_pre_nms_top_n_test": 200, "rpn_post_nms_top_n_test": 20},
    "train": {"steps": 3, "checkpoint_every": 3, "lr": 1e-3},
    "scoring": {"mc_samples": 3},
    "data": {"root": "{root}/data", "labeled_highway": 3, "pool_urban": 6, "test_highway": 2, "test_urban": 2},
    "al": {"batch_frames": 2, "epochs": 1, "min_steps": 2},
}


def tiny(base: Mapping[str, Any], **changes: Any) -> Table:
    """``base`` with ``changes`` merged in: a section given as a dict changes only the keys
    it names, any other value replaces, and :data:`DROP` removes the key or section."""
    out = copy.deepcopy(dict(base))
    for key, value in changes.items():
        if value is DROP:
            out.pop(key, None)
        elif isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = tiny(out[key], **value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _value(value: Any, root: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)  # TOML reads Python's float repr, nan and inf included
    if isinstance(value, str):
        return json.dumps(value.replace("{root}", root))  # a TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(v, root) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_value(v, root)}" for k, v in value.items()) + " }"
    raise TypeError(f"no TOML for {value!r}")


def _lines(table: Mapping[str, Any], root: str, prefix: str) -> list[str]:
    # A table's own keys come before its sub-tables, as TOML requires.
    lines = [f"{k} = {_value(v, root)}" for k, v in table.items() if not isinstance(v, Mapping)]
    for k, v in table.items():
        if isinstance(v, Mapping):
            lines += [f"[{prefix}{k}]", *_lines(v, root, f"{prefix}{k}.")]
    return lines


def tiny_toml(base: Mapping[str, Any], root: str | Path, **changes: Any) -> str:
    """``tiny(base, **changes)`` as TOML text, ``{root}`` in its strings set to ``root``."""
    return "\n".join(_lines(tiny(base, **changes), str(root), "")) + "\n"


def write_tiny(path: Path, base: Mapping[str, Any], root: str | Path | None = None, **changes: Any) -> Path:
    """Write ``tiny_toml(base, root, **changes)`` to ``path`` (``root``: its folder by
    default); returns ``path``."""
    path.write_text(tiny_toml(base, path.parent if root is None else root, **changes))
    return path


def _setup(tmp_path: Path, name: str) -> tuple[Path, str]:
    root = tmp_path / name
    root.mkdir()
    cfg = write_tiny(root / "study.toml", STUDY)
    return cfg, f"sqlite:///{root}/alwork.sqlite"


def _query(db: str, sql: str) -> pd.DataFrame:
    with open_db(db).connect() as c:
        return pd.read_sql(text(sql), c)


def _selections(db: str) -> pd.DataFrame:
    return _query(db, "SELECT e.name, r.round_index, f.key, a.rank FROM acquisitions a "
                      "JOIN rounds r ON r.id = a.round_id JOIN experiments e ON e.id = a.experiment_id "
                      "JOIN frames f ON f.id = a.frame_id ORDER BY e.name, r.round_index, a.rank")


def run_tiny_study(tmp: Path) -> tuple[Path, Path, str, str]:
    """The tiny study with one worker under ``tmp``: ``(tmp, config, db url, stdout)``."""
    cfg, db = _setup(tmp, "a")
    env = dict(os.environ, ALWORK_RUNS=str(tmp / "a" / "runs"))
    out = subprocess.run([sys.executable, "-m", "alwork", "study", str(cfg), "--db", db],
                         capture_output=True, text=True, env=env, cwd=tmp)
    assert out.returncode == 0, out.stderr[-2000:]
    return tmp, cfg, db, out.stdout
