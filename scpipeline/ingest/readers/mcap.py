"""MCAP files: indexed reading through the summary, sequential reading, salvage of damage.

:class:`McapLogReader` reads through the summary's chunk index when it is complete, else the
file sequentially (:class:`~scpipeline.ingest.readers.base.LogTimeWindow` re-orders messages
by log time). Chunks in the common form (only messages on known channels, zstd/lz4/no
compression) are split by a fast path (:func:`_fast_chunk_messages`); every other chunk, and
every damaged record, goes through the mcap library, whose failures become
:class:`~scpipeline.ingest.readers.base.Problem` entries.

Every chunk's content is checked against its CRC (``uncompressed_crc``, when the writer
stored one): a chunk that fails it, or cannot be decompressed to be checked, gives none of
its messages, and a Problem names its byte range. A file cut short yields every message
complete before the cut (:func:`_salvage_cut_chunk`, :func:`_parse_records_tolerant`).

Decompression is bounded (:mod:`~scpipeline.ingest.readers.inflate`): a chunk's declared
uncompressed size is not believed beyond a limit, nor beyond a ratio to its compressed size
(a few kB declaring gigabytes of zeros), and a chunk is never decompressed past the size it
declares; such a chunk gives none of its messages, with a Problem naming its byte range, and
memory stays bounded whatever the file claims.

Channels are decoded by encoding: ``json``, ``cdr`` with ``ros2msg`` schemas (mcap_ros2)
and ``ros1`` with ``ros1msg`` schemas (mcap_ros1); other channels are listed, not decoded.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import io
import json
import operator
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from json import scanner as json_scanner
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, ChunkIndex, McapRecord, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import CRCValidationError, breakup_chunk
from mcap.summary import Summary

from scpipeline.ingest.readers import base, inflate
from scpipeline.ingest.readers.base import Message, Problem, TopicInfo
from scpipeline.ingest.readers.detect import MCAP_MAGIC

__all__ = ["McapLogReader"]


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


def _zstd_frame_size(data: bytes) -> int:
    """The content size a zstd frame's header gives (-1: none)."""
    import zstandard

    return int(zstandard.frame_content_size(data))


def _zstd_one_frame(data: bytes) -> bytes:
    """The first zstd frame of ``data``, decompressed (to the size its header gives)."""
    import zstandard

    return bytes(zstandard.ZstdDecompressor().decompress(data))


def _inflate(chunk: Chunk) -> bytes:
    """The chunk's records, decompressed to at most the size it declares, which is checked
    first (:mod:`~scpipeline.ingest.readers.inflate`); ``inflate.Inflate`` when it declares
    too much, decompresses to another size than it declares, or cannot be decompressed."""
    why = inflate.declared_too_large(chunk.compression, len(chunk.data), chunk.uncompressed_size)
    if why is not None:
        raise inflate.Inflate(why)
    if chunk.compression == "":
        return chunk.data
    if chunk.compression not in ("zstd", "lz4"):
        raise inflate.Inflate(f"unsupported compression {chunk.compression!r}")
    declared = chunk.uncompressed_size
    with contextlib.suppress(Exception):
        if chunk.compression == "zstd" and _zstd_frame_size(chunk.data) == declared:
            # One frame of the declared size (checked above): decompressed at once.
            return bytes(_zstd_one_frame(chunk.data))
    return inflate.exactly(chunk.compression, chunk.data, declared)


def _salvage_cut_chunk(body: bytes) -> list[McapRecord]:
    """Records from the complete part of a chunk record cut by the end of the file."""
    try:
        off = 8 + 8
        (declared,) = struct.unpack_from("<Q", body, off)
        off += 8 + 4
        (clen,) = struct.unpack_from("<I", body, off)
        off += 4
        compression = body[off : off + clen].decode()
        off += clen + 8
        return _parse_records_tolerant(inflate.partially(compression, body[off:], declared))
    except Exception:
        return []


_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, offsets start, summary CRC


def _summary_crc_fails(f: IO[bytes], size: int) -> bool:
    """Whether the summary section (from its start to the footer's CRC field) fails the
    footer's ``summary_crc``; False when the writer stored none (0)."""
    at = size - len(MCAP_MAGIC) - _FOOTER.size
    f.seek(at)
    opcode, _length, start, _offsets, crc = _FOOTER.unpack(f.read(_FOOTER.size))
    if opcode != Opcode.FOOTER or crc == 0 or not 0 < start <= at:
        return False
    f.seek(start)
    return zlib.crc32(f.read(at + _FOOTER.size - 4 - start)) != crc


