"""Streaming readers for recorded logs: MCAP, ROS 1 bags, ROS 2 bags (directory or bare storage).

The format is detected from the content (magic bytes, XML root, CSV header), not from the
suffix. Every reader yields :class:`Message` objects lazily, in log-time order, with the
decoded message as plain Python (dicts, lists, numbers, strings). Damage never raises: each
damaged part is recorded as a :class:`Problem` in ``reader.problems`` and reading goes on (or
stops cleanly at the point of damage).

Typical use::

    with open_log(path) as log:
        for msg in log.messages({"/hv/state"}):
            ...
        for problem in log.problems:
            print(problem.location, problem.reason)
"""

from __future__ import annotations

import array
import bisect
import contextlib
import dataclasses
import heapq
import io
import json
import operator
import re
import struct
import xml.etree.ElementTree as ET
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol, Self

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, ChunkIndex, McapRecord, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk, get_chunk_data_stream
from mcap.summary import Summary

__all__ = [
    "KINDS",
    "LogReader",
    "McapLogReader",
    "Message",
    "NotALog",
    "Problem",
    "Ros1LogReader",
    "Ros2Db3Reader",
    "Ros2DirReader",
    "TopicInfo",
    "detect",
    "open_log",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0"
SQLITE_MAGIC = b"SQLite format 3\x00"

#: Every kind :func:`detect` can return.
KINDS = ("mcap", "ros1", "ros2-dir", "db3", "commonroad-xml", "csv", "empty", "unknown")

#: Streaming MCAP reads (no usable index) re-order messages inside this window.
_WINDOW_MESSAGES = 8192
_WINDOW_BYTES = 64 * 2**20
_HEAD_BYTES = 8192
_CSV_SEPARATORS = (",", ";", "\t")
_CSV_NAME = re.compile(r"^[\w .()\[\]/%°#:+\-'\"]{1,100}$")


# --------------------------------------------------------------------------------------------
# public types


@dataclass(frozen=True)
class Message:
    """One decoded message: ``data`` is plain Python (dicts, lists, numbers, strings)."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]


@dataclass(frozen=True)
class Problem:
    """A damaged or undecodable part of a log: where, and why (one line)."""

    location: str
    reason: str


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a log: its type name, message encoding and message count (None: unknown)."""

    type_name: str
    message_encoding: str
    message_count: int | None


class NotALog(Exception):
    """The path is not a recorded log (a CSV table, a CommonRoad scenario, empty, unknown)."""

    def __init__(self, path: Path, kind: str, reason: str) -> None:
        self.path = path
        self.kind = kind
        self.reason = reason
        super().__init__(f"{path}: not a recorded log ({kind}): {reason}")


class LogReader(Protocol):
    """What every reader offers; obtain one with :func:`open_log`."""

    @property
    def path(self) -> Path: ...

    @property
    def format(self) -> str: ...

    @property
    def problems(self) -> list[Problem]: ...

    @property
    def bytes_read(self) -> int: ...

    def topics(self) -> dict[str, TopicInfo]: ...

    def messages(self, topics: Collection[str] | None = None) -> Iterator[Message]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


# --------------------------------------------------------------------------------------------
# detection


def detect(path: Path) -> str:
    """The kind of ``path``, from its content: one of :data:`KINDS`."""
    path = Path(path)
    if path.is_dir():
        if (path / "metadata.yaml").is_file() or _storage_files(path):
            return "ros2-dir"
        return "unknown"
    try:
        size = path.stat().st_size
        if size == 0:
            return "empty"
        with path.open("rb") as f:
            head = f.read(_HEAD_BYTES)
    except OSError:
        return "unknown"
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(SQLITE_MAGIC):
        return "db3"
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text.startswith(b"<"):
        return "commonroad-xml" if _xml_root(path) == "commonRoad" else "unknown"
    if _looks_like_csv(head):
        return "csv"
    return "unknown"


def _xml_root(path: Path) -> str | None:
    """Local name of the root element, parsing only up to it; None if not XML."""
    try:
        for _event, elem in ET.iterparse(path, events=("start",)):
            return elem.tag.rsplit("}", 1)[-1]
    except (ET.ParseError, OSError, UnicodeDecodeError):
        return None
    return None


def _looks_like_csv(head: bytes) -> bool:
    if b"\x00" in head:
        return False
    try:
        text = head.decode("utf-8-sig")
    except UnicodeDecodeError:
        try:
            text = head.decode("latin-1")
        except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes everything
            return False
    lines = text.splitlines()
    if not lines:
        return False
    first = lines[0].strip()
    for sep in _CSV_SEPARATORS:
        names = [n.strip() for n in first.split(sep)]
        if len(names) >= 2 and all(_CSV_NAME.match(n) for n in names if n) and any(names):
            return True
    return False


def _storage_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir() if p.is_file() and p.suffix in (".mcap", ".db3"))


# --------------------------------------------------------------------------------------------
# conversion of decoded objects to plain Python

_PRIMITIVES: frozenset[type] = frozenset({int, float, str, bool, type(None)})
_FIELD_CACHE: dict[type, tuple[str, ...] | None] = {}


def _field_names(cls: type) -> tuple[str, ...] | None:
    if cls in _FIELD_CACHE:
        return _FIELD_CACHE[cls]
    names: tuple[str, ...] | None
    if dataclasses.is_dataclass(cls):
        names = tuple(f.name for f in dataclasses.fields(cls) if not f.name.startswith("_"))
    else:
        slots: Any = cls.__dict__.get("__slots__")
        if not slots:
            for klass in cls.__mro__[1:]:
                slots = klass.__dict__.get("__slots__")
                if slots:
                    break
        if isinstance(slots, str):
            slots = (slots,)
        names = tuple(s for s in slots if not s.startswith("_")) if slots else None
    _FIELD_CACHE[cls] = names
    return names


