"""The recorder-format writers, read back with each format's own library."""

from __future__ import annotations

import hashlib
import json
import math
import sqlite3
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from scpipeline.contract import export as schema_export
from scpipeline.contract import logschema as schema
from scpipeline.synth import writers

Message = tuple[str, int, dict[str, Any]]

DURATION_S = 3
EEG_FS = 250.0
EEG_CHUNK = 50  # samples per channel in 0.2 s at 250 Hz
METADATA = {"subject_id": "S07", "session_id": "S07-a", "profile": "cautious"}


def _ns(t: float) -> int:
    return round(t * 1e9)


def recording() -> list[Message]:
    """A few seconds of one session: every topic at its rate, in log-time order."""
    msgs: list[tuple[int, int, Message]] = []  # (log time, insertion order, message)

    def add(topic: str, t_ns: int, fields: dict[str, Any]) -> None:
        msgs.append((t_ns, len(msgs), (topic, t_ns, fields)))

    add(
        "/hv/geometry",
        0,
        {
            "stamp": 0.0,
            "lane_width": 3.5,
            "hv_length": 12.0,
            "hv_width": 2.5,
            "av_length": 4.6,
            "av_width": 1.8,
            "cab_w": 2.3,
            "cab_w_e": 1.75,
            "cab_l_e": 1.1,
            "cab_h_e": 2.4,
            "cab_h_sm": 1.9,
            "cab_h_fm": 1.6,
            "cab_length": 2.1,
        },
    )
    events = {0: "spawn", 50: "switch_on", 125: "end", 149: "done"}
    for k in range(DURATION_S * 50):
        t_ns = k * 20_000_000
        s = t_ns / 1e9
        if k in events:
            add(
                "/episode/event",
                t_ns,
                {
                    "stamp": s,
                    "session_id": "S07-a",
                    "subject_id": "S07",
                    "episode_index": 3,
                    "algorithm": "sc",
                    "speed_limit_kmh": 30.0,
                    "kind": events[k],
                },
            )
        add(
            "/hv/state",
            t_ns,
            {
                "stamp": s,
                "x": -40.0 + 8.3 * s + 0.1 * math.sin(s),
                "y": 1.75,
                "heading": 1e-3 * math.cos(3 * s),
                "speed": 8.3 + 0.1 * math.cos(s),
                "accel": -0.1 * math.sin(s) / 3,
            },
        )
        add(
            "/hv/controls",
            t_ns,
            {
                "stamp": s,
                "steering": 0.02 * math.sin(7 * s),
                "throttle": 0.25 + 0.01 * s,
                "brake": 0.0 if k < 100 else 0.1 / 3,
            },
        )
        add(
            "/av/state",
            t_ns,
            {
                "stamp": s,
                "x": 1.75,
                "y": -35.0 + 7.0 * s - 0.25 * s * s,
                "heading": math.pi / 2,
                "speed": max(0.0, 7.0 - 0.5 * s),
                "accel": -0.5,
            },
        )
        if k % 5 == 0:
            rss = k >= 100
            add(
                "/av/decision",
                t_ns,
                {
                    "stamp": s,
                    "algorithm": "rss" if rss else "sc",
                    "decision": ("yield", "go", "aeb")[k % 3],
                    "accel_cmd": -0.5 - s / 7,
                    "visibility": 1.0 / (1.0 + math.exp(-s)),
                    "rule": "Dangerous" if rss else "",
                    "u_av": [] if rss else [math.sin(k + j) for j in range(4)],
                    "u_hv": [] if rss else [math.cos(k + j) / 3 for j in range(4)],
                },
            )
        if k % 10 == 0:
            add(
                "/eeg",
                t_ns,
                {
                    "stamp": s,
                    "fs": EEG_FS,
                    "channels": ["Fz", "Cz"],
                    "samples": [
                        10.0 * math.sin(2 * math.pi * 10 * (s + i / EEG_FS) + c)
                        for c in range(2)
                        for i in range(EEG_CHUNK)
                    ],
                },
            )
    msgs.sort(key=lambda m: (m[0], m[1]))
    return [m[2] for m in msgs]


