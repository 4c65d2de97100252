"""delta-rs glue: table locations, creation, appends, predicate deletes, commits retried on
conflicts with backoff, and SQL literals for predicates.

A store is a local folder or any URL delta-rs accepts (``s3://``, ``gs://``, ``az://``,
``abfs://``, ``file://``). Credentials come from the environment only (``AWS_*``,
``GOOGLE_*``, ``AZURE_*``, read by delta-rs and polars themselves): no storage option is ever
passed as an argument, so none can end up in a log or an error message.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Final, TypeVar

import polars as pl
from deltalake import CommitProperties, DeltaTable, WriterProperties, write_deltalake
from deltalake.exceptions import CommitFailedError, SchemaMismatchError, TableNotFoundError

from scpipeline.store.errors import StoreError, translated

T = TypeVar("T")

#: Attempts of one commit that keeps conflicting with concurrent ones (about a minute in all).
COMMIT_ATTEMPTS: Final = 40
_BACKOFF_S: Final = (0.02, 2.0)
# zstd level 3, as the Parquet store before it: small files, fast enough to write. Row
# groups of at most 128 Ki rows: a streaming read holds a few of them, whatever the table's
# size (a samples row group decodes to about 20 MB).
ROW_GROUP_ROWS: Final = 131_072
WRITER: Final = WriterProperties(
    compression="ZSTD", compression_level=3, max_row_group_size=ROW_GROUP_ROWS
)


def is_url(root: str) -> bool:
    """Whether ``root`` is a URL (``scheme://...``) rather than a local path."""
    return "://" in root


def root_uri(root: str | Path) -> str:
    """The store's location as delta-rs takes it: an absolute local path, or the URL."""
    text = str(root)
    if is_url(text):
        return text.rstrip("/")
    return str(Path(text).absolute())


def join(root: str, name: str) -> str:
    """The location of table ``name`` (a registry name or ``_parts``) in the store."""
    return f"{root}/{name}"


def literal(value: str) -> str:
    """``value`` as a SQL string literal for a delta-rs predicate (quotes doubled)."""
    return "'" + value.replace("'", "''") + "'"


def exists(uri: str) -> bool:
    """Whether a Delta table is at ``uri``."""
    with translated(f"cannot open {uri}"):
        return bool(DeltaTable.is_deltatable(uri))


def open_table(uri: str, version: int | None = None) -> DeltaTable:
    """The table at ``uri`` (at ``version``, else the latest)."""
    where = f"the table at {uri}" + (f" version {version}" if version is not None else "")
    with translated(f"cannot open {where}"):
        return DeltaTable(uri, version=version)


def open_latest(uri: str) -> DeltaTable | None:
    """The latest version of the table at ``uri``, ``None`` if there is no table."""
    with translated(f"cannot open the table at {uri}"):
        try:
            return DeltaTable(uri)
        except TableNotFoundError:
            return None


def refresh(dt: DeltaTable) -> None:
    """Bring ``dt`` to its table's latest version (reads only the newer commits)."""
    with translated(f"cannot open the table at {dt.table_uri}"):
        dt.update_incremental()


def latest_version(uri: str) -> int | None:
    """The latest version of the table at ``uri`` (``None`` if there is no table)."""
    dt = open_latest(uri)
    return None if dt is None else int(dt.version())


def retry(fn: Callable[[], T], what: str) -> T:
    """``fn()``, run again with a growing random backoff while its commit conflicts with a
    concurrent one (delta-rs's ``CommitFailedError``); other errors as ``StoreError``."""
    delay = _BACKOFF_S[0]
    for _ in range(COMMIT_ATTEMPTS):
        try:
            with translated(what):
                return fn()
        except StoreError as exc:
            if not isinstance(exc.__cause__, CommitFailedError):
                raise
        time.sleep(delay * (1.0 + random.random()))
        delay = min(delay * 2.0, _BACKOFF_S[1])
    raise StoreError(
        f"{what}: still conflicting with concurrent commits after {COMMIT_ATTEMPTS} attempts"
    )


def create(uri: str, schema: Mapping[str, pl.DataType], partition_by: Sequence[str]) -> None:
    """Create an empty table at ``uri`` unless one is there (two creators may race: the
    loser finds the winner's table)."""
    if exists(uri):
        return
    arrow = pl.DataFrame(schema=dict(schema)).to_arrow().schema
    try:
        with translated(f"cannot create the table at {uri}"):
            DeltaTable.create(uri, arrow, mode="ignore", partition_by=list(partition_by) or None)
    except StoreError:
        if not exists(uri):
            raise


def append(dt: DeltaTable, df: pl.DataFrame, what: str) -> int:
    """Append ``df`` to ``dt`` (one commit); the table's version after it.

    delta-rs counts an append as a read of the table, so a concurrent delete (another
    part's cleanup) makes it conflict: it is retried on the table brought up to date.
    """
    attempts = 0

    def attempt() -> int:
        nonlocal attempts
        attempts += 1
        if attempts > 1:
            dt.update_incremental()
        try:
            write_deltalake(
                dt,
                df,
                mode="append",
                # A column the registry gained since the table was made is added to it (the
                # rows written before read it as null); every frame has the registry's columns.
                schema_mode="merge",
                writer_properties=WRITER,
                commit_properties=CommitProperties(max_commit_retries=COMMIT_ATTEMPTS),
            )
        except SchemaMismatchError as exc:
            raise StoreError(
                f"{what}: the table in the store has another schema than the registry "
                f"(scpipeline/contract/tables.py): {exc}"
            ) from exc
        return int(dt.version())

    return retry(attempt, what)


def overwrite_where(dt: DeltaTable, df: pl.DataFrame, predicate: str) -> None:
    """Replace the rows of ``dt`` matching ``predicate`` by ``df`` (one commit, conflicting
    with any concurrent commit that touched those rows since ``dt``'s version)."""
    write_deltalake(dt, df, mode="overwrite", predicate=predicate, writer_properties=WRITER)


def delete_where(uri: str, predicate: str, what: str) -> bool:
    """Delete the rows matching ``predicate`` (no commit if none match); whether any were."""

    def attempt() -> bool:
        metrics = DeltaTable(uri).delete(predicate, writer_properties=WRITER)
        return bool(metrics.get("num_deleted_rows", 0))

    return retry(attempt, what)


def read(table: DeltaTable) -> pl.LazyFrame:
    """A lazy scan of ``table`` at the version it was opened at."""
    with translated(f"cannot read the table at {table.table_uri}"):
        return pl.scan_delta(table)


def history(uri: str, limit: int | None = None) -> list[dict[str, Any]]:
    """The table's commits, newest first."""
    with translated(f"cannot read the history of {uri}"):
        return list(DeltaTable(uri).history(limit))
