"""A synthetic study's own truck drivers (``truth.parquet`` of ``scpipe simulate``) into
the store's ``driver_truth``: what the report compares the identified drivers with and
what the ``true`` truck of a replay drives by. ``scpipe identify`` never reads it."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from scpipeline import __version__
from scpipeline.contract import tables
from scpipeline.store import Store

__all__ = ["PART", "ingest_truth"]

#: The store part that holds ``driver_truth`` (one commit: a new truth replaces it).
PART = "truth"


def ingest_truth(path: Path | str, store_dir: Path | str) -> int:
    """Write the driver columns of the study's ``truth.parquet`` at ``path`` into the
    store's ``driver_truth`` (replacing an earlier truth); the number of episodes.
    ``ValueError`` naming the file and the column when one is missing or not numeric."""
    path = Path(path)
    try:
        raw = pl.read_parquet(path)
    except (OSError, pl.exceptions.PolarsError) as err:
        raise ValueError(f"{path}: not a readable truth.parquet ({err})") from err
    spec = tables.table("driver_truth")
    cols = []
    for name, dtype in spec.columns.items():
        if name not in raw.columns:
            raise ValueError(
                f"{path}: no column {name!r} (a truth.parquet of scpipe simulate has it)"
            )
        try:
            cols.append(raw[name].cast(dtype, strict=True))
        except pl.exceptions.PolarsError as err:
            raise ValueError(f"{path}: column {name!r} is not {dtype}") from err
    frame = pl.DataFrame(cols)
    entry = {"kind": "truth", "source": str(path), "version": __version__}
    Store(store_dir).write_part(PART, {"driver_truth": frame}, entry)
    return frame.height