RECORDING = recording()
EXPECTED_COUNTS = Counter(topic for topic, _, _ in RECORDING)


def _by_topic(msgs: list[Message]) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    out: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    for topic, t, fields in msgs:
        out.setdefault(topic, []).append((t, fields))
    return out


EXPECTED = _by_topic(RECORDING)


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return list(value)
    return value


def _fields_of(obj: Any, topic: str) -> dict[str, Any]:
    return {n: _plain(getattr(obj, n)) for n in schema.TOPICS[topic].field_names()}


def _assert_same(got: list[tuple[str, int, dict[str, Any]]]) -> None:
    """Decoded messages equal the written ones exactly, per topic and in order."""
    assert Counter(t for t, _, _ in got) == EXPECTED_COUNTS
    by_topic = _by_topic(got)
    for topic, expected in EXPECTED.items():
        for (t_got, f_got), (t_exp, f_exp) in zip(by_topic[topic], expected, strict=True):
            assert t_got == t_exp
            assert f_got == f_exp, topic  # == on floats: exact equality
            for name, value in f_got.items():
                assert type(value) is type(f_exp[name]), (topic, name)


def _ros1_md5(mtype: schema.MessageType) -> str:
    """ROS 1 md5sum of a message of primitive fields: md5 of 'type name' lines."""
    text = "\n".join(f"{f.ros_type} {f.name}" for f in mtype.fields)
    return hashlib.md5(text.encode()).hexdigest()


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("session")
    return {
        fmt: writers.write_recording(
            writers.output_path(folder / "S07-a", fmt),
            fmt,
            RECORDING,
            profile_metadata=METADATA,
        )
        for fmt in schema.FORMATS
    }


def test_recording_has_every_topic() -> None:
    assert set(EXPECTED_COUNTS) == set(schema.TOPICS)
    assert EXPECTED_COUNTS["/hv/state"] == 150
    assert EXPECTED_COUNTS["/av/decision"] == 30
    assert EXPECTED_COUNTS["/eeg"] == 15
    assert EXPECTED_COUNTS["/hv/geometry"] == 1


def test_all_formats_side_by_side(written: dict[str, Path]) -> None:
    paths = list(written.values())
    assert len({p.parent for p in paths}) == 1
    assert len({p.name for p in paths}) == 4
    assert written["mcap"].name == "S07-a.mcap"
    assert written["mcap-ros2"].suffix == ".mcap"
    assert written["ros1"].suffix == ".bag"
    assert written["ros2"].is_dir()
    for fmt, path in written.items():
        assert path == writers.output_path(path.parent / "S07-a", fmt)


def test_mcap_json(written: dict[str, Path]) -> None:
    with written["mcap"].open("rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == ""
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics is not None
        assert summary.statistics.message_count == len(RECORDING)
        assert summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == set(schema.TOPICS)
        for topic, channel in by_topic.items():
            mtype = schema.TOPICS[topic]
            sch = summary.schemas[channel.schema_id]
            assert sch.encoding == "jsonschema"
            assert sch.name == mtype.ros2_name
            assert sch.data.decode() == schema_export.json_schema_text(mtype)
            counts = summary.statistics.channel_message_counts
            assert counts[channel.id] == EXPECTED_COUNTS[topic]
        # one schema per type, shared by /hv/state and /av/state
        assert len(summary.schemas) == len(schema.MESSAGE_TYPES)
        got = []
        for _, channel, message in reader.iter_messages(log_time_order=False):
            assert message.publish_time == message.log_time
            got.append((channel.topic, message.log_time, json.loads(message.data)))
        _assert_same(got)
        meta = list(reader.iter_metadata())
        assert [(m.name, m.metadata) for m in meta] == [(writers.METADATA_NAME, METADATA)]


def test_mcap_ros2(written: dict[str, Path]) -> None:
    with written["mcap-ros2"].open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        for channel in summary.channels.values():
            mtype = schema.TOPICS[channel.topic]
            sch = summary.schemas[channel.schema_id]
            assert (sch.name, sch.encoding) == (mtype.ros2_name, "ros2msg")
            assert sch.data.decode() == mtype.msg_definition()
        got = [
            (channel.topic, message.log_time, _fields_of(decoded, channel.topic))
            for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False)
        ]
        _assert_same(got)
        meta = list(reader.iter_metadata())
        assert [(m.name, m.metadata) for m in meta] == [(writers.METADATA_NAME, METADATA)]


