"""The local Parquet store (docs/architecture.md, "The store").

Layout on disk (``STORE`` is the root directory)::

    STORE/manifest.json                                the committed state (see below)
    STORE/<table>/part-<keyhash>-<generation>.parquet  one file per (part, table) with rows
    STORE/.lock                                        inter-process writer lock (fcntl.flock)
    STORE/.staging/<txn>/<table>/<file>                files of a transaction being prepared
    STORE/.journal/<generation>-<txn>.json             intent journal of a transaction

Every table is a plain Parquet dataset: ``polars.scan_parquet("STORE/<table>/**/*.parquet")``
sees exactly the committed rows (staging lives outside the table directories, so the glob
cannot reach it). ``Store.read`` goes through the manifest instead, which also gives a
consistent view while another process is in the middle of a write.

Data is organised in *parts*: every write is keyed by an untrusted string (e.g. the id of an
ingested source file). A part contributes rows to any number of tables; writing a part again
replaces exactly that part's rows in every table. File names derive from
``sha256(key)[:16]`` plus a store-wide generation counter, never from the raw key, so keys
cannot name paths and two generations of one part never share a file name.

Manifest (``manifest.json``, sorted keys, no wall-clock values)::

    {"version": 1, "generation": <int, bumped by every committed transaction>,
     "parts": {key: {...caller's entry, "files": {table: filename}, "rows": {table: n}}}}

Transactions (``write_part``, ``part_writer``, ``remove_part``) run under the lock and are
atomic against crashes, including ``kill -9`` at any instant:

1. stage the new Parquet files in ``.staging/<txn>/`` and fsync them (``part_writer``
   appends to them frame by frame, for as long as its block runs: memory holds one frame);
2. write the intent journal (renames, deletions, the complete new manifest) atomically
   (temporary file, fsync, ``os.replace``); *this is the commit point*;
3. move the staged files into the table directories (``os.replace``);
4. write ``manifest.json`` atomically;
5. delete the part's old files, the staging directory and the journal.

Every ``Store`` open (and every transaction) first recovers: a complete journal is rolled
forward (each step is idempotent), staging directories without a journal are discarded, and
part files no manifest entry references are removed. A crash before step 2 therefore leaves
the old rows, a crash after it the new rows, consistently across tables.

Not thread-safe: share a ``Store`` between processes, not between threads.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import filecmp
import hashlib
import io
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TypeAlias

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

if TYPE_CHECKING:
    import pandas as pd

MANIFEST_VERSION: Final = 1
JOURNAL_VERSION: Final = 1

MANIFEST_NAME: Final = "manifest.json"
LOCK_NAME: Final = ".lock"
STAGING_DIR: Final = ".staging"
JOURNAL_DIR: Final = ".journal"

# Parquet settings are fixed so that the same frame always gives the same bytes.
COMPRESSION: Final = "zstd"
COMPRESSION_LEVEL: Final = 3

_TABLE_RE: Final = re.compile(r"[a-z_]+")
_PART_FILE_RE: Final = re.compile(r"part-[0-9a-f]{16}-[0-9]{10,}\.parquet")
_JOURNAL_RE: Final = re.compile(r"[0-9]{10,}-[0-9a-f]{32}\.json")
_RESERVED_ENTRY_KEYS: Final = frozenset({"files", "rows"})
# A reader racing a writer in another process can find a file of its manifest snapshot
# already deleted; re-reading the manifest then gives the new snapshot.
_READ_RETRIES: Final = 5

TableData: TypeAlias = "pl.DataFrame | pa.Table | pd.DataFrame"


class StoreError(Exception):
    """Anything wrong with the store or a request to it."""


class StoreLocked(StoreError):
    """The store's writer lock is held by another process (or another ``Store`` object)."""


def _crash_point(name: str) -> None:
    """Test hook called between the steps of a transaction; does nothing in production.

    Tests replace it (in a subprocess) with a function that ``os._exit``s at ``name``.
    Names, in order: ``staged``, ``journal_tmp``, ``journal``, ``renamed_one``, ``renamed``,
    ``manifest_tmp``, ``manifest``, ``deleted_one``, ``deleted``, ``done``.
    """


def key_hash(key: str) -> str:
    """The 16 hex digits of ``sha256(key)`` used in file names (``surrogatepass``: any str)."""
    return hashlib.sha256(key.encode("utf-8", "surrogatepass")).hexdigest()[:16]


def part_filename(key: str, generation: int) -> str:
    """The file name of ``key``'s rows written by transaction ``generation``."""
    return f"part-{key_hash(key)}-{generation:010d}.parquet"


