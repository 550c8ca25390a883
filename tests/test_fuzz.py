"""Property-based fuzzing of what users hand alwork: KITTI label and calibration files,
experiment configs and study configs. Any input must give a value or a one-line
:class:`AlworkError`, never another exception.

Each property runs twice: a few examples in the default run (``FAST``), many under the
``fuzz`` marker (``pytest -m fuzz``, excluded by default like ``slow``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from alwork.data.calib import read_calib
from alwork.errors import AlworkError
from alwork.data.kitti import read_labels
from alwork.data.kitti_text import parse_label_text
from alwork.config.settings import Settings, load_settings
from alwork.acquire.strategies import STRATEGIES
from alwork.study.design import StudyConfig, load_study, plan_runs

FAST, MANY = 25, 1500
# allow_subnormal=False throughout: a library loaded here (torch) sets the CPU to flush
# subnormal floats to zero, and hypothesis refuses to draw them then.

CALIB_TEXT = (
    "P2: 721.5377 0 609.5593 44.85728 0 721.5377 172.854 0.2163791 0 0 1 0.002745884\n"
    "R0_rect: 0.9999239 0.00983776 -0.007445048 -0.009869795 0.9999421 -0.004278459 "
    "0.007402527 0.004351614 0.9999631\n"
    "Tr_velo_to_cam: 0.007533745 -0.9999714 -0.000616602 -0.004069766 0.01480249 0.0007280733 "
    "-0.9998902 -0.07631618 0.9998621 0.007523790 0.01480755 -0.2717806\n"
)


def _file(data: str | bytes, name: str) -> Callable[[], Any]:
    """Run a check on ``data`` written to a fresh file called ``name``."""
    def run(check: Callable[[Path], Any]) -> Any:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8"))
            return check(path)
    return run


def value_or_one_line(call: Callable[[], Any]) -> Any:
    """``call()``'s value, or None after an AlworkError of one non-empty line; any other
    exception fails the test."""
    try:
        return call()
    except AlworkError as exc:
        message = str(exc)
        assert message and "\n" not in message, repr(message)
        return None


def both(strategy: st.SearchStrategy, check: Callable[[Any], None]):
    """The property ``check`` over ``strategy``: a fast test and a ``fuzz``-marked one."""
    common = dict(deadline=None, derandomize=False, suppress_health_check=[HealthCheck.too_slow])

    @settings(max_examples=FAST, **common)
    @given(strategy)
    def fast(value):
        check(value)

    @pytest.mark.fuzz
    @settings(max_examples=MANY, **common)
    @given(strategy)
    def many(value):
        check(value)

    return fast, many


# -- KITTI label files ---------------------------------------------------------------------

_NUMBER = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False).map(repr),
    st.floats(-100, 100, allow_subnormal=False).map(lambda v: f"{v:.2f}"),
    st.integers(-(10**30), 10**30).map(str),
    st.sampled_from(["-1", "0", "1", "1e309", "-1e309", "nan", "inf", "1_0", "0x10", "+.5", "--1", "1,5"]),
    st.text(alphabet=st.characters(blacklist_categories=("Cs", "Zs", "Cc")), min_size=1, max_size=4),
)
_CLASS = st.one_of(st.sampled_from(["Car", "Van", "Truck", "Pedestrian", "DontCare", "Misc"]),
                   st.text(alphabet=st.characters(blacklist_categories=("Cs", "Zs", "Cc")), min_size=1, max_size=6))
_LABEL_LINE = st.tuples(_CLASS, st.lists(_NUMBER, min_size=12, max_size=17)).map(lambda t: " ".join([t[0], *t[1]]))
_SEP = st.sampled_from(["\n", "\r\n", "\n\n", "\r"])
_TEXT = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=300)

label_files = st.one_of(
    st.tuples(st.lists(_LABEL_LINE, max_size=6), _SEP).map(lambda t: t[1].join(t[0])),
    _TEXT,
    st.binary(max_size=300),
)


def check_label_file(data: str | bytes) -> None:
    run = _file(data, "000000.txt")
    parsed = value_or_one_line(lambda: run(parse_label_text))
    if parsed is not None:
        names, fields = parsed
        assert fields.shape[0] == len(names) and np.isfinite(fields).all()
    read = value_or_one_line(lambda: run(lambda p: read_labels(p, _CALIB)))
    # Both read the same text, so they accept and refuse the same files.
    assert (parsed is None) == (read is None)
    if read is not None:
        boxes, names, _ = read
        assert boxes.shape == (len(names), 7)


def _calib() -> Any:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calib.txt"
        path.write_text(CALIB_TEXT)
        return read_calib(path)


_CALIB = _calib()
test_label_file, test_label_file_many = both(label_files, check_label_file)


# -- KITTI calibration files ---------------------------------------------------------------

_CALIB_KEY = st.one_of(st.sampled_from(["P0", "P1", "P2", "P3", "R0_rect", "R_rect", "Tr_velo_to_cam", "Tr_velo_cam",
                                        "Tr_imu_to_velo"]),
                       st.text(alphabet=st.characters(blacklist_categories=("Cs", "Cc")), max_size=6))
_CALIB_LINE = st.tuples(_CALIB_KEY, st.sampled_from([": ", ":", " ", ""]), st.lists(_NUMBER, max_size=14)).map(
    lambda t: f"{t[0]}{t[1]}{' '.join(t[2])}")
_GOOD_LINES = CALIB_TEXT.splitlines()

calib_files = st.one_of(
    # The three required lines, some replaced by fuzzed ones, others added.
    st.tuples(st.lists(st.one_of(st.sampled_from(_GOOD_LINES), _CALIB_LINE), max_size=7), _SEP).map(
        lambda t: t[1].join(t[0])),
    _TEXT,
    st.binary(max_size=300),
)


def check_calib_file(data: str | bytes) -> None:
    calib = value_or_one_line(lambda: _file(data, "000000.txt")(read_calib))
    if calib is not None:
        for name in ("P2", "R0_rect", "Tr_velo_to_cam"):
            assert np.isfinite(getattr(calib, name)).all()


test_calib_file, test_calib_file_many = both(calib_files, check_calib_file)


# -- configs -------------------------------------------------------------------------------


def _sections(cls: type) -> dict[str, list[str]]:
    """Section -> its keys, for every dataclass field of ``cls`` (Settings)."""
    hints = typing.get_type_hints(cls)
    return {f.name: [g.name for g in dataclasses.fields(hints[f.name])]
            for f in dataclasses.fields(cls) if dataclasses.is_dataclass(hints[f.name])}


SECTIONS = _sections(Settings)
_WORD = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=8)
_SCALAR = st.one_of(
    st.integers(-3, 400), st.integers(-(2**70), 2**70), st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False),
    st.floats(0, 1, allow_subnormal=False), st.booleans(), st.text(max_size=8),
    st.sampled_from([*STRATEGIES, "baseline", "epistemic", "aleatoric", "epistemic_aleatoric", "cpu", "auto",
                     "frames", "boxes", "round0", "previous", "scratch", "oracle", "people", "sum", "max", "mean"]),
)
_VALUE = st.one_of(_SCALAR, st.lists(_SCALAR, max_size=4), st.dictionaries(_WORD, _SCALAR, max_size=3))


@st.composite
def experiment_configs(draw) -> dict[str, Any]:
    """Nested dicts shaped like a config: known sections and keys (and a few unknown
    ones), values of any TOML type."""
    data: dict[str, Any] = {}
    if draw(st.booleans()):
        data["seed"] = draw(_SCALAR)
    for section in draw(st.lists(st.sampled_from([*SECTIONS, "nosuch"]), max_size=4, unique=True)):
        keys = SECTIONS.get(section, ["x"])
        names = draw(st.lists(st.one_of(st.sampled_from(keys), _WORD), max_size=4, unique=True))
        data[section] = {k: draw(_VALUE) for k in names}
    return data


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON's escapes are TOML's, but for lone surrogates (refused)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"


def to_toml(data: dict[str, Any]) -> str:
    """``data`` as TOML text: its scalars first, then one table per dict."""
    lines = [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"[{json.dumps(k)}]")
            lines += [f"{json.dumps(kk)} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


config_files = st.one_of(experiment_configs().map(to_toml), _TEXT, st.binary(max_size=300))


def check_config_file(data: str | bytes) -> None:
    loaded = value_or_one_line(lambda: _file(data, "experiment.toml")(load_settings))
    assert loaded is None or isinstance(loaded, Settings)


test_config_file, test_config_file_many = both(config_files, check_config_file)


_STUDY_KEYS = [f.name for f in dataclasses.fields(StudyConfig)]


@st.composite
def study_configs(draw) -> dict[str, Any]:
    data = draw(experiment_configs())
    study = {}
    for key in draw(st.lists(st.one_of(st.sampled_from(_STUDY_KEYS), _WORD), max_size=5, unique=True)):
        if key in ("strategies", "eval_every_round"):
            study[key] = draw(st.one_of(st.lists(st.sampled_from([*STRATEGIES, "mi_cap2", "nosuch", "test_urban"]),
                                                 max_size=4), _VALUE))
        elif key == "seeds":
            study[key] = draw(st.one_of(st.lists(st.integers(-2, 2**64), max_size=3), _VALUE))
        else:
            study[key] = draw(_VALUE)
    data["study"] = study
    return data


study_files = st.one_of(study_configs().map(to_toml), _TEXT)


def check_study_file(data: str | bytes) -> None:
    def load_and_plan(path: Path):
        study, base = load_study(path)
        return study, plan_runs(study, base)

    loaded = value_or_one_line(lambda: _file(data, "study.toml")(load_and_plan))
    if loaded is not None:
        study, runs = loaded
        assert len(runs) >= len(study.seeds)


test_study_file, test_study_file_many = both(study_files, check_study_file)
