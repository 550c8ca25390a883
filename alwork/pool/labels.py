"""Labels from people: export a round's queries, import the KITTI label files back.

With ``label_source = 'people'`` a round stops in ``awaiting_labels`` after selecting.
:func:`export_queries` writes the queries as CSV (rank, frame key, point cloud path, the
label file name expected back). :func:`import_labels` reads ``<key>.txt`` KITTI label
files from a directory: every query whose file is present is copied into the
experiment's label store (:mod:`alwork.pool.label_store`), acquired and marked labeled in
one transaction, with its box count taken from the file; once all of the round's queries
are labeled the round moves on to ``labeled`` and the next ``run_round`` trains.

Every ``.txt`` file under the directory is accounted for: imported, or reported as lying
flat in the folder instead of in its key's subfolder, naming a frame the round never
queried, already imported unchanged, differing from what was imported (replaced only by
an import with ``correct=True``, recorded as a correction with the history kept), or
naming no frame at all. An import that labels nothing is refused with that account.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import pandas as pd
from sqlalchemy import Engine, exists, func, select, update
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.fileio import atomic_write, sha256_file, writing
from alwork.data.kitti_text import DONTCARE, parse_label_text
from alwork.pool.db import transaction
from alwork.pool.lock import DEFAULT_STALE_AFTER_S, acquire_lock
from alwork.pool.labelings import IN_CHUNK, chunks, pending_queries, record_labeling, update_label_counts
from alwork.pool.label_store import default_store, store_copy
from alwork.pool.schema import Acquisition, Frame, LabelFile, Query, Round, utcnow
from alwork.pool.store import get_experiment, get_round, latest_round

def count_kitti_boxes(path: Path) -> int:
    """Boxes a labeler drew in a KITTI label file: every object except ``DontCare``.

    Raises:
        DataError: a malformed file, as :func:`alwork.data.kitti_text.parse_label_text` says,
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
    """What an import did with each ``.txt`` file under the folder (lists of frame keys,
    or of file names relative to the folder where no frame matched)."""

    round_index: int
    imported: list[str]  # frame keys labeled by this import
    missing: list[str]  # frame keys still without a label file
    status: str  # the round's status afterwards
    corrected: list[str] = field(default_factory=list)  # labeled frames whose labels were replaced
    unchanged: list[str] = field(default_factory=list)  # labeled frames whose file is what was imported
    differing: list[str] = field(default_factory=list)  # labeled frames whose file differs (not corrected)
    not_queried: list[str] = field(default_factory=list)  # frames of the experiment the round did not query
    flat: list[str] = field(default_factory=list)  # files directly in the folder, named like a query's frame
    unknown: list[str] = field(default_factory=list)  # files naming no frame of the experiment
    empty: list[str] = field(default_factory=list)  # imported or corrected frames whose file has no object


def _files(n: int) -> str:
    return f"{n} file{'' if n == 1 else 's'}"


def import_notes(result: ImportResult, correct_hint: str = "--correct") -> list[str]:
    """One line per kind of file the import did not label (empty when there is none)."""
    r, notes = result, []
    if r.flat:
        notes.append(f"{_files(len(r.flat))} lie directly in the folder (first: {r.flat[0]}.txt), but each "
                     "label file belongs in its frame key's subfolder, as the label_file column of "
                     "alwork export names it")
    if r.not_queried:
        notes.append(f"{_files(len(r.not_queried))} for frames that round {r.round_index} did not query "
                     f"(first: {r.not_queried[0]}.txt)")
    if r.unknown:
        notes.append(f"{_files(len(r.unknown))} naming no frame of the experiment (first: {r.unknown[0]}.txt)")
    if r.unchanged:
        notes.append(f"{_files(len(r.unchanged))} already imported unchanged (first: {r.unchanged[0]}.txt)")
    if r.differing:
        notes.append(f"{_files(len(r.differing))} differ from the labels already imported for those frames "
                     f"(first: {r.differing[0]}.txt); to replace them, import again with {correct_hint}")
    return notes


@dataclass
class _Plan:
    """The import, file by file, before anything is written."""

    new: list[tuple[int, int, float | None, str, Path]] = field(default_factory=list)  # fid, rank, score, key, file
    fix: list[tuple[int, str, Path, int]] = field(default_factory=list)  # fid, key, file, labeled_round
    unchanged: list[str] = field(default_factory=list)
    differing: list[str] = field(default_factory=list)
    not_queried: list[str] = field(default_factory=list)
    flat: list[str] = field(default_factory=list)
    unknown: list[str] = field(default_factory=list)


