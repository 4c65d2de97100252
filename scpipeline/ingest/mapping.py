"""Topic and field mapping: a lab's own log layout onto the log schema
(:mod:`scpipeline.contract.logschema`).

A mapping file (TOML, see ``data_schema/mapping.example.toml``) says, per topic of our schema,
which topic of the lab's recorder carries it and how each of our fields is made from the
lab's message: the source field (a dotted path into nested messages), its unit (converted to
ours: km/h to m/s, ms to s, cm to m, deg to rad ...), or a linear ``scale``/``offset``, a
constant ``value``, and for strings a ``values`` table (e.g. the lab's event names onto
``spawn/switch_on/end/done``). Topics and fields the mapping does not mention keep their
names (``passthrough``, on by default); topics of the lab's log that nothing maps to are not
read at all.

Without a mapping file ingest uses :func:`identity`: every schema topic under its own name.

``load_mapping`` validates everything up front and raises :class:`MappingError` naming the
offending key (``topics."/hv/state".fields.speed.unit``) and what is wrong with it.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Mapping as AbcMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scpipeline.contract import logschema as schema
from scpipeline.ingest.readers import Message

__all__ = [
    "UNITS",
    "FieldRule",
    "Mapper",
    "Mapping",
    "MappingError",
    "TopicRule",
    "identity",
    "load_mapping",
    "parse_mapping",
]

#: Unit name -> (our unit it converts to, factor): ``ours = theirs * factor``.
UNITS: dict[str, tuple[str, float]] = {
    # length
    "m": ("m", 1.0),
    "cm": ("m", 0.01),
    "mm": ("m", 0.001),
    "km": ("m", 1000.0),
    "ft": ("m", 0.3048),
    "in": ("m", 0.0254),
    # speed
    "m/s": ("m/s", 1.0),
    "km/h": ("m/s", 1 / 3.6),
    "kph": ("m/s", 1 / 3.6),
    "mph": ("m/s", 0.44704),
    "cm/s": ("m/s", 0.01),
    "mm/s": ("m/s", 0.001),
    # acceleration
    "m/s^2": ("m/s^2", 1.0),
    "m/s2": ("m/s^2", 1.0),
    "cm/s^2": ("m/s^2", 0.01),
    "g": ("m/s^2", 9.80665),
    # time
    "s": ("s", 1.0),
    "ms": ("s", 1e-3),
    "us": ("s", 1e-6),
    "ns": ("s", 1e-9),
    "min": ("s", 60.0),
    # angle
    "rad": ("rad", 1.0),
    "deg": ("rad", math.pi / 180.0),
    # EEG amplitude
    "uV": ("uV", 1.0),
    "nV": ("uV", 1e-3),
    "mV": ("uV", 1e3),
    "V": ("uV", 1e6),
    # frequency
    "Hz": ("Hz", 1.0),
    "kHz": ("Hz", 1e3),
    # dimensionless
    "1": ("1", 1.0),
    "%": ("1", 0.01),
}
# Our speed-limit field is in km/h, so speed units convert to it too.
_KMH_UNITS = {"km/h": 1.0, "kph": 1.0, "m/s": 3.6, "mph": 1.609344}

#: Pseudo source field: the container's log time (s) instead of a message field.
LOG_TIME = "@log_time"

_TOP_KEYS = frozenset({"version", "stamp_origin", "topics"})
_TOPIC_KEYS = frozenset({"from", "passthrough", "fields"})
_FIELD_KEYS = frozenset({"from", "unit", "scale", "offset", "value", "values"})
STAMP_ORIGINS = ("as_is", "first_message")


class MappingError(ValueError):
    """An invalid mapping file: ``key`` is the dotted key at fault."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        self.source = source
        self.key = key
        self.reason = reason
        super().__init__(f"{source}: {key}: {reason}")


@dataclass(frozen=True)
class FieldRule:
    """How one of our fields is made: ``ours = theirs * scale + offset`` (or a constant)."""

    target: str
    source: str | None  # dotted path, LOG_TIME, or None for a constant
    scale: float = 1.0
    offset: float = 0.0
    value: Any = None
    values: dict[str, str] | None = None


@dataclass(frozen=True)
class TopicRule:
    target: str
    source: str
    fields: dict[str, FieldRule] = field(default_factory=dict)
    passthrough: bool = True


