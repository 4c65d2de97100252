"""Parameter files: TOML in, TOML out (the tree itself lives in scpipeline.core.params)."""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path
from typing import Any

from scpipeline.core import params as P

__all__ = ["ParamFileError", "dumps", "load", "params_hash"]


class ParamFileError(ValueError):
    """A parameter file that cannot be read or holds an invalid value."""


def load(path: Path | None) -> P.Params:
    """The defaults overridden by the TOML file ``path`` (any subset of sections/keys)."""
    if path is None:
        return P.Params()
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParamFileError(f"{path}: no such parameter file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ParamFileError(f"{path}: not valid TOML: {err}") from None
    try:
        return P.from_dict(data)
    except P.ParamError as err:
        raise ParamFileError(f"{path}: {err}") from None


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def dumps(params: P.Params, *, comments: bool = True) -> str:
    """The whole tree as TOML, one table per section, each key with its documentation."""
    docs = P.field_docs()
    lines: list[str] = []
    for section, values in P.to_dict(params).items():
        lines.append(f"[{section}]")
        for key, v in values.items():
            doc = docs[section].get(key, "")
            suffix = f"  # {doc}" if comments and doc else ""
            lines.append(f"{key} = {_value(v)}{suffix}")
        lines.append("")
    return "\n".join(lines)


def params_hash(params: P.Params) -> str:
    """A short stable hash of the parameter set (recorded with every replay)."""
    text = json.dumps(P.to_dict(params), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]
