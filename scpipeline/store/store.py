"""The :class:`Store`: a folder (or URL) of Delta tables organised in parts."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import polars as pl
from deltalake import DeltaTable

from scpipeline.store import delta, frames, maintenance, parts, reader, writer
from scpipeline.store.errors import StoreError
from scpipeline.store.parts import PartRecord


class Store:
    """A store of Delta tables organised in parts; see :mod:`scpipeline.store`.

    The state lives in the tables, not in this object: any number of ``Store`` objects, in
    any number of processes, may read and write one store at once.
    """

    def __init__(self, root: str | Path) -> None:
        self._uri = delta.root_uri(root)
        # Tables opened at their latest version, kept to read only newer commits next time
        # (so a Store object is not to be shared between threads).
        self._open: dict[str, DeltaTable] = {}
        if self._latest(parts.NAME) is None:
            _refuse_old_layout(self._uri)
            raise StoreError(f"no store at {self._uri} (use Store.create)")

    @staticmethod
    def location(root: str | Path) -> str:
        """Where a store at ``root`` is (an absolute local path or the URL), as
        :attr:`uri` names it, whether or not one is there."""
        return delta.root_uri(root)

    @staticmethod
    def exists(root: str | Path) -> bool:
        """Whether a store is at ``root`` (without opening it)."""
        return delta.exists(delta.join(delta.root_uri(root), parts.NAME))

    @classmethod
    def create(cls, root: str | Path) -> Store:
        """Create the store (a local folder with its parents, or at a URL) unless it
        exists; open it."""
        uri = delta.root_uri(root)
        _refuse_old_layout(uri)
        if not delta.is_url(uri):
            try:
                Path(uri).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreError(f"cannot create the store folder {uri}: {exc}") from exc
        parts.create(delta.join(uri, parts.NAME))
        return cls(uri)

    @property
    def uri(self) -> str:
        """Where the store is: an absolute local path or a URL."""
        return self._uri

    @property
    def root(self) -> Path:
        """The store folder (absolute; local stores only, else ``StoreError``)."""
        if delta.is_url(self._uri):
            raise StoreError(f"store {self._uri} is not a local folder")
        return Path(self._uri)

    @property
    def name(self) -> str:
        """The last component of the store's path (``store`` for ``/data/study/store``)."""
        return self._uri.rstrip("/").rsplit("/", 1)[-1]

    def __repr__(self) -> str:
        return f"Store({self._uri!r})"

    # ------------------------------------------------------------------ reading

    def snapshot(self, as_of: int | None = None) -> reader.Snapshot:
        """The committed state now, or at ``_parts`` version ``as_of`` (time travel, as far
        back as the last ``vacuum`` retention allows). Reads through it are consistent
        across tables; ``Snapshot.versions()`` names what they read."""
        dt = self._parts_table()
        latest = int(dt.version())
        if as_of is None or as_of == latest:
            records = parts.read_all(dt)
            return reader.Snapshot(self._uri, latest, records, parts_version=self._parts_version)
        if not 0 <= as_of < latest:
            raise StoreError(f"store {self._uri} has no version {as_of} (latest: {latest})")
        old = delta.open_table(delta.join(self._uri, parts.NAME), as_of)
        return reader.Snapshot(self._uri, as_of, parts.read_all(old))

    def _latest(self, name: str) -> DeltaTable | None:
        """Table ``name`` (``_parts`` or a data table) at its latest version, if it exists."""
        dt = self._open.get(name)
        if dt is not None:
            delta.refresh(dt)
            return dt
        dt = delta.open_latest(delta.join(self._uri, name))
        if dt is not None:
            self._open[name] = dt
        return dt

    def _parts_table(self) -> DeltaTable:
        """The latest ``_parts``."""
        dt = self._latest(parts.NAME)
        if dt is None:
            raise StoreError(f"no store at {self._uri} (its part table is gone)")
        return dt

    def _parts_cached(self) -> DeltaTable:
        """``_parts`` at the version it was last read at (not brought up to date)."""
        dt = self._open.get(parts.NAME)
        return dt if dt is not None else self._parts_table()

    def _parts_version(self) -> int:
        return int(self._parts_table().version())

    def _appendable(self, table: str) -> DeltaTable:
        """Data table ``table`` to append to, created (empty, partitioned) if absent. Not
        brought up to date: an append commits on top of whatever came in between."""
        dt = self._open.get(table)
        if dt is None:
            uri = delta.join(self._uri, table)
            spec = frames.check_table_name(table)
            delta.create(uri, frames.storage_schema(spec), frames.partition_columns(spec))
            dt = self._open[table] = delta.open_table(uri)
        return dt

    def read(
        self,
        table: str,
        columns: Sequence[str] | None = None,
        where: pl.Expr | None = None,
        *,
        ordered: bool = True,
    ) -> pl.DataFrame:
        """The committed rows of ``table`` now (see :meth:`Snapshot.read`): parts in
        sorted-key order, rows as written (unless not ``ordered``); ``pl.DataFrame()`` if
        no part has rows there."""
        return self.snapshot().read(table, columns, where, ordered=ordered)

    def scan(
        self,
        table: str,
        columns: Sequence[str] | None = None,
        where: pl.Expr | None = None,
        *,
        ordered: bool = False,
    ) -> pl.LazyFrame:
        """A lazy frame over the committed rows of ``table`` now (see
        :meth:`Snapshot.scan`): ``where`` on ``bucket`` reads only those partitions."""
        return self.snapshot().scan(table, columns, where, ordered=ordered)

    def parts(self) -> dict[str, dict[str, Any]]:
        """Each committed part's entry with its ``rows`` per table, sorted by key."""
        return self.snapshot().parts()

    def manifest(self) -> dict[str, Any]:
        """``{"generation": <_parts version>, "parts": parts()}``."""
        return self.snapshot().manifest()

    def tables(self) -> list[str]:
        """Sorted names of the tables that hold rows of at least one part."""
        return self.snapshot().tables()

    def _record(self, key: str) -> PartRecord | None:
        """Part ``key``'s latest committed record, if any."""
        return parts.read_one(self._parts_table(), key)

    def _known(self, key: str) -> tuple[int, PartRecord | None]:
        """(``_parts`` version, part ``key``'s record there) read now."""
        dt = self._parts_table()
        return int(dt.version()), parts.read_one(dt, key)

    # ------------------------------------------------------------------ writing

    def write_part(
        self,
        key: str,
        tables: Mapping[str, frames.TableData],
        manifest_entry: Mapping[str, Any] | None = None,
    ) -> bool:
        """Write (or replace) part ``key``: its rows in each table of ``tables``; whether
        anything was committed.

        Tables not in ``tables`` or given an empty frame lose this part's old rows. The
        entry (strict JSON; not the keys ``files``/``rows``) is stored with it. Every frame
        is checked first (``StoreError`` naming the table, column and problem: unknown table,
        missing or extra column, a dtype other than the registry's), so bad input writes
        nothing. The same entry and rows as the committed part commit nothing. For a part
        too large for memory, use :meth:`part_writer`.
        """
        key = frames.check_key(key)
        entry = frames.normalise_entry(manifest_entry)
        conformed: dict[str, pl.DataFrame] = {}
        for table in sorted(tables):
            spec = frames.check_table_name(table)
            df = frames.to_polars(table, tables[table])
            if df.height > 0:
                conformed[table] = frames.conform(spec, df, key)
        new = PartRecord(
            key,
            "",
            entry,
            rows={t: df.height for t, df in conformed.items()},
            hashes={t: frames.content_hash(df) for t, df in conformed.items()},
        )
        known = self._known(key)
        if known[1] is not None and known[1].same_content(new):
            return False
        w = writer.PartWriter(self, key)
        w.set_entry(entry)
        try:
            w.append_all(conformed)
        except BaseException:
            w.abort()
            raise
        return w._finish(known)

    @contextlib.contextmanager
    def part_writer(
        self,
        key: str,
        *,
        flush_rows: int = writer.FLUSH_ROWS,
        flush_bytes: int = writer.FLUSH_BYTES,
        flush_partitions: int = writer.FLUSH_PARTITIONS,
    ) -> Iterator[writer.PartWriter]:
        """Write (or replace) part ``key`` streaming, one frame at a time::

            with store.part_writer(key) as w:
                for ...:
                    w.append("samples", frame)   # any number of times, any tables
                w.set_entry(manifest_entry)      # optional; as write_part's

        Rows are buffered per table up to ``flush_rows`` rows or ``flush_bytes`` and then
        appended (uncommitted), at most ``flush_partitions`` partitions per Delta append, so
        memory holds the buffers, not the part. On a clean exit the part is committed as by
        :meth:`write_part`; on an exception nothing is, and appended rows are deleted.
        """
        w = writer.PartWriter(
            self,
            key,
            flush_rows=flush_rows,
            flush_bytes=flush_bytes,
            flush_partitions=flush_partitions,
        )
        try:
            yield w
        except BaseException:
            w.abort()
            raise
        w._finish()

    def prepared_writer(
        self, key: str, *, flush_rows: int = writer.FLUSH_ROWS
    ) -> writer.PartWriter:
        """A :class:`PartWriter` for part ``key`` that the caller ends with
        ``PartWriter.prepare()`` (rows appended, nothing committed) or ``abort()``; the
        prepared record is committed by :meth:`commit_prepared`, in any process."""
        return writer.PartWriter(self, key, flush_rows=flush_rows)

    def commit_prepared(
        self,
        record: PartRecord,
        manifest_entry: Mapping[str, Any] | None = None,
        *,
        check: Callable[[int], None] | None = None,
    ) -> bool:
        """Commit a prepared write (see :meth:`prepared_writer`), with ``manifest_entry``
        instead of the one it was prepared with if given; whether anything was committed
        (the same entry and rows as the committed part commit nothing). ``check(version)``
        runs right after the commit; if it raises, the commit is undone and the write's
        rows deleted (see :func:`writer.commit`)."""
        if manifest_entry is not None:
            record = dataclasses.replace(record, entry=frames.normalise_entry(manifest_entry))
        return writer.commit(self, record, check=check)

    def discard_prepared(self, record: PartRecord) -> None:
        """Give a prepared write up: nothing is committed, its rows are deleted."""
        writer.discard(self._uri, record)

    def remove_part(self, key: str, *, missing_ok: bool = False) -> bool:
        """Remove part ``key`` and its rows; whether it was there (``StoreError`` if not,
        unless ``missing_ok``)."""
        frames.check_key(key)
        record = parts.remove(self._parts_table(), key)
        if record is None:
            if missing_ok:
                return False
            raise StoreError(f"store {self._uri} has no part {key!r}")
        writer._crash_point("committed")
        writer.cleanup(self._uri, record)
        writer._crash_point("cleaned")
        return True

    # ------------------------------------------------------------------ maintenance

    def versions(self) -> dict[str, int]:
        """Each table's current Delta version (``_parts`` and the data tables that exist)."""
        return maintenance.versions(self._uri)

    def vacuum(
        self,
        *,
        retention_hours: float = maintenance.RETENTION_HOURS,
        leftover_hours: float = maintenance.LEFTOVER_HOURS,
        dry_run: bool = False,
    ) -> maintenance.VacuumResult:
        """Delete uncommitted rows older than ``leftover_hours`` and the files no version
        newer than ``retention_hours`` needs (see :func:`maintenance.vacuum`)."""
        return maintenance.vacuum(
            self._uri,
            self.snapshot().records,
            retention_hours=retention_hours,
            leftover_hours=leftover_hours,
            dry_run=dry_run,
        )

    def optimize(self) -> dict[str, dict[str, int]]:
        """Compact each table's small files (one Delta commit per table that had any)."""
        return maintenance.optimize(self._uri)


def _refuse_old_layout(uri: str) -> None:
    """``StoreError`` if ``uri`` is a store of the old Parquet layout (its manifest.json)."""
    if not delta.is_url(uri) and (Path(uri) / "manifest.json").is_file():
        raise StoreError(
            f"{uri} is a store of the old Parquet layout: copy it into a Delta store first "
            f"(scpipe store migrate {uri} NEW)"
        )
