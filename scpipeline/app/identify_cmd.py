"""`scpipe identify`: each subject's own truck driver from its logged episodes
(:mod:`scpipeline.replay.identify`) into the store's ``driver_traits``."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from scpipeline.app import options, progress
from scpipeline.app.options import StoreOpt, StoreParamsOpt, WorkersOpt

__all__ = ["identify"]


def identify(
    store: StoreOpt,
    workers: WorkersOpt = 1,
    seed: Annotated[int, typer.Option(help="The seed of the search and its noise.")] = 0,
    subject: Annotated[
        list[str] | None, typer.Option(help="Only this subject (repeat for more).")
    ] = None,
    params: StoreParamsOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Identify every subject's truck driver from its logged episodes into `driver_traits`,
    with the store's recorded parameter set (--params laid over it).

    Exit status: 0 every subject identified; 1 some subjects skipped (too few usable
    episodes, each named on stderr); 2 refused (no store, an unknown subject, no subject
    that can be identified).
    """
    from scpipeline.replay import identify as ident
    from scpipeline.store import StoreError

    options.need_store(store)
    # The store's recorded set (its study's population), as `scpipe replay` uses.
    p = options.store_params(store, params).params
    try:
        summary = ident.identify(
            store,
            params=p,
            workers=workers,
            seed=seed,
            subjects=subject or None,
            progress=None if json_out else progress.Bar("identify"),
            say=lambda msg: typer.echo(options.printable(msg), err=True),
        )
    except (ValueError, StoreError) as err:
        options.fail(str(err))
    if json_out:
        typer.echo(json.dumps(summary.to_dict(), indent=2))
    else:
        typer.echo(
            f"{summary.subjects} subjects identified ({summary.rows} episode rows), "
            f"{len(summary.skipped)} skipped; parameters {summary.params_hash}"
        )
    if summary.skipped:  # done, but some subjects (named on stderr) have no driver
        raise typer.Exit(options.EXIT_PROBLEMS)
