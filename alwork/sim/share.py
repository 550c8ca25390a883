"""A simulated data set made from an identical one beside it by hard links, not simulated again.

A study's runs of one seed keep their data under one root, ``data.root/<run>/<split>``,
and their splits are the same frames byte for byte: a split is a pure function of its
seed and its configs, which its manifest records. Simulating each run's copy anew cost
minutes of CPU per run and a full copy of the data on disk per run. So before a split is
simulated, :func:`link_from_sibling` looks for another experiment's folder under the same
root holding that split whole (``base/<other>/<split>/manifest.json`` accepted by the
caller's match, every frame file present), and builds the new folder from its files by
``os.link``: the same inodes, no new data blocks, no simulation.

Why sharing inodes is safe: nothing alwork writes changes a data set's file in place.
The writer (:mod:`alwork.sim.writer`) builds a whole data set in a temporary folder and
renames it into place (a re-simulation replaces the folder, and with it only that
experiment's links); every KITTI file writer replaces its file by rename
(:func:`alwork.fileio.atomic_path`), which gives that one path a new inode and leaves the
other links as they were; imported or corrected labels go to the label store under the
runs folder, never into a data folder; ``alwork export`` and bundles only read the data.
Deleting one experiment's folder removes its links and leaves the others' data whole. The
manifest is copied rather than linked: it is each folder's own record that the folder is
complete, and a hand edit of one must not reach the others.

Where the file system refuses a link (another device, no permission, no hard links, too
many links to one file) the files are copied (``shutil.copy2``). The new folder is built
in a temporary folder beside its target and renamed into place, as the writer does, so a
crash leaves no half data set under the split's name; a sibling that changes or vanishes
while it is read is given up, and the caller simulates instead.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from alwork.errors import DataError
from alwork.fileio import (
    NO_SPACE,
    is_temp_name,
    read_json,
    remove_stale_temps,
    replace_folder,
    temp_dir_prefix,
    writing,
)
from alwork.sim.writer import FOLDERS, MANIFEST, SPLIT, dataset_files, frame_id


@dataclass(frozen=True)
class Shared:
    """How a data set was made from a sibling: the sibling's folder and how many of its
    files were hard-linked and how many copied (the manifest, always copied, not counted)."""

    source: Path
    linked: int
    copied: int


def readable_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest at ``path``, or None where there is none or it cannot be read."""
    if not path.is_file():
        return None
    try:
        m = read_json(path, "a data set's manifest")
    except DataError:
        return None
    return m if isinstance(m, dict) else None


def complete_files(folder: Path, manifest: dict[str, Any]) -> list[str] | None:
    """The frame files of the data set at ``folder`` (relative paths,
    :func:`alwork.sim.writer.dataset_files`) when it is whole: its ``manifest`` lists the
    frames the writer names for its frame count, and every file of them is there as a
    regular file. None otherwise (damaged, edited, or files removed)."""
    frames = manifest.get("frames")
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 0:
        return None
    info = manifest.get("frame_info")
    if not isinstance(info, list) or [e.get("frame_id") if isinstance(e, dict) else None
                                      for e in info] != [frame_id(i) for i in range(frames)]:
        return None
    files = dataset_files(frames)
    return files if all((folder / f).is_file() for f in files) else None


@dataclass(frozen=True)
class Sibling:
    """A whole copy of a data set in another experiment's folder: where, its manifest and
    its frame files (relative paths)."""

    folder: Path
    manifest: dict[str, Any]
    files: list[str]


def sibling_splits(base: Path, own: str, split: str,
                   accepts: Callable[[dict[str, Any]], bool]) -> Iterator[Sibling]:
    """Whole copies of ``split`` under ``base`` that another experiment than ``own`` holds
    and whose manifest ``accepts``, by experiment name (lazily: each is checked file by
    file only when the one before it was not used). A writer's temporary folder (at either
    level) or a folder without a readable manifest is never one."""
    if not base.is_dir():
        return
    for exp in sorted(base.iterdir()):
        folder = exp / split
        if exp.name == own or is_temp_name(exp.name) or not exp.is_dir():
            continue
        manifest = readable_manifest(folder / MANIFEST)
        if manifest is None or not accepts(manifest):
            continue
        files = complete_files(folder, manifest)
        if files is not None:
            yield Sibling(folder, manifest, files)


def link_from_sibling(base: Path, out: Path, accepts: Callable[[dict[str, Any]], bool]) -> Shared | None:
    """Make the data set ``out`` (``base/<experiment>/<split>``) from the first sibling
    copy of it (:func:`sibling_splits`) that stays unchanged and readable while it is
    linked, replacing what ``out`` held; None (``out`` untouched) where there is none, so
    the caller simulates."""
    for sibling in sibling_splits(base, out.parent.name, out.name, accepts):
        shared = _build(sibling, out)
        if shared is not None:
            return shared
    return None


def _build(sibling: Sibling, out: Path) -> Shared | None:
    """``out`` from ``sibling``'s manifest and files, built in a temporary folder beside
    ``out`` and renamed into place; None (nothing kept) where the sibling could not be
    used whole."""
    with writing(f"the data set {out}", out):
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out.parent, out.name)  # what a killed init left
        tmp = Path(tempfile.mkdtemp(prefix=temp_dir_prefix(out.name), dir=out.parent))
        try:
            counts = _fill(sibling, tmp)
            if counts is not None:
                replace_folder(tmp, out)
                return Shared(sibling.folder, *counts)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return None


def _fill(sibling: Sibling, tmp: Path) -> tuple[int, int] | None:
    """Copy the sibling's manifest and link (or copy) its files into ``tmp``:
    ``(linked, copied)``, or None where the sibling changed under us or cannot be read.

    A re-simulated sibling is a new folder (the writer renames a whole data set into
    place), so the same folder inode before and after, the manifest that was accepted and
    every file found mean that the files all came from the data set asked for. A full
    disk is raised (simulating would need the space too); any other error gives the
    sibling up, and simulating meets the error again if it is this folder's own."""
    src = sibling.folder
    for folder in FOLDERS:
        (tmp / SPLIT / folder).mkdir(parents=True)
    linked = copied = 0
    link = True
    try:
        before = os.stat(src).st_ino
        shutil.copy2(src / MANIFEST, tmp / MANIFEST)
        if readable_manifest(tmp / MANIFEST) != sibling.manifest:
            return None
        for rel in sibling.files:
            link = _link_or_copy(src / rel, tmp / rel, link)
            linked, copied = linked + link, copied + (not link)
        if os.stat(src).st_ino != before:
            return None
    except OSError as exc:
        if exc.errno in NO_SPACE:
            raise
        return None
    return linked, copied


def _link_or_copy(src: Path, dst: Path, link: bool) -> bool:
    """Hard-link ``src`` at ``dst``, or copy it where ``link`` is False or the file system
    refuses the link; whether it was linked (once refused, the caller copies the rest:
    another device or a file system without links refuses every file)."""
    if link:
        try:
            os.link(src, dst)
            return True
        except FileNotFoundError:
            raise  # the sibling lost the file: no copy would find it either
        except OSError:
            pass  # EXDEV, EPERM, ENOTSUP, EMLINK
    shutil.copy2(src, dst)
    return False
