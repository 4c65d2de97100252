"""Readers on damaged logs built here: chunk CRCs, out-of-order messages, ROS 1 bags without
their index, files named as logs that are none."""

from __future__ import annotations

import random
import struct
from pathlib import Path
from typing import Any

import _jsonmcap
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType

from scpipeline.ingest.readers import Message, NotALog, Problem, base, open_log

SIMPLE_MSG = "float64 stamp\nfloat64 x\n"
SIMPLE_TYPE = "scpipe_msgs/msg/Simple"

Written = list[tuple[str, int, dict[str, Any]]]


def _messages(n: int) -> Written:
    """``n`` steps of 20 ms: a state each step, a decision every fifth (same log time)."""
    out: Written = []
    for i in range(n):
        t = 1_000_000_000 + i * 20_000_000
        out.append(("/hv/state", t, {"stamp": t / 1e9, "x": 10.0 + i, "speed": 11.57}))
        if i % 5 == 0:
            out.append(("/av/decision", t, {"stamp": t / 1e9, "decision": "yield"}))
    return out


def write_mcap(path: Path, messages: Written, **kw: Any) -> Path:
    """:func:`_jsonmcap.write_mcap` with small chunks (2,000 bytes) unless told."""
    kw.setdefault("chunk_size", 2000)
    return _jsonmcap.write_mcap(path, messages, **kw)


def chunks(data: bytes) -> list[tuple[int, int]]:
    """(start, end) byte ranges of the top-level chunk records of an MCAP file."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            out.append((pos, pos + 9 + length))
        if opcode == 0x02:
            break
        pos += 9 + length
    return out


def chunk_times(path: Path) -> list[tuple[int, int]]:
    """(first, last) log time of each chunk, in file order (from the chunk index)."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    return [(c.message_start_time, c.message_end_time) for c in indexes]


def read_all(path: Path) -> tuple[list[Message], list[Problem]]:
    with open_log(path) as log:
        return list(log.messages()), list(log.problems)


def as_written(msgs: list[Message]) -> Written:
    return [(m.topic, m.log_time_ns, m.data) for m in msgs]


# ------------------------------------------------------------------------------ chunk CRCs


@pytest.mark.parametrize("indexed", [True, False])
def test_a_flipped_digit_in_an_uncompressed_chunk_leaves_that_chunk_out(
    tmp_path: Path, indexed: bool
) -> None:
    written = _messages(200)
    p = write_mcap(tmp_path / "s.mcap", written, compression=CompressionType.NONE)
    times = chunk_times(p)
    if not indexed:
        p = write_mcap(
            tmp_path / "s.mcap", written, compression=CompressionType.NONE, indexed=False
        )
    data = bytearray(p.read_bytes())
    ranges = chunks(bytes(data))
    assert len(ranges) >= 4
    s, e = ranges[2]
    at = data.index(b'"speed": 11.57', s)
    assert at < e
    data[at + len(b'"speed": ')] = ord("9")  # 11.57 m/s -> 91.57 m/s: still valid JSON
    p.write_bytes(bytes(data))
    msgs, problems = read_all(p)
    first, last = times[2]
    assert as_written(msgs) == [m for m in written if not first <= m[1] <= last]
    assert all(m.data.get("speed") != 91.57 for m in msgs)
    (problem,) = [pr for pr in problems if pr.location == f"s.mcap: chunk at byte {s}"]
    assert f"bytes {s}-{e} (uncompressed) fail the chunk's CRC" in problem.reason
    assert "messages (log time" in problem.reason and "are left out" in problem.reason


