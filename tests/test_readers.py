"""Readers on tiny logs written here with the libraries themselves (MCAP, ROS 1, ROS 2)."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path
from typing import Any

import _jsonmcap
import numpy as np
import pytest
from mcap.records import Chunk
from mcap.writer import CompressionType, Writer

from scpipeline.contract.logschema import DECISION, TOPICS, VEHICLE_STATE
from scpipeline.ingest.readers import (
    KINDS,
    Message,
    NotALog,
    Problem,
    TopicInfo,
    detect,
    open_log,
    to_plain,
)

SIMPLE_MSG = "float64 stamp\nfloat64 x\n"
SIMPLE_TYPE = "scpipe_msgs/msg/Simple"


def _state(i: int) -> dict[str, Any]:
    return {
        "stamp": i * 0.02,
        "x": 1.0 + i,
        "y": -2.0,
        "heading": 0.5,
        "speed": 3.0,
        "accel": 0.0,
    }


def _decision(i: int) -> dict[str, Any]:
    return {
        "stamp": i * 0.1,
        "algorithm": "sc",
        "decision": "yield",
        "accel_cmd": -1.5,
        "visibility": 0.25,
        "rule": "",
        "u_av": [1.0, 2.0, 3.0, 4.0],
        "u_hv": [0.5, 0.5, 0.5, 0.5],
    }


def write_json_mcap(
    path: Path,
    n: int = 20,
    *,
    chunked: bool = True,
    compression: CompressionType = CompressionType.ZSTD,
    chunk_size: int = 1024 * 1024,
) -> list[tuple[str, int, dict[str, Any]]]:
    """An MCAP with json channels of our schema; returns (topic, log_time, data) written."""
    written: list[tuple[str, int, dict[str, Any]]] = []
    with path.open("wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=compression, use_chunking=chunked)
        w.start(profile="", library="test")
        chans = {}
        for topic in ("/hv/state", "/av/decision"):
            mt = TOPICS[topic]
            sid = w.register_schema(mt.name, "jsonschema", json.dumps({"type": "object"}).encode())
            chans[topic] = w.register_channel(topic, "json", sid)
        for i in range(n):
            t = 1_000_000_000 + i * 20_000_000
            data = _state(i)
            w.add_message(chans["/hv/state"], t, json.dumps(data).encode(), t)
            written.append(("/hv/state", t, data))
            if i % 5 == 0:
                d = _decision(i)
                w.add_message(chans["/av/decision"], t + 1, json.dumps(d).encode(), t + 1)
                written.append(("/av/decision", t + 1, d))
        w.finish()
    return written


def _read_all(path: Path) -> tuple[list[Message], list[Problem]]:
    with open_log(path) as log:
        msgs = list(log.messages())
        return msgs, list(log.problems)


# ------------------------------------------------------------------------------------------
# MCAP


def test_mcap_json_roundtrip(tmp_path: Path) -> None:
    p = tmp_path / "session.mcap"
    written = write_json_mcap(p, n=20)
    assert detect(p) == "mcap"
    with open_log(p) as log:
        assert log.format == "mcap"
        topics = log.topics()
        assert topics["/hv/state"] == TopicInfo("VehicleState", "json", 20)
        assert topics["/av/decision"] == TopicInfo("Decision", "json", 4)
        msgs = list(log.messages())
        assert log.problems == []
        assert log.bytes_read == p.stat().st_size
    assert [(m.topic, m.log_time_ns, m.data) for m in msgs] == written
    assert set(msgs[0].data) == set(VEHICLE_STATE.field_names())
    dec = next(m for m in msgs if m.topic == "/av/decision")
    assert set(dec.data) == set(DECISION.field_names())
    assert dec.data["u_av"] == [1.0, 2.0, 3.0, 4.0]


def test_mcap_chunk_with_known_channel_records_is_split_without_the_library(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Writers put the schema and channel records in the first chunk; those the summary
    already holds change nothing, so that chunk is split by the fast path too, into the
    same messages."""
    from mcap.stream_reader import breakup_chunk

    from scpipeline.ingest.readers import mcap as mcap_reader

    p = tmp_path / "s.mcap"
    written = write_json_mcap(p, n=30, chunk_size=200)
    with open_log(p) as log:
        assert [(m.topic, m.log_time_ns, m.data) for m in log.messages()] == written
    by_library: list[Chunk] = []

    def spy(chunk: Chunk, validate_crc: bool = False) -> list[Any]:
        by_library.append(chunk)
        return breakup_chunk(chunk, validate_crc)

    monkeypatch.setattr(mcap_reader, "breakup_chunk", spy)
    msgs, problems = _read_all(p)
    assert [(m.topic, m.log_time_ns, m.data) for m in msgs] == written
    assert problems == [] and by_library == []


