"""GitHub Markdown tables and fences, for every report alwork writes."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
import pandas as pd


def cell(v: Any, digits: int = 3) -> str:
    """One table cell: floats to ``digits`` places, NaN and missing as 'n/a', pipes escaped.

    Floats below ``10**-(digits-1)`` or from 1e5 up keep ``digits`` significant digits
    instead: variances span decades (1e-4 .. 10 m^2), and 0.000 would hide them.
    """
    if v is None or v is pd.NA:
        return "n/a"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            return "n/a"
        if v != 0 and (abs(v) < 10.0 ** -(digits - 1) or abs(v) >= 1e5):
            return f"{v:.{digits}g}"
        return f"{v:.{digits}f}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def markdown_table(df: pd.DataFrame, digits: int = 3, index: bool = False) -> str:
    """A GitHub Markdown table of ``df`` (cells by :func:`cell`); ``index`` adds the index
    as the first columns."""
    frame = df.reset_index() if index else df
    header = [str(c).replace("|", "\\|") for c in frame.columns]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    for row in frame.itertuples(index=False):
        lines.append("| " + " | ".join(cell(v, digits) for v in row) + " |")
    return "\n".join(lines)


def fence(text: str, lang: str) -> str:
    """``text`` in a code fence long enough that nothing inside can end it."""
    # A config holding ``` would end a ``` fence early; a longer fence always fits.
    ticks = "`" * max(3, max((len(m) for m in re.findall(r"`+", text)), default=0) + 1)
    return f"{ticks}{lang}\n{text.rstrip()}\n{ticks}"
