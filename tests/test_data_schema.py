"""data_schema/ matches scpipeline.contract.logschema, and its JSON Schemas accept the messages."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import pytest
from mcap_ros2._dynamic import serialize_dynamic
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from scpipeline.contract import export as schema_export
from scpipeline.contract import logschema as schema

DATA_SCHEMA = Path(__file__).resolve().parents[1] / "data_schema"


def test_committed_files_equal_a_fresh_export(tmp_path: Path) -> None:
    fresh = schema_export.export(tmp_path)
    assert fresh, "export wrote nothing"
    for path in fresh:
        rel = path.relative_to(tmp_path)
        committed = DATA_SCHEMA / rel
        assert committed.is_file(), f"{rel} missing: run python -m scpipeline.contract.export"
        assert committed.read_bytes() == path.read_bytes(), f"{rel} drifted from schema.py"
    # no stale files beside the generated ones
    for sub, pattern in (("json", "*.schema.json"), ("ros", "*.msg")):
        committed_set = {p.relative_to(DATA_SCHEMA) for p in (DATA_SCHEMA / sub).rglob(pattern)}
        fresh_set = {p.relative_to(tmp_path) for p in (tmp_path / sub).rglob(pattern)}
        assert committed_set == fresh_set


def test_export_is_idempotent_and_removes_stale(tmp_path: Path) -> None:
    first = {p: p.read_bytes() for p in schema_export.export(tmp_path)}
    stale = tmp_path / "json" / "Old.schema.json"
    stale.write_text("{}")
    second = {p: p.read_bytes() for p in schema_export.export(tmp_path)}
    assert first == second
    assert not stale.exists()


# -- a validator for the JSON Schema subset the export uses ---------------------------------

_TYPES: dict[str, Any] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
}
_KNOWN = {
    "$schema",
    "title",
    "description",
    "type",
    "properties",
    "required",
    "additionalProperties",
    "items",
    "enum",
    "minimum",
    "maximum",
}


def errors(instance: Any, sch: dict[str, Any], where: str = "$") -> list[str]:
    unknown = set(sch) - _KNOWN
    assert not unknown, f"validator does not implement {unknown}"
    out: list[str] = []
    if "type" in sch and not _TYPES[sch["type"]](instance):
        return [f"{where}: not {sch['type']}"]
    if "enum" in sch and instance not in sch["enum"]:
        out.append(f"{where}: {instance!r} not in enum")
    if "minimum" in sch and instance < sch["minimum"]:
        out.append(f"{where}: below minimum")
    if "maximum" in sch and instance > sch["maximum"]:
        out.append(f"{where}: above maximum")
    if isinstance(instance, dict):
        props = sch.get("properties", {})
        out += [f"{where}: missing {r}" for r in sch.get("required", []) if r not in instance]
        for key, value in instance.items():
            if key in props:
                out += errors(value, props[key], f"{where}.{key}")
            elif sch.get("additionalProperties", True) is False:
                out.append(f"{where}: extra {key}")
    if isinstance(instance, list) and "items" in sch:
        for i, item in enumerate(instance):
            out += errors(item, sch["items"], f"{where}[{i}]")
    return out


SAMPLES: dict[str, dict[str, Any]] = {
    "VehicleState": {
        "stamp": 1.24,
        "x": -12.5,
        "y": 1.75,
        "heading": 0.0,
        "speed": 8.3,
        "accel": -0.4,
    },
    "Controls": {"stamp": 1.24, "steering": -0.01, "throttle": 0.3, "brake": 0},
    "Decision": {
        "stamp": 1.3,
        "algorithm": "sc",
        "decision": "yield",
        "accel_cmd": -1.5,
        "visibility": 0.42,
        "rule": "",
        "u_av": [1.0, -2.0, 0.5, 0.0],
        "u_hv": [0.0, 1.0, -1.0, 2.5],
    },
    "EpisodeEvent": {
        "stamp": 0.0,
        "session_id": "S01-a",
        "subject_id": "S01",
        "episode_index": 0,
        "algorithm": "rss",
        "speed_limit_kmh": 30.0,
        "kind": "switch_on",
    },
    "EEG": {"stamp": 2.0, "fs": 250.0, "channels": ["Fz", "Cz"], "samples": [1.5, -2.0]},
    "Geometry": {"stamp": 0.0, **{f.name: 2.0 for f in schema.GEOMETRY.fields[1:]}},
}


def _schema_file(mtype: schema.MessageType) -> dict[str, Any]:
    loaded: dict[str, Any] = json.loads(
        (DATA_SCHEMA / "json" / f"{mtype.name}.schema.json").read_text()
    )
    return loaded


@pytest.mark.parametrize("mtype", schema.MESSAGE_TYPES, ids=lambda m: m.name)
def test_json_schema_structure(mtype: schema.MessageType) -> None:
    sch = _schema_file(mtype)
    assert sch["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert sch["title"] == mtype.name
    assert mtype.doc in sch["description"]
    assert sch["type"] == "object"
    assert sch["additionalProperties"] is False
    assert sch["required"] == list(mtype.field_names())
    assert list(sch["properties"]) == list(mtype.field_names())
    for f in mtype.fields:
        desc = sch["properties"][f.name]["description"]
        assert f.doc in desc
        if f.unit not in ("", "1"):
            assert f"[{f.unit}]" in desc
        if f.unit == "1":
            assert "[dimensionless]" in desc


@pytest.mark.parametrize("mtype", schema.MESSAGE_TYPES, ids=lambda m: m.name)
def test_json_schema_accepts_samples_and_rejects_bad_ones(mtype: schema.MessageType) -> None:
    sch = _schema_file(mtype)
    sample = SAMPLES[mtype.name]
    assert set(sample) == set(mtype.field_names())
    assert errors(sample, sch) == []
    first = mtype.fields[1]
    missing = {k: v for k, v in sample.items() if k != first.name}
    assert any("missing" in e for e in errors(missing, sch))
    assert any("extra" in e for e in errors({**sample, "bogus": 1.0}, sch))
    assert errors({**sample, "stamp": "1.0"}, sch)
    assert errors({**sample, first.name: None}, sch)


def test_json_schema_enums_and_arrays() -> None:
    sch = _schema_file(schema.DECISION)
    good = SAMPLES["Decision"]
    assert errors({**good, "decision": "maybe"}, sch)
    assert errors({**good, "u_av": [1.0, "x"]}, sch)
    assert errors({**good, "u_av": [], "u_hv": [], "algorithm": "rss"}, sch) == []
    ev = _schema_file(schema.EPISODE_EVENT)
    assert errors({**SAMPLES["EpisodeEvent"], "episode_index": 1.5}, ev)
    assert errors({**SAMPLES["EpisodeEvent"], "episode_index": 2**31}, ev)
    assert errors({**SAMPLES["EEG"], "channels": [1]}, _schema_file(schema.EEG))


def test_json_schema_accepts_what_the_mcap_writer_writes(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from scpipeline.synth import writers

    msgs = [
        (topic, round(SAMPLES[mtype.name]["stamp"] * 1e9), SAMPLES[mtype.name])
        for topic, mtype in schema.TOPICS.items()
    ]
    msgs.sort(key=lambda m: m[1])
    path = writers.write_recording(tmp_path / "s", "mcap", msgs)
    with path.open("rb") as f:
        n = 0
        for sch, _, message in make_reader(f).iter_messages():
            assert sch is not None
            assert errors(json.loads(message.data), json.loads(sch.data)) == []
            n += 1
    assert n == len(schema.TOPICS)


# -- .msg files -----------------------------------------------------------------------------


@pytest.mark.parametrize("mtype", schema.MESSAGE_TYPES, ids=lambda m: m.name)
def test_msg_files_parse_with_both_libraries(mtype: schema.MessageType) -> None:
    text = (DATA_SCHEMA / "ros" / schema.PACKAGE / "msg" / f"{mtype.name}.msg").read_text()
    for f in mtype.fields:
        unit = {"": "", "1": "dimensionless"}.get(f.unit, f.unit)
        line = next(x for x in text.splitlines() if x.startswith(f"{f.ros_type} {f.name} "))
        assert line.endswith(f"[{unit}]") if unit else line.endswith(f.doc)

    typs = get_types_from_msg(text, mtype.ros2_name)
    _, fields = typs[mtype.ros2_name]
    assert [name for name, _ in fields] == list(mtype.field_names())
    store = get_typestore(Stores.EMPTY)
    store.register(typs)
    msgdef, md5 = store.generate_msgdef(mtype.ros2_name)
    # comments do not reach the definition stored in bags, nor the ROS 1 md5sum
    assert msgdef == mtype.msg_definition()
    plain = "\n".join(f"{f.ros_type} {f.name}" for f in mtype.fields)
    assert md5 == hashlib.md5(plain.encode()).hexdigest()

    encoders = serialize_dynamic(mtype.ros2_name, text)
    assert mtype.ros2_name in encoders
    assert encoders[mtype.ros2_name](SAMPLES[mtype.name])


# -- README ---------------------------------------------------------------------------------


def test_readme_documents_topics_fields_and_frames() -> None:
    text = (DATA_SCHEMA / "README.md").read_text()
    assert set(schema_export.TOPIC_RATES) == set(schema.TOPICS)
    for topic, mtype in schema.TOPICS.items():
        row = f"| `{topic}` | `{mtype.ros2_name}` | {schema_export.TOPIC_RATES[topic]} |"
        assert row in text
    for mtype in schema.MESSAGE_TYPES:
        assert f"### {mtype.name}" in text
        for f in mtype.fields:
            assert f"| `{f.name}` | `{f.ros_type}` |" in text
    assert "intersection frame" in text
    assert "counter-clockwise from +x" in text
    assert "## CSV files" in text
    assert "see csv/README.md" in text
