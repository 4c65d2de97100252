"""Parameter files: TOML in, TOML out (the tree itself lives in scpipeline.core.params)."""

from __future__ import annotations

import hashlib
import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from scpipeline.core import params as P

__all__ = [
    "POPULATIONS",
    "ParamFileError",
    "dumps",
    "load",
    "load_population",
    "params_hash",
    "population_path",
]

#: The population presets shipped with the package (``scpipeline/data/population-NAME.toml``).
POPULATIONS = ("paper", "legacy")


class ParamFileError(ValueError):
    """A parameter file that cannot be read or holds an invalid value."""


def _read(path: Path, what: str) -> dict[str, Any]:
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (FileNotFoundError, IsADirectoryError):
        raise ParamFileError(f"{path}: no such {what}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ParamFileError(f"{path}: not valid TOML: {err}") from None


def load(path: Path | None, base: P.Params | None = None) -> P.Params:
    """``base`` (default: the defaults) overridden by the TOML file ``path`` (any subset of
    sections/keys)."""
    if path is None:
        return base or P.Params()
    data = _read(path, "parameter file")
    try:
        return P.from_dict(data, base=base)
    except P.ParamError as err:
        raise ParamFileError(f"{path}: {err}") from None


def population_path(spec: str | Path) -> Path:
    """The file of a population: a shipped preset's name (:data:`POPULATIONS`) or a path."""
    if str(spec) in POPULATIONS:
        ref = resources.files("scpipeline") / "data" / f"population-{spec}.toml"
        return Path(str(ref))
    return Path(spec)


def load_population(spec: str | Path, base: P.Params | None = None) -> P.Params:
    """``base`` (default: the defaults) with the population file ``spec`` (a preset's name or
    a path) laid over it: a TOML overlay of the parameter tree that sets only its own
    sections and keys and must have a ``[population]`` table with a ``name``."""
    path = population_path(spec)
    data = _read(path, "population file")
    pop = data.get("population")
    if not isinstance(pop, dict) or not isinstance(pop.get("name"), str) or not pop["name"]:
        raise ParamFileError(
            f"{path}: not a population file: needs a [population] table with a name"
        )
    try:
        return P.from_dict(data, base=base)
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