def _label_files(label_dir: Path) -> dict[str, Path]:
    """``key -> file`` for every ``.txt`` file under ``label_dir`` (the key is the path
    relative to it, without the suffix, with ``/``)."""
    try:
        found = sorted(p for p in label_dir.rglob("*.txt") if p.is_file())
    except OSError as exc:
        raise AlworkError(f"cannot list the label directory {label_dir}: {exc.strerror}") from None
    return {p.relative_to(label_dir).with_suffix("").as_posix(): p for p in found}


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise AlworkError(f"cannot read the label file {path}: {exc.strerror}") from None


def _digest_of_stored(label_path: str | None, stored: str | None) -> str | None:
    """The sha256 of a labeled frame's current labels: the stored digest of alwork's copy,
    else that of the data set's own file (None where there is none)."""
    if stored is not None:
        return stored
    if label_path is not None and Path(label_path).is_file():
        return sha256_file(label_path)
    return None


def _plan(s: Session, exp_id: int, round_keys: dict[int, str], pending, files: dict[str, Path],
          correct: bool) -> _Plan:  # type: ignore[no-untyped-def]
    """Sort every file of the folder into what the import does with it."""
    plan = _Plan()
    waiting = {round_keys[f]: (f, rank, score) for f, rank, score in pending}
    frames: dict[str, tuple] = {}
    keys = list(files)
    for part in chunks(keys, IN_CHUNK):
        for row in s.execute(
            select(Frame.key, Frame.id, Frame.split, Frame.labeled_round, Frame.label_path, Frame.label_sha256)
            .where(Frame.experiment_id == exp_id, Frame.key.in_(list(part)))
        ):
            frames[row[0]] = tuple(row[1:])
    frame_ids = {k.rsplit("/", 1)[-1] for k in round_keys.values()}
    for key, path in files.items():
        if key in waiting:
            fid, rank, score = waiting[key]
            plan.new.append((fid, rank, score, key, path))
        elif key in frames and frames[key][1] == "labeled":
            fid, _, labeled_round, label_path, stored = frames[key]
            if hashlib.sha256(_read(path)).hexdigest() == _digest_of_stored(label_path, stored):
                plan.unchanged.append(key)
            elif correct:
                plan.fix.append((fid, key, path, int(labeled_round)))
            else:
                plan.differing.append(key)
        elif key in frames:
            plan.not_queried.append(key)
        elif "/" not in key and key in frame_ids:
            plan.flat.append(key)
        else:
            plan.unknown.append(key)
    return plan


def _read_checked(path: Path, count_boxes: Callable[[Path], int]) -> tuple[bytes, int]:
    """A label file's bytes and box count, the file checked by ``count_boxes`` (its
    errors name ``file:line``) and read whole before and after, so that what is copied
    is what was checked."""
    data = _read(path)
    n = int(count_boxes(path))
    if _read(path) != data:
        raise AlworkError(f"label file {path} changed while it was being imported; import again")
    return data, n


def _refusal(experiment: str, label_dir: Path, result: ImportResult, n_files: int, awaiting: bool) -> str:
    """The one line of an import that labels nothing: what the folder held instead."""
    wanted = (f"{len(result.missing)} frames of round {result.round_index} waiting for labels "
              f"(first: {result.missing[0]}.txt)") if awaiting and result.missing else "a labeled frame to correct"
    held = "; ".join(import_notes(result)) if n_files else "it holds no .txt file"
    return f"{experiment}: no label file in {label_dir} matched {wanted}: {held}"