def _read_anyreader(path: Path) -> tuple[AnyReader, list[tuple[str, int, dict[str, Any]]]]:
    with AnyReader([path]) as reader:
        got = [
            (conn.topic, t, _fields_of(reader.deserialize(raw, conn.msgtype), conn.topic))
            for conn, t, raw in reader.messages()
        ]
        return reader, got


def test_ros1(written: dict[str, Path]) -> None:
    path = written["ros1"]
    assert path.read_bytes().startswith(b"#ROSBAG V2.0\n")
    assert b"compression=lz4" in path.read_bytes()
    with AnyReader([path]) as reader:
        assert not reader.is2
        assert reader.message_count == len(RECORDING)
        assert {c.topic for c in reader.connections} == set(schema.TOPICS)
        for conn in reader.connections:
            mtype = schema.TOPICS[conn.topic]
            assert conn.msgtype == mtype.ros2_name  # rosbags' normalised name
            assert conn.msgcount == EXPECTED_COUNTS[conn.topic]
            assert conn.digest == _ros1_md5(mtype)
            assert conn.msgdef.data.strip() == mtype.msg_definition().strip()
            latching = conn.ext.latching  # type: ignore[union-attr]
            assert latching == (1 if conn.topic == "/hv/geometry" else None)
        got = [
            (conn.topic, t, _fields_of(reader.deserialize(raw, conn.msgtype), conn.topic))
            for conn, t, raw in reader.messages()
        ]
    _assert_same(got)
    # the type name on disk is the ROS 1 spelling
    assert b"type=scpipe_msgs/VehicleState" in path.read_bytes()


def test_ros2(written: dict[str, Path]) -> None:
    path = written["ros2"]
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9
    assert meta["storage_identifier"] == "sqlite3"
    assert meta["message_count"] == len(RECORDING)
    assert meta["custom_data"] == METADATA
    assert meta["relative_file_paths"] == [f"{path.name}.db3"]
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert set(topics) == set(schema.TOPICS)
    for name, info in topics.items():
        tm = info["topic_metadata"]
        assert info["message_count"] == EXPECTED_COUNTS[name]
        assert tm["type"] == schema.TOPICS[name].ros2_name
        assert tm["serialization_format"] == "cdr"
        assert tm["type_description_hash"].startswith("RIHS01_")
    assert topics["/hv/geometry"]["topic_metadata"]["offered_qos_profiles"][0]["durability"] == (
        "transient_local"
    )

    with sqlite3.connect(path / f"{path.name}.db3") as db:
        defs = db.execute(
            "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"
        ).fetchall()
    assert {d[0] for d in defs} == {m.ros2_name for m in schema.MESSAGE_TYPES}
    assert {d[1] for d in defs} == {"ros2msg"}

    # no default typestore: the bag's own definitions must suffice
    with AnyReader([path]) as reader:
        assert reader.is2
        for conn in reader.connections:
            assert conn.msgtype == schema.TOPICS[conn.topic].ros2_name
            assert conn.msgdef.data.strip() == schema.TOPICS[conn.topic].msg_definition().strip()
        got = [
            (conn.topic, t, _fields_of(reader.deserialize(raw, conn.msgtype), conn.topic))
            for conn, t, raw in reader.messages()
        ]
    _assert_same(got)


def _tree_bytes(path: Path) -> dict[str, bytes]:
    if path.is_dir():
        return {p.name: p.read_bytes() for p in sorted(path.iterdir())}
    return {path.name: path.read_bytes()}