def test_mcap_topic_filter_and_order(tmp_path: Path) -> None:
    p = tmp_path / "s.mcap"
    write_json_mcap(p, n=30, chunk_size=200)  # many small chunks
    with open_log(p) as log:
        only = list(log.messages({"/av/decision"}))
        both = list(log.messages())
    assert len(only) == 6 and {m.topic for m in only} == {"/av/decision"}
    times = [m.log_time_ns for m in both]
    assert times == sorted(times) and len(both) == 36


def test_mcap_ros2_writer_roundtrip(tmp_path: Path) -> None:
    from mcap_ros2.writer import Writer as Ros2Writer

    p = tmp_path / "ros2.mcap"
    with p.open("wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef(VEHICLE_STATE.ros2_name, VEHICLE_STATE.msg_definition())
        dschema = w.register_msgdef(DECISION.ros2_name, DECISION.msg_definition())
        for i in range(10):
            w.write_message("/hv/state", schema, _state(i), log_time=100 + i)
        w.write_message("/av/decision", dschema, _decision(0), log_time=200)
        w.finish()
    with open_log(p) as log:
        t = log.topics()
        assert t["/hv/state"] == TopicInfo("scpipe_msgs/msg/VehicleState", "cdr", 10)
        msgs = list(log.messages())
        assert log.problems == []
    assert len(msgs) == 11
    assert msgs[3].data == _state(3) and msgs[3].log_time_ns == 103
    assert msgs[-1].data["u_av"] == [1.0, 2.0, 3.0, 4.0]
    assert msgs[-1].data["decision"] == "yield"


def test_mcap_renamed_bag_is_still_mcap(tmp_path: Path) -> None:
    p = tmp_path / "session.mcap"
    write_json_mcap(p, n=5)
    q = tmp_path / "looks_like_ros1.bag"
    shutil.copy(p, q)
    assert detect(q) == "mcap"
    msgs, problems = _read_all(q)
    assert len(msgs) == 6 and problems == []


def test_mcap_unknown_encoding_gives_one_problem_per_topic(tmp_path: Path) -> None:
    p = _jsonmcap.write_raw_mcap(
        tmp_path / "mixed.mcap",
        {
            "/hv/state": ("VehicleState", "jsonschema", b"{}", "json"),
            "/pb": ("foo.Bar", "protobuf", b"\x00\x01", "protobuf"),
        },
        [
            m
            for i in range(4)
            for m in (("/hv/state", i, json.dumps(_state(i)).encode()), ("/pb", i, b"\x08\x01"))
        ],
    )
    with open_log(p) as log:
        assert set(log.topics()) == {"/hv/state", "/pb"}
        msgs = list(log.messages())
        problems = list(log.problems)
    assert [m.topic for m in msgs] == ["/hv/state"] * 4
    assert len(problems) == 1
    assert problems[0].location.endswith("topic /pb (4 messages)")
    assert "no decoder for encoding protobuf" in problems[0].reason


def test_mcap_json_messages_read_as_json_loads_reads_them(tmp_path: Path) -> None:
    """Whatever the bytes around or inside the object (whitespace, extra data, NaN, a lone
    surrogate, a non-object), a json message gives json.loads's value, or its error."""
    raws = [
        b'{"stamp": 0.5, "x": [1, 2.5e3, null], "s": "\\u00e9"}',
        b'{"stamp": 1.0}  \n',
        b' \t{"stamp": 2.0}',
        b'{"stamp": 3.0} {"stamp": 4.0}',
        b'{"stamp": NaN, "y": -Infinity}',
        b'{"s": "\\ud800"}',
        '{"s": "\u00e9t\u00e9"}'.encode(),
        b'{"stamp": 5.0',
        b"[1, 2]",
        b"7",
        b"{}",
    ]
    p = _jsonmcap.write_raw_mcap(
        tmp_path / "raw.mcap",
        {"/x": ("X", "jsonschema", b"{}", "json")},
        [("/x", i, raw) for i, raw in enumerate(raws)],
    )
    msgs, problems = _read_all(p)
    expected, failed = [], []
    for raw in raws:
        try:
            value = json.loads(raw)
        except ValueError as exc:
            failed.append(f"decode failed: {type(exc).__name__} {exc}")
            continue
        expected.append(value if isinstance(value, dict) else {"value": value})
    assert [repr(m.data) for m in msgs] == [repr(v) for v in expected]
    assert len(failed) == 2
    assert sorted(pr.reason for pr in problems) == sorted(failed)
    assert all(pr.location.endswith("topic /x (1 messages)") for pr in problems)


def test_mcap_bad_ros2_schema_is_a_topic_problem(tmp_path: Path) -> None:
    cdr = b"\x00\x01\x00\x00"
    p = _jsonmcap.write_raw_mcap(
        tmp_path / "bad.mcap",
        {
            "/good": ("std_msgs/msg/Float64", "ros2msg", b"float64 data\n", "cdr"),
            "/bad": ("x/srv/Y_Event", "ros2msg", b"int64 a\n---\nint64 b\n", "cdr"),
        },
        [
            m
            for i in range(3)
            for m in (("/good", i, cdr + struct.pack("<d", float(i))), ("/bad", i, cdr + bytes(16)))
        ],
    )
    msgs, problems = _read_all(p)
    assert [m.data for m in msgs] == [{"data": 0.0}, {"data": 1.0}, {"data": 2.0}]
    assert len(problems) == 1 and "topic /bad (3 messages)" in problems[0].location
    assert problems[0].reason.startswith("cannot decode schema x/srv/Y_Event (ros2msg)")


def _record_ends(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of the top-level records of an MCAP file."""
    out = []
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((opcode, pos, pos + 9 + length))
        pos += 9 + length
        if opcode == 0x02:
            break
    return out


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.5, 0.77, 0.95, 0.999])
def test_truncated_unchunked_mcap(tmp_path: Path, fraction: float) -> None:
    full = tmp_path / "full.mcap"
    written = write_json_mcap(full, n=40, chunked=False)
    data = full.read_bytes()
    cut = max(9, int(len(data) * fraction))
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:cut])
    complete = sum(1 for op, _s, e in _record_ends(data) if op == 0x05 and e <= cut)
    msgs, problems = _read_all(p)
    assert len(msgs) == complete
    assert [(m.topic, m.log_time_ns, m.data) for m in msgs] == written[:complete]
    assert any(f"truncated at byte {cut}" in pr.reason for pr in problems), problems


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.ZSTD])
@pytest.mark.parametrize("fraction", [0.1, 0.4, 0.66, 0.9])
def test_truncated_chunked_mcap(
    tmp_path: Path, compression: CompressionType, fraction: float
) -> None:
    full = tmp_path / "full.mcap"
    written = write_json_mcap(full, n=200, chunk_size=2000, compression=compression)
    data = full.read_bytes()
    cut = int(len(data) * fraction)
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:cut])
    # messages in chunks that end before the cut must all come back
    with full.open("rb") as f:
        from mcap.reader import make_reader

        summary = make_reader(f).get_summary()
    assert summary is not None
    done_chunks = [c for c in summary.chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut]
    last_time = max((c.message_end_time for c in done_chunks), default=-1)
    must = sum(1 for _t, lt, _d in written if lt <= last_time)
    msgs, problems = _read_all(p)
    got = [(m.topic, m.log_time_ns, m.data) for m in msgs]
    assert len(got) >= must
    assert got == written[: len(got)]  # a prefix, nothing invented
    assert any(f"truncated at byte {cut}" in pr.reason for pr in problems), problems
    if compression == CompressionType.NONE and fraction > 0.2:
        assert len(got) > must  # the complete messages of the cut chunk are recovered


def test_damaged_chunk_in_the_middle(tmp_path: Path) -> None:
    p = tmp_path / "d.mcap"
    written = write_json_mcap(p, n=200, chunk_size=2000, compression=CompressionType.ZSTD)
    data = bytearray(p.read_bytes())
    chunks = [(s, e) for op, s, e in _record_ends(bytes(data)) if op == 0x06]
    assert len(chunks) >= 4
    s, e = chunks[2]
    mid = (s + e) // 2
    data[mid : mid + 40] = b"\xff" * 40  # corrupt the compressed payload
    p.write_bytes(bytes(data))
    msgs, problems = _read_all(p)
    assert any(f"chunk at byte {s}" in pr.location for pr in problems), problems
    assert 0 < len(msgs) < len(written)
    # everything outside the damaged chunk is there
    lost = {(t, lt) for t, lt, _d in written} - {(m.topic, m.log_time_ns) for m in msgs}
    assert lost and len(lost) < len(written) // 2


def test_summary_without_channels_falls_back(tmp_path: Path) -> None:
    """Like TenMessages-ch-chx-mx: chunk index present, channels missing from the summary."""
    p = tmp_path / "s.mcap"
    with p.open("wb") as f:
        w = Writer(f, repeat_channels=False, repeat_schemas=False, use_statistics=False)
        w.start()
        sid = w.register_schema("VehicleState", "jsonschema", b"{}")
        cid = w.register_channel("/hv/state", "json", sid)
        for i in range(10):
            w.add_message(cid, i, json.dumps(_state(i)).encode(), i)
        w.finish()
    with open_log(p) as log:
        assert log.topics()["/hv/state"].message_count == 10
        assert len(list(log.messages())) == 10


def test_chunk_header_parse_helper_matches_library(tmp_path: Path) -> None:
    """Sanity: the chunk record layout used for salvage matches mcap's Chunk record."""
    p = tmp_path / "c.mcap"
    write_json_mcap(p, n=3, compression=CompressionType.NONE)
    data = p.read_bytes()
    (s, _e) = next((s, e) for op, s, e in _record_ends(data) if op == 0x06)
    from io import BytesIO

    from mcap.data_stream import ReadDataStream

    chunk = Chunk.read(ReadDataStream(BytesIO(data[s + 9 :])))
    assert chunk.compression == ""


# ------------------------------------------------------------------------------------------
# ROS 1 and ROS 2 through rosbags writers


def _simple_typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.EMPTY)
    ts.register(get_types_from_msg(SIMPLE_MSG, SIMPLE_TYPE))
    return ts


def test_ros1_bag_roundtrip(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer as Writer1

    ts = _simple_typestore()
    cls = ts.types[SIMPLE_TYPE]
    p = tmp_path / "s.bag"
    with Writer1(p) as w:
        c1 = w.add_connection("/hv/state", SIMPLE_TYPE, typestore=ts)
        c2 = w.add_connection("/av/state", SIMPLE_TYPE, typestore=ts)
        for i in range(7):
            w.write(
                c1, 1000 + 2 * i, ts.serialize_ros1(cls(stamp=i * 0.1, x=float(i)), SIMPLE_TYPE)
            )
            w.write(c2, 1001 + 2 * i, ts.serialize_ros1(cls(stamp=i * 0.1, x=-i), SIMPLE_TYPE))
    assert detect(p) == "ros1"
    with open_log(p) as log:
        assert log.format == "ros1"
        assert log.topics()["/hv/state"] == TopicInfo(SIMPLE_TYPE, "ros1", 7)
        msgs = list(log.messages())
        assert log.problems == []
        assert log.bytes_read == p.stat().st_size
        assert [m.data for m in log.messages({"/av/state"})][2] == {"stamp": 0.2, "x": -2.0}
    assert len(msgs) == 14
    assert [m.log_time_ns for m in msgs] == sorted(m.log_time_ns for m in msgs)
    assert msgs[0] == Message("/hv/state", 1000, {"stamp": 0.0, "x": 0.0})


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bag_roundtrip(tmp_path: Path, storage: str) -> None:
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    ts = _simple_typestore()
    cls = ts.types[SIMPLE_TYPE]
    bag = tmp_path / "bag"
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    with Writer2(bag, version=9, storage_plugin=plugin) as w:
        conn = w.add_connection("/hv/state", SIMPLE_TYPE, typestore=ts)
        for i in range(12):
            w.write(conn, 5000 + i, ts.serialize_cdr(cls(stamp=i * 0.02, x=2.0 * i), SIMPLE_TYPE))
    assert detect(bag) == "ros2-dir"
    with open_log(bag) as log:
        assert log.topics()["/hv/state"].message_count == 12
        msgs = list(log.messages())
        assert log.problems == []
    assert len(msgs) == 12
    assert msgs[5] == Message("/hv/state", 5005, {"stamp": 0.1, "x": 10.0})
    # the bare storage file reads the same
    (storage_file,) = [p for p in bag.iterdir() if p.suffix in (".db3", ".mcap")]
    assert detect(storage_file) == ("db3" if storage == "sqlite3" else "mcap")
    bare, problems = _read_all(storage_file)
    assert problems == [] and [m.data for m in bare] == [m.data for m in msgs]


# ------------------------------------------------------------------------------------------
# detection and non-logs


def test_detect_kinds(tmp_path: Path) -> None:
    (tmp_path / "empty.bag").write_bytes(b"")
    (tmp_path / "garbage.mcap").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "ratings.txt").write_text("subject_id;item;score\nS01;1;4\n")
    (tmp_path / "tabs.dat").write_text("a\tb\tc\n1\t2\t3\n")
    (tmp_path / "scen.xml").write_text(
        '<?xml version="1.0"?>\n<!-- c -->\n<commonRoad timeStepSize="0.1"><x/></commonRoad>'
    )
    (tmp_path / "map.osm").write_text('<?xml version="1.0"?><osm version="0.6"></osm>')
    (tmp_path / "fake.db3").write_bytes(b"SQLite format 3\x00" + b"\x00" * 100)
    (tmp_path / "old.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 10)
    (tmp_path / "folder").mkdir()
    expected = {
        "empty.bag": "empty",
        "garbage.mcap": "unknown",
        "ratings.txt": "csv",
        "tabs.dat": "csv",
        "scen.xml": "commonroad-xml",
        "map.osm": "unknown",
        "fake.db3": "db3",
        "old.bag": "ros1",
        "folder": "unknown",
    }
    for name, kind in expected.items():
        assert detect(tmp_path / name) == kind, name
        assert kind in KINDS


@pytest.mark.parametrize(
    ("name", "content", "kind"),
    [
        ("garbage.bin", bytes(range(256)) * 4, "unknown"),
        ("empty.mcap", b"", "empty"),
        ("t.csv", b"a,b\n1,2\n", "csv"),
        ("s.xml", b"<commonRoad></commonRoad>", "commonroad-xml"),
    ],
)
def test_not_a_log(tmp_path: Path, name: str, content: bytes, kind: str) -> None:
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(NotALog) as err:
        open_log(p)
    assert err.value.kind == kind and err.value.path == p
    assert kind in str(err.value)


def test_damaged_db3_and_bag_do_not_raise(tmp_path: Path) -> None:
    fake = tmp_path / "fake.db3"
    fake.write_bytes(b"SQLite format 3\x00" + b"\x00" * 100)
    bag = tmp_path / "old.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 10)
    opened = {"fake.db3": ("db3", "the sqlite3 storage"), "old.bag": ("ros1", "the bag")}
    for p in (fake, bag):
        with open_log(p) as log:
            assert list(log.messages()) == []
            assert log.problems and log.topics() == {}
            fmt, what = opened[p.name]
            assert log.format == fmt
            assert log.problems[0].location == p.name
            assert log.problems[0].reason.startswith(f"cannot open {what}: ")


def test_ros2_dir_rosbags_cannot_open_reads_the_storage_bare(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    ts = _simple_typestore()
    cls = ts.types[SIMPLE_TYPE]
    bag = tmp_path / "bag"
    with Writer2(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/hv/state", SIMPLE_TYPE, typestore=ts)
        for i in range(3):
            w.write(conn, 5000 + i, ts.serialize_cdr(cls(stamp=i * 0.02, x=2.0 * i), SIMPLE_TYPE))
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("version: 9", "version: 999"))
    with open_log(bag) as log:
        assert log.format == "ros2-dir"
        assert log.topics()["/hv/state"].message_count == 3
        msgs = list(log.messages())
        (problem,) = log.problems
    assert [m.data for m in msgs] == [{"stamp": 0.02 * i, "x": 2.0 * i} for i in range(3)]
    assert problem.location == "bag/metadata.yaml"
    assert problem.reason.startswith("rosbags cannot open the bag directory (")
    assert problem.reason.endswith("); reading the storage files bare")


def test_to_plain() -> None:
    class Slotted:
        __slots__ = ("a", "b")

        def __init__(self) -> None:
            self.a = np.arange(3, dtype=np.float64)
            self.b = [np.float32(1.5)]

    out = to_plain({"k": Slotted(), "raw": b"\x01\x02", "n": np.int32(4)})
    assert out == {"k": {"a": [0.0, 1.0, 2.0], "b": [1.5]}, "raw": [1, 2], "n": 4}


@pytest.mark.parametrize("fraction", [0.3, 0.8])
def test_truncated_ros1_bag_does_not_raise(tmp_path: Path, fraction: float) -> None:
    from rosbags.rosbag1 import Writer as Writer1

    ts = _simple_typestore()
    cls = ts.types[SIMPLE_TYPE]
    full = tmp_path / "full.bag"
    with Writer1(full) as w:
        c = w.add_connection("/hv/state", SIMPLE_TYPE, typestore=ts)
        for i in range(50):
            w.write(c, 1000 + i, ts.serialize_ros1(cls(stamp=i * 0.1, x=float(i)), SIMPLE_TYPE))
    data = full.read_bytes()
    p = tmp_path / "cut.bag"
    p.write_bytes(data[: int(len(data) * fraction)])
    with open_log(p) as log:
        msgs = list(log.messages())
        assert log.problems  # the index at the end is gone: reported, not raised
    assert len(msgs) <= 50
