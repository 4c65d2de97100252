"""The Delta tables of one store as a process holds them open, shared by the writer and the
readers of a :class:`~scpipeline.store.Store`.

- *live* handles: each table at its latest version, brought up to date by reading only the
  newer commits; appends and ``_parts`` commits go through them;
- *pinned* handles: a table opened at one version, which never moves (the version a
  snapshot reads it at); the two newest of each table are kept for the next snapshots;
- the records of ``_parts`` at the versions last read (a version never changes), so
  snapshots of an unchanged store do not read ``_parts`` again.

A ``Handles`` object is not to be shared between threads (its handles move under it).
"""

from __future__ import annotations

from typing import Final

from deltalake import DeltaTable

from scpipeline.store import delta, frames, parts
from scpipeline.store.errors import StoreError

#: ``_parts`` versions whose records are kept (the latest and a few ``as_of`` ones).
_RECORDS_KEPT: Final = 4
#: Pinned handles kept per table (the newest versions): an ingest's claims check reads the
#: state before each commit, which the check before that commit read as the latest
#: (opening a table at a version reads its log).
_PINNED_KEPT: Final = 2


class Handles:
    """The open tables of the store at ``root`` (an absolute path or a URL)."""

    def __init__(self, root: str) -> None:
        self.root = root
        self._live: dict[str, DeltaTable] = {}
        self._pinned: dict[str, list[DeltaTable]] = {}  # newest version first
        self._records: dict[int, dict[str, parts.PartRecord]] = {}
        self._checked: set[tuple[str, int, int]] = set()

    def uri(self, name: str) -> str:
        """Where table ``name`` (a registry name or ``_parts``) is."""
        return delta.join(self.root, name)

    # ------------------------------------------------------------------ live

    def latest(self, name: str) -> DeltaTable | None:
        """Table ``name`` at its latest version, if it exists."""
        dt = self._live.get(name)
        if dt is not None:
            delta.refresh(dt)
            return dt
        dt = delta.open_latest(self.uri(name))
        if dt is not None:
            self._live[name] = dt
        return dt

    def parts_table(self) -> DeltaTable:
        """The latest ``_parts``; ``StoreError`` if it is gone."""
        dt = self.latest(parts.NAME)
        if dt is None:
            raise StoreError(f"no store at {self.root} (its part table {parts.NAME} is gone)")
        return dt

    def parts_cached(self) -> DeltaTable:
        """``_parts`` at the version it was last read at (not brought up to date)."""
        dt = self._live.get(parts.NAME)
        return dt if dt is not None else self.parts_table()

    def parts_version(self) -> int:
        """The latest ``_parts`` version."""
        return int(self.parts_table().version())

    def appendable(self, table: str) -> DeltaTable:
        """Data table ``table`` to append to, created (empty, partitioned) if absent. Not
        brought up to date: an append commits on top of whatever came in between."""
        dt = self._live.get(table)
        if dt is None:
            uri = self.uri(table)
            spec = frames.check_table_name(table)
            delta.create(uri, frames.storage_schema(spec), frames.partition_columns(spec))
            dt = self._live[table] = delta.open_table(uri)
        return dt

    # ------------------------------------------------------------------ records

    def records(self, version: int | None = None) -> tuple[int, dict[str, parts.PartRecord]]:
        """(``_parts`` version, every committed part's record there, sorted by key): the
        latest version, or ``version``; ``StoreError`` if the store has no such version."""
        dt = self.parts_table()
        latest = int(dt.version())
        if version is None:
            version = latest
        if not 0 <= version <= latest:
            raise StoreError(f"store {self.root} has no version {version} (latest: {latest})")
        cached = self._records.get(version)
        if cached is None:
            at = dt if version == latest else delta.open_table(self.uri(parts.NAME), version)
            cached = parts.read_all(at)
            self._records[version] = cached
            while len(self._records) > _RECORDS_KEPT:
                del self._records[min(self._records)]
        return version, cached

    def record(self, key: str) -> parts.PartRecord | None:
        """Part ``key``'s latest committed record, if any."""
        return self.known(key)[1]

    def known(self, key: str) -> parts.Known:
        """(``_parts`` version, part ``key``'s record there) read now."""
        dt = self.parts_table()
        return int(dt.version()), parts.read_one(dt, key)

    # ------------------------------------------------------------------ pinned

    def pinned(self, table: str, version: int) -> DeltaTable:
        """Data table ``table`` opened at ``version``, a handle that never moves."""
        for dt in self._pinned.get(table, ()):
            if int(dt.version()) == version:
                return dt
        dt = delta.open_table(self.uri(table), version)
        self._keep_pinned(table, dt)
        return dt

    def _keep_pinned(self, table: str, dt: DeltaTable) -> None:
        """Keep ``dt`` if it is among the newest versions of ``table`` opened."""
        kept = self._pinned.setdefault(table, [])
        kept.append(dt)
        kept.sort(key=lambda d: -int(d.version()))
        del kept[_PINNED_KEPT:]

    def pinned_latest(self, table: str) -> DeltaTable | None:
        """Data table ``table`` at its latest version, as a handle that never moves
        (``None`` if there is no table). The first call opens the table once; later ones
        learn the latest version from a live handle brought up to date."""
        if table not in self._live and table not in self._pinned:
            dt = delta.open_latest(self.uri(table))
            if dt is not None:
                self._keep_pinned(table, dt)
            return dt
        live = self.latest(table)
        return None if live is None else self.pinned(table, int(live.version()))

    # ------------------------------------------------------------------ verification

    def was_checked(self, key: tuple[str, int, int]) -> bool:
        """Whether (table, its version, ``_parts`` version) was verified in this process."""
        return key in self._checked

    def mark_checked(self, key: tuple[str, int, int]) -> None:
        """Remember that (table, its version, ``_parts`` version) is sound."""
        self._checked.add(key)
