"""Tests of the Delta Lake store (scpipeline/store/): parts, atomicity, concurrency, time
travel, maintenance, migration from the old Parquet layout, and the `scpipe store` CLI."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from _shared import modules_loaded_by
from polars.testing import assert_frame_equal
from typer.testing import CliRunner

from scpipeline.app import store_cli
from scpipeline.contract import questionnaire, tables
from scpipeline.store import PartRecord, Store, StoreError, hooks, legacy, migrate

REPO = Path(__file__).resolve().parents[1]
Rows = list[tuple[str, int]]

# How each test table carries (part, value): the part in a string column, the value in an
# integer (or float) one. Samples and decisions keep the part in episode_id ("part|n").
TAGS: dict[str, Callable[[str, int], dict[str, Any]]] = {
    "episodes": lambda p, v: {"episode_id": f"{p}|{v}", "source": p, "episode_index": v},
    "samples": lambda p, v: {"episode_id": f"{p}|{v % 3}", "k": v},
    "decisions": lambda p, v: {"episode_id": f"{p}|{v % 3}", "t_s": float(v)},
    "quarantine": lambda p, v: {"source": p, "location": str(v), "reason": "test"},
}


def frame(table: str, part: str, values: list[int]) -> pl.DataFrame:
    """Registry-shaped rows of ``table`` tagged with their part and a value each."""
    return tables.table(table).frame([TAGS[table](part, v) for v in values])


def rows(table: str, df: pl.DataFrame) -> Rows:
    """Sorted (part, value) pairs of a frame of ``table``; [] for the column-less frame."""
    if df.width == 0:
        return []
    if table == "episodes":
        pairs = zip(df["source"], df["episode_index"], strict=True)
    elif table == "samples":
        pairs = zip(df["episode_id"].str.split("|").list.first(), df["k"], strict=True)
    elif table == "decisions":
        part = df["episode_id"].str.split("|").list.first()
        pairs = zip(part, df["t_s"].cast(pl.Int64), strict=True)
    else:
        pairs = zip(df["source"], df["location"].cast(pl.Int64), strict=True)
    return sorted((str(p), int(v)) for p, v in pairs)


def subjects_frame(ids: list[str]) -> pl.DataFrame:
    """Subjects with every column set (a null would change dtype through pandas)."""
    scores = {c: 3 for c in questionnaire.SELF_ASSESSMENT_COLUMNS}
    person = {"age": 30, "sex": "f", "years_licensed": 12, "extra": '{"site": "lab 2"}'}
    return tables.table("subjects").frame(
        [{"subject_id": i, **scores, "group": "A", **person} for i in ids]
    )


def raw(store: Store, table: str) -> pl.DataFrame:
    """Every row the Delta table holds (committed or not), internal columns included."""
    path = store.root / table
    return pl.read_delta(str(path)) if path.is_dir() else pl.DataFrame()


def _in_table(root: Path, path: Path) -> bool:
    top = path.relative_to(root).parts[0]
    return top == "_parts" or top in tables.REGISTRY


def run_child(code: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture
def store(tmp_path: Path) -> Store:
    return Store.create(tmp_path / "store")


# --------------------------------------------------------------------------- basics


def test_round_trip_all_input_kinds(store: Store) -> None:
    subjects = subjects_frame(["S01"])
    store.write_part(
        "src-1",
        {
            "episodes": frame("episodes", "src-1", [1, 2]),
            "quarantine": frame("quarantine", "src-1", [7]).to_arrow(),
            "subjects": subjects.to_pandas(),
        },
        {"sha256": "ab" * 32, "path": "raw/s1.mcap", "counts": (1, 2)},
    )
    assert rows("episodes", store.read("episodes")) == [("src-1", 1), ("src-1", 2)]
    assert rows("quarantine", store.read("quarantine")) == [("src-1", 7)]
    assert store.read("subjects").equals(subjects)
    for name in ("episodes", "quarantine", "subjects"):
        assert store.read(name).schema == pl.Schema(tables.table(name).columns), name
    assert store.tables() == ["episodes", "quarantine", "subjects"]
    entry = store.parts()["src-1"]
    # The caller's entry comes back as JSON (tuple -> list) with the rows per table.
    assert entry == {
        "sha256": "ab" * 32,
        "path": "raw/s1.mcap",
        "counts": [1, 2],
        "rows": {"episodes": 2, "quarantine": 1, "subjects": 1},
    }
    assert store.manifest() == {"generation": 1, "parts": {"src-1": entry}}
    # A fresh Store object sees the same (the state lives in the tables, not the object).
    again = Store(store.root)
    assert rows("episodes", again.read("episodes")) == [("src-1", 1), ("src-1", 2)]
    assert rows("episodes", again.scan("episodes").collect()) == [("src-1", 1), ("src-1", 2)]
    assert repr(again) == f"Store({str(store.root)!r})" and again.name == "store"


def test_named_pandas_index_is_kept(store: Store) -> None:
    df = subjects_frame(["s1", "s2"])
    store.write_part("subjects", {"subjects": df.to_pandas().set_index("subject_id")})
    assert store.read("subjects").equals(df)


def test_missing_table_reads_empty(store: Store) -> None:
    assert store.read("replays").shape == (0, 0)
    assert store.scan("replays").collect().shape == (0, 0)
    assert store.tables() == [] and store.parts() == {}
    assert store.versions() == {"_parts": 0}


def test_open_nonexistent_store_raises(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no store"):
        Store(tmp_path / "nope")
    (tmp_path / "plain").mkdir()
    with pytest.raises(StoreError, match="no store"):
        Store(tmp_path / "plain")
    assert not Store.exists(tmp_path / "plain")
    Store.create(tmp_path / "plain")
    assert Store.exists(tmp_path / "plain")


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ("", "invalid table name"),
        ("Episodes", "invalid table name"),
        ("../x", "invalid table name"),
        ("_parts", "invalid table name"),
        ("x/y", "invalid table name"),
        ("my_new_table", "unknown table 'my_new_table': not in the registry"),
    ],
)
def test_invalid_or_unknown_table_names_refused(store: Store, bad: str, message: str) -> None:
    with pytest.raises(StoreError, match=message):
        store.write_part("k", {bad: frame("quarantine", "k", [1])})
    with pytest.raises(StoreError, match=message):
        store.read(bad)
    with pytest.raises(StoreError, match=message), store.part_writer("k") as w:
        w.append(bad, frame("quarantine", "k", [1]))
    assert store.versions() == {"_parts": 0}
    assert sorted(p.name for p in store.root.iterdir()) == ["_parts"]


def test_reserved_or_non_json_manifest_entry_refused(store: Store) -> None:
    q = {"quarantine": frame("quarantine", "k", [1])}
    with pytest.raises(StoreError, match="files"):
        store.write_part("k", q, {"files": {}})
    with pytest.raises(StoreError, match="JSON"):
        store.write_part("k", q, {"x": float("nan")})
    with pytest.raises(StoreError, match="JSON"):
        store.write_part("k", q, {"x": object()})
    with pytest.raises(StoreError, match="non-empty str"):
        store.write_part("", q)
    assert store.versions() == {"_parts": 0}


def test_unwritable_data_refused(store: Store) -> None:
    with pytest.raises(StoreError, match="unsupported data type"):
        store.write_part("k", {"quarantine": [1, 2, 3]})  # type: ignore[dict-item]
    objects = frame("quarantine", "k", [1, 2]).with_columns(
        pl.Series("reason", [object(), object()], dtype=pl.Object)
    )
    with pytest.raises(StoreError, match=r"'quarantine'.*'reason'.*Python objects"):
        store.write_part("k", {"quarantine": objects})
    assert store.versions() == {"_parts": 0}


# --------------------------------------------------------------------------- schema


def test_schema_errors_name_table_column_problem_and_write_nothing(store: Store) -> None:
    store.write_part("a", {"episodes": frame("episodes", "a", [1])})
    before = store.versions()
    good = frame("quarantine", "c", [1])
    wrong_dtype = frame("episodes", "c", [2]).with_columns(pl.col("episode_index").cast(pl.Int64))
    with pytest.raises(StoreError) as info:
        store.write_part("c", {"quarantine": good, "episodes": wrong_dtype})
    message = str(info.value)
    assert "'episodes'" in message and "'episode_index'" in message
    assert "Int64" in message and "Int32" in message and "\n" not in message
    with pytest.raises(StoreError, match=r"'episodes'.*missing column\(s\) 'source'"):
        store.write_part("c", {"episodes": frame("episodes", "c", [2]).drop("source")})
    extra = frame("quarantine", "c", [2]).with_columns(pl.lit(1).alias("bonus"))
    with pytest.raises(StoreError, match=r"'quarantine'.*extra column\(s\) 'bonus'"):
        store.write_part("c", {"quarantine": extra})
    assert store.versions() == before and list(store.parts()) == ["a"]
    # Column order is presentation: a permuted frame is stored in the registry's order.
    permuted = frame("quarantine", "c", [3]).select("reason", "source", "location")
    store.write_part("c", {"quarantine": permuted})
    assert store.read("quarantine").columns == list(tables.columns("quarantine"))


def test_read_columns_where_and_unknown_columns(store: Store) -> None:
    for key in ["b", "a"]:
        store.write_part(key, {"episodes": frame("episodes", key, [1, 2, 3])})
    full = store.read("episodes")
    some = store.read("episodes", columns=["source", "episode_index"])
    assert some.columns == ["source", "episode_index"]
    assert some.equals(full.select("source", "episode_index"))
    picked = store.read("episodes", where=pl.col("episode_index") >= 2)
    assert rows("episodes", picked) == [("a", 2), ("a", 3), ("b", 2), ("b", 3)]
    assert picked.equals(full.filter(pl.col("episode_index") >= 2))
    with pytest.raises(StoreError, match=r"'episodes' has no column\(s\) nope"):
        store.read("episodes", columns=["source", "nope"])
    with pytest.raises(StoreError, match="list of names"):
        store.read("episodes", columns="source")


# --------------------------------------------------------------------------- parts


def test_replace_part_replaces_exactly_its_rows_in_every_table(store: Store) -> None:
    store.write_part(
        "a", {"episodes": frame("episodes", "a", [1, 2]), "samples": frame("samples", "a", [10])}
    )
    store.write_part(
        "b", {"episodes": frame("episodes", "b", [3]), "samples": frame("samples", "b", [12])}
    )
    store.write_part(
        "a",
        {
            "episodes": frame("episodes", "a", [5]),
            "samples": frame("samples", "a", [])[:0],  # empty: part a loses its samples
            "decisions": frame("decisions", "a", [7, 8]),
        },
        {"sha256": "new"},
    )
    assert rows("episodes", store.read("episodes")) == [("a", 5), ("b", 3)]
    assert rows("samples", store.read("samples")) == [("b", 12)]
    assert rows("decisions", store.read("decisions")) == [("a", 7), ("a", 8)]
    assert store.parts()["a"] == {"sha256": "new", "rows": {"decisions": 2, "episodes": 1}}
    # A table absent from the new write also loses the part's old rows.
    store.write_part("a", {"decisions": frame("decisions", "a", [9])})
    assert rows("episodes", store.read("episodes")) == [("b", 3)]
    assert rows("decisions", store.read("decisions")) == [("a", 9)]
    # The cleanup deleted the replaced rows: the Delta tables hold only the live ones.
    for table in ("episodes", "samples", "decisions"):
        assert rows(table, raw(store, table)) == rows(table, store.read(table)), table


def test_part_with_no_rows_is_recorded(store: Store) -> None:
    store.write_part("empty-src", {"episodes": pl.DataFrame()}, {"sha256": "e"})
    assert store.parts()["empty-src"] == {"sha256": "e", "rows": {}}
    assert store.read("episodes").shape == (0, 0)


def test_remove_part(store: Store) -> None:
    store.write_part(
        "a", {"episodes": frame("episodes", "a", [1]), "samples": frame("samples", "a", [2])}
    )
    store.write_part("b", {"episodes": frame("episodes", "b", [3])})
    assert store.remove_part("a") is True
    assert list(store.parts()) == ["b"]
    assert rows("episodes", store.read("episodes")) == [("b", 3)]
    assert store.read("samples").shape == (0, 0)
    assert store.tables() == ["episodes"]
    assert raw(store, "samples").height == 0
    with pytest.raises(StoreError, match="no part 'a'"):
        store.remove_part("a")
    assert store.remove_part("a", missing_ok=True) is False


def test_read_order_is_sorted_by_part_key_then_written_order(tmp_path: Path) -> None:
    one = Store.create(tmp_path / "one")
    two = Store.create(tmp_path / "two")
    for key in ["c", "a", "b"]:
        one.write_part(key, {"quarantine": frame("quarantine", key, [3, 1, 2])})
    for key in ["b", "c", "a"]:
        two.write_part(key, {"quarantine": frame("quarantine", key, [3, 1, 2])})
    expected = [(k, v) for k in "abc" for v in (3, 1, 2)]
    for s in (one, two):
        df = s.read("quarantine")
        assert list(zip(df["source"], df["location"].cast(int), strict=True)) == expected
        ordered = s.scan("quarantine", ordered=True).collect()
        assert ordered.equals(df)


def test_unchanged_rewrite_commits_nothing(store: Store) -> None:
    parts_ = {"episodes": frame("episodes", "a", [1, 2]), "samples": frame("samples", "a", [4])}
    assert store.write_part("a", parts_, {"sha256": "x"}) is True
    before = store.versions()
    assert store.write_part("a", parts_, {"sha256": "x"}) is False
    with store.part_writer("s") as w:
        w.append("samples", frame("samples", "s", [1, 2]))
        w.append("samples", frame("samples", "s", [3]))
    after_stream = store.versions()
    with store.part_writer("s") as w:
        w.append("samples", frame("samples", "s", [1, 2]))
        w.append("samples", frame("samples", "s", [3]))
    assert store.versions() == after_stream  # no Delta commit at all, in any table
    assert after_stream["_parts"] == before["_parts"] + 1
    # A changed entry alone is a change: one new generation, same rows.
    assert store.write_part("a", parts_, {"sha256": "y"}) is True
    assert store.manifest()["generation"] == after_stream["_parts"] + 1
    assert store.parts()["a"]["sha256"] == "y"
    assert rows("episodes", store.read("episodes")) == [("a", 1), ("a", 2)]


# --------------------------------------------------------------------------- safety

UNTRUSTED = [
    "../../etc/passwd",
    "/etc/passwd",
    "..",
    "a/../../b",
    "it's",
    "x' OR '1'='1",
    'quote"s\\and\\backslash',
    "ünïcode ☃ 漢字",
    "glob[*?]chars%20",
    "nul\x00byte",
    "lone\udcffsurrogate",
]


def test_untrusted_keys_are_values_never_paths(tmp_path: Path) -> None:
    store = Store.create(tmp_path / "store")
    for i, key in enumerate(UNTRUSTED):
        # Tag rows with the index: polars cannot hold the lone surrogate (the store can).
        store.write_part(
            key,
            {
                "quarantine": frame("quarantine", f"k{i}", [i]),
                "samples": frame("samples", "x", [i]),
            },
            {"source": key},
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]
    root = store.root.resolve()
    for path in root.rglob("*"):
        assert path.resolve().is_relative_to(root)
        assert _in_table(root, path), path
    assert list(store.parts()) == sorted(UNTRUSTED)
    assert {e["source"] for e in store.parts().values()} == set(UNTRUSTED)
    assert sorted(store.read("quarantine")["location"].cast(int)) == list(range(len(UNTRUSTED)))
    # The predicates replace and remove exactly the part they name.
    store.write_part("x' OR '1'='1", {"quarantine": frame("quarantine", "new", [99])})
    store.remove_part("it's")
    left = rows("quarantine", store.read("quarantine"))
    expected = {f"k{i}" for i, k in enumerate(UNTRUSTED) if k not in ("it's", "x' OR '1'='1")}
    assert {p for p, _ in left} == expected | {"new"}
    assert store.read("samples").height == len(UNTRUSTED) - 2
    assert rows("quarantine", raw(store, "quarantine")) == left


def test_corrupt_data_file_is_a_store_error(store: Store) -> None:
    store.write_part("a", {"quarantine": frame("quarantine", "a", [1])})
    (bad,) = (store.root / "quarantine").glob("*.parquet")
    # Its size and Parquet's end marker kept: only reading it tells.
    bad.write_bytes(bytes(bad.stat().st_size - 4) + b"PAR1")
    with pytest.raises(StoreError, match=r"cannot read table 'quarantine' at .*store/quarantine"):
        store.read("quarantine")
    bad.write_bytes(b"this is not parquet" * 10)
    with pytest.raises(StoreError, match=r"damaged: table 'quarantine' .* has 190 bytes"):
        Store(store.root).read("quarantine")


FULL_DISK = """
import resource, signal, sys
import polars as pl
from scpipeline.store import Store, StoreError
store = Store(sys.argv[1])
n = 200_000
big = pl.DataFrame({
    "source": ["big"] * n,
    "location": pl.int_range(n, eager=True).cast(pl.String).str.zfill(64),
    "reason": pl.int_range(n, eager=True).cast(pl.String),
})
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))
try:
    store.write_part("big", {"quarantine": big})
