"""What the `scpipe` commands share: their common options, how they refuse input, and how
they print what a store holds.

Exit codes, one per kind of outcome (README, "The commands"): 0 done; 1 done, but something
the output names went wrong (a failed interaction of ``sim``, a quarantined source of
``ingest``, a failed report section, a problem of the demo); 2 the command or its input was
refused (a bad option, a missing or unreadable store, a condition or parameter file that
cannot be used), with one line on stderr that starts ``error:``.

Nothing here imports more than typer: ``scpipe --version`` and ``--help`` stay fast, and each
command imports what it uses when it runs.
"""

from __future__ import annotations

import math
import unicodedata
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Final, NoReturn

import typer

if TYPE_CHECKING:
    from scpipeline.common.studyparams import Choice
    from scpipeline.core.params import Params
    from scpipeline.store import Store

__all__ = [
    "EXIT_PROBLEMS",
    "EXIT_REFUSED",
    "AllowMixedOpt",
    "MemoryGbOpt",
    "ParamsOpt",
    "PopulationOpt",
    "StoreOpt",
    "StoreParamsOpt",
    "WhereOpt",
    "WorkersOpt",
    "cell",
    "fail",
    "load_params",
    "need_store",
    "open_store",
    "printable",
    "store_params",
]

#: The command ran, but something it names went wrong.
EXIT_PROBLEMS: Final = 1
#: The command or its input was refused (one ``error:`` line).
EXIT_REFUSED: Final = 2

StoreOpt = Annotated[
    str, typer.Option("--store", help="The store: a folder, or a URL such as s3://bucket/store.")
]
ParamsOpt = Annotated[
    Path | None,
    typer.Option("--params", help="TOML file overriding any subset of the parameters."),
]
StoreParamsOpt = Annotated[
    Path | None,
    typer.Option(
        "--params",
        help="TOML file overriding any subset of the store's recorded parameter set (the "
        "one its study was simulated with; the defaults if it records none).",
    ),
]
AllowMixedOpt = Annotated[
    bool,
    typer.Option(
        "--allow-mixed",
        help="Show replays made under different parameter sets separately, one set at a "
        "time, instead of refusing to pool them.",
    ),
]
MemoryGbOpt = Annotated[
    float,
    typer.Option(
        "--memory-gb",
        min=0.05,
        help="Memory budget of the replay, GB: the episodes held at a time follow it.",
    ),
]
PopulationOpt = Annotated[
    str,
    typer.Option(
        "--population",
        help="Truck-driver population: a shipped preset (paper, legacy) or a population "
        "TOML file; --params applies on top.",
    ),
]
WorkersOpt = Annotated[int, typer.Option(min=1, help="Worker processes.")]
WhereOpt = Annotated[
    str | None,
    typer.Option(help="SQL condition on episodes, e.g. \"algorithm = 'rss' AND danger\"."),
]

#: Unicode categories printed as escapes: controls, format characters (such as the
#: direction overrides) and line or paragraph separators.
_UNPRINTABLE: Final = frozenset(("Cc", "Cf", "Zl", "Zp"))


def printable(text: str, *, backslash: bool = True) -> str:
    """``text`` as one line of a terminal shows it unambiguously: a control or format
    character or a line separator as its Python escape (``\\n``, ``\\x1b``, ``\\u202e``),
    and a backslash as ``\\\\`` (unless ``backslash`` is false: a message that quotes a value
    with ``repr`` has escaped it already), every other character as it is. A string from a
    store (an episode id, a reason) printed this way can neither break a line nor forge one."""
    if text.isprintable() and not (backslash and "\\" in text):
        return text
    out = []
    for ch in text:
        if (backslash and ch == "\\") or unicodedata.category(ch) in _UNPRINTABLE:
            out.append(ch.encode("unicode_escape").decode("ascii"))
        else:
            out.append(ch)
    return "".join(out)


def cell(value: Any, digits: int = 2) -> str:
    """A value as a cell of a text table: ``-`` for none or NaN, yes / no, a float with
    ``digits`` decimals, any other value :func:`printable`."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:.{digits}f}"
    return printable(str(value))


def fail(message: str) -> NoReturn:
    """Refuse the command: ``error: MESSAGE`` as one line on stderr, exit code 2."""
    line = " ".join(part.strip() for part in message.splitlines() if part.strip())
    typer.echo(f"error: {printable(line, backslash=False)}", err=True)
    raise typer.Exit(EXIT_REFUSED)


def need_store(store: str) -> None:
    """Refuse the command when ``store`` (a folder or URL) holds no store. A store of the
    old layout passes: opening it refuses it with how to migrate."""
    from scpipeline.store import Store, StoreError, legacy

    try:
        found = Store.exists(store) or legacy.is_legacy(store)
    except StoreError as err:
        fail(str(err))
    if not found:
        fail(f"no store at {store} (scpipe ingest creates one; scpipe demo builds a whole one)")


def open_store(store: str) -> Store:
    """The store at ``store``; the command is refused if there is none or it cannot be
    opened (one of the old layout: with how to migrate it)."""
    from scpipeline.store import Store, StoreError

    need_store(store)
    try:
        return Store(store)
    except StoreError as err:
        fail(str(err))


def load_params(path: Path | None, population: str | None = None) -> Params:
    """The parameters: the defaults, with the population file (if any), then ``path``; the
    command is refused when a file cannot be read or breaks a rule."""
    from scpipeline.common import paramfile

    try:
        base = None if population is None else paramfile.load_population(population)
        return paramfile.load(path, base=base)
    except paramfile.ParamFileError as err:
        fail(str(err))


def store_params(store: str, path: Path | None) -> Choice:
    """The parameter set a command uses on ``store`` (its recorded set, ``path`` laid over
    it; the defaults when it records none) and where it comes from; the command is refused
    when the store cannot be read, its sources disagree (without ``path``) or a file is bad."""
    from scpipeline.common import paramfile, studyparams
    from scpipeline.replay import paramset
    from scpipeline.store import StoreError

    try:
        return paramset.choose(open_store(store), path)
    except (StoreError, studyparams.ParamsError, paramfile.ParamFileError) as err:
        fail(str(err))
