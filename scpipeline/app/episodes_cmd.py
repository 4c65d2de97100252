"""`scpipe episodes`: the episodes of a store, one line each (or JSON)."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from scpipeline.replay import whatif

__all__ = ["episodes"]

#: Column headings of the text listing, by key of ``whatif.list_episodes``.
HEADINGS = {
    "episode_id": "episode",
    "subject_id": "subject",
    "algorithm": "algorithm",
    "speed_bin": "bin",
    "initial_speed_kmh": "v0 (km/h)",
    "failed": "failed",
    "outcome": "outcome",
    "replays": "replays",
}


def _text(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.1f}"
    return str(v)


def episodes(
    store: Annotated[
        str,
        typer.Option("--store", help="The store: a folder, or a URL such as s3://bucket/store."),
    ],
    where: Annotated[
        str | None,
        typer.Option(help="SQL condition on episodes, e.g. \"algorithm = 'rss' AND danger\"."),
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the list as JSON.")] = False,
) -> None:
    """List the store's episodes: id, subject, algorithm, speed bin, outcome, replays."""
    from scpipeline.store import Store, StoreError, legacy

    try:
        found = Store.exists(store) or legacy.is_legacy(store)
    except StoreError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    if not found:
        typer.echo(f"error: no store at {store} (scpipe ingest creates one)", err=True)
        raise typer.Exit(2)
    try:
        rows = whatif.list_episodes(store, where)
    except (whatif.WhatIfError, StoreError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    if json_out:
        typer.echo(json.dumps(rows, indent=2))
        return
    keys = [k for k in HEADINGS if not rows or k in rows[0]]
    cells = [[_text(r.get(k)) for k in keys] for r in rows]
    widths = [max([len(HEADINGS[k]), *(len(c[i]) for c in cells)]) for i, k in enumerate(keys)]
    typer.echo("  ".join(HEADINGS[k].ljust(w) for k, w in zip(keys, widths, strict=True)))
    for c in cells:
        typer.echo("  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)))
    typer.echo(f"{len(rows)} episodes" + (f" where {where}" if where else ""))
