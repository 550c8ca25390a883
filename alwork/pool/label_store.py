"""People's label files kept by the experiment: copied at import, hashed, verified.

An imported label file is copied into the experiment's label store (by default
``runs/<experiment>/labels``) under a name that holds its key and the start of its
sha256 (``pool_urban/000012.3f5a9c01d2e4b6a7.txt``), so a correction never overwrites the
copy an earlier round trained on. The frame's ``label_path`` then names the copy and
``label_sha256`` its digest; training reads the copy, and :func:`verify_label_files`
checks every copy of the labeled set against its digest first, as a round's checkpoint is
checked before it is loaded. Editing or deleting the user's own file afterwards changes
nothing.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.fileio import atomic_write, sha256_file
from alwork.pool.schema import Frame

DIGEST_CHARS = 16  # of the sha256 in a copy's name: enough to keep versions apart


def default_store(experiment: str) -> Path:
    """``runs/<experiment>/labels`` (``$ALWORK_RUNS`` as :func:`alwork.names.runs_dir`)."""
    from alwork.names import runs_dir

    return runs_dir(experiment) / "labels"


def copy_path(store: Path, key: str, digest: str) -> Path:
    """Where the copy of ``key``'s label file with sha256 ``digest`` lives in ``store``.

    Raises AlworkError: a key that would put the copy outside ``store``.
    """
    root = Path(store).resolve()
    path = (root / f"{key}.{digest[:DIGEST_CHARS]}.txt").resolve()
    if not path.is_relative_to(root):
        raise AlworkError(f"frame key {key!r} would put its label copy outside {root}")
    return path


def store_copy(store: Path, key: str, data: bytes) -> tuple[Path, str, bool]:
    """Copy ``data`` (a label file's bytes) into ``store`` for frame ``key``:
    ``(path, sha256, created)``, ``created`` False where that exact copy was there already.
    Written atomically, so a crash leaves the copy whole or absent."""
    digest = hashlib.sha256(data).hexdigest()
    path = copy_path(store, key, digest)
    if path.is_file() and sha256_file(path) == digest:
        return path, digest, False
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, data)
    except OSError as exc:
        raise AlworkError(f"cannot copy the label file of {key!r} to {path}: {exc.strerror}") from None
    return path, digest, True


def verify_label_files(session: Session, experiment_id: int) -> int:
    """Check every stored label copy of the experiment's labeled set against its sha256;
    returns how many were checked. A frame whose labels are the data set's own file
    (``label_sha256`` NULL) is not checked.

    Raises AlworkError: a copy missing or changed since its import, naming it.
    """
    rows = session.execute(
        select(Frame.key, Frame.label_path, Frame.label_sha256).where(
            Frame.experiment_id == experiment_id, Frame.split == "labeled", Frame.label_sha256.is_not(None)
        ).order_by(Frame.id)
    ).all()
    for key, path, expected in rows:
        if path is None or not Path(path).is_file():
            raise AlworkError(f"label file {path} of frame {key} is missing; import its labels again "
                              "with alwork import-labels --correct")
        digest = sha256_file(path)
        if digest != expected:
            raise AlworkError(
                f"label file {path} of frame {key} has changed since it was imported (sha256 "
                f"{digest[:12]}... != {expected[:12]}...); restore it, or import the new labels "
                "with alwork import-labels --correct"
            )
    return len(rows)
