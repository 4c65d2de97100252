"""``scpipe store ...``: maintenance of a store (vacuum, optimize, versions) and the
migration of a store of the old Parquet layout. Each command parses its options and calls
one library function; a store problem ends with a one-line message."""

from __future__ import annotations

import datetime
import json
from pathlib import Path
from typing import Annotated, Any

import typer

from scpipeline.app import options
from scpipeline.app.options import StoreOpt

app = typer.Typer(
    help="Maintain a store: vacuum, optimize, versions; migrate an old one.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.command()
def vacuum(
    store: StoreOpt,
    retention_hours: Annotated[
        float | None,
        typer.Option(
            help="Keep the files the table versions of these last hours need (default 168: "
            "time travel reaches a week back)."
        ),
    ] = None,
    leftover_hours: Annotated[
        float | None,
        typer.Option(
            help="Delete the uncommitted rows of writes started this long ago (default 24; "
            "0 only when no write is running)."
        ),
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Only report what would be removed.")
    ] = False,
) -> None:
    """Remove leftover rows of crashed or superseded writes, then unreferenced files."""
    from scpipeline.store import StoreError

    s = options.open_store(store)
    hours: dict[str, Any] = {}
    if retention_hours is not None:
        hours["retention_hours"] = retention_hours
    if leftover_hours is not None:
        hours["leftover_hours"] = leftover_hours
    try:
        result = s.vacuum(dry_run=dry_run, **hours)
    except StoreError as err:
        options.fail(str(err))
    verb = "would remove" if dry_run else "removed"
    for table, n in result.leftover_writes.items():
        typer.echo(f"{options.printable(table)}: {verb} the rows of {n} uncommitted write(s)")
    for table, n in result.files.items():
        typer.echo(f"{options.printable(table)}: {verb} {n} unreferenced file(s)")
    if not result.leftover_writes and not result.files:
        typer.echo("nothing to remove")


@app.command()
def optimize(store: StoreOpt) -> None:
    """Compact each table's small files (the rows and their order stay as they are)."""
    from scpipeline.store import StoreError

    s = options.open_store(store)
    try:
        result = s.optimize()
    except StoreError as err:
        options.fail(str(err))
    for table, n in result.items():
        typer.echo(
            f"{options.printable(table)}: {n['removed']} file(s) compacted into {n['added']}"
        )
    if not result:
        typer.echo("nothing to compact")


#: How many earlier generations ``store versions`` lists.
EARLIER_GENERATIONS = 5


def _commit_time(ms: Any) -> str:
    """A Delta commit's timestamp (ms since the epoch) as UTC text; "?" if it has none."""
    if not isinstance(ms, int | float):
        return "?"
    moment = datetime.datetime.fromtimestamp(ms / 1000.0, tz=datetime.UTC)
    return moment.strftime("%Y-%m-%d %H:%M:%S UTC")


def _history(uri: str, name: str, limit: int) -> list[tuple[int, str]]:
    """The latest ``limit`` commits of table ``name``: (version, UTC time), newest first."""
    from scpipeline.store import delta

    commits = delta.history(delta.join(uri, name), limit)
    return [(int(c.get("version", -1)), _commit_time(c.get("timestamp"))) for c in commits]


@app.command()
def versions(
    store: StoreOpt,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print JSON: each table's version, _parts first.")
    ] = False,
) -> None:
    """Print the store's generation (the version of _parts, which `scpipe report --as-of`
    takes) with its latest commits, and each table's current Delta version and commit time."""
    from scpipeline.store import StoreError

    s = options.open_store(store)
    try:
        result = s.versions()
        generations = _history(s.uri, "_parts", EARLIER_GENERATIONS + 1)
        times = {t: _history(s.uri, t, 1) for t in result if t != "_parts"}
    except StoreError as err:
        options.fail(str(err))
    if json_out:
        typer.echo(json.dumps(result, indent=2, sort_keys=True))
        return
    generation = result.get("_parts")
    latest = f" at {generations[0][1]}" if generations else ""
    typer.echo(f"generation {generation}{latest} (the version of _parts)")
    if len(generations) > 1:
        typer.echo("earlier generations (scpipe report --as-of GENERATION reads one):")
        for v, t in generations[1:]:
            typer.echo(f"  {v} at {t}")
    typer.echo("table versions:")
    for table, version in result.items():
        if table != "_parts":
            when = f" at {times[table][0][1]}" if times.get(table) else ""
            typer.echo(f"  {options.printable(table)}: {version}{when}")


@app.command()
def migrate(
    old: Annotated[Path, typer.Argument(help="The store of the old layout (manifest.json).")],
    new: Annotated[str, typer.Argument(help="The Delta store to write (folder or URL).")],
) -> None:
    """Copy every part of an old-layout store into a Delta store: same keys, entries, rows."""
    from scpipeline.store import StoreError, legacy

    try:
        store = legacy.migrate(old, new)
    except StoreError as err:
        options.fail(str(err))
    n = len(store.parts())
    typer.echo(f"{n} parts of {old} in {store.uri} ({', '.join(store.tables()) or 'no rows'})")
