"""`scpipe episodes`: the episodes of a store, one line each (or JSON).

The text listing prints every value from the store escaped (:func:`options.printable`): an
id holding a line break or a terminal control sequence shows as its escape, so no line of
the listing can be forged; ``--json`` gives the values as they are.
"""

from __future__ import annotations

from typing import Annotated

import typer

from scpipeline.app import options
from scpipeline.app.options import StoreOpt, WhereOpt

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
    "invalid_replays": "invalid",
}


def episodes(
    store: StoreOpt,
    where: WhereOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the list as JSON.")] = False,
) -> None:
    """List the store's episodes: id, subject, algorithm, speed bin, outcome, and the
    valid and invalid replays stored of each."""
    from scpipeline.replay import whatif
    from scpipeline.store import StoreError

    options.need_store(store)
    try:
        rows = whatif.list_episodes(store, where)
    except (whatif.WhatIfError, StoreError) as err:
        options.fail(str(err))
    if json_out:
        typer.echo(options.json_text(rows))
        return
    keys = [k for k in HEADINGS if not rows or k in rows[0]]
    cells = [[options.cell(r.get(k), digits=1) for k in keys] for r in rows]
    widths = [max([len(HEADINGS[k]), *(len(c[i]) for c in cells)]) for i, k in enumerate(keys)]
    typer.echo("  ".join(HEADINGS[k].ljust(w) for k, w in zip(keys, widths, strict=True)))
    for c in cells:
        typer.echo("  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)))
    shown = f" where {options.printable(where)}" if where else ""
    typer.echo(f"{len(rows)} episodes{shown}")