def import_labels(
    engine: Engine,
    experiment: str,
    label_dir: Path,
    *,
    correct: bool = False,
    store: Path | None = None,
    count_boxes: Callable[[Path], int] = count_kitti_boxes,
    stale_after_s: float = DEFAULT_STALE_AFTER_S,
) -> ImportResult:
    """Label the awaiting round's queries whose ``<key>.txt`` is in ``label_dir``; with
    ``correct``, also replace the labels of frames already labeled whose file differs.

    Every file is read and checked before anything is written; each one used is copied
    into ``store`` (default :func:`alwork.pool.label_store.default_store`); then one
    transaction records the copies and their sha256, the acquisitions, the frames' box
    counts and (once no query is left) moves the round to ``labeled``.

    Raises:
        AlworkError: no round waiting for labels (and not ``correct``); a file that does
            not parse, naming ``file:line``; or no file matching a frame to label or
            correct, with what the folder held instead. The database is then unchanged.
    """
    label_dir = Path(label_dir)
    if not label_dir.is_dir():
        raise AlworkError(f"label directory {label_dir} does not exist")
    store = Path(store) if store is not None else default_store(experiment)
    with transaction(engine) as s:
        get_experiment(s, experiment)
    with acquire_lock(engine, experiment, purpose="import-labels", stale_after_s=stale_after_s) as lock:
        with transaction(engine) as s:
            exp = get_experiment(s, experiment)
            rnd = latest_round(s, exp.id)
            awaiting = rnd is not None and rnd.status == "awaiting_labels"
            if rnd is None or not (awaiting or correct):
                state = f"round {rnd.round_index} is '{rnd.status}'" if rnd else "it has no rounds"
                hint = "; to replace labels already imported, add --correct" if rnd else ""
                raise AlworkError(f"no round of experiment {experiment!r} is waiting for labels ({state}){hint}")
            pending = pending_queries(s, rnd.id) if awaiting else []
            round_keys = dict(
                s.execute(
                    select(Frame.id, Frame.key).join(Query, Query.frame_id == Frame.id).where(
                        Query.round_id == rnd.id
                    )
                ).all()
            ) if awaiting else {}
            files = _label_files(label_dir)
            plan = _plan(s, exp.id, round_keys, pending, files, correct)
        read = {key: _read_checked(path, count_boxes) for _, _, _, key, path in plan.new}
        read.update({key: _read_checked(path, count_boxes) for _, key, path, _ in plan.fix})
        labeled = {key for *_, key, _ in plan.new}
        missing = [round_keys[f] for f, _, _ in pending if round_keys[f] not in labeled]
        result = ImportResult(
            rnd.round_index, [k for *_, k, _ in plan.new], missing, rnd.status,
            corrected=[k for _, k, _, _ in plan.fix], unchanged=plan.unchanged, differing=plan.differing,
            not_queried=plan.not_queried, flat=plan.flat, unknown=plan.unknown,
            empty=[k for k, (_, n) in read.items() if n == 0],
        )
        if not read:
            raise AlworkError(_refusal(experiment, label_dir, result, len(files), awaiting))
        created: list[Path] = []
        try:
            copies = {}
            for key, (data, n) in read.items():
                path, digest, new = store_copy(store, key, data)
                copies[key] = (str(path), digest, n)
                if new:
                    created.append(path)
            status = _record(engine, lock, rnd.id, plan, copies, files, finish=awaiting and not missing)
        except BaseException:
            for path in created:  # nothing was recorded: no copy is left that no row names
                path.unlink(missing_ok=True)
            raise
    return replace(result, status=status)


def _record(engine: Engine, lock, round_id: int, plan: _Plan, copies: dict[str, tuple[str, str, int]],
            files: dict[str, Path], finish: bool) -> str:  # type: ignore[no-untyped-def]
    """One transaction: the copies, their history rows, the acquisitions and counters."""
    now = utcnow()
    with transaction(engine) as s:
        lock.assert_held(s)
        rnd = s.get_one(Round, round_id, populate_existing=True)
        entries = [(fid, key, "import", rnd.round_index) for fid, _, _, key, _ in plan.new]
        entries += [(fid, key, "correction", labeled_round) for fid, key, _, labeled_round in plan.fix]
        for fid, key, kind, round_index in entries:
            path, digest, n = copies[key]
            s.execute(update(Frame.__table__).where(Frame.id == fid).values(
                label_path=path, label_sha256=digest, n_boxes=n))
            s.add(LabelFile(experiment_id=rnd.experiment_id, frame_id=fid, round_index=round_index, kind=kind,
                            source=str(files[key].absolute()), path=path, sha256=digest, n_boxes=n,
                            imported_at=now))
        if plan.new:
            record_labeling(s, rnd, [(fid, rank, score) for fid, rank, score, _, _ in plan.new])
        before_training = rnd.status in ("awaiting_labels", "labeled")
        for fid, key, _, labeled_round in plan.fix:
            if before_training and labeled_round == rnd.round_index:
                # The round has not trained on them yet: its acquisitions count the new boxes.
                s.execute(update(Acquisition.__table__).where(
                    Acquisition.round_id == rnd.id, Acquisition.frame_id == fid).values(n_boxes=copies[key][2]))
        if before_training:
            update_label_counts(s, rnd)
        elif rnd.status in ("trained", "evaluated", "done"):
            rnd.boxes_labeled = int(s.scalar(select(func.coalesce(func.sum(Frame.n_boxes), 0)).where(
                Frame.experiment_id == rnd.experiment_id, Frame.split == "labeled")))
        if finish:
            rnd.status = "labeled"
        return rnd.status