@pytest.mark.parametrize("fmt", schema.FORMATS)
def test_deterministic_bytes(fmt: str, tmp_path: Path) -> None:
    a = writers.write_recording(writers.output_path(tmp_path / "a" / "s", fmt), fmt, RECORDING)
    b = writers.write_recording(writers.output_path(tmp_path / "b" / "s", fmt), fmt, RECORDING)
    assert _tree_bytes(a) == _tree_bytes(b)
    # and the content depends on the messages
    changed = list(RECORDING)
    topic, t, fields = changed[-1]
    changed[-1] = (topic, t, {**fields, "stamp": fields["stamp"] + 1e-9})
    c = writers.write_recording(writers.output_path(tmp_path / "c" / "s", fmt), fmt, changed)
    assert _tree_bytes(c) != _tree_bytes(a)


def test_suffix_appended_and_no_overwrite(tmp_path: Path) -> None:
    msgs = RECORDING[:20]
    assert writers.write_recording(tmp_path / "x", "mcap", msgs) == tmp_path / "x.mcap"
    assert writers.write_recording(tmp_path / "y", "ros1", msgs) == tmp_path / "y.bag"
    assert writers.write_recording(tmp_path / "z", "ros2", msgs) == tmp_path / "z"
    before = (tmp_path / "x.mcap").read_bytes()
    for fmt, target in (("mcap", "x"), ("mcap-ros2", "x.mcap"), ("ros1", "y"), ("ros2", "z")):
        with pytest.raises(FileExistsError):
            writers.write_recording(tmp_path / target, fmt, msgs)
    assert (tmp_path / "x.mcap").read_bytes() == before


@pytest.mark.parametrize("fmt", schema.FORMATS)
@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda f: {k: v for k, v in f.items() if k != "speed"}, ["/av/state", "missing", "speed"]),
        (lambda f: {**f, "yaw_rate": 0.0}, ["/av/state", "extra", "yaw_rate"]),
    ],
    ids=["missing", "extra"],
)
def test_bad_field_raises_and_leaves_nothing(
    fmt: str, change: Any, words: list[str], tmp_path: Path
) -> None:
    msgs = list(RECORDING[:40])
    i = next(i for i, m in enumerate(msgs) if m[0] == "/av/state" and i > 10)
    topic, t, fields = msgs[i]
    msgs[i] = (topic, t, change(fields))
    target = writers.output_path(tmp_path / "bad", fmt)
    with pytest.raises(ValueError) as err:
        writers.write_recording(target, fmt, msgs)
    for word in words:
        assert word in str(err.value)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []


def test_bad_topic_time_format(tmp_path: Path) -> None:
    fields = dict(RECORDING[1][2])
    with pytest.raises(ValueError, match="/nope"):
        writers.write_recording(tmp_path / "a", "mcap", [("/nope", 0, fields)])
    backwards = [RECORDING[-1], RECORDING[1]]
    assert backwards[0][1] > backwards[1][1]
    with pytest.raises(ValueError, match="nondecreasing"):
        writers.write_recording(tmp_path / "b", "ros1", backwards)
    with pytest.raises(ValueError, match="not an integer"):
        float_time: Any = 0.5
        state = EXPECTED["/hv/state"][0][1]
        writers.write_recording(tmp_path / "e", "ros2", [("/hv/state", float_time, state)])
    with pytest.raises(ValueError, match="hdf5"):
        writers.write_recording(tmp_path / "c", "hdf5", RECORDING)
    with pytest.raises(ValueError, match="/av/decision"):
        bad = {**EXPECTED["/av/decision"][0][1], "accel_cmd": float("nan")}
        writers.write_recording(tmp_path / "d", "mcap", [("/av/decision", 0, bad)])
    assert list(tmp_path.iterdir()) == []


def test_field_order_and_numpy_inputs_do_not_change_output(tmp_path: Path) -> None:
    """Callers may pass numpy arrays/scalars and any key order; the files are the same."""
    variant: list[Message] = []
    for topic, t, fields in RECORDING:
        f = {k: fields[k] for k in reversed(list(fields))}
        for k, v in f.items():
            if isinstance(v, list) and v and isinstance(v[0], float):
                f[k] = np.asarray(v)
        variant.append((topic, t, f))
    for fmt in ("mcap", "ros1"):
        a = writers.write_recording(writers.output_path(tmp_path / "a", fmt), fmt, RECORDING)
        b = writers.write_recording(writers.output_path(tmp_path / "b", fmt), fmt, variant)
        assert a.read_bytes() == b.read_bytes()
