"""TensorBoard event files: one run's text and scalars as the bytes of one event file.

A run is a folder holding one file, :data:`EVENT_FILE`, which :func:`write_run` replaces
whole on every sync (:mod:`alwork.study.tracking` rebuilds it from the database). The
file is a pure function of what it is given, wall times included, so a rewrite after a
new round starts with the old file's bytes: a TensorBoard that is watching the folder
reads on from where it stopped (it reopens the file by name at its offset) and sees
each step once.

The records are what TensorBoard's own writers produce (``tensorboard.summary.writer``,
which ``torch.utils.tensorboard`` wraps): a ``file_version`` event, text summaries for
the text plugin, and scalars as ``simple_value``, which TensorBoard stores as float32.
Written with TensorBoard's protobufs directly, without torch: the study's reading side
does not load it.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from alwork.fileio import atomic_write, writing

# Any name holding "tfevents" is read as an event file: one fixed name per run folder,
# so a rewrite replaces it instead of adding a second file of the same steps.
EVENT_FILE = "events.out.tfevents.0.alwork"
FILE_VERSION = "brain.Event:2"


@dataclass(frozen=True)
class Step:
    """One step of a run: its scalars (tag -> value) at ``step``, stamped ``wall_time``
    (seconds since the epoch)."""

    step: int
    wall_time: float
    values: Mapping[str, float]


def _text_summary(tag: str, text: str):
    from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
    from tensorboard.compat.proto.tensor_pb2 import TensorProto
    from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto
    from tensorboard.plugins.text.plugin_data_pb2 import TextPluginData

    meta = SummaryMetadata(plugin_data=SummaryMetadata.PluginData(
        plugin_name="text", content=TextPluginData(version=0).SerializeToString()))
    tensor = TensorProto(dtype="DT_STRING", string_val=[text.encode("utf-8")],
                         tensor_shape=TensorShapeProto(dim=[TensorShapeProto.Dim(size=1)]))
    return Summary.Value(tag=tag, metadata=meta, tensor=tensor)


def event_file(start: float, texts: Mapping[str, str], steps: Iterable[Step]) -> bytes:
    """The bytes of an event file: the file version and ``texts`` (tag -> Markdown, at
    step 0) stamped ``start`` (seconds since the epoch), then one event per step of
    ``steps`` in their order, its scalars sorted by tag (so a step's bytes depend on that
    step alone)."""
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.compat.proto.summary_pb2 import Summary
    from tensorboard.summary.writer.record_writer import RecordWriter

    buffer = io.BytesIO()
    records = RecordWriter(buffer)
    records.write(Event(wall_time=start, file_version=FILE_VERSION).SerializeToString())
    if texts:
        summary = Summary(value=[_text_summary(tag, text) for tag, text in texts.items()])
        records.write(Event(wall_time=start, step=0, summary=summary).SerializeToString())
    for s in steps:
        values = [Summary.Value(tag=tag, simple_value=float(v)) for tag, v in sorted(s.values.items())]
        records.write(Event(wall_time=s.wall_time, step=s.step, summary=Summary(value=values)).SerializeToString())
    return buffer.getvalue()


def write_run(folder: Path, data: bytes) -> Path:
    """Make ``data`` the event file of the run folder ``folder`` (created if missing),
    replacing the one it held in one rename; returns the file's path.

    Raises:
        AlworkError: the folder cannot be created or written (the path and the reason).
    """
    path = folder / EVENT_FILE
    with writing("a TensorBoard run folder", folder):
        folder.mkdir(parents=True, exist_ok=True)
    # The temporary file must not be named *tfevents*, or a watching TensorBoard would
    # read it as a second file of the same steps.
    atomic_write(path, data, temp_stem="alwork-events")
    return path