def check_table_name(table: str) -> None:
    """Raise ``StoreError`` unless ``table`` matches ``[a-z_]+`` (so it is a safe dir name)."""
    if not isinstance(table, str) or _TABLE_RE.fullmatch(table) is None:
        raise StoreError(f"invalid table name {table!r}: must match [a-z_]+")


def _check_key(key: str) -> None:
    if not isinstance(key, str) or key == "":
        raise StoreError(f"invalid part key {key!r}: must be a non-empty str")


def _empty_manifest() -> dict[str, Any]:
    return {"version": MANIFEST_VERSION, "generation": 0, "parts": {}}


def _dumps(obj: Any) -> bytes:
    """Canonical JSON: sorted keys, ASCII only (any key survives), strict (no NaN)."""
    return (
        json.dumps(obj, sort_keys=True, indent=2, ensure_ascii=True, allow_nan=False) + "\n"
    ).encode("ascii")


def _normalise_entry(entry: Mapping[str, Any] | None) -> dict[str, Any]:
    """The caller's manifest entry as it will read back from JSON (tuples become lists)."""
    if entry is None:
        return {}
    if not isinstance(entry, Mapping):
        raise StoreError(f"manifest_entry must be a mapping, not {type(entry).__name__}")
    for k in entry:
        if not isinstance(k, str):
            raise StoreError(f"manifest_entry keys must be str, got {k!r}")
    reserved = sorted(_RESERVED_ENTRY_KEYS.intersection(entry))
    if reserved:
        raise StoreError(f"manifest_entry may not set the store's own keys {reserved}")
    try:
        normalised: dict[str, Any] = json.loads(_dumps(dict(entry)))
    except (TypeError, ValueError) as exc:
        raise StoreError(f"manifest_entry is not strict JSON: {exc}") from exc
    return normalised


def _to_polars(table: str, data: object) -> pl.DataFrame:
    """Convert a polars/pyarrow/pandas frame; a named pandas index is kept as columns."""
    if isinstance(data, pl.DataFrame):
        return data
    if isinstance(data, pa.Table):
        out = pl.from_arrow(data)
        assert isinstance(out, pl.DataFrame)
        return out
    import pandas as pd  # imported lazily: most callers hand over polars frames

    if isinstance(data, pd.DataFrame):
        # An unnamed index is just row labels (e.g. after filtering); a named one is data.
        named = any(name is not None for name in data.index.names)
        try:
            return pl.from_pandas(data, include_index=named)
        except Exception as exc:  # e.g. an object column of mixed types
            raise StoreError(f"table {table!r}: cannot convert the pandas frame: {exc}") from exc
    raise StoreError(
        f"table {table!r}: unsupported data type {type(data).__name__} "
        "(expected polars.DataFrame, pyarrow.Table or pandas.DataFrame)"
    )


def _serialise(df: pl.DataFrame) -> bytes:
    """Parquet bytes of ``df``, deterministic for a given polars version."""
    buf = io.BytesIO()
    df.write_parquet(
        buf, compression=COMPRESSION, compression_level=COMPRESSION_LEVEL, statistics=True
    )
    return buf.getvalue()


def _parquet_schema(source: Path | bytes) -> dict[str, pl.DataType]:
    """The polars schema a Parquet file reads back as (footer only)."""
    target: Path | io.BytesIO = io.BytesIO(source) if isinstance(source, bytes) else source
    try:
        return dict(pl.read_parquet_schema(target))
    except FileNotFoundError:
        raise
    except Exception as exc:
        what = "(new data being written)" if isinstance(source, bytes) else str(source)
        raise StoreError(f"corrupt Parquet file {what}: {exc}") from exc


