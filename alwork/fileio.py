"""Files written whole or not at all, their hashes, and what a failed write means.

Every file alwork writes for others to read (KITTI files, checkpoints, reports, tables)
goes through :func:`atomic_path`: written beside its target under a temporary name and
renamed over it, so a reader or a rerun after a crash never sees half a file.

:func:`writing` is the one place an operating-system error of a write becomes a user's
one line: a full disk or quota (``ENOSPC``, ``EDQUOT``) is :class:`NoSpaceError`, "no
space left on DEVICE while writing WHAT", any other (a folder where a file should be, a
read-only file system, no permission) names the path and the reason. The temporary names
carry the writer's process id, so :func:`remove_stale_temps` can clear what a killed
writer left without touching a running one's.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alwork.errors import AlworkError, DataError, NoSpaceError

NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
# ".<name>.<pid>.<hex>.tmp" (atomic_path) and "<name>.tmp-<pid>-<random>" (folders).
_TEMP = re.compile(r"^\..+\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp$|^.+\.tmp-(?P<dpid>\d+)-[^/]+$")


def device_of(path: str | Path) -> str:
    """The mount point holding ``path`` (or its nearest existing parent)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    p = p.resolve()
    while not os.path.ismount(p) and p != p.parent:
        p = p.parent
    return str(p)


def write_error(exc: OSError, what: str, path: str | Path) -> AlworkError:
    """The one-line error of ``exc``, raised while writing ``what`` at ``path``."""
    if exc.errno in NO_SPACE:
        return NoSpaceError(f"no space left on {device_of(path)} while writing {what}; "
                            "nothing half-written was kept, free some space and run the command again")
    where = f" ({exc.filename})" if exc.filename and str(exc.filename) not in what else ""
    return AlworkError(f"cannot write {what}{where}: {exc.strerror or exc}")


@contextmanager
def writing(what: str, path: str | Path) -> Iterator[None]:
    """A block that writes ``what`` (words for the user) at ``path``: an OSError inside
    becomes :func:`write_error`'s line; a full disk met deeper down is restated as
    writing ``what``."""
    try:
        yield
    except NoSpaceError:
        raise NoSpaceError(f"no space left on {device_of(path)} while writing {what}; nothing "
                           "half-written was kept, free some space and run the command again") from None
    except OSError as exc:
        raise write_error(exc, what, path) from None


def read_error(exc: OSError | UnicodeDecodeError, what: str, path: str | Path) -> DataError:
    """The one-line error of a failed read of ``what`` at ``path``."""
    if isinstance(exc, UnicodeDecodeError):
        return DataError(f"{path}: {what} is not UTF-8 text (byte {exc.start}); damaged or not {what}?")
    if isinstance(exc, FileNotFoundError):
        return DataError(f"{path}: file not found ({what})")
    if isinstance(exc, IsADirectoryError):
        return DataError(f"{path}: a folder where {what} should be")
    if isinstance(exc, NotADirectoryError):
        return DataError(f"{path}: a file where a folder on the way to {what} should be")
    return DataError(f"{path}: cannot read {what} ({exc.strerror or exc})")


def read_text_file(path: str | Path, what: str = "the file") -> str:
    """A UTF-8 text file's contents; any failure is a one-line :class:`DataError` naming
    ``path`` (missing, a folder, unreadable, not text)."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise read_error(exc, what, path) from None


def read_json(path: str | Path, what: str = "the JSON file") -> object:
    """A JSON file's value; a damaged one is a one-line :class:`DataError` naming its line."""
    import json

    try:
        return json.loads(read_text_file(path, what))
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}:{exc.lineno}: {what} is damaged (not valid JSON: {exc.msg})") from None


def temp_dir_prefix(name: str) -> str:
    """The prefix of a temporary folder built beside ``name`` (``tempfile.mkdtemp``)."""
    return f"{name}.tmp-{os.getpid()}-"


def is_temp_name(name: str) -> bool:
    """Whether ``name`` is a temporary file's or folder's name (:func:`atomic_path`, a
    ``mkdtemp`` with :func:`temp_dir_prefix`): a writer's unfinished work, never data."""
    return _TEMP.match(name) is not None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(folder: str | Path, stem: str | None = None) -> list[Path]:
    """Remove the temporary files and folders in ``folder`` (those for target ``stem``
    only, if given) whose writer is no longer running (killed: no cleanup ran); returns
    what was removed."""
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        m = _TEMP.match(p.name)
        if stem is not None and not p.name.startswith((stem, f".{stem}")):
            continue
        if m is None or _alive(int(m.group("pid") or m.group("dpid"))):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def replace_folder(tmp: Path, out: Path) -> None:
    """Move the finished folder ``tmp`` to ``out`` (same parent), replacing what is there:
    a reader sees the previous folder or the new one, never a mix. The previous one is
    moved aside under a temporary name first and removed only once the new one is in place."""
    if not out.exists():
        os.rename(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=temp_dir_prefix(out.name), dir=out.parent))
    os.rename(out, old / out.name)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old / out.name, out)  # put the previous folder back
        raise
    shutil.rmtree(old, ignore_errors=True)


@contextmanager
def atomic_path(path: str | Path, temp_stem: str | None = None) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed to ``path`` when the block
    ends without an exception, removed otherwise. The parent folder must exist.
    ``temp_stem`` names the temporary file instead of ``path``'s name, for a folder whose
    readers pick files by name (TensorBoard reads any file named ``*tfevents*``).

    No fsync: it cost about 4 ms a file here, and what a power cut could lose (the newest
    files) is regenerated by rerunning the step that wrote them.
    """
    path = Path(path)
    tmp = path.with_name(f".{temp_stem or path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    with writing(str(path), path):
        try:
            yield tmp
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


def atomic_write(path: str | Path, data: bytes | str, temp_stem: str | None = None) -> None:
    """Write ``data`` (text as UTF-8) to ``path`` atomically (see :func:`atomic_path`)."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path, temp_stem) as tmp:
        tmp.write_bytes(raw)


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file's bytes (what the pool stores per round checkpoint)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()
