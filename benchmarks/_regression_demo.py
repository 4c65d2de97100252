"""Bit-identity check of a demo's outputs (store tables and report files).

``digest DIR`` prints, as JSON, one sha256 per store table (its rows in a canonical order:
sorted by every column that can be sorted, so the store's file layout and row order do not
matter, but every value, column name and dtype does) and one per report file (the bytes).
``compare A.json B.json`` lists what differs.

    python benchmarks/_regression_demo.py digest demo-out > before.json
    python benchmarks/_regression_demo.py compare before.json after.json
"""

from __future__ import annotations

import hashlib
import io
import json
import sys
from pathlib import Path

import polars as pl


def _normalised(df: pl.DataFrame, prefix: str) -> pl.DataFrame:
    """String columns with the demo folder's absolute path replaced by ``<OUT>``, and the
    store writes that rows name (``*_txn``: a write's time and a random id, new in every
    run) named by the first of the rows that carry each (the least of their other string
    columns): the same in every run, one name per write."""
    strings = [c for c, t in df.schema.items() if t == pl.String]
    df = df.with_columns(pl.col(c).str.replace_all(prefix, "<OUT>", literal=True) for c in strings)
    txns = [c for c in strings if c.endswith("_txn")]
    others = [pl.col(c).fill_null("") for c in strings if c not in txns]
    if not txns or not others:
        return df
    row = pl.concat_str(others, separator="|")
    return df.with_columns(
        pl.when(pl.col(c).is_null()).then(None).otherwise("txn@" + row.min().over(c)).alias(c)
        for c in txns
    )


def _table_digest(df: pl.DataFrame) -> str:
    keys = [c for c, t in df.schema.items() if not isinstance(t, pl.List | pl.Array | pl.Struct)]
    if keys and df.height:
        df = df.sort(keys, nulls_last=True, maintain_order=True)
    buf = io.BytesIO()
    df.rechunk().write_ipc(buf, compression="uncompressed")
    h = hashlib.sha256()
    h.update(json.dumps({c: str(t) for c, t in df.schema.items()}).encode())
    h.update(buf.getvalue())
    return f"{h.hexdigest()[:16]} rows={df.height}"


def _store_tables(store_dir: Path) -> dict[str, pl.DataFrame]:
    from scpipeline.store import Store

    store = Store(store_dir)
    names = sorted(set(store.tables()))
    return {name: store.read(name) for name in names}


def digest(out_dir: Path) -> dict[str, str]:
    """Digests of a demo folder's outputs; its absolute path is replaced by ``<OUT>`` first,
    so that two demos run in different folders compare equal."""
    out_dir = out_dir.resolve()
    prefix = str(out_dir)
    result: dict[str, str] = {}
    store_dir = out_dir / "store"
    if store_dir.is_dir():
        for name, df in _store_tables(store_dir).items():
            result[f"store/{name}"] = _table_digest(_normalised(df, prefix))
    report = out_dir / "report"
    if report.is_dir():
        for path in sorted(p for p in report.rglob("*") if p.is_file()):
            rel = path.relative_to(out_dir).as_posix()
            data = path.read_bytes().replace(prefix.encode(), b"<OUT>")
            result[rel] = hashlib.sha256(data).hexdigest()[:16]
    return result


def compare(a: dict[str, str], b: dict[str, str]) -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            out.append(f"{key}: {a.get(key)} -> {b.get(key)}")
    return out


def main(argv: list[str]) -> int:
    if len(argv) >= 2 and argv[0] == "digest":
        print(json.dumps(digest(Path(argv[1])), indent=1, sort_keys=True))
        return 0
    if len(argv) >= 3 and argv[0] == "compare":
        diffs = compare(*(json.loads(Path(p).read_text()) for p in argv[1:3]))
        print("\n".join(diffs) if diffs else "identical")
        return 1 if diffs else 0
    print(__doc__)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
