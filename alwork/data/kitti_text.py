"""The text of KITTI label files, line by line: fields parsed and checked, no geometry.

Kept apart from :mod:`alwork.data.kitti` (which converts boxes to the LiDAR frame and so needs
the geometry module and torch) so that the pool can check and count people's label files
with the same rules, without loading the model's libraries.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from alwork.errors import DataError
from alwork.fileio import read_text_file

PathLike = str | os.PathLike

DONTCARE = "DontCare"

_LABEL_FIELDS = (
    "truncated", "occluded", "alpha", "bbox_left", "bbox_top", "bbox_right", "bbox_bottom",
    "height", "width", "length", "x", "y", "z", "rotation_y", "score",
)  # fmt: skip


def check_box_size(path: PathLike, lineno: int, hwl) -> None:
    """Refuse a label line whose box height, width or length (KITTI's ``h w l``, metres)
    is not positive: :class:`DataError` naming ``file:line`` and the field.

    ``DontCare`` lines carry -1 sentinels there and are not checked by the callers.
    """
    for name, value in zip(("height", "width", "length"), hwl):
        if not float(value) > 0:
            raise DataError(f"{path}:{lineno}: box {name} must be positive, got {value!r}")


def parse_label_text(path: PathLike) -> tuple[list[str], np.ndarray]:
    """``(names[K], fields[K, 14 or 15])`` of a KITTI label file, the numbers in file order
    (``truncated .. rotation_y``, then ``score`` when the file has one). An empty file
    gives ``K = 0``.

    Raises:
        DataError: naming ``file:line``, for a line without 15 (or 16, with a score)
            fields, mixed lines with and without a score, a field that is not a finite
            number, a non-integer ``occluded``, or (but for ``DontCare``) a box size that
            is not positive; or a missing or binary file.
    """
    path = Path(path)
    text = read_text_file(path, "a label file")
    names: list[str] = []
    rows: list[list[float]] = []
    first_lineno: dict[bool, int] = {}  # has_score -> first line of that kind
    for lineno, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) not in (15, 16):
            raise DataError(
                f"{path}:{lineno}: expected 15 label fields (16 with a score), got {len(tokens)}"
            )
        has_score = len(tokens) == 16
        first_lineno.setdefault(has_score, lineno)
        if len(first_lineno) > 1:
            raise DataError(
                f"{path}:{lineno}: {'has' if has_score else 'lacks'} a score field, unlike "
                f"line {first_lineno[not has_score]}"
            )
        values = []
        for i, tok in enumerate(tokens[1:]):
            try:
                value = float(tok)
            except ValueError:
                value = float("nan")
            if not np.isfinite(value):
                raise DataError(
                    f"{path}:{lineno}: {_LABEL_FIELDS[i]} is not a finite number: {tok!r}"
                )
            values.append(value)
        if values[1] != int(values[1]):
            raise DataError(f"{path}:{lineno}: occluded must be an integer, got {tokens[2]!r}")
        if tokens[0] != DONTCARE:
            check_box_size(path, lineno, values[7:10])
        names.append(tokens[0])
        rows.append(values)

    table = np.array(rows, dtype=np.float64) if rows else np.zeros((0, 14))
    return names, table