def test_flipped_bytes_in_a_zstd_chunk_leave_that_chunk_out(tmp_path: Path) -> None:
    written = _messages(400)
    p = write_mcap(tmp_path / "z.mcap", written, compression=CompressionType.ZSTD)
    times = chunk_times(p)
    data = bytearray(p.read_bytes())
    ranges = chunks(bytes(data))
    s, e = ranges[3]
    for k in range(16):
        data[s + 80 + k * ((e - s - 100) // 16)] ^= 0x5A
    p.write_bytes(bytes(data))
    msgs, problems = read_all(p)
    first, last = times[3]
    assert as_written(msgs) == [m for m in written if not first <= m[1] <= last]
    (problem,) = [pr for pr in problems if pr.location == f"z.mcap: chunk at byte {s}"]
    assert problem.reason.startswith(f"bytes {s}-{e} (zstd) ")
    assert "CRC" in problem.reason or "cannot be read" in problem.reason


def test_a_summary_that_fails_its_crc_is_not_trusted(tmp_path: Path) -> None:
    written = _messages(300)
    p = write_mcap(tmp_path / "s.mcap", written)
    data = bytearray(p.read_bytes())
    footer = len(data) - 8 - 29
    (pos,) = struct.unpack_from("<Q", data, footer + 9)  # the summary's start
    while data[pos] != 0x08:  # to its first chunk index record
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    data[pos + 9 + 1] ^= 0x01  # its chunk's first log time, off by 256 ns: still parses
    p.write_bytes(bytes(data))
    msgs, problems = read_all(p)
    assert as_written(msgs) == written  # read sequentially instead
    assert (
        Problem(
            "s.mcap: summary",
            "the summary fails its CRC (footer's summary_crc); reading the file sequentially",
        )
        in problems
    )


def test_an_intact_file_passes_its_crcs(tmp_path: Path) -> None:
    written = _messages(300)
    for compression in (CompressionType.NONE, CompressionType.ZSTD, CompressionType.LZ4):
        p = write_mcap(tmp_path / f"{compression.name}.mcap", written, compression=compression)
        msgs, problems = read_all(p)
        assert problems == [] and as_written(msgs) == written


# ------------------------------------------------------------------------------ log-time order


def _shuffled_within(written: Written, span_ns: int, seed: int) -> Written:
    """``written`` with its messages shuffled inside consecutive windows of ``span_ns``."""
    rng = random.Random(seed)
    out: Written = []
    i = 0
    while i < len(written):
        j = i
        while j < len(written) and written[j][1] < written[i][1] + span_ns:
            j += 1
        block = written[i:j]
        rng.shuffle(block)
        out += block
        i = j
    return out


def test_an_unindexed_file_out_of_order_within_seconds_comes_back_in_order(
    tmp_path: Path,
) -> None:
    written = _messages(1000)  # 20 s
    p = write_mcap(
        tmp_path / "u.mcap", _shuffled_within(written, 2_000_000_000, seed=1), indexed=False
    )
    msgs, problems = read_all(p)
    assert not [pr for pr in problems if "log time" in pr.location]
    times = [m.log_time_ns for m in msgs]
    assert times == sorted(times)
    key = lambda m: (m[1], m[0])  # noqa: E731 - ties of one log time: any order
    assert sorted(as_written(msgs), key=key) == sorted(written, key=key)


def test_a_message_later_than_the_window_is_left_out_and_reported(tmp_path: Path) -> None:
    written = _messages(1000)  # 20 s
    late = ("/hv/state", written[0][1] - 1, {"stamp": 0.999, "x": -1.0, "speed": 1.0})
    p = write_mcap(tmp_path / "late.mcap", [*written, late], indexed=False, chunk_size=1 << 20)
    msgs, problems = read_all(p)
    assert as_written(msgs) == [late, *written]  # the file is one chunk: sorted whole
    assert problems == []
    p = write_mcap(tmp_path / "late.mcap", [*written, late], indexed=False)
    msgs, problems = read_all(p)
    assert as_written(msgs) == written
    (problem,) = [pr for pr in problems if pr.location == "late.mcap: log time"]
    assert problem.reason.startswith("1 messages out of log-time order by more than")
    assert f"({base.WINDOW_S:g} s of log time" in problem.reason


def test_the_window_releases_in_order_and_counts_the_late() -> None:
    window: base.LogTimeWindow[str] = base.LogTimeWindow(span_s=1.0, max_items=3, max_bytes=100)
    got: list[tuple[int, str]] = []
    for t, item in ((5, "a"), (3, "b"), (5, "c"), (4, "d")):
        window.push(t * 10**9, item)
        got += window.ready()
    assert got == [(3 * 10**9, "b")]  # four held: the oldest goes
    window.push(1, "too late")
    window.push(int(7.5e9), "e")
    got += window.ready()
    got += window.drain()
    assert [i for _, i in got] == ["b", "d", "a", "c", "e"]
    assert window.late == 1


# ------------------------------------------------------------------------------ ROS 1 bags


def _simple_typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.EMPTY)
    ts.register(get_types_from_msg(SIMPLE_MSG, SIMPLE_TYPE))
    return ts


def write_bag(path: Path, n: int, compression: str) -> list[tuple[str, int, dict[str, float]]]:
    """A ROS 1 bag of ``n`` messages on two topics, in chunks of about 2 kB."""
    from rosbags.rosbag1 import Writer as Writer1

    ts = _simple_typestore()
    cls = ts.types[SIMPLE_TYPE]
    written = []
    w = Writer1(path)
    if compression != "none":
        w.set_compression(getattr(Writer1.CompressionFormat, compression.upper()))
    w.chunk_threshold = 2000
    with w:
        conns = {t: w.add_connection(t, SIMPLE_TYPE, typestore=ts) for t in ("/a", "/b")}
        for i in range(n):
            topic = "/a" if i % 3 else "/b"
            data = {"stamp": i * 0.01, "x": float(i)}
            w.write(conns[topic], 1000 + i, ts.serialize_ros1(cls(**data), SIMPLE_TYPE))
            written.append((topic, 1000 + i, data))
    return written


@pytest.mark.parametrize("compression", ["none", "lz4", "bz2"])
def test_a_ros1_bag_cut_in_half_keeps_what_is_left(tmp_path: Path, compression: str) -> None:
    full = tmp_path / "full.bag"
    written = write_bag(full, 600, compression)
    data = full.read_bytes()
    p = tmp_path / "cut.bag"
    p.write_bytes(data[: len(data) // 2])
    with open_log(p) as log:
        topics = log.topics()
        msgs = list(log.messages())
        problems = list(log.problems)
    got = [(m.topic, m.log_time_ns, m.data) for m in msgs]
    assert len(got) > 200 and got == written[: len(got)]  # a prefix, nothing invented
    assert sum(t.message_count or 0 for t in topics.values()) == len(got)
    (problem,) = problems
    assert problem.location == "cut.bag"
    assert problem.reason.startswith("cannot open the bag: ReaderError Bag index looks damaged")
    assert f"read without its index, record by record: {len(got)} messages on 2 connections" in (
        problem.reason
    )
    assert f"the file ends at byte {len(data) // 2} inside a record at byte" in problem.reason
    assert problem.reason.endswith("the rest of the recording is lost")


def test_an_unindexed_ros1_bag_is_read_whole(tmp_path: Path) -> None:
    p = tmp_path / "open.bag"
    written = write_bag(p, 300, "lz4")
    data = bytearray(p.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at : at + 8] = bytes(8)  # as a recorder leaves a bag it never closed
    p.write_bytes(bytes(data))
    msgs, problems = read_all(p)
    assert [(m.topic, m.log_time_ns, m.data) for m in msgs] == written
    (problem,) = problems
    assert "Bag is not indexed" in problem.reason
    assert "300 messages on 2 connections" in problem.reason
    assert "lost" not in problem.reason


# ------------------------------------------------------------------------------ not logs


@pytest.mark.parametrize("suffix", [".mcap", ".bag", ".db3"])
def test_files_named_as_logs_that_are_none_say_what_they_are(tmp_path: Path, suffix: str) -> None:
    empty = tmp_path / f"empty{suffix}"
    empty.write_bytes(b"")
    noise = tmp_path / f"noise{suffix}"
    noise.write_bytes(random.Random(3).randbytes(5000))
    with pytest.raises(NotALog) as err:
        open_log(empty)
    assert err.value.kind == "empty"
    assert err.value.problem is not None and err.value.problem.location == empty.name
    assert err.value.problem.reason.startswith("a zero-byte file named as ")
    assert f"({suffix}): nothing was recorded in it" in err.value.problem.reason
    with pytest.raises(NotALog) as err:
        open_log(noise)
    assert err.value.kind == "unknown"
    assert err.value.problem is not None
    assert err.value.problem.reason.startswith("5000 bytes of no known log format named as ")
    assert noise.read_bytes()[:4].hex(" ") in err.value.problem.reason
    other = tmp_path / "notes.txt"
    other.write_bytes(b"\x00\x01 not a log")
    with pytest.raises(NotALog) as err:
        open_log(other)
    assert err.value.problem is None  # named as nothing: skipped as before


# ------------------------------------------------------------------ decompression bombs

BOMB_ZEROS = 1_500_000_000  # 1.5 GB of zeros compress to about 46 kB in zstd
SPAWN = {"stamp": 0.0, "kind": "spawn", "session_id": "S9", "subject_id": "S9"}


def _zstd_zeros(prefix: bytes, zeros: int) -> bytes:
    """``prefix`` and ``zeros`` zero bytes as one zstd frame (its header gives the size),
    compressed a block at a time (never held uncompressed)."""
    import io

    import zstandard

    out = io.BytesIO()
    w = zstandard.ZstdCompressor().stream_writer(out, size=len(prefix) + zeros, closefd=False)
    w.write(prefix)
    block = bytes(1 << 24)
    for _ in range(zeros // len(block)):
        w.write(block)
    w.write(bytes(zeros % len(block)))
    w.flush(zstandard.FLUSH_FRAME)
    return out.getvalue()


@pytest.fixture(scope="module")
def bomb() -> tuple[bytes, int]:
    """One event record followed by 1.5 GB of zeros, zstd-compressed, and its size."""
    prefix = _jsonmcap.event_record(0, SPAWN)
    return _zstd_zeros(prefix, BOMB_ZEROS), len(prefix) + BOMB_ZEROS


@pytest.mark.parametrize("indexed", [True, False])
@pytest.mark.parametrize("lies", [False, True])
def test_a_chunk_declaring_gigabytes_of_zeros_is_left_out_unread(
    tmp_path: Path, bomb: tuple[bytes, int], indexed: bool, lies: bool
) -> None:
    """The chunk declares its 1.5 GB (over the limit: not decompressed), or lies that it
    holds 1 MiB (decompressed to that size, not further)."""
    data, size = bomb
    declared = 1 << 20 if lies else size
    path = _jsonmcap.write_one_chunk_mcap(tmp_path / "bomb.mcap", data, declared, indexed=indexed)
    assert path.stat().st_size < 50_000
    with open_log(path) as log:
        msgs = list(log.messages())
        problems = list(log.problems)
    chunk = [p for p in problems if "chunk at byte" in p.location]
    assert len(chunk) == 1, problems
    if lies:
        assert "decompresses to more than the 1,048,576 bytes it declares" in chunk[0].reason
        # No CRC to check: what precedes the declared size is salvaged.
        assert [m.data["kind"] for m in msgs] == ["spawn"]
    else:
        ((start, end),) = chunks(path.read_bytes())
        assert chunk[0].reason == (
            f"bytes {start}-{end} (zstd) declares {size:,} bytes uncompressed, more than the "
            "limit of 268,435,456 bytes: the chunk's messages (log time 0.000 s to 0.000 s) "
            "are left out"
        )
        assert msgs == []


def test_a_small_chunk_declaring_a_thousandfold_size_is_left_out(tmp_path: Path) -> None:
    """200 MB of zeros (under the size limit) from 6 kB: more than 1,000 times its bytes."""
    prefix = _jsonmcap.event_record(0, SPAWN)
    zeros = 200_000_000
    data = _zstd_zeros(prefix, zeros)
    path = _jsonmcap.write_one_chunk_mcap(tmp_path / "ratio.mcap", data, len(prefix) + zeros)
    with open_log(path) as log:
        assert list(log.messages()) == []
        (problem,) = log.problems
    assert f"from {len(data):,} bytes, more than 1,000 times as many" in problem.reason


#: Runs the command of its arguments (its stderr discarded) and writes the command's peak
#: RSS in KiB (``ru_maxrss``) to stderr, exiting with the command's status. The command is
#: started from this small process because ``ru_maxrss`` carries the starting process's
#: size over ``exec``: started from the test process, which may hold a gigabyte after the
#: tests it ran before, the figure was that process's, not the command's.
_PEAK_RSS = """
import os, subprocess, sys
proc = subprocess.Popen(sys.argv[1:], stderr=subprocess.DEVNULL)
_pid, status, usage = os.wait4(proc.pid, 0)
sys.stderr.write(str(usage.ru_maxrss))
sys.exit(os.waitstatus_to_exitcode(status))
"""


def test_ingest_of_a_decompression_bomb_is_one_line_in_bounded_memory(
    tmp_path: Path, bomb: tuple[bytes, int]
) -> None:
    """``scpipe ingest`` of the 46 kB file: exit status 1, one problem line naming the
    chunk, and a peak memory far below the 1.5 GB the chunk declares."""
    import subprocess
    import sys

    data, size = bomb
    path = _jsonmcap.write_one_chunk_mcap(tmp_path / "bomb.mcap", data, size)
    cmd = [sys.executable, "-m", "scpipeline.app.cli", "ingest", str(path)]
    cmd += ["--store", str(tmp_path / "store")]
    done = subprocess.run(
        [sys.executable, "-c", _PEAK_RSS, *cmd], capture_output=True, text=True, check=False
    )
    out = done.stdout
    assert done.returncode == 1, out
    lines = out.splitlines()
    assert lines[0].startswith(f"ingested  {path}: 0 episodes")
    problems = [ln for ln in lines[1:] if ln.startswith(f"{path}: ")]
    assert len(problems) == 1 and "more than the limit" in problems[0], out
    assert int(done.stderr) * 1024 < 1_000_000_000  # KiB on Linux