except StoreError as exc:
    print(exc)
    sys.exit(3)
"""


def test_full_disk_is_one_line_naming_the_path_and_nothing_visible(store: Store) -> None:
    store.write_part("a", {"quarantine": frame("quarantine", "a", [1])})
    result = run_child(FULL_DISK, str(store.root))
    assert result.returncode == 3, result.stderr
    message = result.stdout.strip()
    assert "\n" not in message and str(store.root / "quarantine") in message
    assert "no space left on device" in message
    # delta-rs's writer threads panic on the full disk: their reports are not printed.
    assert "panicked" not in result.stderr and result.stderr.strip() == "", result.stderr
    assert list(store.parts()) == ["a"]
    assert rows("quarantine", store.read("quarantine")) == [("a", 1)]


# --------------------------------------------------------------------------- same values


def _values(dtype: pl.DataType, n: int, rng: np.random.Generator) -> list[Any]:
    """Awkward values of one dtype: nulls, NaN, infinities, -0.0, unicode, extremes."""
    if dtype == pl.Float64:
        pool = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e-308, 1.5, -2.25, None]
        return [pool[i] if i < len(pool) else float(rng.normal()) for i in rng.integers(0, 12, n)]
    if dtype in (pl.Int64, pl.Int32):
        hi = 2**31 - 1 if dtype == pl.Int32 else 2**63 - 1
        pool = [0, -1, hi, -hi - 1, None]
        return [
            pool[i] if i < len(pool) else int(rng.integers(-999, 999))
            for i in rng.integers(0, 8, n)
        ]
    if dtype == pl.Boolean:
        return [[True, False, None][i] for i in rng.integers(0, 3, n)]
    pool = ["", "a", "ünï ☃", "x'y\"z", "../p", None, "S01-1/00", "S02-1/03"]
    return [pool[i] for i in rng.integers(0, len(pool), n)]


def registry_frame(name: str, n: int, seed: int) -> pl.DataFrame:
    """``n`` rows of registry table ``name`` with awkward values in every column."""
    rng = np.random.default_rng(seed)
    spec = tables.table(name)
    return pl.DataFrame(
        {c: pl.Series(c, _values(t, n, rng), dtype=t) for c, t in spec.columns.items()}
    )


def write_old_layout(
    root: Path, parts: dict[str, tuple[dict[str, Any], dict[str, pl.DataFrame]]]
) -> None:
    """A store of the old Parquet layout, as the old writer left it: manifest.json and one
    file per (part, table) with rows."""
    root.mkdir(parents=True)
    manifest: dict[str, Any] = {"version": 1, "generation": len(parts), "parts": {}}
    for generation, key in enumerate(sorted(parts), start=1):
        entry, frames_ = parts[key]
        digest = hashlib.sha256(key.encode("utf-8", "surrogatepass")).hexdigest()[:16]
        name = f"part-{digest}-{generation:010d}.parquet"
        files, counts = {}, {}
        for table, df in frames_.items():
            if df.height:
                (root / table).mkdir(exist_ok=True)
                df.write_parquet(root / table / name, compression="zstd")
                files[table], counts[table] = name, df.height
        manifest["parts"][key] = {**entry, "files": files, "rows": counts}
    (root / "manifest.json").write_text(json.dumps(manifest, sort_keys=True, indent=2))


def test_migrate_reads_back_the_same_values_and_order(tmp_path: Path) -> None:
    """Every registry table through the old layout and through migrate: same columns,
    dtypes, values (NaN, -0.0, nulls, unicode) and row order (parts by key, rows as
    written), and the same parts and entries."""
    parts: dict[str, tuple[dict[str, Any], dict[str, pl.DataFrame]]] = {}
    for i, key in enumerate(["log:/s/b.mcap", "log:/s/a.mcap", "it's/../x", "replay:0/1"]):
        chosen = tables.TABLE_NAMES[i::2]
        parts[key] = (
            {"sha256": f"{i:064x}", "n": [i, None]},
            {t: registry_frame(t, 40 + 7 * i, seed=10 * i + j) for j, t in enumerate(chosen)},
        )
    old = tmp_path / "old"
    write_old_layout(old, parts)
    new = migrate(old, tmp_path / "new")
    assert sorted(new.tables()) == sorted({t for _, frames_ in parts.values() for t in frames_})
    for table in tables.TABLE_NAMES:
        expected = (
            pl.concat(
                [parts[k][1][table] for k in sorted(parts) if table in parts[k][1]], how="vertical"
            )
            if any(table in f for _, f in parts.values())
            else pl.DataFrame()
        )
        got = new.read(table)
        assert got.schema == expected.schema, table
        assert_frame_equal(got, expected, check_exact=True)
        assert_frame_equal(legacy.read_table(old, table), expected, check_exact=True)
        # NaN and -0.0 survive bit for bit (assert_frame_equal treats -0.0 == 0.0).
        for column, dtype in expected.schema.items():
            if dtype == pl.Float64:
                bits = got[column].to_numpy().view(np.uint64)
                assert (bits == expected[column].to_numpy().view(np.uint64)).all()
    assert new.parts() == {
        k: {**json.loads(json.dumps(e)), "rows": {t: df.height for t, df in sorted(f.items())}}
        for k, (e, f) in parts.items()
    }
    # Migrating again commits nothing.
    before = new.versions()
    migrate(old, new.root)
    assert new.versions() == before
    # The old store itself is not taken for (or turned into) a Delta store.
    for make in (Store, Store.create):
        with pytest.raises(StoreError, match=r"old Parquet layout.*scpipe store migrate"):
            make(old)
    assert not (old / "_parts").exists()


def test_migrate_refuses_what_the_registry_does_not_know(tmp_path: Path) -> None:
    old = tmp_path / "old"
    bad = registry_frame("quarantine", 3, 0).with_columns(pl.col("location").cast(pl.Categorical))
    write_old_layout(old, {"k": ({}, {"quarantine": bad})})
    with pytest.raises(StoreError, match=r"'quarantine'.*'location'.*Categorical"):
        migrate(old, tmp_path / "new")
    assert Store(tmp_path / "new").parts() == {}
    (old / ".journal").mkdir()
    (old / ".journal" / "0000000002-ab.json").write_text("{}")
    with pytest.raises(StoreError, match="unfinished transaction"):
        migrate(old, tmp_path / "new2")


# --------------------------------------------------------------------------- crashes

CRASHER = """
import os, sys
from scpipeline.contract import tables
from scpipeline.store import hooks
from scpipeline.store import Store