def _write_durably(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    # A rename or unlink is durable only once its directory is synced.
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write(path: Path, data: bytes, crash_name: str) -> None:
    """Replace ``path`` by ``data`` all at once: temporary file, fsync, ``os.replace``."""
    tmp = path.with_name(f".{path.name}.tmp")
    _write_durably(tmp, data)
    _crash_point(crash_name)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


class Store:
    """A directory of Parquet tables organised in parts; see the module docstring."""

    def __init__(self, root: Path | str) -> None:
        self._root = Path(root).absolute()
        if not self._root.is_dir():
            raise StoreError(f"no store at {self._root} (use Store.create)")
        self._lock_fd: int | None = None
        self._lock_depth = 0
        self._active_txns: set[str] = set()  # open part_writers' staging, kept by recovery
        self._try_recover()

    @classmethod
    def create(cls, root: Path | str) -> Store:
        """Create the directory (and parents) with an empty manifest if absent; open it."""
        path = Path(root)
        path.mkdir(parents=True, exist_ok=True)
        if not (path / MANIFEST_NAME).exists():
            _atomic_write(path / MANIFEST_NAME, _dumps(_empty_manifest()), "create")
        return cls(path)

    @property
    def root(self) -> Path:
        """The store directory (absolute)."""
        return self._root

    def __repr__(self) -> str:
        return f"Store({str(self._root)!r})"

    # ------------------------------------------------------------------ reading

    def manifest(self) -> dict[str, Any]:
        """The whole committed manifest (a fresh copy read from disk)."""
        path = self._root / MANIFEST_NAME
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return _empty_manifest()
        try:
            manifest = json.loads(raw)
        except ValueError as exc:
            raise StoreError(f"corrupt manifest {path}: {exc}") from exc
        if not isinstance(manifest, dict) or manifest.get("version") != MANIFEST_VERSION:
            raise StoreError(f"manifest {path}: unsupported version (expected {MANIFEST_VERSION})")
        manifest.setdefault("generation", 0)
        manifest.setdefault("parts", {})
        return manifest

    def parts(self) -> dict[str, dict[str, Any]]:
        """Manifest entries by part key (each with its ``files`` and ``rows``), sorted by key."""
        parts: dict[str, dict[str, Any]] = self.manifest()["parts"]
        return {k: parts[k] for k in sorted(parts)}

    def tables(self) -> list[str]:
        """Sorted names of the tables that hold rows of at least one part."""
        return sorted({t for entry in self.parts().values() for t in entry.get("files", {})})

    def _live_files(self, manifest: Mapping[str, Any], table: str) -> list[tuple[Path, int]]:
        """(path, row count) of ``table``'s files in part-key order."""
        out = []
        for key in sorted(manifest["parts"]):
            entry = manifest["parts"][key]
            name = entry.get("files", {}).get(table)
            if name is None:
                continue
            if not isinstance(name, str) or _PART_FILE_RE.fullmatch(name) is None:
                raise StoreError(f"manifest names an invalid file {name!r} for part {key!r}")
            out.append((self._root / table / name, int(entry["rows"][table])))
        return out

    def read(self, table: str, columns: Sequence[str] | None = None) -> pl.DataFrame:
        """All rows of ``table`` (only ``columns``, if given), parts concatenated in
        sorted-key order.

        An empty ``pl.DataFrame()`` (no columns) if no part has rows there. Raises
        ``StoreError`` naming the file if a file is corrupt, disagrees with the manifest or
        lacks one of ``columns``.
        """
        check_table_name(table)
        for attempt in range(_READ_RETRIES):
            files = self._live_files(self.manifest(), table)
            try:
                frames = [self._read_file(path, rows, columns) for path, rows in files]
            except FileNotFoundError as exc:
                if attempt == _READ_RETRIES - 1:
                    raise StoreError(
                        f"table {table!r}: file {exc.filename} listed in the manifest is missing"
                    ) from exc
                continue
            break
        if not frames:
            return pl.DataFrame()
        try:
            return pl.concat(frames, how="vertical")
        except pl.exceptions.PolarsError as exc:
            raise StoreError(f"table {table!r}: parts have incompatible schemas: {exc}") from exc

    @staticmethod
    def _read_file(path: Path, rows: int, columns: Sequence[str] | None = None) -> pl.DataFrame:
        # Opening first makes a concurrent delete harmless once we hold the handle, and a
        # missing file a clean FileNotFoundError (the caller retries with a new manifest).
        with open(path, "rb") as fh:
            if columns is not None:
                missing = sorted(set(columns) - set(_parquet_schema(path)))
                if missing:
                    raise StoreError(f"Parquet file {path} has no column(s) {', '.join(missing)}")
            try:
                df = pl.read_parquet(fh, columns=list(columns) if columns is not None else None)
            except Exception as exc:
                raise StoreError(f"corrupt Parquet file {path}: {exc}") from exc
        if df.height != rows:
            raise StoreError(f"Parquet file {path} has {df.height} rows, manifest says {rows}")
        return df

    def scan(self, table: str) -> pl.LazyFrame:
        """A lazy scan over ``table``'s committed files, in sorted-key order.

        The footers are checked now (``StoreError`` naming a corrupt file); the data is read
        at ``collect()``, so a part rewritten in between can make the scan fail.
        """
        check_table_name(table)
        paths = []
        for path, _rows in self._live_files(self.manifest(), table):
            try:
                _parquet_schema(path)
            except FileNotFoundError as exc:
                raise StoreError(f"table {table!r}: file {path} is missing") from exc
            paths.append(path)
        if not paths:
            return pl.LazyFrame()
        # glob=False: the store path itself may contain glob metacharacters.
        return pl.scan_parquet(paths, glob=False)

    # ------------------------------------------------------------------ locking

    @contextlib.contextmanager
    def lock(self, owner: str = "ingest") -> Iterator[None]:
        """Hold the store's exclusive writer lock (``fcntl.flock`` on ``STORE/.lock``).

        Non-blocking: raises ``StoreLocked`` naming the store and the holder's pid/owner if
        another process (or another ``Store`` object) holds it. Re-entrant within this
        object, so ``write_part`` inside ``with store.lock():`` works.
        """
        if self._lock_fd is not None:
            self._lock_depth += 1
            try:
                yield
            finally:
                self._lock_depth -= 1
            return
        fd = self._acquire(owner)
        self._lock_fd, self._lock_depth = fd, 1
        try:
            yield
        finally:
            self._lock_fd, self._lock_depth = None, 0
            self._release(fd)

    def _acquire(self, owner: str) -> int:
        path = self._root / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"cannot open the lock file {path}: {exc}") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _describe_holder(fd)
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise StoreLocked(f"store {self._root} is locked by {holder}") from None
            raise StoreError(f"cannot lock {path}: {exc}") from exc
        # Truncate only once we own the lock: before, the content is the holder's.
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "owner": owner}).encode(), 0)
        return fd

    @staticmethod
    def _release(fd: int) -> None:
        try:
            # Emptied so that a stale pid is never reported (and the store stays byte-stable).
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    # ------------------------------------------------------------------ writing

    def write_part(
        self,
        key: str,
        tables: Mapping[str, TableData],
        manifest_entry: Mapping[str, Any] | None = None,
    ) -> None:
        """Write (or replace) part ``key``: its rows in each table of ``tables``.

        Tables not in ``tables`` or given an empty frame lose this part's old rows. The
        manifest entry (strict JSON; may not use the keys ``files``/``rows``) is stored with
        it. Raises ``StoreError`` before touching the disk on invalid names, unsupported data
        or a schema differing from other parts' (naming table, column and both types);
        ``StoreLocked`` if another writer holds the lock. Rewriting identical data and entry
        changes nothing on disk. Every frame is held in memory: for a part too large for
        that, use :meth:`part_writer`.
        """
        _check_key(key)
        entry = _normalise_entry(manifest_entry)
        frames: dict[str, pl.DataFrame] = {}
        for table in sorted(tables):
            check_table_name(table)
            df = _to_polars(table, tables[table])
            if df.height > 0:
                frames[table] = df
        with self.lock("write_part"):
            self._recover_locked()
            manifest = self.manifest()
            payloads = {t: self._payload(manifest, key, t, df) for t, df in frames.items()}
            rows = {t: df.height for t, df in frames.items()}
            deletes = _entry_paths(manifest["parts"].get(key))
            new_entry, generation = self._next_entry(manifest, key, entry, rows, payloads)
            if new_entry is None:
                return
            txn, staging = self._new_staging()
            staged: dict[str, tuple[str, str]] = {}
            for table, data in sorted(payloads.items()):
                name = new_entry["files"][table]
                (staging / table).mkdir()
                _write_durably(staging / table / name, data)
                _fsync_dir(staging / table)
                staged[table] = (name, name)
            self._commit(generation, txn, staged, deletes, manifest)

    @contextlib.contextmanager
    def part_writer(self, key: str) -> Iterator[PartWriter]:
        """Write (or replace) part ``key`` streaming, one frame at a time.

        ::

            with store.part_writer(key) as w:
                for ...:
                    w.append("samples", frame)   # any number of times, any tables
                w.set_entry(manifest_entry)      # optional; as write_part's manifest_entry

        Frames are appended to per-table Parquet files staged outside the tables (one row
        group or more per append), so memory holds one frame, not the part. The lock is held
        for the whole block. On a clean exit the part is committed exactly as by
        ``write_part`` (same journal, same crash guarantees; tables with no rows lose this
        part's old rows; identical files and entry change nothing); on an exception nothing
        changes. The schema of each table is checked against the other parts' on its first
        non-empty append (``StoreError``, as ``write_part``), and every later append must
        have that schema. The same appends give byte-identical files (not the same bytes as
        ``write_part``, which writes through polars; both read back the same).
        """
        _check_key(key)
        with self.lock("write_part"):
            self._recover_locked()
            txn, staging = self._new_staging()
            self._active_txns.add(txn)
            writer = PartWriter(self, key, self.manifest(), staging)
            try:
                try:
                    yield writer
                finally:
                    writer._close()
                self._finish_stream(key, txn, writer)
            except BaseException:
                if not self._journaled(txn):
                    shutil.rmtree(staging, ignore_errors=True)
                raise
            finally:
                self._active_txns.discard(txn)

    def _finish_stream(self, key: str, txn: str, writer: PartWriter) -> None:
        """Commit a closed ``PartWriter``'s staged files (see ``part_writer``)."""
        staging = self._root / STAGING_DIR / txn
        manifest = self.manifest()
        files = writer._staged_files()
        deletes = _entry_paths(manifest["parts"].get(key))
        for path in files.values():
            _fsync_file(path)
            _fsync_dir(path.parent)
        new_entry, generation = self._next_entry(
            manifest, key, writer._entry, writer.rows, dict(files)
        )
        if new_entry is None:
            shutil.rmtree(staging, ignore_errors=True)
            return
        staged = {t: (path.name, new_entry["files"][t]) for t, path in files.items()}
        self._commit(generation, txn, staged, deletes, manifest)

    def _next_entry(
        self,
        manifest: dict[str, Any],
        key: str,
        entry: dict[str, Any],
        rows: Mapping[str, int],
        payloads: Mapping[str, bytes | Path],
    ) -> tuple[dict[str, Any] | None, int]:
        """The part's new manifest entry, put into ``manifest`` with the new generation.

        ``(None, 0)`` if the committed part already holds exactly this entry and data.
        """
        new_entry = {**entry, "files": {}, "rows": {t: rows[t] for t in sorted(payloads)}}
        old_entry = manifest["parts"].get(key)
        if old_entry is not None and self._unchanged(old_entry, new_entry, payloads):
            return None, 0
        generation = int(manifest["generation"]) + 1
        new_entry["files"] = {t: part_filename(key, generation) for t in sorted(payloads)}
        manifest["parts"][key] = new_entry
        manifest["generation"] = generation
        return new_entry, generation

    def remove_part(self, key: str) -> None:
        """Remove part ``key`` and all its rows; ``StoreError`` if there is no such part."""
        _check_key(key)
        with self.lock("remove_part"):
            self._recover_locked()
            manifest = self.manifest()
            if key not in manifest["parts"]:
                raise StoreError(f"store {self._root} has no part {key!r}")
            old_entry = manifest["parts"].pop(key)
            manifest["generation"] = int(manifest["generation"]) + 1
            txn, _staging = self._new_staging()
            self._commit(int(manifest["generation"]), txn, {}, _entry_paths(old_entry), manifest)

    def _reference(self, manifest: Mapping[str, Any], key: str, table: str) -> Path | None:
        """A file of ``table`` from another part than ``key`` (the schema to match), if any."""
        for other, entry in sorted(manifest["parts"].items()):
            if other != key and table in entry.get("files", {}):
                return self._root / table / entry["files"][table]
        return None

    @staticmethod
    def _reference_schema(table: str, reference: Path) -> dict[str, pl.DataType]:
        try:
            return _parquet_schema(reference)
        except FileNotFoundError as exc:
            raise StoreError(f"table {table!r}: file {reference} is missing") from exc

    @staticmethod
    def _check_schema(
        key: str,
        table: str,
        reference: Path,
        old: Mapping[str, pl.DataType],
        new: Mapping[str, pl.DataType],
    ) -> None:
        """Raise ``StoreError`` naming the first column whose type differs (or is absent)."""
        for column in [*old, *(c for c in new if c not in old)]:
            old_type, new_type = old.get(column), new.get(column)
            if old_type != new_type:
                raise StoreError(
                    f"schema conflict in table {table!r}, column {column!r}: part {key!r} has "
                    f"{new_type if new_type is not None else '<absent>'}, existing parts have "
                    f"{old_type if old_type is not None else '<absent>'} (e.g. {reference})"
                )

    def _payload(
        self, manifest: Mapping[str, Any], key: str, table: str, df: pl.DataFrame
    ) -> bytes:
        """Serialise ``df`` for ``table``, matching the other parts' schema or raising."""
        try:
            data = _serialise(df)
        except Exception as exc:  # e.g. an Object column: Parquet cannot hold it
            raise StoreError(f"table {table!r}: cannot write as Parquet: {exc}") from exc
        reference = self._reference(manifest, key, table)
        if reference is None:
            return data
        old = self._reference_schema(table, reference)
        new = _parquet_schema(data)
        if set(new) == set(old) and list(new) != list(old):
            # Column order is presentation, not schema: follow the existing parts' order.
            data = _serialise(df.select(list(old)))
            new = _parquet_schema(data)
        self._check_schema(key, table, reference, old, new)
        return data

    def _unchanged(
        self,
        old: Mapping[str, Any],
        new: Mapping[str, Any],
        payloads: Mapping[str, bytes | Path],
    ) -> bool:
        """Whether the committed part already holds exactly this entry and these bytes.

        A payload is the new file's bytes, or the path of a staged file holding them.
        """
        strip = ("files",)
        if {k: v for k, v in old.items() if k not in strip} != {
            k: v for k, v in new.items() if k not in strip
        }:
            return False
        files = old.get("files", {})
        if set(files) != set(payloads):
            return False
        for table, data in payloads.items():
            committed = self._root / table / files[table]
            try:
                if isinstance(data, Path):
                    if not filecmp.cmp(committed, data, shallow=False):
                        return False
                elif committed.read_bytes() != data:
                    return False
            except OSError:
                return False
        return True

    # ------------------------------------------------------------------ transactions

    def _new_staging(self) -> tuple[str, Path]:
        """A new transaction id and its (created, empty) staging directory."""
        txn = uuid.uuid4().hex
        staging = self._root / STAGING_DIR / txn
        staging.mkdir(parents=True)
        return txn, staging

    def _journaled(self, txn: str) -> bool:
        """Whether transaction ``txn`` reached its commit point (its journal exists)."""
        return any((self._root / JOURNAL_DIR).glob(f"*-{txn}.json"))

    def _commit(
        self,
        generation: int,
        txn: str,
        staged: Mapping[str, tuple[str, str]],
        deletes: list[str],
        manifest: dict[str, Any],
    ) -> None:
        """Journal and apply: see the module docstring. Must hold the lock.

        ``staged`` maps each table to (file name in ``.staging/<txn>/<table>/``, final file
        name); the staged files (and their directories) are already durable.
        """
        staging = self._root / STAGING_DIR / txn
        renames = [
            [f"{STAGING_DIR}/{txn}/{table}/{src}", f"{table}/{dst}"]
            for table, (src, dst) in sorted(staged.items())
        ]
        _fsync_dir(staging)
        _fsync_dir(staging.parent)
        _crash_point("staged")
        journal_dir = self._root / JOURNAL_DIR
        if not journal_dir.is_dir():
            journal_dir.mkdir()
            _fsync_dir(self._root)
        journal = {
            "version": JOURNAL_VERSION,
            "txn": txn,
            "renames": renames,
            "deletes": deletes,
            "manifest": manifest,
        }
        journal_path = journal_dir / f"{generation:010d}-{txn}.json"
        _atomic_write(journal_path, _dumps(journal), "journal_tmp")
        _crash_point("journal")
        self._apply(journal_path, journal)

    def _resolve(self, rel: object) -> Path:
        """A journal path, refused unless it is a plain relative path inside the store."""
        # An absolute path splits into a leading "", so it is refused with ".." and ".".
        parts = rel.split("/") if isinstance(rel, str) else []
        if not parts or any(p in ("", ".", "..") for p in parts):
            raise StoreError(f"journal names an unsafe path {rel!r}")
        return self._root.joinpath(*parts)

    def _apply(self, journal_path: Path, journal: Mapping[str, Any]) -> None:
        """Roll a durable journal forward; every step is idempotent (recovery re-runs it)."""
        touched: set[Path] = set()
        for i, (src_rel, dst_rel) in enumerate(journal["renames"]):
            src, dst = self._resolve(src_rel), self._resolve(dst_rel)
            if src.exists():
                if not dst.parent.is_dir():
                    dst.parent.mkdir()
                    touched.add(self._root)  # a new table directory must be durable too
                os.replace(src, dst)
                touched.add(dst.parent)
            elif not dst.exists():
                raise StoreError(
                    f"journal {journal_path}: neither {src} nor {dst} exists; store damaged"
                )
            if i == 0:
                _crash_point("renamed_one")
        for directory in sorted(touched):
            _fsync_dir(directory)
        _crash_point("renamed")
        _atomic_write(self._root / MANIFEST_NAME, _dumps(journal["manifest"]), "manifest_tmp")
        _crash_point("manifest")
        touched = set()
        for i, rel in enumerate(journal["deletes"]):
            path = self._resolve(rel)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                touched.add(path.parent)
            if i == 0:
                _crash_point("deleted_one")
        for directory in sorted(touched):
            _fsync_dir(directory)
        _crash_point("deleted")
        txn = journal["txn"]
        if not isinstance(txn, str) or re.fullmatch(r"[0-9a-f]{32}", txn) is None:
            raise StoreError(f"journal {journal_path}: invalid transaction id {txn!r}")
        shutil.rmtree(self._root / STAGING_DIR / txn, ignore_errors=True)
        journal_path.unlink()
        _fsync_dir(journal_path.parent)
        _crash_point("done")

    def _try_recover(self) -> None:
        """Recover on open if no one else holds the lock (a live holder recovers itself)."""
        try:
            fd = self._acquire("recovery")
        except StoreError:
            # Locked by a live writer (its next transaction recovers) or a read-only store.
            return
        try:
            self._recover_locked()
        finally:
            self._release(fd)

    def _recover_locked(self) -> None:
        """Finish or discard interrupted transactions and sweep orphans. Must hold the lock."""
        journal_dir = self._root / JOURNAL_DIR
        if journal_dir.is_dir():
            for path in sorted(journal_dir.iterdir()):
                if _JOURNAL_RE.fullmatch(path.name):
                    try:
                        journal = json.loads(path.read_bytes())
                        if journal.get("version") != JOURNAL_VERSION:
                            raise ValueError("unsupported journal version")
                    except ValueError as exc:
                        # Journals are written atomically: a bad one means outside damage.
                        raise StoreError(f"corrupt journal {path}: {exc}") from exc
                    self._apply(path, journal)
                elif path.name.endswith(".tmp"):
                    # An incomplete journal: its transaction never reached the commit point.
                    path.unlink()
        staging_root = self._root / STAGING_DIR
        if staging_root.is_dir():
            for path in staging_root.iterdir():
                # Without a journal these were never committed (applied ones are gone).
                if path.name in self._active_txns:
                    continue  # an open part_writer of this object: not a crash's leftover
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink()
        with contextlib.suppress(FileNotFoundError):
            (self._root / f".{MANIFEST_NAME}.tmp").unlink()
        self._sweep_orphans()

    def _sweep_orphans(self) -> None:
        """Delete part files that no manifest entry references, so the glob matches ``read``."""
        manifest = self.manifest()
        live = {
            (table, name)
            for entry in manifest["parts"].values()
            for table, name in entry.get("files", {}).items()
        }
        for directory in self._root.iterdir():
            if not directory.is_dir() or _TABLE_RE.fullmatch(directory.name) is None:
                continue
            for path in directory.iterdir():
                if _PART_FILE_RE.fullmatch(path.name) and (directory.name, path.name) not in live:
                    path.unlink()


