"""Labels from people: export a round's queries, import the KITTI label files back.

With ``label_source = 'people'`` a round stops in ``awaiting_labels`` after selecting.
:func:`export_queries` writes the queries as CSV (rank, frame key, point cloud path, the
label file name expected back). :func:`import_labels` reads ``<key>.txt`` KITTI label
files from a directory: every query whose file is present is acquired and marked labeled
in one transaction, with its box count taken from the file; once all of the round's
queries are labeled the round moves on to ``labeled`` and the next ``run_round`` trains.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from sqlalchemy import Engine, exists, select, update

from alwork.errors import AlworkError
from alwork.fileio import atomic_write, writing
from alwork.kitti_text import DONTCARE, parse_label_text
from alwork.pool.db import transaction
from alwork.pool.lock import DEFAULT_STALE_AFTER_S, acquire_lock
from alwork.pool.acquire import pending_queries, record_labeling, update_label_counts
from alwork.pool.schema import Acquisition, Frame, Query, Round
from alwork.pool.store import get_experiment, get_round, latest_round

def count_kitti_boxes(path: Path) -> int:
    """Boxes a labeler drew in a KITTI label file: every object except ``DontCare``.

    Raises:
        DataError: a malformed file, as :func:`alwork.kitti_text.parse_label_text` says,
            naming ``file:line``.
    """
    names, _ = parse_label_text(path)
    return sum(name != DONTCARE for name in names)


def _round_with_queries(s, exp, round_index: int | None) -> Round:  # type: ignore[no-untyped-def]
    if round_index is not None:
        return get_round(s, exp, round_index)
    rnd = s.execute(
        select(Round)
        .where(Round.experiment_id == exp.id, exists().where(Query.round_id == Round.id))
        .order_by(Round.round_index.desc())
        .limit(1)
    ).scalar_one_or_none()
    if rnd is None:
        raise AlworkError(f"experiment {exp.name!r} has no round with queries yet")
    return rnd


def export_queries(
    engine: Engine, experiment: str, round_index: int | None = None, out: Path | None = None
) -> pd.DataFrame:
    """A round's queries (default: the latest round that has some), rank order.

    Columns: ``round, rank, frame_id, key, path, domain, source, score, label_file,
    labeled``; ``label_file`` is the file name :func:`import_labels` looks for. Written
    as CSV to ``out`` when given.
    """
    with transaction(engine, read_only=True) as s:
        exp = get_experiment(s, experiment)
        rnd = _round_with_queries(s, exp, round_index)
        acquired = exists().where(Acquisition.round_id == rnd.id, Acquisition.frame_id == Query.frame_id)
        rows = s.execute(
            select(Query.rank, Frame.id, Frame.key, Frame.path, Frame.domain, Frame.source,
                   Query.score, acquired)
            .join(Frame, Frame.id == Query.frame_id)
            .where(Query.round_id == rnd.id)
            .order_by(Query.rank)
        ).all()
        if not rows:
            raise AlworkError(
                f"round {rnd.round_index} of {experiment!r} has no queries (status '{rnd.status}')"
            )
    df = pd.DataFrame(
        rows, columns=["rank", "frame_id", "key", "path", "domain", "source", "score", "labeled"]
    )
    df.insert(0, "round", rnd.round_index)
    df.insert(len(df.columns) - 1, "label_file", [f"{k}.txt" for k in df["key"]])
    df["labeled"] = df["labeled"].astype(bool)
    if out is not None:
        out = Path(out)
        with writing(f"the queries {out}", out):
            out.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(out, df.to_csv(index=False))
    return df


@dataclass(frozen=True)
class ImportResult:
    round_index: int
    imported: list[str]  # frame keys labeled by this import
    missing: list[str]  # frame keys still without a label file
    status: str  # the round's status afterwards


def import_labels(
    engine: Engine,
    experiment: str,
    label_dir: Path,
    *,
    count_boxes: Callable[[Path], int] = count_kitti_boxes,
    stale_after_s: float = DEFAULT_STALE_AFTER_S,
) -> ImportResult:
    """Label the awaiting round's queries whose ``<key>.txt`` is in ``label_dir``.

    Every file is read and checked before anything is written; then one transaction
    records the acquisitions, the frames' label paths and box counts, and (once no query
    is left) moves the round to ``labeled``.
    """
    label_dir = Path(label_dir)
    if not label_dir.is_dir():
        raise AlworkError(f"label directory {label_dir} does not exist")
    with transaction(engine) as s:
        get_experiment(s, experiment)
    with acquire_lock(engine, experiment, purpose="import-labels", stale_after_s=stale_after_s) as lock:
        with transaction(engine) as s:
            exp = get_experiment(s, experiment)
            rnd = latest_round(s, exp.id)
            if rnd is None or rnd.status != "awaiting_labels":
                state = f"round {rnd.round_index} is '{rnd.status}'" if rnd else "it has no rounds"
                raise AlworkError(
                    f"no round of experiment {experiment!r} is waiting for labels ({state})"
                )
            pending = pending_queries(s, rnd.id)
            keys = dict(
                s.execute(
                    select(Frame.id, Frame.key).join(Query, Query.frame_id == Frame.id).where(
                        Query.round_id == rnd.id
                    )
                ).all()
            )
        found: list[tuple[int, int, float | None]] = []
        counts: dict[int, tuple[str, int]] = {}
        missing: list[str] = []
        for fid, rank, score in pending:
            path = label_dir / f"{keys[fid]}.txt"
            if path.is_file():
                counts[fid] = (str(path.absolute()), int(count_boxes(path)))
                found.append((fid, rank, score))
            else:
                missing.append(keys[fid])
        with transaction(engine) as s:
            lock.assert_held(s)
            rnd = s.get_one(Round, rnd.id, populate_existing=True)
            for fid, (path, n) in counts.items():
                s.execute(
                    update(Frame.__table__).where(Frame.id == fid).values(label_path=path, n_boxes=n)
                )
            if found:
                record_labeling(s, rnd, found)
            update_label_counts(s, rnd)
            if not missing:
                rnd.status = "labeled"
            status = rnd.status
    return ImportResult(rnd.round_index, [keys[f] for f, _, _ in found], missing, status)