root, op, point = sys.argv[1:4]

def crash(name):
    if name == point:
        os._exit(17)

hooks.set_crash_hook(crash)
store = Store(root)
TAGS = {
    "episodes": lambda p, v: {"episode_id": f"{p}|{v}", "source": p, "episode_index": v},
    "samples": lambda p, v: {"episode_id": f"{p}|{v % 3}", "k": v},
    "quarantine": lambda p, v: {"source": p, "location": str(v), "reason": "test"},
}
def frame(table, part, values):
    return tables.table(table).frame([TAGS[table](part, v) for v in values])

if op == "stream":
    with store.part_writer("a", flush_rows=2) as w:
        w.append("episodes", frame("episodes", "a", [5]))
        w.append("samples", frame("samples", "a", []))
        w.append("episodes", frame("episodes", "a", [6, 7]))
        w.append("quarantine", frame("quarantine", "a", [50]))
        w.set_entry({"sha256": "new"})
elif op == "midstream":
    with store.part_writer("a", flush_rows=1) as w:
        w.append("episodes", frame("episodes", "a", [5]))
        w.append("quarantine", frame("quarantine", "a", [50]))
        os._exit(17)  # killed between two appends: nothing was committed
elif op == "write":
    store.write_part(
        "a",
        {
            "episodes": frame("episodes", "a", [5, 6, 7]),
            "samples": frame("samples", "a", []),
            "quarantine": frame("quarantine", "a", [50]),
        },
        {"sha256": "new"},
    )
