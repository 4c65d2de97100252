"""The Parquet layout stores had before Delta Lake, read-only, and :func:`migrate` from it.

That layout (a local folder)::

    STORE/manifest.json                                {"version": 1, "generation": n,
                                                        "parts": {key: {..., "files": {table:
                                                        name}, "rows": {table: n}}}}
    STORE/<table>/part-<keyhash>-<generation>.parquet  one file per (part, table) with rows

The manifest was the commit point; a transaction cut short left an intent journal in
``STORE/.journal/`` that the old code rolled forward on the next open. Such a store is
refused here (open it once with the old code, or ingest again).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Final

import polars as pl
import pyarrow.parquet as pq

from scpipeline.store.errors import StoreError, translated
from scpipeline.store.store import Store

MANIFEST: Final = "manifest.json"
_FILE_RE: Final = re.compile(r"part-[0-9a-f]{16}-[0-9]{10,}\.parquet")
_TABLE_RE: Final = re.compile(r"[a-z_]+")


def is_legacy(root: str | Path) -> bool:
    """Whether ``root`` is a local folder of the old layout (it has ``manifest.json``)."""
    return (Path(root) / MANIFEST).is_file()


def read_manifest(root: str | Path) -> dict[str, Any]:
    """The old store's manifest; ``StoreError`` if it is not one or was left mid-write."""
    path = Path(root) / MANIFEST
    try:
        manifest = json.loads(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise StoreError(f"not a store of the old layout: {path}: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("version") != 1:
        raise StoreError(f"{path}: unsupported manifest version (expected 1)")
    journal = Path(root) / ".journal"
    if journal.is_dir() and any(journal.glob("*.json")):
        raise StoreError(
            f"{journal}: the old store has an unfinished transaction; open it once with the "
            "scpipeline version that wrote it"
        )
    parts = manifest.get("parts", {})
    if not isinstance(parts, dict):
        raise StoreError(f"{path}: 'parts' is not an object")
    return manifest


def part_files(root: str | Path, entry: dict[str, Any], key: str) -> dict[str, Path]:
    """``{table: file}`` of one old part, every name checked (never a path of the key)."""
    out: dict[str, Path] = {}
    for table, name in sorted(entry.get("files", {}).items()):
        if not isinstance(table, str) or _TABLE_RE.fullmatch(table) is None:
            raise StoreError(f"old part {key!r} names an invalid table {table!r}")
        if not isinstance(name, str) or _FILE_RE.fullmatch(name) is None:
            raise StoreError(f"old part {key!r} names an invalid file {name!r}")
        out[table] = Path(root) / table / name
    return out


def batches(path: Path) -> Iterator[pl.DataFrame]:
    """The rows of one old Parquet file, in order, a row group at a time (the old writer
    made one per append, at most about a million rows)."""
    with translated(f"cannot read {path}"):
        reader = pq.ParquetFile(path)
        for i in range(reader.num_row_groups):
            out = pl.from_arrow(reader.read_row_group(i))
            assert isinstance(out, pl.DataFrame)
            yield out


def read_table(root: str | Path, table: str) -> pl.DataFrame:
    """All rows of ``table`` as the old store read them: parts in sorted-key order, each
    part's file in order; ``pl.DataFrame()`` if no part has rows there."""
    manifest = read_manifest(root)
    chunks: list[pl.DataFrame] = []
    for key in sorted(manifest["parts"]):
        path = part_files(root, manifest["parts"][key], key).get(table)
        if path is not None:
            chunks.extend(batches(path))
    return pl.concat(chunks, how="vertical") if chunks else pl.DataFrame()


def migrate(
    old: str | Path,
    new: str | Path,
    progress: Callable[[str, int, int], None] | None = None,
) -> Store:
    """Write every part of the old-layout store ``old`` into the Delta store ``new``
    (created if absent): same keys, entries and rows, in sorted-key order, each part
    streamed a row group at a time (so the new store reads it back in the same chunks).
    A part already in ``new`` with the same content commits nothing, so an interrupted
    migration can simply be run again."""
    manifest = read_manifest(old)
    store = Store.create(new)
    keys = sorted(manifest["parts"])
    for i, key in enumerate(keys, start=1):
        entry = dict(manifest["parts"][key])
        files = part_files(old, entry, key)
        rows = entry.pop("rows", {})
        entry.pop("files", None)
        with store.part_writer(key) as w:
            for table, path in files.items():
                for df in batches(path):
                    w.append(table, df)
            w.set_entry(entry)
            if w.rows != {t: n for t, n in sorted(rows.items()) if n}:
                raise StoreError(
                    f"old part {key!r}: its files hold {w.rows} rows, its manifest says {rows}"
                )
        if progress is not None:
            progress("migrate", i, len(keys))
    return store
