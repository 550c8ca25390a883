"""A deep ensemble's checkpoint: K member checkpoints and the manifest that names them.

A round stores one checkpoint path and the SHA-256 of that file, and verifies it before
reuse (:func:`alwork.pool.store.verify_checkpoint`). A K-member ensemble keeps that
contract: each member is an ordinary checkpoint (:mod:`alwork.model.checkpoint`, its own
config, weights hash and resume state) in its own file beside the round's path
(``round_001.pt`` -> ``round_001.member_0.pt`` ... ``round_001.member_{K-1}.pt``), and the
round's path holds a small JSON manifest that lists each member file, relative to the
manifest's folder, with its SHA-256. The round's stored hash covers the manifest, whose
hashes cover the members, so a missing or changed member is refused when the ensemble is
loaded (:func:`member_paths`), as a changed single checkpoint is.

Training writes the members one after the other and the manifest last (as
:func:`copy_checkpoint` does: a study's runs of one seed share round 0 by copying it), so a
killed round resumes member by member: a finished member's file is at its last step and is kept, an
interrupted one resumes from its own last save (:func:`alwork.model.train.train`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from alwork.errors import AlworkError
from alwork.fileio import atomic_write, read_error, sha256_file

FORMAT = "alwork-ensemble/1"


def member_path(path: str | Path, k: int) -> Path:
    """Where member ``k`` of the ensemble whose manifest is ``path`` is written."""
    path = Path(path)
    return path.with_name(f"{path.stem}.member_{k}{path.suffix}")


def is_manifest(path: str | Path) -> bool:
    """Whether ``path`` is an ensemble manifest (a torch checkpoint is a zip archive; a
    manifest is JSON text, so its first byte tells them apart without reading the rest)."""
    try:
        with Path(path).open("rb") as fh:
            return fh.read(1) == b"{"
    except OSError:
        return False


def save_manifest(path: str | Path, members: list[Path]) -> None:
    """Write the manifest at ``path`` (atomically) listing ``members`` (files in
    ``path``'s folder) with their SHA-256, in member order."""
    path = Path(path)
    entries = []
    for m in members:
        m = Path(m)
        if m.parent.resolve() != path.parent.resolve():
            raise AlworkError(f"{m}: an ensemble member must lie beside its manifest {path}")
        entries.append({"file": m.name, "sha256": sha256_file(m)})
    text = json.dumps({"format": FORMAT, "members": entries}, indent=1, sort_keys=True) + "\n"
    atomic_write(path, text)


def _entries(path: Path) -> list[dict]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise read_error(exc, "the ensemble manifest", path) from None
    except json.JSONDecodeError:
        data = None
    members = data.get("members") if isinstance(data, dict) and data.get("format") == FORMAT else None
    if not isinstance(members, list) or not members or not all(
            isinstance(e, dict) and isinstance(e.get("file"), str) and isinstance(e.get("sha256"), str)
            for e in members):
        raise AlworkError(f"{path}: not an alwork ensemble manifest")
    return members


def member_paths(path: str | Path, expected: int | None = None) -> list[Path]:
    """The member checkpoints the manifest at ``path`` lists, after checking each file is
    there and unchanged (its SHA-256 is the manifest's) and, with ``expected``, that there
    are that many; any problem is one :class:`AlworkError` naming the member."""
    path = Path(path)
    entries = _entries(path)
    if expected is not None and len(entries) != expected:
        raise AlworkError(f"{path}: an ensemble of {len(entries)} members where {expected} are configured")
    out = []
    for k, entry in enumerate(entries):
        member = path.parent / entry["file"]
        if Path(entry["file"]).name != entry["file"]:
            raise AlworkError(f"{path}: member {k} ({entry['file']!r}) must be a file beside the manifest")
        if not member.is_file():
            raise AlworkError(f"{path}: member {k} ({member}) is missing")
        digest = sha256_file(member)
        if digest != entry["sha256"]:
            raise AlworkError(f"{path}: member {k} ({member}) has changed since the manifest was written "
                              f"(sha256 {digest[:12]}... != {entry['sha256'][:12]}...)")
        out.append(member)
    return out


def first_member(path: str | Path) -> Path:
    """``path`` itself for a single checkpoint, member 0 (verified) for a manifest."""
    return member_paths(path)[0] if is_manifest(path) else Path(path)


def copy_checkpoint(src: str | Path, dst: str | Path, copy_file: Callable[[Path, Path], None]) -> None:
    """Copy a checkpoint with ``copy_file(from, to)``: a single one as it is; an ensemble
    as its members (verified first) to ``member_path(dst, k)`` and then a manifest at
    ``dst`` naming those copies, written last, so that a manifest at ``dst`` means every
    member is there."""
    src, dst = Path(src), Path(dst)
    if not is_manifest(src):
        copy_file(src, dst)
        return
    copies = []
    for k, member in enumerate(member_paths(src)):
        copies.append(member_path(dst, k))
        copy_file(member, copies[-1])
    save_manifest(dst, copies)