@dataclass(frozen=True)
class Mapping:
    """A validated mapping; ``canonical`` is its normalised content (for the config hash)."""

    topics: dict[str, TopicRule]
    stamp_origin: str = "as_is"
    origin: str = "<identity>"

    @property
    def is_identity(self) -> bool:
        return self.stamp_origin == "as_is" and all(
            r.source == r.target and not r.fields for r in self.topics.values()
        )

    @property
    def canonical(self) -> dict[str, Any]:
        return {
            "stamp_origin": self.stamp_origin,
            "topics": {
                t: {
                    "from": r.source,
                    "passthrough": r.passthrough,
                    "fields": {
                        f: [fr.source, fr.scale, fr.offset, fr.value, fr.values]
                        for f, fr in sorted(r.fields.items())
                    },
                }
                for t, r in sorted(self.topics.items())
            },
        }

    def digest(self) -> str:
        text = json.dumps(self.canonical, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()

    def source_for(self, target: str) -> str | None:
        rule = self.topics.get(target)
        return rule.source if rule is not None else None

    def source_topics(self) -> dict[str, list[str]]:
        """Lab topic -> our topics made from it."""
        out: dict[str, list[str]] = {}
        for rule in self.topics.values():
            out.setdefault(rule.source, []).append(rule.target)
        return out

    def mapper(self) -> Mapper:
        """A fresh per-recording applier (it holds the stamp origin of the recording)."""
        return Mapper(self)


class Mapper:
    """Applies a :class:`Mapping` to the messages of one recording."""

    def __init__(self, mapping: Mapping) -> None:
        self._mapping = mapping
        self._by_source = mapping.source_topics()
        self._identity = mapping.is_identity
        self._origin: float | None = None
        #: (topic, reason) -> count of messages that could not be mapped
        self.trouble: dict[tuple[str, str], int] = {}

    def apply(self, msg: Message) -> list[Message]:
        """Our messages made from ``msg`` (none if its topic is not mapped)."""
        if self._identity:
            return [msg] if msg.topic in self._by_source else []
        targets = self._by_source.get(msg.topic)
        if not targets:
            return []
        out = []
        for target in targets:
            rule = self._mapping.topics[target]
            try:
                data = self._convert(rule, msg)
            except _FieldTrouble as exc:
                key = (msg.topic, str(exc))
                self.trouble[key] = self.trouble.get(key, 0) + 1
                continue
            out.append(Message(target, msg.log_time_ns, data))
        return out

    def _convert(self, rule: TopicRule, msg: Message) -> dict[str, Any]:
        data: dict[str, Any] = dict(msg.data) if rule.passthrough else {}
        for name, fr in rule.fields.items():
            if fr.source is None:
                data[name] = fr.value
                continue
            if fr.source == LOG_TIME:
                raw: Any = msg.log_time_ns / 1e9
            else:
                raw = _lookup(msg.data, fr.source)
            data[name] = _transform(fr, raw)
        if "stamp" not in data or not _is_number(data["stamp"]):
            data["stamp"] = msg.log_time_ns / 1e9
        else:
            data["stamp"] = _seconds(data["stamp"])
        if self._mapping.stamp_origin == "first_message":
            if self._origin is None:
                self._origin = float(data["stamp"])
            data["stamp"] = float(data["stamp"]) - self._origin
        return data


class _FieldTrouble(Exception):
    pass


def _is_number(x: Any) -> bool:
    return (isinstance(x, int | float) and not isinstance(x, bool)) or _time_dict(x) is not None


def _time_dict(x: Any) -> float | None:
    """A ROS time ({sec, nanosec} or {secs, nsecs}) as seconds; None if not one."""
    if isinstance(x, dict):
        for s, ns in (("sec", "nanosec"), ("secs", "nsecs")):
            if s in x and ns in x:
                return float(x[s]) + float(x[ns]) * 1e-9
    return None


def _seconds(x: Any) -> float:
    t = _time_dict(x)
    return t if t is not None else float(x)


def _lookup(data: dict[str, Any], path: str) -> Any:
    cur: Any = data
    for part in path.split("."):
        if isinstance(cur, dict) and part in cur:
            cur = cur[part]
        elif isinstance(cur, list) and part.isdigit() and int(part) < len(cur):
            cur = cur[int(part)]
        else:
            raise _FieldTrouble(f"no field {path!r}")
    return cur


def _transform(fr: FieldRule, raw: Any) -> Any:
    if fr.values is not None:
        key = str(raw)
        return fr.values.get(key, key)
    if fr.scale == 1.0 and fr.offset == 0.0:
        t = _time_dict(raw)
        return t if t is not None else raw
    t = _time_dict(raw)
    if t is not None:
        raw = t
    if isinstance(raw, list):
        try:
            return [float(v) * fr.scale + fr.offset for v in raw]
        except (TypeError, ValueError):
            raise _FieldTrouble(f"field {fr.source!r} is not numeric") from None
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise _FieldTrouble(f"field {fr.source!r} is not numeric ({type(raw).__name__})")
    return float(raw) * fr.scale + fr.offset


# ------------------------------------------------------------------------------- building


def identity() -> Mapping:
    """Every schema topic under its own name, fields as they are."""
    return Mapping({t: TopicRule(t, t) for t in schema.TOPICS})


def load_mapping(path: Path) -> Mapping:
    """Read and validate a mapping file; :class:`MappingError` names the key at fault."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise MappingError(str(path), "(file)", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise MappingError(str(path), "(file)", "not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MappingError(str(path), "(file)", f"not valid TOML: {exc}") from None
    return parse_mapping(data, source=str(path))


def _q(topic: str) -> str:
    return f'topics."{topic}"'


def parse_mapping(data: AbcMapping[str, Any], source: str = "<mapping>") -> Mapping:
    """Validate the parsed TOML content of a mapping file."""

    def err(key: str, reason: str) -> MappingError:
        return MappingError(source, key, reason)

    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise err(unknown[0], f"unknown key (allowed: {', '.join(sorted(_TOP_KEYS))})")
    version = data.get("version", 1)
    if version != 1:
        raise err("version", f"unsupported version {version!r} (expected 1)")
    origin = data.get("stamp_origin", "as_is")
    if origin not in STAMP_ORIGINS:
        raise err("stamp_origin", f"{origin!r} is not one of {', '.join(STAMP_ORIGINS)}")
    topics_in = data.get("topics", {})
    if not isinstance(topics_in, dict):
        raise err("topics", "must be a table of topics")
    rules: dict[str, TopicRule] = {t: TopicRule(t, t) for t in schema.TOPICS}
    for target, spec in topics_in.items():
        key = _q(target)
        mtype = schema.TOPICS.get(target)
        if mtype is None:
            raise err(key, f"unknown topic of our schema (known: {', '.join(schema.TOPICS)})")
        if isinstance(spec, str):
            spec = {"from": spec}
        if not isinstance(spec, dict):
            raise err(key, "must be a table (or the lab's topic name as a string)")
        bad = sorted(set(spec) - _TOPIC_KEYS)
        if bad:
            raise err(f"{key}.{bad[0]}", f"unknown key (allowed: {', '.join(sorted(_TOPIC_KEYS))})")
        src = spec.get("from", target)
        if not isinstance(src, str) or not src:
            raise err(f"{key}.from", "must be a non-empty topic name")
        passthrough = spec.get("passthrough", True)
        if not isinstance(passthrough, bool):
            raise err(f"{key}.passthrough", "must be true or false")
        fields_in = spec.get("fields", {})
        if not isinstance(fields_in, dict):
            raise err(f"{key}.fields", "must be a table")
        units = {f.name: f.unit for f in mtype.fields}
        frules: dict[str, FieldRule] = {}
        for fname, fspec in fields_in.items():
            fkey = f"{key}.fields.{fname}"
            if fname not in units:
                raise err(fkey, f"{target} has no field {fname!r} ({', '.join(units)})")
            frules[fname] = _field_rule(fname, fspec, units[fname], fkey, err)
        rules[target] = TopicRule(target, src, frules, passthrough)
    return Mapping(rules, origin, source)


def _field_rule(name: str, spec: Any, our_unit: str, key: str, err: Any) -> FieldRule:
    if isinstance(spec, str):
        spec = {"from": spec}
    if not isinstance(spec, dict):
        raise err(key, "must be a table or the lab's field name as a string")
    bad = sorted(set(spec) - _FIELD_KEYS)
    if bad:
        raise err(f"{key}.{bad[0]}", f"unknown key (allowed: {', '.join(sorted(_FIELD_KEYS))})")
    if "value" in spec:
        if len(spec) > 1:
            raise err(f"{key}.value", "a constant value excludes every other key")
        return FieldRule(name, None, value=spec["value"])
    src = spec.get("from", name)
    if not isinstance(src, str) or not src:
        raise err(f"{key}.from", "must be a non-empty field name (dotted for nested fields)")
    if "values" in spec:
        values = spec["values"]
        if not isinstance(values, dict) or not all(isinstance(v, str) for v in values.values()):
            raise err(f"{key}.values", "must be a table of their value = our value (strings)")
        if set(spec) - {"from", "values"}:
            raise err(f"{key}.values", "a value table excludes unit/scale/offset")
        return FieldRule(name, src, values={str(k): v for k, v in values.items()})
    scale = 1.0
    if "unit" in spec:
        unit = spec["unit"]
        if not isinstance(unit, str):
            raise err(f"{key}.unit", "must be a string")
        if our_unit in ("",):
            raise err(f"{key}.unit", f"field {name!r} has no unit")
        if our_unit == "km/h":
            if unit not in _KMH_UNITS:
                raise err(f"{key}.unit", f"{unit!r} is not a speed unit ({', '.join(_KMH_UNITS)})")
            scale = _KMH_UNITS[unit]
        else:
            conv = UNITS.get(unit)
            if conv is None:
                raise err(f"{key}.unit", f"unknown unit {unit!r} (known: {', '.join(UNITS)})")
            if conv[0] != our_unit:
                raise err(
                    f"{key}.unit", f"{unit!r} converts to {conv[0]}, but {name} is in {our_unit}"
                )
            scale = conv[1]
    for k in ("scale", "offset"):
        if k in spec:
            v = spec[k]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise err(f"{key}.{k}", "must be a finite number")
    if "scale" in spec:
        if "unit" in spec:
            raise err(f"{key}.scale", "give either unit or scale, not both")
        scale = float(spec["scale"])
    return FieldRule(name, src, scale=scale, offset=float(spec.get("offset", 0.0)))