else:
    store.remove_part("a")
os._exit(0)
"""

OLD_A: dict[str, Rows] = {
    "episodes": [("a", 1), ("a", 2)],
    "samples": [("a", 10), ("a", 11), ("a", 12)],
    "decisions": [("a", 100)],
    "quarantine": [],
}
NEW_A: dict[str, dict[str, Rows]] = {
    "write": {
        "episodes": [("a", 5), ("a", 6), ("a", 7)],
        "samples": [],
        "decisions": [],
        "quarantine": [("a", 50)],
    },
    "remove": {"episodes": [], "samples": [], "decisions": [], "quarantine": []},
}
NEW_A["stream"] = NEW_A["write"]
B_ROWS: dict[str, Rows] = {
    "episodes": [("b", 3)],
    "samples": [("b", 13)],
    "decisions": [],
    "quarantine": [],
}
WRITE_POINTS = list(hooks.POINTS)
BEFORE_COMMIT = {"appended_one", "appended"}
CASES = [(op, p) for op in ("write", "stream") for p in WRITE_POINTS] + [
    ("remove", p) for p in ("committed", "cleaned_one", "cleaned")
]


@pytest.fixture(scope="module")
def seeded(tmp_path_factory: pytest.TempPathFactory) -> Callable[[Path], Store]:
    """A copy of one seeded store per test (Delta tables are plain files: copying is safe)."""
    template = seeded_store(tmp_path_factory.mktemp("seeded") / "store")

    def copy(root: Path) -> Store:
        shutil.copytree(template.root, root)
        return Store(root)

    return copy


def seeded_store(root: Path) -> Store:
    store = Store.create(root)
    store.write_part(
        "a",
        {
            "episodes": frame("episodes", "a", [1, 2]),
            "samples": frame("samples", "a", [10, 11, 12]),
            "decisions": frame("decisions", "a", [100]),
        },
        {"sha256": "old"},
    )
    store.write_part(
        "b", {"episodes": frame("episodes", "b", [3]), "samples": frame("samples", "b", [13])}
    )
    return store


def assert_reads(store: Store, expect_a: dict[str, Rows]) -> None:
    for table, a_rows in expect_a.items():
        assert rows(table, store.read(table)) == sorted(a_rows + B_ROWS[table]), table


@pytest.mark.parametrize(("op", "point"), CASES)
def test_kill_at_every_step_leaves_old_or_new(
    seeded: Callable[[Path], Store], tmp_path: Path, op: str, point: str
) -> None:
    store = seeded(tmp_path / "store")
    result = run_child(CRASHER, str(store.root), op, point)
    assert result.returncode == 17, result.stderr  # the crash really happened at `point`
    reopened = Store(store.root)
    if point in BEFORE_COMMIT:
        assert_reads(reopened, OLD_A)
        assert reopened.parts()["a"]["sha256"] == "old"
    else:
        assert_reads(reopened, NEW_A[op])
        assert reopened.parts().get("a", {}).get("sha256") == (None if op == "remove" else "new")
    # What the crash left behind is invisible; vacuum removes it (no writer is running).
    reopened.vacuum(leftover_hours=0)
    for table in ("episodes", "samples", "decisions", "quarantine"):
        assert rows(table, raw(reopened, table)) == rows(table, reopened.read(table)), table
    # The store keeps working: a rewrite still replaces exactly part a.
    reopened.write_part("a", {"episodes": frame("episodes", "a", [42])})
    assert rows("episodes", reopened.read("episodes")) == [("a", 42), ("b", 3)]
    assert rows("episodes", raw(reopened, "episodes")) == [("a", 42), ("b", 3)]


def test_kill_between_appends_leaves_the_old_part(
    seeded: Callable[[Path], Store], tmp_path: Path
) -> None:
    store = seeded(tmp_path / "store")
    result = run_child(CRASHER, str(store.root), "midstream", "none")
    assert result.returncode == 17, result.stderr
    assert rows("quarantine", raw(store, "quarantine")) == [("a", 50)]  # appended, uncommitted
    assert_reads(store, OLD_A)
    assert store.parts()["a"]["sha256"] == "old"
    # A leftover younger than the grace is kept: its writer might still be running.
    assert store.vacuum().leftover_writes == {}
    assert store.vacuum(leftover_hours=0).leftover_writes == {"episodes": 1, "quarantine": 1}
    assert raw(store, "quarantine").height == 0


KILLER = """
import sys
from scpipeline.contract import tables
from scpipeline.store import Store
store = Store(sys.argv[1])
print("ready", flush=True)
n = 0
while True:
    n += 1
    values = list(range(n, n + 50))
    store.write_part("a", {
        "episodes": tables.table("episodes").frame(
            [{"episode_id": f"a|{v}", "source": "a", "episode_index": v} for v in values]),
        "quarantine": tables.table("quarantine").frame(
            [{"source": "a", "location": str(v), "reason": "test"} for v in values]),
    }, {"n": n})
