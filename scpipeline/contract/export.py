"""Export the log schema of ``scpipeline.contract.logschema`` to ``data_schema/``.

Writes, from the one definition in ``scpipeline.contract.logschema``:

- ``json/<Type>.schema.json``: JSON Schema (draft 2020-12) of each message type, the schema
  the MCAP ``json`` channels carry (``scpipeline.synth.writers`` embeds the same text);
- ``ros/scpipe_msgs/msg/<Type>.msg``: the ROS message definitions, with the unit and meaning
  of each field as a trailing comment (both rosbags' and mcap_ros2's parsers accept them; the
  comments do not change the ROS 1 md5sum or the ROS 2 RIHS01 hash);
- ``README.md``: the topic table, the fields of each type and the frame conventions.

Regenerate with ``python -m scpipeline.contract.export data_schema``.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

from scpipeline.contract import logschema as schema
from scpipeline.contract import vocabulary

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

#: Publication rate of each topic (data_schema/README.md); the message types have no rate field.
TOPIC_RATES: dict[str, str] = {
    "/hv/state": "50 Hz",
    "/hv/controls": "50 Hz",
    "/av/state": "50 Hz",
    "/av/decision": "10 Hz",
    "/episode/event": "on change",
    "/eeg": "5 Hz (chunks of 0.2 s)",
    "/hv/geometry": "once",
}

#: Closed vocabularies of string fields, keyed by (type name, field name).
ENUMS: dict[tuple[str, str], tuple[str, ...]] = {
    (schema.DECISION.name, "algorithm"): vocabulary.ALGORITHMS,
    (schema.DECISION.name, "decision"): schema.DECISIONS,
    (schema.EPISODE_EVENT.name, "algorithm"): vocabulary.ALGORITHMS,
    (schema.EPISODE_EVENT.name, "kind"): schema.EVENT_KINDS,
}

_INT_RANGES: dict[str, tuple[int, int]] = {
    "int8": (-(2**7), 2**7 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint8": (0, 2**8 - 1),
    "uint16": (0, 2**16 - 1),
    "uint32": (0, 2**32 - 1),
    "uint64": (0, 2**64 - 1),
}


def _unit_text(unit: str) -> str:
    if unit == "":
        return ""
    if unit == "1":
        return "dimensionless"
    return unit


def _describe(field: schema.Field) -> str:
    unit = _unit_text(field.unit)
    return f"{field.doc} [{unit}]" if unit else field.doc


def _primitive_schema(ros_type: str) -> dict[str, Any]:
    if ros_type in ("float32", "float64"):
        return {"type": "number"}
    if ros_type in _INT_RANGES:
        lo, hi = _INT_RANGES[ros_type]
        return {"type": "integer", "minimum": lo, "maximum": hi}
    if ros_type == "string":
        return {"type": "string"}
    if ros_type == "bool":
        return {"type": "boolean"}
    raise ValueError(f"no JSON Schema mapping for ROS type {ros_type!r}")


def _field_schema(mtype: schema.MessageType, field: schema.Field) -> dict[str, Any]:
    out: dict[str, Any] = {"description": _describe(field)}
    if field.ros_type.endswith("[]"):
        out["type"] = "array"
        out["items"] = _primitive_schema(field.ros_type[:-2])
    else:
        out.update(_primitive_schema(field.ros_type))
    choices = ENUMS.get((mtype.name, field.name))
    if choices is not None:
        out["enum"] = list(choices)
    return out


def json_schema(mtype: schema.MessageType) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one message type, as a dict."""
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": mtype.name,
        "description": f"{mtype.doc} ROS type {mtype.ros2_name}.",
        "type": "object",
        "properties": {f.name: _field_schema(mtype, f) for f in mtype.fields},
        "required": list(mtype.field_names()),
        "additionalProperties": False,
    }


def json_schema_text(mtype: schema.MessageType) -> str:
    """The JSON Schema as the text written to disk and embedded in MCAP files."""
    return json.dumps(json_schema(mtype), indent=2, ensure_ascii=False) + "\n"


def msg_text(mtype: schema.MessageType) -> str:
    """The ``.msg`` text with a header comment and the unit and meaning per field."""
    lines = [f"# {mtype.doc}", ""]
    for f in mtype.fields:
        lines.append(f"{f.ros_type} {f.name}  # {_describe(f)}")
    return "\n".join(lines) + "\n"