_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length
_JSON = json.JSONDecoder()  # json.loads's own settings
# Its scanner (``JSONDecoder.scan_once``); typeshed types the context as the scanner class,
# of which a decoder is the documented duck type.
_SCAN_JSON = json_scanner.make_scanner(_JSON)  # type: ignore[arg-type]
_MESSAGE_HEADER = struct.Struct("<HIQ")  # channel id, sequence, log time (publish time follows)
_MESSAGE_FIXED = 22  # channel id, sequence, log time, publish time


def _known_record(
    opcode: int, body: bytes, channels: dict[int, Channel], schemas: dict[int, Schema]
) -> bool:
    """Whether ``body`` is a complete, well-formed Channel (or Schema) record whose id is
    already known: the mcap reading of the chunk would keep the known one
    (``setdefault``), so the record changes nothing and the fast path may pass over it."""
    stream = ReadDataStream(io.BytesIO(body))
    try:
        if opcode == Opcode.CHANNEL:
            known = Channel.read(stream).id in channels
        else:
            known = Schema.read(stream).id in schemas
    except Exception:
        return False
    return known and stream.count == len(body)


def _json_object(
    raw: bytes, scan: Callable[[str, int], tuple[Any, int]], decode: Callable[[str], Any]
) -> Any:
    """What ``json.loads(raw)`` gives for a message starting ``{`` in UTF-8, as MCAP's json
    encoding is, without finding the encoding first nor the whitespace around it: the C
    scanner (``scan``, ``JSONDecoder.scan_once``) reads the object; only a message it does
    not end (trailing whitespace, extra data, an error) goes through ``decode``
    (``JSONDecoder.decode``), which gives json.loads's own value or error."""
    text = raw.decode("utf-8", "surrogatepass")
    try:
        value, end = scan(text, 0)
    except Exception:
        return decode(text)
    return value if end == len(text) else decode(text)


def _fast_chunk_messages(
    chunk: Chunk,
    channels: dict[int, Channel],
    schemas: dict[int, Schema],
    wanted: Collection[str] | None,
    keep: dict[int, bool],
) -> list[tuple[int, int, bytes]] | None:
    """(log_time, channel id, data) of the wanted messages of a plain chunk, in file order.

    The common case only, with no side effect: a chunk holding anything else (a channel or
    schema record not already known from the summary, or not well formed, a message on an
    unknown channel, a record cut short, a short message, an undecompressable body, content
    that fails the chunk's CRC) gives None, and the caller reads it through mcap
    (``breakup_chunk``), which handles and reports every such case. (Writers put the channel
    and schema records in the first chunk: passing over known ones keeps it on this path.)
    """
    try:
        data = _inflate(chunk)
    except inflate.Inflate:
        return None
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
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
        elif opcode in special and not _known_record(opcode, data[start:off], channels, schemas):
            return None
    return out


