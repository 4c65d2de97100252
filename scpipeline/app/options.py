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

import json
import math
import sys
import unicodedata
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Final, NoReturn

import typer
import typer.core

if TYPE_CHECKING:
    from scpipeline.common.studyparams import Choice
    from scpipeline.core.params import Params
    from scpipeline.store import Store

__all__ = [
    "EXIT_PROBLEMS",
    "EXIT_REFUSED",
    "AllowMixedOpt",
    "EpisodesCommand",
    "MemoryGbOpt",
    "ParamsOpt",
    "PopulationOpt",
    "RootGroup",
    "StoreOpt",
    "StoreParamsOpt",
    "WhereCommand",
    "WhereOpt",
    "WorkersOpt",
    "cell",
    "fail",
    "json_text",
    "jsonable",
    "load_params",
    "need_store",
    "open_store",
    "printable",
    "store_params",
    "usage_line",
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


def jsonable(value: Any) -> Any:
    """``value`` with every float that JSON cannot hold replaced, in nested dicts, lists
    and tuples too: NaN as None (``null``), an infinity as the string ``"inf"`` / ``"-inf"``
    (as a store's outcome columns are read: ``pet_s`` is ``inf`` when the lagging vehicle
    never enters); any other value that is not plain JSON as its ``str``."""
    if isinstance(value, float):
        if math.isnan(value):
            return None
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return value
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if value is None or isinstance(value, str | int):
        return value
    try:  # numpy scalars and the like
        item = value.item()
    except AttributeError:
        return str(value)
    return jsonable(item) if isinstance(item, float | int | bool | str) else str(value)


def json_text(value: Any, *, sort_keys: bool = False) -> str:
    """``value`` as strict JSON (:func:`jsonable`: never a bare ``NaN`` or ``Infinity``),
    indented by 2."""
    return json.dumps(jsonable(value), indent=2, sort_keys=sort_keys, allow_nan=False)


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


def usage_line(err: typer.TyperException) -> str:
    """The one line (without ``error:``) that refuses a command line the parser could not
    take: the command, what is wrong, the closest option for an unknown one, and where
    the options are listed (``--help``)."""
    ctx = getattr(err, "ctx", None)
    path = str(getattr(ctx, "command_path", "")) or "scpipe"
    option = getattr(err, "option_name", None)
    if option is not None:  # an unknown option; its close matches, best first
        close = list(getattr(err, "possibilities", None) or ())
        hint = f" (did you mean {close[0]}?)" if close else ""
        what = f"no such option {option}{hint}"
    else:
        what = " ".join(err.format_message().split()).rstrip(".")
    return f"{path}: {what}; see {path} --help"


def _usage_error(err: typer.TyperException) -> bool:
    """Whether ``err`` is the parser's refusal of a command line (click's ``UsageError``,
    exit code 2, which typer does not export by name), not its help for a bare group."""
    return err.exit_code == EXIT_REFUSED and type(err).__name__ != "NoArgsIsHelpError"


class RootGroup(typer.core.TyperGroup):
    """The ``scpipe`` command group: a command line it cannot parse (an unknown option, a
    missing or bad value) ends with one ``error:`` line and exit code 2, like every other
    refused input, instead of the parser's usage block; the help of a bare group, an abort
    and the commands' own exits are as the parser has them."""

    def main(  # type: ignore[override]
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except typer.TyperException as err:
            if not _usage_error(err):  # shown as the parser shows it
                show = getattr(err, "show", None)
                if show is None:
                    typer.echo(err.format_message(), err=True)
                else:
                    show()
                sys.exit(err.exit_code)
            typer.echo(f"error: {printable(usage_line(err), backslash=False)}", err=True)
            sys.exit(EXIT_REFUSED)
        except typer.Abort:
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        sys.exit(code if isinstance(code, int) else 0)


def where_columns(extra: Sequence[str] = ()) -> str:
    """The columns a ``--where`` condition may name (the ``episodes`` table's, then
    ``extra``), as one line; the registry is imported here, when help is asked for."""
    from scpipeline.contract import tables

    return ", ".join((*tables.table("episodes").names, *extra))


class WhereCommand(typer.core.TyperCommand):
    """A command with ``--where``: its help ends with the columns a condition may use
    (computed when the help is shown, so that loading the command line loads no table
    registry)."""

    #: Columns the command adds to the episodes' own for its condition.
    extra_columns: tuple[str, ...] = ()

    def format_epilog(self, ctx: Any, formatter: Any) -> None:
        formatter.write_paragraph()
        with formatter.indentation():
            formatter.write_text(
                "Columns a --where condition may use: " + where_columns(self.extra_columns) + "."
            )
        super().format_epilog(ctx, formatter)


class EpisodesCommand(WhereCommand):
    """``scpipe episodes``: its condition may also use the replay counts it lists."""

    extra_columns = ("replays", "invalid_replays")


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