"""


def test_sigkill_during_repeated_writes(tmp_path: Path) -> None:
    store = Store.create(tmp_path / "store")
    store.write_part(
        "b", {"episodes": frame("episodes", "b", [0]), "quarantine": frame("quarantine", "b", [0])}
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for delay in (0.3, 0.7, 1.3):
        child = subprocess.Popen(
            [sys.executable, "-c", KILLER, str(store.root)], env=env, stdout=subprocess.PIPE
        )
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b"ready"
        time.sleep(delay)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
        snap = Store(store.root).snapshot()
        n = snap.parts().get("a", {}).get("n")
        episodes = rows("episodes", snap.read("episodes"))
        quarantine = rows("quarantine", snap.read("quarantine"))
        # Whole and consistent: 50 rows of one write, the same one in both tables.
        a_values = [v for p, v in episodes if p == "a"]
        assert a_values == ([] if n is None else list(range(n, n + 50)))
        assert quarantine == episodes
        assert ("b", 0) in episodes


READER = """
import json, os, sys
from scpipeline.store import Store
store = Store(sys.argv[1])
done = sys.argv[2]
print("ready", flush=True)
while not os.path.exists(done):
    snap = store.snapshot()
    n = snap.parts().get("a", {}).get("n")
    ep = snap.read("episodes")
    q = snap.read("quarantine")
    ep_a = sorted(ep.filter(ep["source"] == "a")["episode_index"].to_list())
    q_a = sorted(int(x) for x in q.filter(q["source"] == "a")["location"].to_list())
    want = [0] if n == 0 else list(range(n, n + 50))
    print(json.dumps([n, ep_a == q_a == want]), flush=True)
"""


def test_reader_in_another_process_never_sees_half_a_write(tmp_path: Path) -> None:
    """A reader process snapshots and reads both tables over and over while this process
    writes part ``a`` a fixed number of times; every 4 writes the writer waits until the
    reader has seen that write, so the reader sees several writes go by, however slow
    either side is, and most of its reads run while a write is under way."""
    store = Store.create(tmp_path / "store")
    store.write_part(
        "a",
        {"episodes": frame("episodes", "a", [0]), "quarantine": frame("quarantine", "a", [0])},
        {"n": 0},
    )
    done = tmp_path / "done"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    reader = subprocess.Popen(
        [sys.executable, "-c", READER, str(store.root), str(done)],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert reader.stdout is not None and reader.stdout.readline().strip() == "ready"
    seen: list[list[Any]] = []
    changed = threading.Condition()

    def collect() -> None:
        assert reader.stdout is not None
        for line in reader.stdout:
            with changed:
                seen.append(json.loads(line))
                changed.notify_all()

    collector = threading.Thread(target=collect, daemon=True)
    collector.start()
    try:
        for n in range(1, 13):
            values = list(range(n, n + 50))
            store.write_part(
                "a",
                {
                    "episodes": frame("episodes", "a", values),
                    "quarantine": frame("quarantine", "a", values),
                },
                {"n": n},
            )
            if n % 4 == 0:
                with changed:  # the timeout only keeps a broken reader from hanging the test
                    assert changed.wait_for(lambda n=n: any(s[0] >= n for s in seen), 300)
    finally:
        done.touch()
        reader.wait(timeout=300)
        collector.join(timeout=60)
    assert seen and all(ok for _, ok in seen), [s for s in seen if not s[1]][:3]
    # The reader saw the writes go by: those the writer waited for, at least.
    assert {4, 8, 12} <= {s[0] for s in seen}


# --------------------------------------------------------------------------- prepared writes


def test_a_prepared_write_commits_with_a_check_that_can_undo_it(store: Store) -> None:
    """``commit_prepared(check=...)`` runs the check right after the commit, with the
    ``_parts`` version it made; if the check fails the part is as it was before (its old
    rows readable again), and none of the undone write's rows is left in the tables."""
    store.write_part("a", {"quarantine": frame("quarantine", "a", [1])})
    before = store.manifest()["generation"]

    def prepared(key: str, values: list[int]) -> PartRecord:
        w = store.prepared_writer(key)
        w.append("quarantine", frame("quarantine", key, values))
        return w.prepare()

    seen: list[tuple[int, list[str]]] = []

    def refusing(version: int) -> None:
        seen.append((version, list(store.parts())))
        raise ValueError("refused by the check")

    for key, values in (("a", [2, 3]), ("b", [4])):
        with pytest.raises(ValueError, match="refused by the check"):
            store.commit_prepared(prepared(key, values), check=refusing)
    assert seen == [(before + 1, ["a"]), (before + 3, ["a", "b"])]
    assert list(store.parts()) == ["a"]
    assert rows("quarantine", store.read("quarantine")) == [("a", 1)]
    assert pl.read_delta(str(store.root / "quarantine")).height == 1

    passed: list[int] = []
    assert store.commit_prepared(prepared("b", [5]), check=passed.append)
    assert passed == [store.manifest()["generation"]]
    assert rows("quarantine", store.read("quarantine")) == [("a", 1), ("b", 5)]


