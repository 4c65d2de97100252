"""Streaming readers for recorded logs: MCAP, ROS 1 bags, ROS 2 bags (directory or bare storage).

The format is detected from the content (magic bytes, XML root, CSV header), not from the
suffix. Every reader yields :class:`Message` objects lazily, in log-time order, with the
decoded message as plain Python (dicts, lists, numbers, strings). Damage never raises: each
damaged part is recorded as a :class:`Problem` in ``reader.problems`` and reading goes on (or
stops cleanly at the point of damage). The topics and fields of a study log are described in
data_schema/README.md. A file whose name says it is a log (``.mcap``, ``.bag``, ``.db3``)
but that is empty or of no known format raises :class:`NotALog` with a ``problem`` saying
what it is.

Typical use::

    with open_log(path) as log:
        for msg in log.messages({"/hv/state"}):
            ...
        for problem in log.problems:
            print(problem.location, problem.reason)

The rooms: :mod:`~scpipeline.ingest.readers.detect` (the kind of a path),
:mod:`~scpipeline.ingest.readers.base` (the records, the :class:`LogReader` protocol and the
readers' shared part), :mod:`~scpipeline.ingest.readers.mcap` (MCAP, with salvage of damaged
files), :mod:`~scpipeline.ingest.readers.rosbags` (ROS 1 bags, ``.db3`` storage and rosbag2
directories through rosbags), :mod:`~scpipeline.ingest.readers.ros1scan` (ROS 1 bags whose
index is lost, read record by record) and :mod:`~scpipeline.ingest.readers.ros2dir` (ROS 2
bag folders and their fallback). Here, :func:`open_log` picks the reader by the kind of the path.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from scpipeline.ingest.readers import rosbags
from scpipeline.ingest.readers.base import (
    LogReader,
    Message,
    NotALog,
    Problem,
    TopicInfo,
    to_plain,
)

# The package's ``detect`` is the function (the module of the same name stays importable as
# ``scpipeline.ingest.readers.detect`` through ``from ... import``).
from scpipeline.ingest.readers.detect import KINDS, detect
from scpipeline.ingest.readers.mcap import McapLogReader
from scpipeline.ingest.readers.ros2dir import Ros2DirReader
from scpipeline.ingest.readers.rosbags import RosbagsReader

__all__ = [
    "KINDS",
    "LogReader",
    "McapLogReader",
    "Message",
    "NotALog",
    "Problem",
    "Ros2DirReader",
    "RosbagsReader",
    "TopicInfo",
    "detect",
    "open_log",
    "to_plain",
]

#: The reader of each kind of log :func:`detect` recognises.
_READERS: dict[str, Callable[[Path], LogReader]] = {
    "mcap": McapLogReader,
    "ros1": lambda path: RosbagsReader(path, rosbags.ROS1_BAG),
    "db3": lambda path: RosbagsReader(path, rosbags.DB3_STORAGE),
    "ros2-dir": Ros2DirReader,
}

#: The formats a file's suffix claims, for the Problem of a file whose content is none.
_CLAIMED: dict[str, str] = {
    ".mcap": "an MCAP file",
    ".bag": "a ROS 1 bag",
    ".db3": "a rosbag2 sqlite3 storage file",
}

#: Why each other kind is not a log.
_NOT_LOGS: dict[str, str] = {
    "csv": "a CSV table (ratings/subjects/tracks), not a recorded log; ingest it as a table",
    "commonroad-xml": "a CommonRoad scenario (XML), not a recorded log",
    "empty": "the file is empty (0 bytes)",
    "unknown": "no known log format (MCAP, ROS 1 bag, rosbag2 directory or .db3) by content",
}


def open_log(path: Path) -> LogReader:
    """A reader for the log at ``path``, chosen by :func:`detect`; NotALog for other kinds."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(path)
    kind = detect(path)
    factory = _READERS.get(kind)
    if factory is None:
        raise NotALog(path, kind, _NOT_LOGS.get(kind, "not a recorded log"), _claimed(path, kind))
    return factory(path)


def _claimed(path: Path, kind: str) -> Problem | None:
    """The Problem of a file named as a log (:data:`_CLAIMED`) that is empty or of no known
    format, saying what it is; None for any other file."""
    claimed = _CLAIMED.get(path.suffix.lower()) if path.is_file() else None
    if claimed is None or kind not in ("empty", "unknown"):
        return None
    named = f"named as {claimed} ({path.suffix})"
    if kind == "empty":
        return Problem(path.name, f"a zero-byte file {named}: nothing was recorded in it")
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(16)
    return Problem(
        path.name,
        f"{size} bytes of no known log format {named}: not {claimed} (damaged or "
        f"mislabelled; the file starts with {head.hex(' ')})",
    )