@dataclass
class _StreamTable:
    """One table of a ``PartWriter``: its staged file, open writer and first schema."""

    path: Path
    writer: pq.ParquetWriter
    arrow: pa.Schema
    columns: list[str]
    schema: dict[str, pl.DataType]
    rows: int = 0


class PartWriter:
    """Appends frames of one part to staged Parquet files; made by ``Store.part_writer``."""

    def __init__(self, store: Store, key: str, manifest: dict[str, Any], staging: Path) -> None:
        self._store = store
        self._key = key
        self._manifest = manifest
        self._staging = staging
        self._tables: dict[str, _StreamTable] = {}
        self._entry: dict[str, Any] = {}
        self._closed = False

    @property
    def key(self) -> str:
        """The part being written."""
        return self._key

    @property
    def rows(self) -> dict[str, int]:
        """Rows appended so far, by table (tables with rows only), sorted by table."""
        return {t: self._tables[t].rows for t in sorted(self._tables)}

    def set_entry(self, manifest_entry: Mapping[str, Any] | None) -> None:
        """The part's manifest entry (as ``write_part``'s; the last call wins)."""
        self._entry = _normalise_entry(manifest_entry)

    def append(self, table: str, data: TableData) -> None:
        """Append ``data``'s rows to ``table``; an empty frame appends nothing.

        The first non-empty append of a table is checked against the other parts' schema
        (columns in another order are reordered to theirs); later ones must match it.
        """
        if self._closed:
            raise StoreError(f"part {self._key!r}: the part writer is closed")
        check_table_name(table)
        df = _to_polars(table, data)
        if df.height == 0:
            return
        objects = [c for c, t in df.schema.items() if t == pl.Object]
        if objects:
            # polars would export the objects' addresses as binary: refuse, as write_part does
            raise StoreError(
                f"table {table!r}: cannot write as Parquet: column {objects[0]!r} holds "
                "Python objects"
            )
        state = self._tables.get(table)
        if state is None:
            state = self._open(table, df)
        df = self._conform(table, state, df)
        try:
            arrow = df.rechunk().to_arrow()
            if arrow.schema != state.arrow:
                arrow = arrow.cast(state.arrow)
            state.writer.write_table(arrow)
        except StoreError:
            raise
        except Exception as exc:
            raise StoreError(f"table {table!r}: cannot write as Parquet: {exc}") from exc
        state.rows += df.height

    def _open(self, table: str, df: pl.DataFrame) -> _StreamTable:
        """Check ``df`` against the other parts, then open the table's staged file."""
        new = _readback_schema(table, df)
        reference = self._store._reference(self._manifest, self._key, table)
        if reference is not None:
            old = self._store._reference_schema(table, reference)
            if set(new) == set(old) and list(new) != list(old):
                df = df.select(list(old))  # follow the existing parts' column order
                new = _readback_schema(table, df)
            self._store._check_schema(self._key, table, reference, old, new)
        (self._staging / table).mkdir()
        path = self._staging / table / "stream.parquet"
        arrow = df.head(0).to_arrow().schema
        try:
            writer = pq.ParquetWriter(
                str(path),
                arrow,
                compression=COMPRESSION,
                compression_level=COMPRESSION_LEVEL,
                write_statistics=True,
            )
        except Exception as exc:
            raise StoreError(f"table {table!r}: cannot write as Parquet: {exc}") from exc
        state = _StreamTable(path, writer, arrow, list(df.columns), dict(df.schema))
        self._tables[table] = state
        return state

    def _conform(self, table: str, state: _StreamTable, df: pl.DataFrame) -> pl.DataFrame:
        """``df`` in the table's first column order; ``StoreError`` if its schema differs."""
        schema = dict(df.schema)
        if schema == state.schema and list(df.columns) == state.columns:
            return df
        if set(schema) == set(state.schema):
            df = df.select(state.columns)
        for column in [*state.columns, *(c for c in schema if c not in state.schema)]:
            old_type, new_type = state.schema.get(column), schema.get(column)
            if old_type != new_type:
                raise StoreError(
                    f"schema change in table {table!r}, column {column!r}: part {self._key!r} "
                    f"appended {new_type if new_type is not None else '<absent>'} after "
                    f"{old_type if old_type is not None else '<absent>'}"
                )
        return df

    def _close(self) -> None:
        """Close every staged file (idempotent); no more appends."""
        if self._closed:
            return
        self._closed = True
        errors = []
        for state in self._tables.values():
            try:
                state.writer.close()
            except Exception as exc:  # close them all; report the first failure
                errors.append(exc)
        if errors:
            raise StoreError(f"part {self._key!r}: cannot finish a Parquet file: {errors[0]}")

    def _staged_files(self) -> dict[str, Path]:
        return {t: self._tables[t].path for t in sorted(self._tables)}