class McapLogReader(base.BaseReader):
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
        self._metadata: dict[str, dict[str, str]] | None = None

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
                bad_crc = summary is not None and _summary_crc_fails(f, self._size)
        except Exception as exc:
            self._problem(
                f"{self.name}: summary",
                f"summary unreadable ({base.one_line(exc)}); reading the file sequentially",
            )
            return None
        if bad_crc:
            self._problem(
                f"{self.name}: summary",
                "the summary fails its CRC (footer's summary_crc); reading the file sequentially",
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
            for rec in (r for batch in self._scan() for r in batch):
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

    def _scan(self) -> Iterator[list[McapRecord]]:
        """The Schema, Channel and Message records of each top-level record (a chunk's all at
        once), in file order; damage -> Problem, and the scan stops at a cut."""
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
                if end > size:
                    yield self._cut_record(f, opcode, pos, length)
                    self._bytes_read = size
                    return
                if opcode == Opcode.FOOTER:
                    self._bytes_read = size
                    return
                if opcode in (Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA, Opcode.CHUNK):
                    yield self._top_record(opcode, f.read(length), pos, end)
                else:
                    f.seek(length, io.SEEK_CUR)
                pos = end

    def _top_record(self, opcode: int, body: bytes, pos: int, end: int) -> list[McapRecord]:
        """The records of one complete top-level record (bytes ``pos``..``end``)."""
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if opcode == Opcode.MESSAGE:
                return [McapMessage.read(stream, len(body))]
            if opcode == Opcode.CHANNEL:
                return [Channel.read(stream)]
            if opcode == Opcode.SCHEMA:
                return [Schema.read(stream)]
            return self._chunk_records(Chunk.read(stream), pos, end)
        except Exception as exc:
            what = _opcode_name(opcode)
            self._problem(f"{self.name}: {what} at byte {pos}", f"unreadable: {base.one_line(exc)}")
            return []

    def _cut_record(self, f: IO[bytes], opcode: int, pos: int, length: int) -> list[McapRecord]:
        """What the complete part of a record cut by the end of the file holds (the messages
        complete before the cut, for a chunk), with the Problem of the cut."""
        size = self._size
        what = _opcode_name(opcode)
        salvaged: list[McapRecord] = []
        extra = ""
        if opcode == Opcode.CHUNK:
            salvaged = _salvage_cut_chunk(f.read(size - pos - 9))
            n_msgs = sum(isinstance(r, McapMessage) for r in salvaged)
            extra = f"; {n_msgs} complete messages of it recovered" if n_msgs else ""
        self._problem(
            f"{self.name}: {what} at byte {pos}",
            f"truncated at byte {size}: file ends inside a {what} record "
            f"({length} bytes declared){extra}",
        )
        return salvaged

    def _chunk_records(self, chunk: Chunk, start: int, end: int) -> list[McapRecord]:
        """The records of the complete chunk record at bytes ``start``..``end``, its content
        checked against its CRC by mcap. A chunk that fails the check, or cannot be
        decompressed for it, gives no record: its bytes cannot be trusted. Verified content
        (or content the writer stored no CRC for) whose records are damaged gives the records
        before the damage."""
        size = chunk.uncompressed_size
        why = inflate.declared_too_large(chunk.compression, len(chunk.data), size)
        if why is not None:
            return self._bad_chunk(chunk, start, end, why)
        try:
            data = _inflate(chunk)
        except inflate.Inflate as exc:
            if chunk.uncompressed_crc != 0 or chunk.compression not in ("zstd", "lz4"):
                return self._bad_chunk(chunk, start, end, str(exc))
            # No CRC to check: the part that decompresses is salvaged.
            damage = str(exc)
            data = inflate.partially(chunk.compression, chunk.data, chunk.uncompressed_size)
        else:
            # Decompressed here (bounded), then read by mcap as an uncompressed chunk.
            plain = dataclasses.replace(chunk, compression="", data=data)
            try:
                return breakup_chunk(plain, validate_crc=True)
            except CRCValidationError as exc:
                why = (
                    f"fail the chunk's CRC (stored {exc.expected:#010x}, "
                    f"computed {exc.actual:#010x})"
                )
                return self._bad_chunk(chunk, start, end, why)
            except Exception as exc:
                damage = base.one_line(exc)
        salvaged = _parse_records_tolerant(data)
        n = sum(isinstance(r, McapMessage) for r in salvaged)
        self._problem(
            f"{self.name}: chunk at byte {start}",
            f"damaged chunk ({damage}); {n} messages recovered",
        )
        return salvaged

    def _bad_chunk(self, chunk: Chunk, start: int, end: int, why: str) -> list[McapRecord]:
        """No record of a chunk whose content cannot be trusted, and the Problem saying so."""
        t0, t1 = chunk.message_start_time / 1e9, chunk.message_end_time / 1e9
        self._problem(
            f"{self.name}: chunk at byte {start}",
            f"bytes {start}-{end} ({chunk.compression or 'uncompressed'}) {why}: the chunk's "
            f"messages (log time {t0:.3f} s to {t1:.3f} s) are left out",
        )
        return []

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
                fast = _fast_chunk_messages(chunk, channels, schemas, wanted, keep)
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
        start = ci.chunk_start_offset
        for rec in self._chunk_records(chunk, start, start + ci.chunk_length):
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
            self._problem(f"{self.name}: chunk at byte {pos}", f"unreadable: {base.one_line(exc)}")
            return None
        return chunk

    def _streamed(
        self,
        wanted: Collection[str] | None,
        channels: dict[int, Channel],
        schemas: dict[int, Schema],
    ) -> Iterator[tuple[int, int, bytes]]:
        """(log_time, channel id, data) by a sequential read, re-ordered by log time inside a
        bounded window (``base.LogTimeWindow``, which always spans the chunk being read; a
        message later than the window is left out and counted in a Problem); fills
        ``channels``/``schemas`` as records are met."""
        window: base.LogTimeWindow[McapMessage] = base.LogTimeWindow()
        for batch in self._scan():
            for rec in batch:
                if isinstance(rec, McapMessage):
                    ch_ = channels.get(rec.channel_id)
                    if ch_ is None:
                        self._problem(
                            f"{self.name}: channel {rec.channel_id}",
                            "messages before (or without) their channel record skipped",
                        )
                        continue
                    if wanted is None or ch_.topic in wanted:
                        window.push(rec.log_time, rec, len(rec.data))
                elif isinstance(rec, Channel):
                    channels.setdefault(rec.id, rec)
                elif isinstance(rec, Schema):
                    schemas.setdefault(rec.id, rec)
            for log_time, m in window.ready():
                yield log_time, m.channel_id, m.data
        for log_time, m in window.drain():
            yield log_time, m.channel_id, m.data
        if window.late:
            self._problem(f"{self.name}: log time", window.late_reason())

    # -- decoding ----------------------------------------------------------------------------

    def _make_decoder(self, channel: Channel, schema: Schema | None) -> base.Decoder | str:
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
                    dec: base.Decoder | None = self._ros2_factory.decoder_for(enc, schema)
            except Exception as exc:
                return f"cannot decode schema {sname} ({senc}): {base.one_line(exc)}"
            if dec is not None:
                return dec
        if enc == "ros1" and senc == "ros1msg":
            if self._ros1_factory is None:
                from mcap_ros1.decoder import DecoderFactory as Ros1Factory

                self._ros1_factory = Ros1Factory()
            try:
                dec = self._ros1_factory.decoder_for(enc, schema)
            except Exception as exc:
                return f"cannot decode schema {sname} ({senc}): {base.one_line(exc)}"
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
        decoders: dict[int, tuple[str, base.Decoder | str]] = {}
        trouble: dict[tuple[str, str], int] = {}
        loads = json.loads
        decode_json = _JSON.decode
        scan = _SCAN_JSON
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
                        # "{" then a NUL is UTF-16 to json.loads: it decodes that one itself.
                        utf8 = raw[:1] == b"{" and raw[1:2] != b"\x00"
                        plain = _json_object(raw, scan, decode_json) if utf8 else loads(raw)
                    except Exception as exc:
                        self._topic_trouble(trouble, topic, f"decode failed: {base.one_line(exc)}")
                        continue
                elif type(dec) is str:
                    self._topic_trouble(trouble, topic, dec)
                    continue
                else:
                    try:
                        plain = base.to_plain(dec(raw))  # type: ignore[operator]
                    except Exception as exc:
                        self._topic_trouble(trouble, topic, f"decode failed: {base.one_line(exc)}")
                        continue
                yield Message(topic, log_time, plain if type(plain) is dict else {"value": plain})
        finally:
            self._finish_trouble(trouble)

    # -- metadata records --------------------------------------------------------------------

    def metadata(self) -> dict[str, dict[str, str]]:
        """The file's metadata records, ``{name: {key: value}}`` (a later record of one name
        replaces an earlier one).

        Metadata records sit between the chunks, never inside one, so the top-level records
        are walked by their lengths (chunks are skipped, not read) up to the footer; a file
        cut short gives the records before the cut. An unreadable record is a Problem.
        """
        if self._metadata is not None:
            return self._metadata
        out: dict[str, dict[str, str]] = {}
        with self._path.open("rb") as f:
            pos = len(MCAP_MAGIC)
            while pos + _RECORD_HEADER.size <= self._size:
                f.seek(pos)
                opcode, length = _RECORD_HEADER.unpack(f.read(_RECORD_HEADER.size))
                end = pos + _RECORD_HEADER.size + length
                if opcode == Opcode.FOOTER:
                    break
                if end > self._size:
                    break  # cut short: messages() reports where
                if opcode == Opcode.METADATA:
                    try:
                        rec = Metadata.read(ReadDataStream(io.BytesIO(f.read(length))))
                    except Exception as exc:
                        self._problem(
                            f"{self.name}: metadata at byte {pos}",
                            f"unreadable metadata record ({base.one_line(exc)})",
                        )
                    else:
                        out[rec.name] = dict(rec.metadata)
                pos = end
        self._metadata = out
        return out