# --------------------------------------------------------------------------- concurrency

WRITER = """
import sys
from scpipeline.contract import tables
from scpipeline.store import Store
store = Store(sys.argv[1])
who, n = sys.argv[2], int(sys.argv[3])
for i in range(n):
    key = f"{who}-{i:02d}"
    store.write_part(key, {
        "samples": tables.table("samples").frame(
            [{"episode_id": f"{key}|{k % 4}", "k": k} for k in range(20 + i)]),
        "quarantine": tables.table("quarantine").frame(
            [{"source": key, "location": str(k), "reason": who} for k in range(i + 1)]),
    }, {"who": who})
"""


def test_two_writer_processes_lose_no_row(tmp_path: Path) -> None:
    store = Store.create(tmp_path / "store")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    children = [
        subprocess.Popen(
            [sys.executable, "-c", WRITER, str(store.root), who, "12"],
            env=env,
            stderr=subprocess.PIPE,
            text=True,
        )
        for who in ("A", "B")
    ]
    for child in children:
        _, err = child.communicate(timeout=300)
        assert child.returncode == 0, err
    keys = [f"{who}-{i:02d}" for who in "AB" for i in range(12)]
    assert list(store.parts()) == sorted(keys)
    samples, quarantine = store.read("samples"), store.read("quarantine")
    assert samples.height == sum(20 + i for _ in "AB" for i in range(12))
    assert quarantine.height == sum(i + 1 for _ in "AB" for i in range(12))
    counts = samples.group_by(pl.col("episode_id").str.split("|").list.first()).len()
    assert dict(counts.iter_rows()) == {k: 20 + int(k[2:]) for k in keys}
    assert raw(store, "samples").height == samples.height


def test_interleaved_writers_of_one_part_last_commit_wins(store: Store) -> None:
    with store.part_writer("a") as first:
        first.append("quarantine", frame("quarantine", "a", [1]))
        with store.part_writer("a") as second:
            second.append("quarantine", frame("quarantine", "a", [2]))
        assert rows("quarantine", store.read("quarantine")) == [("a", 2)]
    assert rows("quarantine", store.read("quarantine")) == [("a", 1)]
    assert rows("quarantine", raw(store, "quarantine")) == [("a", 1)]


# --------------------------------------------------------------------------- time travel


def _state(snap: Any) -> dict[str, Any]:
    return {t: snap.read(t) for t in snap.tables()} | {"_parts": snap.parts()}


def test_snapshot_as_of_rebuilds_every_earlier_state(store: Store) -> None:
    states = {0: _state(store.snapshot())}
    steps: list[Callable[[], object]] = [
        lambda: store.write_part("a", {"episodes": frame("episodes", "a", [1, 2])}),
        lambda: store.write_part("b", {"samples": frame("samples", "b", [5, 6])}),
        lambda: store.write_part(
            "a", {"episodes": frame("episodes", "a", [3]), "samples": frame("samples", "a", [7])}
        ),
        lambda: store.remove_part("b"),
        lambda: store.write_part("c", {"quarantine": frame("quarantine", "c", [9])}),
        lambda: store.write_part("a", {"quarantine": frame("quarantine", "a", [8])}),
    ]
    for step in steps:
        step()
        snap = store.snapshot()
        states[snap.version] = _state(snap)
    assert sorted(states) == list(range(len(steps) + 1))
    store.optimize()  # compaction keeps every version's rows readable
    for version, state in states.items():
        old = store.snapshot(as_of=version)
        assert old.version == version
        got = _state(old)
        assert got.keys() == state.keys(), version
        for name, value in state.items():
            if isinstance(value, pl.DataFrame):
                assert got[name].equals(value), (version, name)
            else:
                assert got[name] == value, (version, name)
    with pytest.raises(StoreError, match="no version 99"):
        store.snapshot(as_of=99)


def test_a_snapshot_stays_put_while_writes_go_on(store: Store) -> None:
    store.write_part("a", {"episodes": frame("episodes", "a", [1])})
    snap = store.snapshot()
    pinned = snap.versions()
    store.write_part("a", {"episodes": frame("episodes", "a", [2])})
    store.write_part("b", {"episodes": frame("episodes", "b", [3])})
    assert rows("episodes", snap.read("episodes")) == [("a", 1)]
    assert snap.versions() == pinned
    assert rows("episodes", store.read("episodes")) == [("a", 2), ("b", 3)]


# --------------------------------------------------------------------------- maintenance


def test_vacuum_and_optimize_keep_every_committed_row(store: Store) -> None:
    for i in range(12):
        store.write_part(
            f"p{i:02d}",
            {
                "samples": frame("samples", f"p{i:02d}", list(range(i + 3))),
                "quarantine": frame("quarantine", f"p{i:02d}", [i]),
            },
        )
    for i in range(0, 12, 3):  # rewrites leave removed files behind
        store.write_part(f"p{i:02d}", {"quarantine": frame("quarantine", f"p{i:02d}", [100 + i])})
    before = {t: store.read(t) for t in store.tables()}
    n_files = len(list((store.root / "samples").rglob("*.parquet")))
    result = store.optimize()
    assert result["samples"]["removed"] > result["samples"]["added"]
    assert store.vacuum(retention_hours=0).files["samples"] > 0
    assert len(list((store.root / "samples").rglob("*.parquet"))) < n_files
    for table, df in before.items():
        assert store.read(table).equals(df), table
    assert store.optimize() == {}  # nothing left to compact
    assert store.vacuum(retention_hours=0, dry_run=True).files == {}


