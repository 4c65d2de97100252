"""Readers on real logs written by other tools (see PROVENANCE.md in the external data
folder, tests/_external.py).

Every file and bag directory under the external folder is opened with ``open_log`` and read
to the end: only ``NotALog`` may escape, and only for non-logs. Files are read in place (the
folder may be read-only in CI); a copy of the folder, every target in it read to the end,
shows that reading leaves no side files.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import _external
import pytest

from scpipeline.ingest.readers import NotALog, detect, open_log

EXTERNAL = _external.EXTERNAL
SKIP_REASON = f"external test data folder {EXTERNAL.resolve()} is absent"

#: relative path -> messages decoded (from PROVENANCE.md, "decoded n/m").
DECODED = {
    "foxglove-mcap/TenMessages.mcap": 0,
    "foxglove-mcap/TenMessages-ch-chx-mx.mcap": 0,
    "foxglove-mcap/chatter.db3": 7,
    "lichtblick-mcap/example.mcap": 111,
    "rerun-mcap/simple-protobuf.mcap": 292,
    "rerun-mcap/rosbag2_2025_09_10-13_03_56_0.mcap": 194,
    "plotjuggler-samples/tilt_laser.bag": 4093,
    "plotjuggler-samples/fake_joint_state.bag": 2725,
    "plotjuggler-samples/out.bag": 194,
    "plotjuggler-samples/rosbag2_test": 4695,
    "plotjuggler-samples/test_sample_0_6.mcap": 0,
    "rosbagjs-fixtures/example.bag": 8647,
    "rosbagjs-fixtures/example-bz2.bag": 8647,
    "rosbagjs-fixtures/example-lz4.bag": 8647,
    "rosbagjs-fixtures/example-unsorted-chunks.bag": 3,
    "rosbagjs-fixtures/no-messages.bag": 0,
    "embag-fixtures/test.bag": 15,
    "embag-fixtures/array_test.bag": 20,
    "embag-fixtures/test_2.bag": 2,
    "inorbit-sample/fake_sensors_sample.bag": 20,
    "rosbag2-fixtures/mcap/cdr_test": 7,
    "rosbag2-fixtures/sqlite3/cdr_test": 7,
    "rosbag2-fixtures/mcap/talker": 20,
    "rosbag2-fixtures/sqlite3/talker": 20,
    "rosbag2-fixtures/mcap/test_bag_for_seek": 5,
    "rosbag2-fixtures/mcap/wrong_rmw_test": 0,
    "rosbag2-fixtures/mcap/reindex_multiple_files": 1324 + 1324 + 529,
    "rosbag2-fixtures/mcap/bag_with_topics_and_service_events": 2,
    "rosbag2-fixtures/sqlite3/bag_with_topics_and_service_events": 2,
    "rosbag2-fixtures/sqlite3/empty_bag": 0,
    "rosbag2-fixtures/standalone/only_services.mcap": 0,
    "rosbag2-fixtures/standalone/topics_and_services.mcap": 7,
    "rosbag2-fixtures/standalone/topics_and_services.db3": 7,
}

#: relative path -> topics that must have no Problem naming them (and all their messages).
CLEAN_TOPICS = {
    "rosbag2-fixtures/mcap/bag_with_topics_and_service_events": {"/test_topic1", "/test_topic2"},
    "rosbag2-fixtures/sqlite3/bag_with_topics_and_service_events": {
        "/test_topic1",
        "/test_topic2",
    },
    "rosbag2-fixtures/standalone/topics_and_services.mcap": {"/parameter_events"},
    "rosbag2-fixtures/standalone/topics_and_services.db3": {"/parameter_events"},
}

#: relative path -> topics with a Problem (service events, no decoder, wrong format).
PROBLEM_TOPICS = {
    "rosbag2-fixtures/mcap/bag_with_topics_and_service_events": {
        "/test_service1/_service_event",
        "/test_service2/_service_event",
    },
    "rosbag2-fixtures/sqlite3/bag_with_topics_and_service_events": {
        "/test_service1/_service_event",
        "/test_service2/_service_event",
    },
    "rosbag2-fixtures/standalone/only_services.mcap": {"/add_two_ints/_service_event"},
    "rosbag2-fixtures/standalone/topics_and_services.mcap": {"/add_two_ints/_service_event"},
    "rosbag2-fixtures/standalone/topics_and_services.db3": {"/add_two_ints/_service_event"},
    "rosbag2-fixtures/mcap/wrong_rmw_test": {"/test_topic", "/array_topic"},
    "rerun-mcap/simple-protobuf.mcap": {"pose"},
    "plotjuggler-samples/test_sample_0_6.mcap": {"channelA", "channelB"},
    "foxglove-mcap/TenMessages-ch-chx-mx.mcap": {"example"},
}

#: relative path -> total messages listed by topics() (read, decoded or not).
LISTED = {
    "foxglove-mcap/TenMessages.mcap": 10,
    "foxglove-mcap/TenMessages-ch-chx-mx.mcap": 10,
    "foxglove-mcap/TenMessages-ch-chx-mx-pad-rch-rsh-st-sum.mcap": 10,
    "plotjuggler-samples/test_sample_0_7.mcap": 1500,
    "rosbag2-fixtures/mcap/bag_with_topics_and_service_events": 10,
    "rosbag2-fixtures/mcap/wrong_rmw_test": 7,
}

NOT_LOGS = {
    "rosbagjs-fixtures/empty-file.bag": "empty",
    "interaction-testscenario/vehicle_tracks_000.csv": "csv",
    "sind-xian/Traffic_Lights.csv": "csv",
    "commonroad-ngsim/USA_Peach-4_8_T-1.xml": "commonroad-xml",
    "foxglove-mcap/TenMessages.json": "unknown",
}

BARE_STORAGE_DIRS = ("standalone", "foxglove-mcap")


def _targets(root: Path = EXTERNAL) -> list[Path]:
    """Files and bag directories under ``root`` (the external folder or a copy of it): a bag
    directory is one target, its files are not."""
    if not root.is_dir():
        return []
    out: list[Path] = []
    bag_dirs = {d for d in root.rglob("*") if d.is_dir() and detect(d) == "ros2-dir"} - {
        root / b for b in BARE_STORAGE_DIRS
    }
    out.extend(sorted(bag_dirs))
    for p in sorted(root.rglob("*")):
        if p.is_file() and not any(parent in bag_dirs for parent in p.parents):
            out.append(p)
    return out


def _rel(p: Path) -> str:
    return p.relative_to(EXTERNAL).as_posix()


TARGETS = _targets()


def _listing(root: Path) -> list[tuple[str, int]]:
    return sorted((p.relative_to(root).as_posix(), p.stat().st_size) for p in root.rglob("*"))


def _read_to_the_end(target: Path) -> None:
    try:
        log = open_log(target)
    except NotALog:
        return
    with log:
        log.topics()
        list(log.messages())


@pytest.mark.skipif(not TARGETS, reason=SKIP_REASON)
@pytest.mark.parametrize("target", TARGETS, ids=[_rel(t) for t in TARGETS] or None)
def test_external_reads_without_exceptions(target: Path) -> None:
    rel = _rel(target)
    try:
        log = open_log(target)
    except NotALog as exc:
        assert exc.kind in ("csv", "commonroad-xml", "unknown", "empty"), rel
        assert rel not in DECODED, f"{rel} should be a log"
        if rel in NOT_LOGS:
            assert exc.kind == NOT_LOGS[rel]
        return
    assert rel not in NOT_LOGS
    with log:
        topics = log.topics()
        msgs = list(log.messages())
        problems = list(log.problems)
        assert log.bytes_read >= 0
    if rel in DECODED:
        assert len(msgs) == DECODED[rel], (rel, problems)
    if rel in LISTED:
        listed = sum(t.message_count or 0 for t in topics.values())
        assert listed == LISTED[rel], (rel, topics)
    for m in msgs:
        assert isinstance(m.data, dict) and m.topic in topics
    times = [m.log_time_ns for m in msgs]
    assert times == sorted(times), rel
    for topic in CLEAN_TOPICS.get(rel, set()):
        assert not any(f"topic {topic} " in p.location + " " for p in problems), problems
        assert any(m.topic == topic for m in msgs)
    for topic in PROBLEM_TOPICS.get(rel, set()):
        assert any(f"topic {topic} (" in p.location for p in problems), (topic, problems)
        assert not any(m.topic == topic for m in msgs)
    for p in problems:
        assert "\n" not in p.reason and p.location


@pytest.mark.skipif(not TARGETS, reason=SKIP_REASON)
def test_bare_storage_files_of_bag_dirs_also_read() -> None:
    """The storage files inside bag directories read bare too (talker: 20 each)."""
    for rel in (
        "rosbag2-fixtures/mcap/talker/talker.mcap",
        "rosbag2-fixtures/sqlite3/talker/talker.db3",
    ):
        with open_log(EXTERNAL / rel) as log:
            assert len(list(log.messages())) == 20, (rel, log.problems)


@pytest.mark.skipif(not TARGETS, reason=SKIP_REASON)
def test_specific_traps() -> None:
    # trap 1: summary without channels -> sequential fallback still sees all 10 messages
    with open_log(EXTERNAL / "foxglove-mcap/TenMessages-ch-chx-mx.mcap") as log:
        assert log.topics()["example"].message_count == 10
        list(log.messages())
        assert any("(10 messages)" in p.location for p in log.problems)
    # trap 3: QoS mismatch in the sqlite3 talker directory is detected and worked around
    with open_log(EXTERNAL / "rosbag2-fixtures/sqlite3/talker") as log:
        msgs = list(log.messages())
        assert len(msgs) == 20
        assert {m.topic for m in msgs} == {"/topic", "/rosout"}
        assert any("0 of 20 messages" in p.reason for p in log.problems)
        assert msgs[0].data.keys() >= {"data"} or msgs[0].data.keys() >= {"msg"}
    # trap 4: test_msgs/BasicTypes without /msg/ decodes
    with open_log(EXTERNAL / "rosbag2-fixtures/mcap/test_bag_for_seek") as log:
        msgs = list(log.messages())
        assert len(msgs) == 5 and "float64_value" in msgs[0].data
    # cdr_test: arrays come back as plain lists
    with open_log(EXTERNAL / "rosbag2-fixtures/mcap/cdr_test") as log:
        arrays = [m for m in log.messages({"/array_topic"})]
        assert len(arrays) == 4
        data = arrays[0].data
        assert all(isinstance(v, list) for k, v in data.items() if k.endswith("_values"))
        assert data["string_values"] == ["Complex Hello1", "Complex Hello2", "Complex Hello3"]
        assert isinstance(data["basic_types_values"][0], dict)
    # trap 8: old db3 without definitions decodes through the default typestore
    with open_log(EXTERNAL / "plotjuggler-samples/rosbag2_test") as log:
        imu = next(iter(log.messages({"/imu"})))
        assert set(imu.data) >= {"header", "orientation", "angular_velocity"}
        assert isinstance(imu.data["orientation_covariance"], list)
    # ROS 1 with bz2 and lz4 chunks gives the same data
    ref = None
    for name in ("example.bag", "example-bz2.bag", "example-lz4.bag"):
        with open_log(EXTERNAL / "rosbagjs-fixtures" / name) as log:
            first = [m for _, m in zip(range(50), log.messages({"/turtle1/pose"}), strict=False)]
        ref = ref or first
        assert first == ref
    assert detect(EXTERNAL / "rosbagjs-fixtures/empty-file.bag") == "empty"


@pytest.mark.skipif(not TARGETS, reason=SKIP_REASON)
def test_reading_creates_no_side_files(tmp_path: Path) -> None:
    """Reading never writes beside the files it reads (the external folder may be read-only;
    SQLite would leave -wal and -shm files). A copy of the folder, so that no other test's
    reads of the originals, in this process or another, can come in between."""
    copy = tmp_path / "external"
    shutil.copytree(EXTERNAL, copy)
    before = _listing(copy)
    targets = _targets(copy)
    assert len(targets) == len(TARGETS)
    for target in targets:
        _read_to_the_end(target)
    assert _listing(copy) == before