def to_plain(value: Any) -> Any:
    """A decoded ROS/JSON object as plain Python: messages -> dicts, arrays -> lists."""
    cls = type(value)
    if cls in _PRIMITIVES:
        return value
    if cls is list or cls is tuple:
        if not value:
            return []
        if type(value[0]) in _PRIMITIVES:
            return list(value)
        return [to_plain(v) for v in value]
    if cls is np.ndarray:
        return value.tolist()
    if cls is bytes or cls is bytearray or cls is memoryview:
        return list(value)
    if cls is dict:
        return {k: to_plain(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, array.array):
        return value.tolist()
    names = _field_names(cls)
    if names is None:
        return str(value)
    return {n: to_plain(getattr(value, n)) for n in names}


def _as_dict(value: Any) -> dict[str, Any]:
    return value if type(value) is dict else {"value": value}


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if len(text) > 200:
        text = text[:197] + "..."
    return f"{type(exc).__name__} {text}".strip()


# --------------------------------------------------------------------------------------------
# common reader machinery


class _Base:
    """Context manager, problems, per-topic trouble counts."""

    format = "unknown"

    def __init__(self, path: Path, problems: list[Problem] | None = None) -> None:
        self._path = Path(path)
        self._problems: list[Problem] = problems if problems is not None else []
        self._bytes_read = 0
        self._trouble_index: dict[tuple[str, str], int] = {}
        self._open_iterators: list[Iterator[Message]] = []

    @property
    def path(self) -> Path:
        return self._path

    @property
    def problems(self) -> list[Problem]:
        return self._problems

    @property
    def bytes_read(self) -> int:
        return self._bytes_read

    @property
    def name(self) -> str:
        return self._path.name

    def _problem(self, location: str, reason: str) -> None:
        problem = Problem(location, reason)
        if problem not in self._problems:
            self._problems.append(problem)

    def _topic_trouble(self, counts: dict[tuple[str, str], int], topic: str, reason: str) -> None:
        """Count a message of ``topic`` that cannot be decoded; one Problem per topic+reason."""
        key = (topic, reason)
        n = counts.get(key, 0)
        counts[key] = n + 1
        if n == 0 and key not in self._trouble_index:
            self._trouble_index[key] = len(self._problems)
            self._problems.append(Problem(f"{self.name}: topic {topic}", reason))

    def _finish_trouble(self, counts: dict[tuple[str, str], int]) -> None:
        for (topic, reason), n in counts.items():
            problem = Problem(f"{self.name}: topic {topic} ({n} messages)", reason)
            idx = self._trouble_index.get((topic, reason))
            if idx is not None and idx < len(self._problems):
                self._problems[idx] = problem
            else:
                self._problem(problem.location, problem.reason)

    def _track(self, it: Iterator[Message]) -> Iterator[Message]:
        self._open_iterators.append(it)
        return it

    def close(self) -> None:
        for it in self._open_iterators:
            close = getattr(it, "close", None)
            if close is not None:
                close()
        self._open_iterators.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# MCAP

_Decoder = Callable[[bytes], Any]


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown (opcode {opcode:#x})"


def _parse_records_tolerant(data: bytes) -> list[McapRecord]:
    """Schema/Channel/Message records of (partial) chunk content, up to the first cut record."""
    out: list[McapRecord] = []
    off, n = 0, len(data)
    while off + 9 <= n:
        opcode, length = struct.unpack_from("<BQ", data, off)
        start, end = off + 9, off + 9 + length
        if end > n:
            break
        if opcode in (Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA):
            stream = ReadDataStream(io.BytesIO(data[start:end]))
            try:
                if opcode == Opcode.MESSAGE:
                    out.append(McapMessage.read(stream, length))
                elif opcode == Opcode.CHANNEL:
                    out.append(Channel.read(stream))
                else:
                    out.append(Schema.read(stream))
            except Exception:
                break
        off = end
    return out


def _decompress_partial(compression: str, data: bytes) -> bytes:
    """As much of a cut or damaged compressed chunk as decompresses (never raises)."""
    if compression == "":
        return data
    out: list[bytes] = []
    try:
        if compression == "zstd":
            import zstandard

            dobj: Any = zstandard.ZstdDecompressor().decompressobj()
        elif compression == "lz4":
            import lz4.frame

            dobj = lz4.frame.LZ4FrameDecompressor()
        else:
            return b""
        step = 4096
        for i in range(0, len(data), step):
            out.append(bytes(dobj.decompress(data[i : i + step])))
    except Exception:
        pass
    return b"".join(out)


def _salvage_cut_chunk(body: bytes) -> list[McapRecord]:
    """Records from the complete part of a chunk record cut by the end of the file."""
    try:
        off = 8 + 8 + 8 + 4
        (clen,) = struct.unpack_from("<I", body, off)
        off += 4
        compression = body[off : off + clen].decode()
        off += clen + 8
        return _parse_records_tolerant(_decompress_partial(compression, body[off:]))
    except Exception:
        return []


_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEADER = struct.Struct("<HIQ")  # channel id, sequence, log time (publish time follows)
_MESSAGE_FIXED = 22  # channel id, sequence, log time, publish time


def _decompress_chunk(chunk: Chunk) -> bytes | None:
    """The chunk's records as ``mcap.stream_reader.get_chunk_data_stream`` decompresses them;
    None for a compression left to mcap (which raises what the slow path reports)."""
    if chunk.compression == "zstd":
        import zstandard

        return bytes(zstandard.decompress(chunk.data, chunk.uncompressed_size))
    if chunk.compression == "lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(chunk.data))
    if chunk.compression == "":
        return chunk.data
    return None


def _fast_chunk_messages(
    chunk: Chunk,
    channels: dict[int, Channel],
    wanted: Collection[str] | None,
    keep: dict[int, bool],
) -> list[tuple[int, int, bytes]] | None:
    """(log_time, channel id, data) of the wanted messages of a plain chunk, in file order.

    The common case only, with no side effect: a chunk holding anything else (channel or
    schema records, a message on an unknown channel, a record cut short, a short message,
    an undecompressable body) gives None, and the caller reads it through mcap
    (``breakup_chunk``), which handles and reports every such case.
    """
    try:
        data = _decompress_chunk(chunk)
    except Exception:
        return None
    if data is None:
        return None
    out: list[tuple[int, int, bytes]] = []
    append = out.append
    record_header = _RECORD_HEADER.unpack_from
    message_header = _MESSAGE_HEADER.unpack_from
    message = int(Opcode.MESSAGE)
    special = (int(Opcode.CHANNEL), int(Opcode.SCHEMA))
    n = len(data)
    off = 0
    while off < n:
        if off + 9 > n:
            return None
        opcode, length = record_header(data, off)
        start = off + 9
        off = start + length
        if off > n:
            return None
        if opcode == message:
            if length < _MESSAGE_FIXED:
                return None
            cid, _seq, log_time = message_header(data, start)
            ok = keep.get(cid)
            if ok is None:
                ch = channels.get(cid)
                if ch is None:
                    return None
                ok = keep[cid] = wanted is None or ch.topic in wanted
            if ok:
                append((log_time, cid, data[start + _MESSAGE_FIXED : off]))
        elif opcode in special:
            return None
    return out


class McapLogReader(_Base):
    """An MCAP file: json, ros2msg/cdr and ros1msg channels decoded; others listed only.

    Uses the summary/chunk index when it is complete, else reads the file sequentially
    (a bounded re-order window keeps log-time order). Truncated or damaged files yield every
    message that is complete before the damage, plus a Problem naming the byte offset.
    """

    format = "mcap"

    def __init__(self, path: Path, problems: list[Problem] | None = None) -> None:
        super().__init__(path, problems)
        self._size = self._path.stat().st_size
        self._summary_loaded = False
        self._summary: Summary | None = None
        self._topics: dict[str, TopicInfo] | None = None
        self._ros2_factory: Any = None
        self._ros1_factory: Any = None

    # -- summary ---------------------------------------------------------------------------

    def _get_summary(self) -> Summary | None:
        """The summary if usable for indexed reading of every message, else None."""
        if self._summary_loaded:
            return self._summary
        self._summary_loaded = True
        summary: Summary | None = None
        try:
            with self._path.open("rb") as f:
                f.seek(max(0, self._size - len(MCAP_MAGIC)))
                if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    self._problem(
                        f"{self.name}: end of file",
                        f"no closing magic (truncated at byte {self._size}?); "
                        "reading the file sequentially",
                    )
                    return None
                f.seek(0)
                summary = SeekingReader(f).get_summary()
        except Exception as exc:
            self._problem(
                f"{self.name}: summary",
                f"summary unreadable ({_one_line(exc)}); reading the file sequentially",
            )
            return None
        if summary is None or not summary.chunk_indexes:
            return None
        missing = {
            cid
            for ci in summary.chunk_indexes
            for cid in ci.message_index_offsets
            if cid not in summary.channels
        }
        missing_schemas = {
            ch.schema_id
            for ch in summary.channels.values()
            if ch.schema_id != 0 and ch.schema_id not in summary.schemas
        }
        stats = summary.statistics
        if missing or missing_schemas or not summary.channels:
            self._problem(
                f"{self.name}: summary",
                "summary incomplete (channels or schemas missing); reading the file sequentially",
            )
            return None
        if stats is not None and stats.chunk_count != len(summary.chunk_indexes):
            self._problem(
                f"{self.name}: summary",
                f"chunk index lists {len(summary.chunk_indexes)} of {stats.chunk_count} chunks; "
                "reading the file sequentially",
            )
            return None
        self._summary = summary
        return summary

    # -- topics ----------------------------------------------------------------------------

    def topics(self) -> dict[str, TopicInfo]:
        if self._topics is not None:
            return self._topics
        summary = self._get_summary()
        channels: dict[int, Channel]
        schemas: dict[int, Schema]
        counts: dict[int, int] | None
        if summary is not None:
            channels, schemas = summary.channels, summary.schemas
            stats = summary.statistics
            counts = dict(stats.channel_message_counts) if stats is not None else None
        else:
            channels, schemas, counts = {}, {}, {}
            for rec in self._scan():
                if isinstance(rec, McapMessage):
                    counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
        out: dict[str, TopicInfo] = {}
        for cid, ch in sorted(channels.items()):
            schema = schemas.get(ch.schema_id)
            n = None if counts is None else counts.get(cid, 0)
            prev = out.get(ch.topic)
            if prev is not None:
                n = None if n is None or prev.message_count is None else n + prev.message_count
            out[ch.topic] = TopicInfo(schema.name if schema else "", ch.message_encoding, n)
        self._topics = out
        return out

    # -- low-level record iteration ----------------------------------------------------------

    def _scan(self) -> Iterator[McapRecord]:
        """Schema, Channel and Message records in file order; damage -> Problem, stop."""
        name, size = self.name, self._size
        with self._path.open("rb") as f:
            pos = len(MCAP_MAGIC)
            f.seek(pos)
            while True:
                self._bytes_read = pos
                hdr = f.read(9)
                if len(hdr) < 9:
                    self._problem(
                        f"{name}: end of file",
                        f"truncated at byte {size}: no footer"
                        + (" (file ends between records)" if not hdr else ""),
                    )
                    return
                opcode, length = struct.unpack("<BQ", hdr)
                end = pos + 9 + length
                what = _opcode_name(opcode)
                if end > size:
                    if opcode == Opcode.CHUNK:
                        rest = f.read(size - pos - 9)
                        salvaged = _salvage_cut_chunk(rest)
                        yield from salvaged
                        n_msgs = sum(isinstance(r, McapMessage) for r in salvaged)
                        extra = f"; {n_msgs} complete messages of it recovered" if n_msgs else ""
                    else:
                        extra = ""
                    self._problem(
                        f"{name}: {what} at byte {pos}",
                        f"truncated at byte {size}: file ends inside a {what} record "
                        f"({length} bytes declared){extra}",
                    )
                    self._bytes_read = size
                    return
                if opcode == Opcode.FOOTER:
                    self._bytes_read = size
                    return
                if opcode in (Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA, Opcode.CHUNK):
                    body = f.read(length)
                    stream = ReadDataStream(io.BytesIO(body))
                    try:
                        if opcode == Opcode.MESSAGE:
                            yield McapMessage.read(stream, length)
                        elif opcode == Opcode.CHANNEL:
                            yield Channel.read(stream)
                        elif opcode == Opcode.SCHEMA:
                            yield Schema.read(stream)
                        else:
                            yield from self._chunk_records(Chunk.read(stream), pos)
                    except Exception as exc:
                        self._problem(
                            f"{name}: {what} at byte {pos}", f"unreadable: {_one_line(exc)}"
                        )
                else:
                    f.seek(length, io.SEEK_CUR)
                pos = end

    def _chunk_records(self, chunk: Chunk, pos: int) -> list[McapRecord]:
        try:
            return breakup_chunk(chunk)
        except Exception as exc:
            try:
                stream, _ = get_chunk_data_stream(chunk)
                data = stream.read(chunk.uncompressed_size)
            except Exception:
                data = _decompress_partial(chunk.compression, chunk.data)
            salvaged = _parse_records_tolerant(data)
            n = sum(isinstance(r, McapMessage) for r in salvaged)
            self._problem(
                f"{self.name}: chunk at byte {pos}",
                f"damaged chunk ({_one_line(exc)}); {n} messages recovered",
            )
            return salvaged

    def _indexed(
        self,
        summary: Summary,
        wanted: Collection[str] | None,
        channels: dict[int, Channel],
        schemas: dict[int, Schema],
    ) -> Iterator[tuple[int, int, bytes]]:
        """(log_time, channel id, data) via the chunk index, in log-time order.

        Fills ``channels``/``schemas`` as records are met. Messages are released once no later
        chunk can hold an earlier one (chunk-overlap bounded memory); ties keep file order.
        """
        channels.update(summary.channels)
        schemas.update(summary.schemas)
        chunk_indexes: list[ChunkIndex] = sorted(
            summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset)
        )
        # Sorted by log time, ties in arrival order (a stable sort keeps it so).
        pending: list[tuple[int, int, bytes]] = []
        keep: dict[int, bool] = {}  # channel id -> wanted (fast path cache)
        first = operator.itemgetter(0)
        done = 0
        with self._path.open("rb") as f:
            for ci in chunk_indexes:
                if wanted is not None and ci.message_index_offsets:
                    topics = {channels[c].topic for c in ci.message_index_offsets if c in channels}
                    if not topics & set(wanted):
                        done += ci.chunk_length
                        continue
                if pending and pending[0][0] <= ci.message_start_time:
                    cut = bisect.bisect_right(pending, ci.message_start_time, key=first)
                    ready, pending = pending[:cut], pending[cut:]
                    yield from ready
                    del ready
                chunk = self._read_chunk_at(f, ci)
                done += ci.chunk_length
                self._bytes_read = min(self._size, done)
                if chunk is None:
                    continue
                fast = _fast_chunk_messages(chunk, channels, wanted, keep)
                if fast is not None:
                    pending += fast
                else:
                    pending += self._slow_chunk_messages(chunk, ci, channels, schemas, wanted)
                    keep.clear()
                pending.sort(key=first)
        yield from pending
        self._bytes_read = self._size

    def _slow_chunk_messages(
        self,
        chunk: Chunk,
        ci: ChunkIndex,
        channels: dict[int, Channel],
        schemas: dict[int, Schema],
        wanted: Collection[str] | None,
    ) -> list[tuple[int, int, bytes]]:
        """Every record of the chunk in order (channels, schemas, damage) through mcap."""
        out: list[tuple[int, int, bytes]] = []
        for rec in self._chunk_records(chunk, ci.chunk_start_offset):
            if isinstance(rec, McapMessage):
                ch_ = channels.get(rec.channel_id)
                if ch_ is None:
                    self._problem(
                        f"{self.name}: chunk at byte {ci.chunk_start_offset}",
                        f"message on unknown channel id {rec.channel_id} skipped",
                    )
                    continue
                if wanted is not None and ch_.topic not in wanted:
                    continue
                out.append((rec.log_time, rec.channel_id, rec.data))
            elif isinstance(rec, Channel):
                channels.setdefault(rec.id, rec)
            elif isinstance(rec, Schema):
                schemas.setdefault(rec.id, rec)
        return out

    def _read_chunk_at(self, f: IO[bytes], ci: ChunkIndex) -> Chunk | None:
        pos = ci.chunk_start_offset
        try:
            f.seek(pos)
            hdr = f.read(9)
            if len(hdr) < 9:
                raise EOFError("chunk index points past the end of the file")
            opcode, length = struct.unpack("<BQ", hdr)
            if opcode != Opcode.CHUNK:
                raise ValueError(f"chunk index points at a {_opcode_name(opcode)} record")
            if pos + 9 + length > self._size:
                raise EOFError(f"truncated at byte {self._size}: file ends inside the chunk")
            chunk = Chunk.read(ReadDataStream(f))
        except Exception as exc:
            self._problem(f"{self.name}: chunk at byte {pos}", f"unreadable: {_one_line(exc)}")
            return None
        return chunk

    def _streamed(
        self,
        wanted: Collection[str] | None,
        channels: dict[int, Channel],
        schemas: dict[int, Schema],
    ) -> Iterator[tuple[int, int, bytes]]:
        """(log_time, channel id, data) by a sequential read, re-ordered by log time inside a
        bounded window; fills ``channels``/``schemas`` as records are met."""
        heap: list[tuple[int, int, McapMessage]] = []
        held = 0
        seq = 0
        last = -(2**63)
        late = 0

        def pop() -> tuple[int, int, bytes]:
            nonlocal held, last, late
            _, _, m = heapq.heappop(heap)
            held -= len(m.data)
            if m.log_time < last:
                late += 1
            else:
                last = m.log_time
            return m.log_time, m.channel_id, m.data

        for rec in self._scan():
            if isinstance(rec, McapMessage):
                ch_ = channels.get(rec.channel_id)
                if ch_ is None:
                    self._problem(
                        f"{self.name}: channel {rec.channel_id}",
                        "messages before (or without) their channel record skipped",
                    )
                    continue
                if wanted is not None and ch_.topic not in wanted:
                    continue
                heapq.heappush(heap, (rec.log_time, seq, rec))
                seq += 1
                held += len(rec.data)
                while len(heap) > _WINDOW_MESSAGES or held > _WINDOW_BYTES:
                    yield pop()
            elif isinstance(rec, Channel):
                channels.setdefault(rec.id, rec)
            elif isinstance(rec, Schema):
                schemas.setdefault(rec.id, rec)
        while heap:
            yield pop()
        if late:
            self._problem(
                f"{self.name}: log time",
                f"{late} messages out of log-time order beyond the re-order window",
            )

    # -- decoding ----------------------------------------------------------------------------

    def _make_decoder(self, channel: Channel, schema: Schema | None) -> _Decoder | str:
        enc = channel.message_encoding
        if enc == "json":
            return json.loads
        sname = schema.name if schema is not None else ""
        senc = schema.encoding if schema is not None else ""
        if enc == "cdr" and senc == "ros2msg":
            if self._ros2_factory is None:
                from mcap_ros2.decoder import DecoderFactory as Ros2Factory

                self._ros2_factory = Ros2Factory()
            try:
                with contextlib.redirect_stderr(io.StringIO()):  # the vendored parser prints
                    dec: _Decoder | None = self._ros2_factory.decoder_for(enc, schema)
            except Exception as exc:
                return f"cannot decode schema {sname} ({senc}): {_one_line(exc)}"
            if dec is not None:
                return dec
        if enc == "ros1" and senc == "ros1msg":
            if self._ros1_factory is None:
                from mcap_ros1.decoder import DecoderFactory as Ros1Factory

                self._ros1_factory = Ros1Factory()
            try:
                dec = self._ros1_factory.decoder_for(enc, schema)
            except Exception as exc:
                return f"cannot decode schema {sname} ({senc}): {_one_line(exc)}"
            if dec is not None:
                return dec
        detail = f" (schema {sname}, {senc})" if schema is not None else ""
        return f"no decoder for encoding {enc or '(none)'}{detail}"

    def messages(self, topics: Collection[str] | None = None) -> Iterator[Message]:
        return self._track(self._messages(topics))

    def _messages(self, topics: Collection[str] | None) -> Iterator[Message]:
        wanted = set(topics) if topics is not None else None
        summary = self._get_summary()
        channels: dict[int, Channel] = {}
        schemas: dict[int, Schema] = {}
        source = (
            self._indexed(summary, wanted, channels, schemas)
            if summary is not None
            else self._streamed(wanted, channels, schemas)
        )
        # channel id -> (topic, decoder or the reason there is none)
        decoders: dict[int, tuple[str, _Decoder | str]] = {}
        trouble: dict[tuple[str, str], int] = {}
        loads = json.loads
        try:
            for log_time, cid, raw in source:
                entry = decoders.get(cid)
                if entry is None:
                    channel = channels[cid]
                    dec_ = self._make_decoder(channel, schemas.get(channel.schema_id))
                    entry = decoders[cid] = (channel.topic, dec_)
                topic, dec = entry
                if dec is loads:
                    try:
                        plain = loads(raw)
                    except Exception as exc:
                        self._topic_trouble(trouble, topic, f"decode failed: {_one_line(exc)}")
                        continue
                elif type(dec) is str:
                    self._topic_trouble(trouble, topic, dec)
                    continue
                else:
                    try:
                        plain = to_plain(dec(raw))  # type: ignore[operator]
                    except Exception as exc:
                        self._topic_trouble(trouble, topic, f"decode failed: {_one_line(exc)}")
                        continue
                yield Message(topic, log_time, plain if type(plain) is dict else {"value": plain})
        finally:
            self._finish_trouble(trouble)


# --------------------------------------------------------------------------------------------
# rosbags-based readers (ROS 1 bags, ROS 2 sqlite3 storage and directories)


def _ros2_default_store_name(distro: str | None) -> str:
    from rosbags.typesys import Stores

    if distro:
        key = f"ros2_{distro.lower()}"
        if any(s.value == key for s in Stores):
            order = ["ros2_humble", "ros2_iron", "ros2_jazzy", "ros2_kilted", "ros2_lyrical"]
            if key in order:
                return key
    return "ros2_humble"


def _bind(deserialize: Callable[[bytes, str], Any], typename: str) -> _Decoder:
    return lambda raw: deserialize(raw, typename)


class _RosTypes:
    """Typestores for rosbags connections: the bag's own definitions, else a distro store."""

    def __init__(self, ros1: bool, distro: str | None = None) -> None:
        from rosbags.typesys import Stores, get_typestore

        self._ros1 = ros1
        self._own = get_typestore(Stores.EMPTY)
        self._default: Any = None
        self._default_name = "" if ros1 else _ros2_default_store_name(distro)
        self._cache: dict[tuple[str, str, str], _Decoder | str] = {}

    def _default_store(self) -> Any:
        if self._default is None:
            from rosbags.typesys import Stores, get_typestore

            self._default = get_typestore(Stores(self._default_name))
        return self._default

    def decoder(self, conn: Any) -> _Decoder | str:
        """A function raw bytes -> decoded object for the connection, or the reason why not."""
        from rosbags.interfaces import ConnectionExtRosbag2, MessageDefinitionFormat

        key = (conn.msgtype, conn.msgdef.data, getattr(conn.ext, "serialization_format", ""))
        if key in self._cache:
            return self._cache[key]
        result: _Decoder | str
        if isinstance(conn.ext, ConnectionExtRosbag2) and conn.ext.serialization_format != "cdr":
            result = f"no decoder for serialization format {conn.ext.serialization_format}"
        else:
            from rosbags.typesys.msg import normalize_msgtype

            typename = normalize_msgtype(conn.msgtype) if "/" in conn.msgtype else conn.msgtype
            fmt = conn.msgdef.format
            store: Any = None
            if fmt != MessageDefinitionFormat.NONE and conn.msgdef.data:
                try:
                    self._own.register(self._parse(conn.msgdef, typename))
                    store = self._own
                    if typename not in store.types:
                        raise KeyError(typename)
                except Exception as exc:
                    kind = (
                        "ros1msg"
                        if self._ros1
                        else ("ros2msg" if fmt == MessageDefinitionFormat.MSG else "ros2idl")
                    )
                    result = f"cannot decode schema {conn.msgtype} ({kind}): {_one_line(exc)}"
                    self._cache[key] = result
                    return result
            elif not self._ros1 and typename in self._default_store().types:
                store = self._default_store()
            if store is None:
                where = f" nor in the {self._default_name} typestore" if not self._ros1 else ""
                result = f"unknown type {conn.msgtype}: no definition in the bag{where}"
            else:
                result = _bind(
                    store.deserialize_ros1 if self._ros1 else store.deserialize_cdr, typename
                )

        self._cache[key] = result
        return result

    @property
    def default_name(self) -> str:
        return self._default_name

    def fallback(self, conn: Any) -> _Decoder | None:
        """The distro typestore's decoder when the bag's own definition is unusable."""
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys.msg import normalize_msgtype

        if self._ros1 or conn.msgdef.format == MessageDefinitionFormat.NONE:
            return None
        typename = normalize_msgtype(conn.msgtype) if "/" in conn.msgtype else conn.msgtype
        store = self._default_store()
        if typename not in store.types:
            return None
        return _bind(store.deserialize_cdr, typename)

    @staticmethod
    def _parse(msgdef: Any, typename: str) -> Any:
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        if msgdef.format == MessageDefinitionFormat.MSG:
            return get_types_from_msg(msgdef.data, typename)
        typs: dict[str, Any] = {}
        sep = "=" * 80 + "\n"
        if msgdef.data.startswith(f"{sep}IDL: "):
            for part in msgdef.data.split(sep)[1:]:
                _hdr, idl = part.split("\n", 1)
                typs.update(get_types_from_idl(idl))
        else:
            typs.update(get_types_from_idl(msgdef.data))
        return typs


def _rosbags_topics(connections: list[Any], fmt: str) -> dict[str, TopicInfo]:
    out: dict[str, TopicInfo] = {}
    for c in connections:
        enc = getattr(c.ext, "serialization_format", fmt)
        prev = out.get(c.topic)
        n = c.msgcount + (prev.message_count or 0 if prev else 0)
        out[c.topic] = TopicInfo(c.msgtype, enc, n)
    return out


class _RosbagsReader(_Base):
    """Shared decode loop over rosbags (connection, timestamp, rawdata) streams."""

    _ros1 = False

    def __init__(
        self, path: Path, problems: list[Problem] | None = None, distro: str | None = None
    ) -> None:
        super().__init__(path, problems)
        self._types = _RosTypes(self._ros1, distro)
        self._connections: list[Any] = []
        self._total_bytes = self._size_of(self._path)
        self._total_msgs = 0

    @staticmethod
    def _size_of(path: Path) -> int:
        if path.is_dir():
            return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
        return path.stat().st_size

    def topics(self) -> dict[str, TopicInfo]:
        return _rosbags_topics(self._connections, "ros1" if self._ros1 else "cdr")

    def _raw(self, conns: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
        raise NotImplementedError

    def messages(self, topics: Collection[str] | None = None) -> Iterator[Message]:
        return self._track(self._messages(topics))

    def _messages(self, topics: Collection[str] | None) -> Iterator[Message]:
        conns = [c for c in self._connections if topics is None or c.topic in topics]
        if not conns:
            return
        total = sum(c.msgcount for c in conns) or 1
        trouble: dict[tuple[str, str], int] = {}
        decoders: dict[int, _Decoder | str] = {}
        retried: set[int] = set()
        done = 0
        try:
            for conn, timestamp, raw in self._raw(conns):
                done += 1
                self._bytes_read = min(self._total_bytes, self._total_bytes * done // total)
                key = id(conn)
                dec = decoders.get(key)
                if dec is None:
                    dec = self._types.decoder(conn)
                    if type(dec) is str and (alt := self._types.fallback(conn)) is not None:
                        self._problem(
                            f"{self.name}: topic {conn.topic}",
                            f"{dec}; decoded with the {self._types.default_name} typestore",
                        )
                        dec = alt
                    decoders[key] = dec
                if type(dec) is str:
                    self._topic_trouble(trouble, conn.topic, dec)
                    continue
                try:
                    data = to_plain(dec(raw))  # type: ignore[operator]
                except Exception as exc:
                    alt = None if key in retried else self._types.fallback(conn)
                    retried.add(key)
                    try:
                        if alt is None:
                            raise
                        data = to_plain(alt(raw))
                    except Exception:
                        self._topic_trouble(trouble, conn.topic, f"decode failed: {_one_line(exc)}")
                        continue
                    self._problem(
                        f"{self.name}: topic {conn.topic}",
                        f"the definition of {conn.msgtype} stored in the bag does not match the "
                        f"data ({_one_line(exc)}); decoded with the "
                        f"{self._types.default_name} typestore",
                    )
                    decoders[key] = alt
                yield Message(conn.topic, timestamp, _as_dict(data))
            self._bytes_read = self._total_bytes
        except Exception as exc:
            self._problem(self.name, f"reading stopped: {_one_line(exc)}")
        finally:
            self._finish_trouble(trouble)


def _close_quietly(resource: Any) -> None:
    """Close a library reader at the end of reading: a failure to close loses nothing."""
    try:
        resource.close()
    except Exception:  # pragma: no cover - closing is best effort
        pass


class Ros1LogReader(_RosbagsReader):
    """A ROS 1 bag (v2.0; bz2/lz4 chunks), types built from the bag's own definitions."""

    format = "ros1"
    _ros1 = True

    def __init__(self, path: Path, problems: list[Problem] | None = None) -> None:
        super().__init__(path, problems)
        from rosbags.rosbag1 import Reader as Reader1

        self._reader: Any = None
        try:
            reader = Reader1(self._path)
            reader.open()
        except Exception as exc:
            self._problem(self.name, f"cannot open the bag: {_one_line(exc)}")
            return
        self._reader = reader
        self._connections = list(reader.connections)

    def _raw(self, conns: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
        assert self._reader is not None
        yield from self._reader.messages(connections=conns)

    def close(self) -> None:
        super().close()
        if self._reader is not None:
            reader, self._reader = self._reader, None
            _close_quietly(reader)


class Ros2Db3Reader(_RosbagsReader):
    """A bare rosbag2 sqlite3 storage file (.db3), opened read-only and immutable."""

    format = "db3"

    def __init__(
        self, path: Path, problems: list[Problem] | None = None, distro: str | None = None
    ) -> None:
        super().__init__(path, problems, distro)
        from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

        self._storage: Any = None
        try:
            storage = Sqlite3Reader(self._path)
            storage.open()
        except Exception as exc:
            self._problem(self.name, f"cannot open the sqlite3 storage: {_one_line(exc)}")
            return
        self._storage = storage
        self._connections = list(storage.connections)

    def _raw(self, conns: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
        assert self._storage is not None
        yield from self._storage.messages(conns)

    def close(self) -> None:
        super().close()
        if self._storage is not None:
            storage, self._storage = self._storage, None
            _close_quietly(storage)


class _Ros2DirRosbags(_RosbagsReader):
    """A rosbag2 directory through rosbags' DirectoryReader (used for sqlite3/compressed)."""

    format = "ros2-dir"

    def __init__(
        self, path: Path, problems: list[Problem] | None = None, distro: str | None = None
    ) -> None:
        super().__init__(path, problems, distro)
        from rosbags.rosbag2 import Reader as Reader2

        reader = Reader2(self._path)
        reader.open()  # errors propagate: Ros2DirReader falls back to bare storage files
        self._reader: Any = reader
        self._connections = list(reader.connections)

    def _raw(self, conns: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
        yield from self._reader.messages(connections=conns)

    def close(self) -> None:
        super().close()
        if self._reader is not None:
            reader, self._reader = self._reader, None
            _close_quietly(reader)


# --------------------------------------------------------------------------------------------
# ROS 2 bag directory


def _load_metadata(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """The ``rosbag2_bagfile_information`` mapping, or (None, reason)."""
    yaml_path = path / "metadata.yaml"
    if not yaml_path.is_file():
        return None, None
    try:
        from ruamel.yaml import YAML

        doc = YAML(typ="safe").load(yaml_path.read_text())
        info = doc["rosbag2_bagfile_information"]
        if not isinstance(info, dict):
            raise TypeError("rosbag2_bagfile_information is not a mapping")
        return info, None
    except Exception as exc:
        return None, f"metadata.yaml unreadable: {_one_line(exc)}"


class Ros2DirReader(_Base):
    """A rosbag2 directory (metadata.yaml + storage files), or a folder of storage files.

    MCAP storage files are read with :class:`McapLogReader` (mcap_ros2 decoder), sqlite3
    storage through rosbags' directory reader, falling back to the bare ``.db3`` files when
    the directory cannot be opened or yields no messages although metadata.yaml counts some
    (QoS mismatch). Split bags are merged in log-time order.
    """

    format = "ros2-dir"

    def __init__(self, path: Path, problems: list[Problem] | None = None) -> None:
        super().__init__(path, problems)
        meta, why = _load_metadata(self._path)
        if why:
            self._problem(f"{self.name}/metadata.yaml", why)
        self._meta = meta
        files: list[Path] = []
        if meta is not None:
            for rel in meta.get("relative_file_paths", []) or []:
                p = self._path / Path(str(rel)).name
                if p.is_file():
                    files.append(p)
                else:
                    self._problem(f"{self.name}/{Path(str(rel)).name}", "storage file missing")
        if not files:
            files = _storage_files(self._path)
        self._files = files
        self._distro: str | None = meta.get("ros_distro") if meta else None
        self._meta_counts: dict[str, int] = {}
        self._meta_types: dict[str, tuple[str, str]] = {}
        if meta is not None:
            for t in meta.get("topics_with_message_count", []) or []:
                try:
                    tm = t["topic_metadata"]
                    self._meta_counts[tm["name"]] = int(t.get("message_count", 0))
                    self._meta_types[tm["name"]] = (tm["type"], tm["serialization_format"])
                except (KeyError, TypeError, ValueError):
                    continue
        compression = str(meta.get("compression_mode", "") or "").lower() if meta else ""
        self._compressed = compression not in ("", "none")
        self._children: list[_Base] | None = None
        self._dir_reader: _Ros2DirRosbags | None = None
        self._dir_failed = False

    @property
    def bytes_read(self) -> int:
        n = self._bytes_read
        if self._dir_reader is not None:
            n += self._dir_reader.bytes_read
        for c in self._children or []:
            n += c.bytes_read
        return n

    def _bare(self) -> list[_Base]:
        if self._children is None:
            children: list[_Base] = []
            for f in self._files:
                kind = detect(f)
                try:
                    if kind == "mcap":
                        children.append(McapLogReader(f, self._problems))
                    elif kind == "db3":
                        children.append(Ros2Db3Reader(f, self._problems, self._distro))
                    else:
                        self._problem(f"{self.name}/{f.name}", f"storage file is {kind}")
                except Exception as exc:
                    self._problem(f"{self.name}/{f.name}", f"cannot open: {_one_line(exc)}")
            self._children = children
        return self._children

    def _use_rosbags_dir(self) -> bool:
        if self._meta is None or self._dir_failed:
            return False
        mcap_only = bool(self._files) and all(detect(f) == "mcap" for f in self._files)
        return self._compressed or not mcap_only

    def _rosbags_dir(self) -> _Ros2DirRosbags | None:
        if self._dir_reader is None and not self._dir_failed:
            try:
                self._dir_reader = _Ros2DirRosbags(self._path, self._problems, self._distro)
            except Exception as exc:
                self._dir_failed = True
                self._problem(
                    f"{self.name}/metadata.yaml",
                    f"rosbags cannot open the bag directory ({_one_line(exc)}); "
                    "reading the storage files bare",
                )
        return self._dir_reader

    def topics(self) -> dict[str, TopicInfo]:
        infos: list[dict[str, TopicInfo]] = []
        if self._use_rosbags_dir() and (d := self._rosbags_dir()) is not None:
            infos.append(d.topics())
        else:
            infos.extend(c.topics() for c in self._bare())  # type: ignore[attr-defined]
        out: dict[str, TopicInfo] = {}
        for info in infos:
            for name, ti in info.items():
                prev = out.get(name)
                if prev is None:
                    out[name] = ti
                else:
                    n = (
                        None
                        if prev.message_count is None or ti.message_count is None
                        else prev.message_count + ti.message_count
                    )
                    out[name] = TopicInfo(prev.type_name, prev.message_encoding, n)
        for name, ti in list(out.items()):
            if ti.message_count is None and name in self._meta_counts:
                out[name] = TopicInfo(ti.type_name, ti.message_encoding, self._meta_counts[name])
        for name, (typ, enc) in self._meta_types.items():
            if name not in out:
                out[name] = TopicInfo(typ, enc, self._meta_counts.get(name))
        return out

    def messages(self, topics: Collection[str] | None = None) -> Iterator[Message]:
        return self._track(self._messages(topics))

    def _merged_bare(self, topics: Collection[str] | None) -> Iterator[Message]:
        children = self._bare()
        its = [c.messages(topics) for c in children]  # type: ignore[attr-defined]
        if len(its) == 1:
            yield from its[0]
        else:
            yield from heapq.merge(*its, key=lambda m: m.log_time_ns)

    def _messages(self, topics: Collection[str] | None) -> Iterator[Message]:
        if self._use_rosbags_dir() and (d := self._rosbags_dir()) is not None:
            n = 0
            for msg in d.messages(topics):
                n += 1
                yield msg
            expected = sum(c for t, c in self._meta_counts.items() if topics is None or t in topics)
            if n > 0 or expected == 0:
                return
            self._problem(
                f"{self.name}/metadata.yaml",
                f"0 of {expected} messages matched through the directory (QoS or types in "
                "metadata.yaml differ from the storage); reading the storage files bare",
            )
        yield from self._merged_bare(topics)

    def close(self) -> None:
        super().close()
        if self._dir_reader is not None:
            self._dir_reader.close()
        for c in self._children or []:
            c.close()


# --------------------------------------------------------------------------------------------
# dispatch

_READERS: dict[str, Callable[[Path], LogReader]] = {
    "mcap": McapLogReader,
    "ros1": Ros1LogReader,
    "db3": Ros2Db3Reader,
    "ros2-dir": Ros2DirReader,
}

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
        raise NotALog(path, kind, _NOT_LOGS.get(kind, "not a recorded log"))
    return factory(path)