def _readback_schema(table: str, df: pl.DataFrame) -> dict[str, pl.DataType]:
    """The polars schema ``df`` reads back as once written by a ``PartWriter``."""
    buf = io.BytesIO()
    try:
        arrow = df.head(0).to_arrow()
        pq.write_table(arrow, buf, compression=COMPRESSION, compression_level=COMPRESSION_LEVEL)
    except Exception as exc:  # e.g. an Object column: Parquet cannot hold it
        raise StoreError(f"table {table!r}: cannot write as Parquet: {exc}") from exc
    return _parquet_schema(buf.getvalue())


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _entry_paths(entry: Mapping[str, Any] | None) -> list[str]:
    """Store-relative paths of a manifest entry's files (sorted, for a stable journal)."""
    if entry is None:
        return []
    return sorted(f"{table}/{name}" for table, name in entry.get("files", {}).items())


def _describe_holder(fd: int) -> str:
    """``pid N (owner 'x')`` from the lock file, as written by the holder."""
    try:
        info = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f"pid {int(info['pid'])} (owner {str(info['owner'])!r})"
    except (ValueError, KeyError, TypeError, OSError):
        # The holder may not have written its pid yet (we raced its flock + write).
        return "another process (pid not yet recorded)"


__all__ = [
    "MANIFEST_VERSION",
    "PartWriter",
    "Store",
    "StoreError",
    "StoreLocked",
    "check_table_name",
    "key_hash",
    "part_filename",
]
