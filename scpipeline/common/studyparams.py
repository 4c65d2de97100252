"""The parameter set a store records, and the one a command uses on it.

A simulated study's logs carry the parameter tree they were made with (the metadata record
``scpipe``: ``params_toml``, ``population``), which ingest keeps in the ``sources`` table;
:func:`study_parameters` reads it back. Every replay part records the set its replays were
made with (its entry's ``params_hash`` and ``params_toml``): :func:`replay_sets`.

:func:`choose` is the rule every command that reads a store follows (``replay``,
``report``, ``whatif``, ``params show --store``): the store's recorded set, with a
``--params`` file laid over it; a store that records none, the defaults (and it says so).
What it chose is said in one sentence (:attr:`Choice.said`), which the commands print and
the report shows.

Pure functions of plain values (the rows of ``sources``, the parts' entries): the store is
read by the callers.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import Any, Final

from scpipeline.common import paramfile
from scpipeline.core import params as P

__all__ = [
    "STUDY_RECORD",
    "Choice",
    "ParamsError",
    "StudyParameters",
    "choose",
    "from_toml",
    "replay_sets",
    "study_parameters",
]

#: The metadata record of a log that holds the study's parameters (``params_toml``: the
#: parameter tree as TOML; ``population``: the population's name).
STUDY_RECORD: Final = "scpipe"


@dataclass(frozen=True)
class StudyParameters:
    """The study's parameters as its logs carry them.

    ``tree``: the parameter tree (parsed ``params_toml``) when every source carries the same
    one, else None; ``population``: its population name ("" when unknown); ``sources``: the
    file names of the study's logs; ``synthetic``: some log carries the record, so the study
    was simulated by scpipeline; ``problem``: "" when the sources agree, else what is wrong,
    naming the sources.
    """

    tree: dict[str, Any] | None
    population: str
    sources: tuple[str, ...]
    synthetic: bool
    problem: str


def _record(metadata: Any) -> tuple[str, str] | None:
    """``(params_toml, population)`` of one source's metadata JSON; None without the record."""
    try:
        meta = json.loads(metadata) if isinstance(metadata, str) else None
    except ValueError:
        return None
    rec = meta.get(STUDY_RECORD) if isinstance(meta, dict) else None
    if not isinstance(rec, dict) or not isinstance(rec.get("params_toml"), str):
        return None
    return rec["params_toml"], str(rec.get("population", ""))


def study_parameters(sources: Iterable[tuple[Any, Any]] | None) -> StudyParameters:
    """The study's parameters from the ``sources`` table's ``(source, metadata)`` pairs
    (None: the store has no such table)."""
    pairs = list(sources) if sources is not None else []
    if not pairs:
        return StudyParameters(
            None, "", (), False, "the store has no sources table (ingested before study logs "
            "kept their metadata, or no study log): the study's parameters are not known"
        )  # fmt: skip
    groups: dict[tuple[str, str], list[str]] = {}
    lacking: list[str] = []
    for src, meta in pairs:
        rec, name = _record(meta), PurePath(str(src)).name
        (lacking if rec is None else groups.setdefault(rec, [])).append(name)
    names = tuple(sorted([*lacking, *(n for g in groups.values() for n in g)]))
    if not groups:
        why = f"no source carries the study's parameters (metadata record '{STUDY_RECORD}')"
        return StudyParameters(None, "", names, False, f"{why}: {', '.join(sorted(lacking))}")
    if len(groups) > 1 or lacking:
        parts = [
            f"population '{pop}' (parameters {hashlib.sha256(toml.encode()).hexdigest()[:8]}): "
            + ", ".join(sorted(g))
            for (toml, pop), g in sorted(groups.items())
        ]
        if lacking:
            parts.append("no parameters: " + ", ".join(sorted(lacking)))
        why = "the sources disagree on the study's parameters: " + "; ".join(parts)
        return StudyParameters(None, "", names, True, why)
    toml, pop = next(iter(groups))
    try:
        tree = tomllib.loads(toml)
    except tomllib.TOMLDecodeError as exc:
        why = f"the study's parameters do not parse as TOML ({exc}): {', '.join(names)}"
        return StudyParameters(None, pop, names, True, why)
    section = tree.get("population")
    population = pop or (str(section.get("name", "")) if isinstance(section, dict) else "")
    return StudyParameters(tree, population, names, True, "")


class ParamsError(ValueError):
    """A recorded parameter set that cannot be used (one line, naming the store's record)."""


def from_toml(text: str, what: str) -> P.Params:
    """The parameter set of a recorded tree (TOML, as :func:`paramfile.dumps` writes it);
    :class:`ParamsError` naming ``what`` if it does not parse or breaks a rule."""
    try:
        return P.from_dict(tomllib.loads(text))
    except (tomllib.TOMLDecodeError, P.ParamError) as exc:
        raise ParamsError(f"{what}: the recorded parameter set cannot be used: {exc}") from None


@dataclass(frozen=True)
class Choice:
    """The parameter set a command uses on a store, and where it comes from.

    ``origin``: ``"store"`` (the study's recorded set), ``"default"`` (the store records
    none), or either with ``"+file"`` (a ``--params`` file laid over it); ``said``: one
    sentence saying so, with the set's hash."""

    params: P.Params
    origin: str
    said: str

    @property
    def params_hash(self) -> str:
        return paramfile.params_hash(self.params)


def choose(study: StudyParameters, path: Path | None) -> Choice:
    """The parameter set of a command on a store whose study is ``study``: the study's
    recorded set (or the defaults, when it records none), with the ``--params`` file
    ``path`` (if any) laid over it. :class:`ParamsError` when the sources record
    disagreeing sets (and no file decides) or the recorded set cannot be used;
    ``paramfile.ParamFileError`` for a bad file."""
    base: P.Params | None = None
    if study.tree is not None:
        try:
            base = P.from_dict(study.tree)
        except P.ParamError as exc:
            raise ParamsError(
                f"the store's recorded parameter set (from {', '.join(study.sources)}) cannot "
                f"be used: {exc}; give --params FILE"
            ) from None
        where = f"the store's recorded set (population '{study.population}', from the study's logs)"
    elif study.synthetic and path is None:
        raise ParamsError(f"{study.problem}; give --params FILE to choose the parameter set")
    else:
        where = "the defaults (the store records no parameter set)"
    chosen = paramfile.load(path, base=base)
    origin = ("store" if base is not None else "default") + ("" if path is None else "+file")
    if path is not None:
        where = f"{path} laid over {where}"
    return Choice(chosen, origin, f"parameters: {where}; hash {paramfile.params_hash(chosen)}")


def replay_sets(entries: Mapping[str, Mapping[str, Any]]) -> dict[str, str | None]:
    """``{params_hash: params_toml or None}`` of the replay parts among ``entries`` (a
    snapshot's parts, by key): the sets the stored replays were made with (None: a part
    written before the replays recorded their whole set)."""
    out: dict[str, str | None] = {}
    for key, entry in entries.items():
        if not key.startswith("replay:") or not isinstance(entry.get("params_hash"), str):
            continue
        toml = entry.get("params_toml")
        h = entry["params_hash"]
        if out.get(h) is None:
            out[h] = toml if isinstance(toml, str) else None
    return dict(sorted(out.items()))
