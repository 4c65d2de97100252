"""Snapshots: the committed parts of one ``_parts`` version and the data tables' versions
that go with it, and the reads through them.

A data row is visible when its (``_part``, ``_txn``) is committed in the snapshot's
``_parts`` version: rows of a write in progress, of a crashed write and of a superseded
write are never seen, whatever the data tables hold.

Which version of a data table goes with ``_parts`` version V:

- the rows of a part committed at V were appended at or before the version its record
  names (``versions``), and they are deleted only after a later ``_parts`` commit has
  superseded or removed the part. So the largest version the records of V name is a
  version that holds every committed row of V: :meth:`Store.snapshot` with ``as_of``
  reads each table there (until ``vacuum`` removes its files, see the retention);
- for the latest state the table's latest version is used if ``_parts`` is still at V once
  it is known (no deletion can follow V's commits before a newer ``_parts`` commit), so
  compaction and vacuum never make a current read fail; otherwise the rule above.
"""

from __future__ import annotations

import bisect
from collections.abc import Collection, Iterator, Mapping, Sequence
from typing import Any

import polars as pl
from deltalake import DeltaTable

from scpipeline.contract import tables
from scpipeline.store import delta, frames, parts, verify
from scpipeline.store.errors import StoreError, translated
from scpipeline.store.handles import Handles


class Snapshot:
    """The committed state of a store at one ``_parts`` version; made by
    :meth:`Store.snapshot`. Reads through one snapshot are consistent across tables."""

    def __init__(
        self,
        handles: Handles,
        version: int,
        records: Mapping[str, parts.PartRecord],
        *,
        latest: bool,
    ) -> None:
        """The state of ``records``, ``_parts`` version ``version`` of the store whose open
        tables are ``handles``; ``latest``: whether it was the latest version when taken
        (else a snapshot ``as_of`` an older one)."""
        self._handles = handles
        self._root = handles.root
        self._version = version
        self._records = dict(records)
        self._latest = latest
        self._pinned: dict[str, DeltaTable] = {}

    @property
    def version(self) -> int:
        """The ``_parts`` version (bumped by every committed write or removal)."""
        return self._version

    @property
    def records(self) -> dict[str, parts.PartRecord]:
        """The committed parts' full records, by key (sorted)."""
        return dict(self._records)

    def parts(self) -> dict[str, dict[str, Any]]:
        """Each committed part's entry with its ``rows`` per table, sorted by key."""
        return {k: r.public() for k, r in self._records.items()}

    def tables(self) -> list[str]:
        """Sorted names of the tables that hold rows of at least one part."""
        return sorted({t for r in self._records.values() for t, n in r.rows.items() if n})

    def versions(self) -> dict[str, int]:
        """The Delta version each table with rows is read at (``{table: version}``, sorted),
        to record beside what was computed from this snapshot."""
        return {t: self._pin(t) for t in self.tables()}

    def manifest(self) -> dict[str, Any]:
        """``{"generation": version, "parts": parts()}``, the shape of the old manifest."""
        return {"generation": self._version, "parts": self.parts()}

    def _pin(self, table: str) -> int:
        """The version ``table`` is read at (see the module docstring)."""
        return int(self._table(table).version())

    def _table(self, table: str) -> DeltaTable:
        """``table`` opened at the version this snapshot reads it at."""
        pinned = self._pinned.get(table)
        if pinned is not None:
            return pinned
        recorded = max(
            (r.versions[table] for r in self._records.values() if table in r.versions),
            default=None,
        )
        if recorded is None:
            raise StoreError(f"table {table!r} has no rows in this snapshot")
        dt = None
        if self._latest:
            dt = self._handles.pinned_latest(table)
            if dt is None:
                raise verify.damaged(
                    self._root, table, "is missing (the part table has rows in it)"
                )
            if dt.version() < recorded:
                raise verify.damaged(
                    self._root,
                    table,
                    f"ends at version {dt.version()}, the part table records version {recorded}",
                )
            if self._handles.parts_version() != self._version:
                dt = None
        if dt is None:
            dt = self._handles.pinned(table, recorded)
        checked = (table, int(dt.version()), self._version)
        if not self._handles.was_checked(checked):
            verify.check_table(self._root, table, dt, self._records)
            self._handles.mark_checked(checked)
        self._pinned[table] = dt
        return dt

    def verify(self) -> None:
        """Check every table with rows against the commit point and its Delta log (from the
        log's metadata; see :mod:`scpipeline.store.verify`), as each read does for its own
        table: ``StoreError`` naming the first damaged table."""
        for table in self.tables():
            self._table(table)

    def scan(
        self,
        table: str,
        columns: Sequence[str] | None = None,
        where: pl.Expr | None = None,
        *,
        ordered: bool = False,
    ) -> pl.LazyFrame:
        """The committed rows of ``table`` as a lazy frame (``pl.LazyFrame()`` if there are
        none). ``where`` may use the table's columns, ``bucket`` (partitioned tables: only
        the matching partitions are read) and ``_part``/``_txn``/``_row``; it and the column
        selection are pushed down to the files. Unordered unless ``ordered`` (then as
        :meth:`read`, which needs the selected rows in memory to sort them)."""
        spec = frames.check_table_name(table)
        names = _columns(spec, columns)
        txns = parts.committed_txns(self._records, table)
        if not txns:
            return pl.LazyFrame()
        lf = delta.read(self._table(table)).filter(pl.col(frames.TXN).is_in(txns))
        lf = _with_new_columns(lf, spec)
        if where is not None:
            lf = lf.filter(where)
        if ordered:
            rank = {frames.encode_key(k): i for i, k in enumerate(self._records)}
            order = pl.col(frames.PART).replace_strict(rank, return_dtype=pl.Int64)
            lf = lf.sort(order, pl.col(frames.ROW))
        return lf.select(names)

    def batches(
        self,
        table: str,
        columns: Sequence[str] | None = None,
        where: pl.Expr | None = None,
        *,
        buckets: Collection[int] | None = None,
    ) -> Iterator[pl.DataFrame]:
        """The committed rows of ``table``, one row group of a file (``ROW_GROUP_ROWS``
        rows) at a time, so memory holds one batch whatever the table's size.

        ``buckets`` (partitioned tables; e.g. ``tables.shard_buckets(i, n)``) selects the
        partitions before any file is opened, files without a committed write are skipped
        by their statistics, and ``where`` (the table's columns, ``bucket``, ``_part``,
        ``_txn``, ``_row``) filters each batch. Unordered: one part's rows, even one
        episode's, may come in several frames; an empty batch is not yielded.
        """
        spec = frames.check_table_name(table)
        names = _columns(spec, columns)
        txns = sorted(parts.committed_txns(self._records, table))
        if not txns:
            return
        dt = self._table(table)
        bucket = f"partition.{tables.BUCKET}"
        with translated(f"cannot list the files of table {table!r} at {dt.table_uri}"):
            files = pl.DataFrame(dt.get_add_actions(flatten=True)).with_columns(
                pl.Series("uri", dt.file_uris())
            )
        if buckets is not None and frames.partitioned(spec):
            files = files.filter(pl.col(bucket).is_in(list(buckets)))
        for row in files.iter_rows(named=True):
            low, high = row.get(f"min.{frames.TXN}"), row.get(f"max.{frames.TXN}")
            if low is not None and high is not None:
                i = bisect.bisect_left(txns, low)
                if i == len(txns) or txns[i] > high:
                    continue  # no committed write in this file
            for offset in range(0, int(row["num_records"]), delta.ROW_GROUP_ROWS):
                # A slice first: polars reads only the row group(s) it covers.
                lf = pl.scan_parquet(row["uri"]).slice(offset, delta.ROW_GROUP_ROWS)
                if frames.partitioned(spec):
                    value = pl.lit(row[bucket], frames.BUCKET_DTYPE)
                    lf = lf.with_columns(value.alias(tables.BUCKET))
                lf = _with_new_columns(lf.filter(pl.col(frames.TXN).is_in(txns)), spec)
                if where is not None:
                    lf = lf.filter(where)
                with translated(f"cannot read table {table!r} file {row['uri']}"):
                    batch = lf.select(names).collect()
                if batch.height:
                    yield batch

    def read(
        self,
        table: str,
        columns: Sequence[str] | None = None,
        where: pl.Expr | None = None,
        *,
        ordered: bool = True,
    ) -> pl.DataFrame:
        """The committed rows of ``table`` (only ``columns``; only those matching ``where``)
        in the order they were written: parts in sorted-key order, each part's rows in its
        append order, one chunk per append (without ``where``). ``pl.DataFrame()`` (no
        columns) if no part has rows there. ``ordered=False``: in no particular order,
        without the sort's copy of the rows (for a caller that sorts them by their key)."""
        lf = self.scan(table, columns, where, ordered=ordered)
        if not parts.committed_txns(self._records, table):
            return pl.DataFrame()
        uri = delta.join(self._root, table)
        with translated(f"cannot read table {table!r} at {uri} version {self._pin(table)}"):
            df = lf.collect()
        if where is None:
            expected = sum(r.rows.get(table, 0) for r in self._records.values())
            if df.height != expected:
                raise StoreError(
                    f"table {table!r} at {uri} version {self._pin(table)}: {df.height} "
                    f"committed rows found, the part table records {expected}; the store is "
                    "damaged (were files removed by hand?)"
                )
            df = _as_appended(
                df, [n for r in self._records.values() for n in r.chunks.get(table, [])]
            )
        return df