def test_samples_are_partitioned_by_bucket_and_a_shard_reads_its_buckets(store: Store) -> None:
    ids = [f"S{s:02d}-1/{e:02d}" for s in range(1, 9) for e in range(9)]
    samples = tables.table("samples").frame(
        [{"episode_id": i, "k": k} for i in ids for k in range(3)]
    )
    store.write_part("all", {"samples": samples})
    assert tables.bucket_of("S01-1/00") == int(hashlib.sha256(b"S01-1/00").hexdigest(), 16) % 64
    buckets = {b.name for b in (store.root / "samples").iterdir() if b.name.startswith("bucket=")}
    assert buckets == {f"bucket={tables.bucket_of(i)}" for i in ids}
    shards = []
    for i in range(4):
        mine = list(tables.shard_buckets(i, 4))
        shard = store.read("samples", where=pl.col(tables.BUCKET).is_in(mine))
        assert {tables.bucket_of(e) % 4 for e in shard["episode_id"]} <= {i}
        shards.append(shard)
    assert pl.concat(shards).sort("episode_id", "k").equals(samples.sort("episode_id", "k"))
    # Batch by batch, the same rows; only the chosen buckets' files are opened.
    snap = store.snapshot()
    mine = tables.shard_buckets(1, 4)
    got = pl.concat(list(snap.batches("samples", ["episode_id", "k"], buckets=mine)))
    assert got.sort("episode_id", "k").equals(
        shards[1].select("episode_id", "k").sort("episode_id", "k")
    )
    picked = pl.concat(list(snap.batches("samples", where=pl.col("k") == 2)))
    assert picked.sort("episode_id").equals(samples.filter(pl.col("k") == 2).sort("episode_id"))
    with pytest.raises(ValueError, match="shard 4/4"):
        tables.shard_buckets(4, 4)


# --------------------------------------------------------------------------- part_writer


def test_part_writer_matches_write_part(tmp_path: Path) -> None:
    streamed, whole = Store.create(tmp_path / "s"), Store.create(tmp_path / "w")
    with streamed.part_writer("a", flush_rows=2) as w:
        w.append("episodes", frame("episodes", "a", [1, 2]))
        w.append("samples", frame("samples", "a", []))  # empty: appends nothing
        w.append("episodes", frame("episodes", "a", [3]).to_arrow())
        w.append("episodes", frame("episodes", "a", [4]))
        w.append("quarantine", frame("quarantine", "a", [7]).to_pandas())
        assert w.rows == {"episodes": 4, "quarantine": 1}
        w.set_entry({"sha256": "x", "n": (1, 2)})
    whole.write_part(
        "a",
        {
            "episodes": frame("episodes", "a", [1, 2, 3, 4]),
            "samples": frame("samples", "a", []),
            "quarantine": frame("quarantine", "a", [7]),
        },
        {"sha256": "x", "n": (1, 2)},
    )
    for table in ("episodes", "quarantine"):
        assert streamed.read(table).equals(whole.read(table)), table
    assert streamed.parts() == whole.parts()
    assert streamed.parts()["a"]["rows"] == {"episodes": 4, "quarantine": 1}
    assert streamed.tables() == ["episodes", "quarantine"]
    # flush_rows=2: the episodes went in as several Delta appends before the commit.
    assert streamed.versions()["episodes"] > whole.versions()["episodes"]


def test_part_writer_order_puts_rows_in_their_place_across_appends(store: Store) -> None:
    # Rows that come in another order than they are to be read (replay's batches): each
    # append gives every row's place, over several Delta appends (flush_rows=2).
    with store.part_writer("a", flush_rows=2) as w:
        w.append("episodes", frame("episodes", "a", [30, 10]), order=pl.Series([30, 10]))
        w.append("episodes", frame("episodes", "a", [20]), order=pl.Series([20], dtype=pl.Int32))
        w.append("episodes", frame("episodes", "a", [5, 40]), order=pl.Series([5, 40]))
    got = store.read("episodes")
    assert got["episode_index"].to_list() == [5, 10, 20, 30, 40]
    assert got.n_chunks() == 1  # one chunk, not one per append
    assert store.parts()["a"]["rows"] == {"episodes": 5}
    # Unordered tables of the same write keep their append order.
    with store.part_writer("b") as w:
        w.append("episodes", frame("episodes", "b", [3, 1]), order=pl.Series([1, 0]))
        w.append("quarantine", frame("quarantine", "b", [9, 8]))
    assert store.read("episodes", where=pl.col("source") == "b")["episode_index"].to_list() == [
        1,
        3,
    ]
    assert store.read("quarantine")["location"].to_list() == ["9", "8"]


@pytest.mark.parametrize(
    ("first", "second", "problem"),
    [
        (pl.Series([0]), None, "every append of a table gives an order, or none does"),
        (None, pl.Series([1]), "every append of a table gives an order, or none does"),
        (pl.Series([0, 1]), pl.Series([2]), "2 order values for 1 rows"),
        (pl.Series([0]), pl.Series([None], dtype=pl.Int64), "integers without nulls"),
        (pl.Series([0]), pl.Series([1.5]), "integers without nulls"),
    ],
)
def test_part_writer_bad_order_is_refused_and_commits_nothing(
    store: Store, first: pl.Series | None, second: pl.Series | None, problem: str
) -> None:
    store.write_part("a", {"quarantine": frame("quarantine", "a", [1])}, {"sha256": "old"})
    with pytest.raises(StoreError, match=problem), store.part_writer("a") as w:
        w.append("quarantine", frame("quarantine", "a", [2]), order=first)
        w.append("quarantine", frame("quarantine", "a", [3]), order=second)
    assert store.parts()["a"]["sha256"] == "old"
    assert rows("quarantine", store.read("quarantine")) == [("a", 1)]


def test_part_writer_flushes_by_bytes(tmp_path: Path) -> None:
    small, big = Store.create(tmp_path / "s"), Store.create(tmp_path / "b")
    parts = [frame("episodes", "a", list(range(i * 50, (i + 1) * 50))) for i in range(4)]
    one = int(parts[0].estimated_size())
    for store, limit in ((small, one), (big, 100 * one)):
        with store.part_writer("a", flush_bytes=limit, flush_partitions=64) as w:
            for p in parts:
                w.append("episodes", p)
    assert small.read("episodes").equals(big.read("episodes"))
    # Over the byte bound, every append went to the table at once; under it, one append.
    assert small.versions()["episodes"] == big.versions()["episodes"] + 3