def _doc_paragraph(title: str) -> str:
    """The paragraph of the log schema's docstring led by ``title:``, as Markdown text."""
    doc = schema.__doc__ or ""
    paragraphs = [p for p in doc.split("\n\n") if p.strip().startswith(title)]
    if not paragraphs:
        raise ValueError(f"the log schema's docstring lost its {title!r} paragraph")
    text = " ".join(line.strip() for line in paragraphs[0].splitlines())
    text = text.removeprefix(f"{title}:").strip()
    text = text[:1].upper() + text[1:]
    return re.sub(r"``([^`]+)``", r"`\1`", text)


def _frames_text() -> str:
    return _doc_paragraph("Units and frames")


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def readme_text() -> str:
    """The whole ``data_schema/README.md``: message part generated, CSV part a pointer."""
    out: list[str] = [
        "# Data schemas",
        "",
        "<!-- Generated by `python -m scpipeline.contract.export data_schema` from",
        "     scpipeline/schema.py; do not edit by hand. -->",
        "",
        "The log messages that `scpipe simulate` writes and `scpipe ingest` expects by default,",
        "in every container format (MCAP with JSON, MCAP with ROS 2 CDR, ROS 1 bag, ROS 2 bag).",
        "",
        "- `json/<Type>.schema.json`: JSON Schema (draft 2020-12) of the MCAP `json` channels.",
        f"- `ros/{schema.PACKAGE}/msg/<Type>.msg`: ROS message definitions (ROS 1 and ROS 2 alike;",
        "  only primitive types are used).",
        "",
        "## Units and frames",
        "",
        _frames_text(),
        "",
        "## Order and gaps",
        "",
        _doc_paragraph("Order and gaps"),
        "",
        "## Topics",
        "",
        "| topic | type | rate |",
        "|---|---|---|",
    ]
    for topic, mtype in schema.TOPICS.items():
        out.append(f"| `{topic}` | `{mtype.ros2_name}` | {TOPIC_RATES[topic]} |")
    out.append("")
    out.append("## Message types")
    for mtype in schema.MESSAGE_TYPES:
        out += [
            "",
            f"### {mtype.name}",
            "",
            f"{mtype.doc} ROS 2 `{mtype.ros2_name}`, ROS 1 `{mtype.ros1_name}`.",
            "",
            "| field | type | unit | meaning |",
            "|---|---|---|---|",
        ]
        for f in mtype.fields:
            unit = f"`{f.unit}`" if f.unit else ""
            meaning = f.doc
            choices = ENUMS.get((mtype.name, f.name))
            if choices is not None:
                meaning += " (one of " + ", ".join(f"`{c}`" for c in choices) + ")"
            out.append(f"| `{f.name}` | `{f.ros_type}` | {unit} | {_cell(meaning)} |")
    out += ["", "## CSV files", "", "see csv/README.md", ""]
    return "\n".join(out)


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = text.encode("utf-8")
    if not path.exists() or path.read_bytes() != data:
        path.write_bytes(data)
    return path


def export(out_dir: Path) -> list[Path]:
    """Write the JSON Schemas, ``.msg`` files and README into ``out_dir``.

    Stale ``*.schema.json`` / ``*.msg`` files (a type renamed or removed) are deleted.
    Returns the paths written, in a fixed order.
    """
    out_dir = Path(out_dir)
    json_dir = out_dir / "json"
    msg_dir = out_dir / "ros" / schema.PACKAGE / "msg"
    written: list[Path] = []
    for mtype in schema.MESSAGE_TYPES:
        written.append(_write(json_dir / f"{mtype.name}.schema.json", json_schema_text(mtype)))
    for mtype in schema.MESSAGE_TYPES:
        written.append(_write(msg_dir / f"{mtype.name}.msg", msg_text(mtype)))
    written.append(_write(out_dir / "README.md", readme_text()))
    keep = set(written)
    for stale in [*json_dir.glob("*.schema.json"), *msg_dir.glob("*.msg")]:
        if stale not in keep:
            stale.unlink()
    return written


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m scpipeline.contract.export OUT_DIR", file=sys.stderr)
        return 2
    for path in export(Path(args[0])):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