def _with_new_columns(lf: pl.LazyFrame, spec: tables.Table) -> pl.LazyFrame:
    """``lf`` with the registry columns its table was written without (a column added to
    the registry later; the next append adds it to the table) as nulls of their dtype."""
    have = set(lf.collect_schema().names())
    missing = [name for name in spec.names if name not in have]
    if not missing:
        return lf
    return lf.with_columns(pl.lit(None, dtype=spec.columns[name]).alias(name) for name in missing)


def _as_appended(df: pl.DataFrame, sizes: Sequence[int]) -> pl.DataFrame:
    """``df`` as one compact chunk per append (``sizes``, in order), the frame the old
    layout's row groups gave: same values, same memory layout."""
    if sum(sizes) != df.height or len(sizes) <= 1:
        return df.rechunk()
    pieces, offset = [], 0
    for n in sizes:
        pieces.append(df.slice(offset, n).rechunk())
        offset += n
    return pl.concat(pieces, how="vertical", rechunk=False)


def _columns(spec: tables.Table, columns: Sequence[str] | None) -> list[str]:
    """The registry columns to return; ``StoreError`` naming any unknown one."""
    if columns is None:
        return list(spec.names)
    if isinstance(columns, str):
        raise StoreError(f"table {spec.name!r}: columns must be a list of names, not a str")
    missing = [c for c in columns if c not in spec.columns]
    if missing:
        raise StoreError(
            f"table {spec.name!r} has no column(s) {', '.join(missing)} "
            f"(registry columns: {', '.join(spec.names)})"
        )
    return list(columns)