def test_part_writer_flush_appends_now_and_commits_at_close(store: Store) -> None:
    store.write_part("b", {"episodes": frame("episodes", "b", [9])}, {"sha256": "b"})
    parts = [frame("episodes", "a", [i]) for i in range(3)]
    before = store.versions()["episodes"]
    with store.part_writer("a") as w:
        w.append("episodes", parts[0])
        w.append("episodes", parts[1])
        w.flush()
        # The rows are in the table, not yet in the store: the part is not committed.
        assert store.versions()["episodes"] == before + 1
        assert "a" not in store.parts()
        w.flush()  # nothing buffered: no append
        assert store.versions()["episodes"] == before + 1
        w.append("episodes", parts[2])
    assert store.versions()["episodes"] == before + 2
    assert rows("episodes", store.read("episodes")) == [("a", 0), ("a", 1), ("a", 2), ("b", 9)]
    with pytest.raises(StoreError, match="closed"):
        w.flush()


def test_part_writer_appends_a_few_partitions_at_a_time(tmp_path: Path) -> None:
    ids = list(range(40))
    spread = len({tables.bucket_of(e) for e in frame("episodes", "a", ids)["episode_id"]})
    assert spread > 6  # the frame's episodes fall into several buckets
    stores = {}
    for most in (2, 64):
        store = stores[most] = Store.create(tmp_path / str(most))
        with store.part_writer("a", flush_partitions=most) as w:
            w.append("episodes", frame("episodes", "a", ids[:25]))
            w.append("episodes", frame("episodes", "a", ids[25:]))
    # One buffer, one Delta append when the bound is not reached; else one per 2 buckets.
    assert stores[64].versions()["episodes"] == 1
    assert stores[2].versions()["episodes"] == -(-spread // 2)
    assert stores[2].read("episodes").equals(stores[64].read("episodes"))  # order included
    assert stores[2].parts()["a"]["rows"] == stores[64].parts()["a"]["rows"]


def test_part_writer_exception_commits_nothing_and_deletes_its_rows(store: Store) -> None:
    store.write_part("a", {"quarantine": frame("quarantine", "a", [1])}, {"sha256": "old"})
    with pytest.raises(RuntimeError, match="boom"), store.part_writer("a", flush_rows=1) as w:
        w.append("quarantine", frame("quarantine", "a", [2, 3]))
        w.set_entry({"sha256": "new"})
        raise RuntimeError("boom")
    assert store.parts()["a"]["sha256"] == "old"
    assert rows("quarantine", store.read("quarantine")) == [("a", 1)]
    assert rows("quarantine", raw(store, "quarantine")) == [("a", 1)]


def test_part_writer_refuses_a_changed_schema_and_commits_nothing(store: Store) -> None:
    before = store.versions()
    with pytest.raises(StoreError, match=r"'quarantine'.*column 'location'.*Int64"):
        with store.part_writer("a") as w:
            w.append("quarantine", frame("quarantine", "a", [1]))
            w.append(
                "quarantine",
                frame("quarantine", "a", [2]).with_columns(pl.lit(2, pl.Int64).alias("location")),
            )
    with pytest.raises(StoreError, match="Python objects"), store.part_writer("a") as w:
        w.append(
            "quarantine",
            frame("quarantine", "a", [1]).with_columns(
                pl.Series("reason", [object()], dtype=pl.Object)
            ),
        )
    with pytest.raises(StoreError, match="closed"):
        w.append("quarantine", frame("quarantine", "a", [1]))
    assert store.versions() == before and store.parts() == {}


def test_a_write_inside_an_open_part_writer(store: Store) -> None:
    with store.part_writer("a") as w:
        w.append("quarantine", frame("quarantine", "a", [1]))
        store.write_part("b", {"quarantine": frame("quarantine", "b", [2])})
        w.append("quarantine", frame("quarantine", "a", [3]))
    assert rows("quarantine", store.read("quarantine")) == [("a", 1), ("a", 3), ("b", 2)]


# --------------------------------------------------------------------------- CLI

runner = CliRunner()


def test_cli_versions_optimize_vacuum(store: Store) -> None:
    for key in ("a", "b"):
        store.write_part(key, {"quarantine": frame("quarantine", key, [1])})
    res = runner.invoke(store_cli.app, ["versions", "--store", str(store.root), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output) == {"_parts": 2, "quarantine": 2}
    res = runner.invoke(store_cli.app, ["optimize", "--store", str(store.root)])
    assert res.exit_code == 0, res.output
    assert "quarantine: 2 file(s) compacted into 1" in res.output
    res = runner.invoke(
        store_cli.app, ["vacuum", "--store", str(store.root), "--retention-hours", "0", "--dry-run"]
    )
    assert res.exit_code == 0 and "quarantine: would remove 2 unreferenced file(s)" in res.output
    res = runner.invoke(
        store_cli.app, ["vacuum", "--store", str(store.root), "--retention-hours", "0"]
    )
    assert res.exit_code == 0 and "quarantine: removed 2 unreferenced file(s)" in res.output
    res = runner.invoke(store_cli.app, ["versions", "--store", str(store.root)])
    assert res.exit_code == 0 and "quarantine: " in res.output
    assert rows("quarantine", store.read("quarantine")) == [("a", 1), ("b", 1)]


def test_cli_migrate_and_errors(tmp_path: Path) -> None:
    old = tmp_path / "old"
    write_old_layout(
        old, {"k": ({"sha256": "s"}, {"quarantine": registry_frame("quarantine", 5, 1)})}
    )
    res = runner.invoke(store_cli.app, ["migrate", str(old), str(tmp_path / "new")])
    assert res.exit_code == 0, res.output
    assert f"1 parts of {old} in {tmp_path / 'new'} (quarantine)" in res.output
    res = runner.invoke(store_cli.app, ["versions", "--store", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "error: no store at" in res.output
    assert "Traceback" not in res.output
    res = runner.invoke(store_cli.app, ["migrate", str(tmp_path / "nope"), str(tmp_path / "x")])
    assert res.exit_code == 2 and "not a store of the old layout" in res.output
    assert not (tmp_path / "x").exists()


def test_a_process_that_writes_and_reads_the_store_does_not_load_pandas(tmp_path: Path) -> None:
    # The store and the tables' contract are imported by every command and every writer
    # process; pandas (about half a second to import) is loaded by the code that uses it.
    probe = (
        "import sys\n"
        "import polars as pl\n"
        "from scpipeline.contract import questionnaire, tables\n"
        "from scpipeline.store import Store\n"
        "store = Store.create(sys.argv[1])\n"
        "empty = pl.DataFrame(schema=tables.table('subjects').columns)\n"
        "store.write_part('p', {'subjects': empty}, {'path': 'p'})\n"
        "assert store.read('subjects').height == 0 and questionnaire.ITEMS\n"
    )
    loaded = modules_loaded_by(probe, str(tmp_path / "st"))
    assert "scpipeline.store" in loaded
    assert not {m for m in loaded if m.split(".")[0] == "pandas"}
