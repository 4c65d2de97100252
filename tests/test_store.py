"""Tests of the local Parquet store (scpipeline/store.py): parts, atomicity, locking."""

from __future__ import annotations

import fcntl
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import polars as pl
import pyarrow as pa
import pytest

from scpipeline.store import Store, StoreError, StoreLocked, key_hash, part_filename

REPO = Path(__file__).resolve().parents[1]
PART_FILE = re.compile(r"part-[0-9a-f]{16}-[0-9]{10}\.parquet")


def frame(part: str, values: list[int]) -> pl.DataFrame:
    """Rows tagged with their part so that tests can tell whose rows they see."""
    return pl.DataFrame(
        {"part": [part] * len(values), "v": values}, schema={"part": pl.String, "v": pl.Int64}
    )


def rows(df: pl.DataFrame) -> list[tuple[str, int]]:
    """Sorted (part, v) pairs of a frame; [] for the column-less empty frame."""
    if df.width == 0:
        return []
    return sorted(zip(df["part"].to_list(), df["v"].to_list(), strict=True))


def glob_rows(root: Path, table: str) -> list[tuple[str, int]]:
    """What an outside reader sees through the documented glob."""
    files = list((root / table).glob("**/*.parquet")) if (root / table).is_dir() else []
    if not files:
        return []
    return rows(pl.scan_parquet(f"{root}/{table}/**/*.parquet").collect())


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under root (None for directories) with file contents."""
    out: dict[str, bytes | None] = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root).as_posix()
        out[rel] = None if path.is_dir() else path.read_bytes()
    return out


def run_child(code: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@pytest.fixture
def store(tmp_path: Path) -> Store:
    return Store.create(tmp_path / "store")


# --------------------------------------------------------------------------- basics


def test_round_trip_all_input_kinds(store: Store) -> None:
    store.write_part(
        "src-1",
        {
            "episodes": frame("src-1", [1, 2]),
            "samples": pa.table({"t": [0.0, 0.02, 0.04], "x": [1.5, 2.5, 3.5]}),
            "ratings": pd.DataFrame({"item": ["q1", "q2"], "score": [3, 5]}),
        },
        {"sha256": "ab" * 32, "path": "raw/s1.mcap", "counts": (1, 2)},
    )
    assert rows(store.read("episodes")) == [("src-1", 1), ("src-1", 2)]
    samples = store.read("samples")
    assert samples.schema == pl.Schema({"t": pl.Float64, "x": pl.Float64})
    assert samples["x"].to_list() == [1.5, 2.5, 3.5]
    assert store.read("ratings").to_dicts() == [
        {"item": "q1", "score": 3},
        {"item": "q2", "score": 5},
    ]
    assert store.tables() == ["episodes", "ratings", "samples"]
    entry = store.parts()["src-1"]
    # The caller's entry comes back as JSON (tuple -> list) with the store's own keys added.
    assert entry["sha256"] == "ab" * 32
    assert entry["counts"] == [1, 2]
    assert entry["rows"] == {"episodes": 2, "samples": 3, "ratings": 2}
    assert set(entry["files"]) == {"episodes", "samples", "ratings"}
    manifest = store.manifest()
    assert manifest["version"] == 1
    assert manifest["parts"]["src-1"] == entry
    # A fresh Store object sees the same thing (state lives on disk, not in the object).
    assert rows(Store(store.root).read("episodes")) == [("src-1", 1), ("src-1", 2)]
    assert rows(store.scan("episodes").collect()) == [("src-1", 1), ("src-1", 2)]


def test_named_pandas_index_is_kept(store: Store) -> None:
    df = pd.DataFrame({"subject_id": ["s1", "s2"], "age": [31, 45]}).set_index("subject_id")
    store.write_part("subjects", {"subjects": df})
    assert store.read("subjects").to_dicts() == [
        {"subject_id": "s1", "age": 31},
        {"subject_id": "s2", "age": 45},
    ]


def test_missing_table_reads_empty(store: Store) -> None:
    assert store.read("replays").shape == (0, 0)
    assert store.scan("replays").collect().shape == (0, 0)
    assert store.tables() == []
    assert store.parts() == {}


def test_open_nonexistent_store_raises(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no store"):
        Store(tmp_path / "nope")


@pytest.mark.parametrize("bad", ["", "Episodes", "a-b", "../x", ".staging", "x/y", "ep1"])
def test_invalid_table_names_refused(store: Store, bad: str) -> None:
    before = snapshot(store.root)
    with pytest.raises(StoreError, match="invalid table name"):
        store.write_part("k", {bad: frame("k", [1])})
    with pytest.raises(StoreError, match="invalid table name"):
        store.read(bad)
    assert snapshot(store.root) == before


def test_any_lowercase_table_name_accepted(store: Store) -> None:
    store.write_part("k", {"my_new_table": frame("k", [4])})
    assert rows(store.read("my_new_table")) == [("k", 4)]


def test_reserved_or_non_json_manifest_entry_refused(store: Store) -> None:
    with pytest.raises(StoreError, match="files"):
        store.write_part("k", {"episodes": frame("k", [1])}, {"files": {}})
    with pytest.raises(StoreError, match="JSON"):
        store.write_part("k", {"episodes": frame("k", [1])}, {"x": float("nan")})
    with pytest.raises(StoreError, match="JSON"):
        store.write_part("k", {"episodes": frame("k", [1])}, {"x": object()})
    assert store.parts() == {}


def test_unwritable_data_refused(store: Store) -> None:
    with pytest.raises(StoreError, match="unsupported data type"):
        store.write_part("k", {"episodes": [1, 2, 3]})
    objects = pl.DataFrame({"o": pl.Series([object(), object()], dtype=pl.Object)})
    with pytest.raises(StoreError, match="'episodes': cannot write"):
        store.write_part("k", {"episodes": objects})
    assert store.parts() == {}


# --------------------------------------------------------------------------- parts


def test_replace_part_replaces_only_its_rows_in_every_table(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1, 2]), "samples": frame("a", [10, 11])})
    store.write_part("b", {"episodes": frame("b", [3]), "samples": frame("b", [12])})
    store.write_part(
        "a",
        {
            "episodes": frame("a", [5]),
            "samples": frame("a", [])[:0],  # empty: part a loses its samples
            "decisions": frame("a", [7, 8]),
        },
        {"sha256": "new"},
    )
    assert rows(store.read("episodes")) == [("a", 5), ("b", 3)]
    assert rows(store.read("samples")) == [("b", 12)]
    assert rows(store.read("decisions")) == [("a", 7), ("a", 8)]
    entry = store.parts()["a"]
    assert entry["rows"] == {"episodes": 1, "decisions": 2}
    assert entry["sha256"] == "new"
    # A table absent from the new write also loses the part's old rows.
    store.write_part("a", {"decisions": frame("a", [9])})
    assert rows(store.read("episodes")) == [("b", 3)]
    assert rows(store.read("decisions")) == [("a", 9)]
    # Only the live files remain on disk.
    on_disk = sorted(p.name for p in store.root.glob("*/*.parquet"))
    live = sorted(n for e in store.parts().values() for n in e["files"].values())
    assert on_disk == live


def test_part_with_no_rows_is_recorded(store: Store) -> None:
    store.write_part("empty-src", {"episodes": pl.DataFrame()}, {"sha256": "e"})
    assert store.parts()["empty-src"] == {"sha256": "e", "files": {}, "rows": {}}
    assert store.read("episodes").shape == (0, 0)


def test_remove_part(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1]), "samples": frame("a", [2])})
    store.write_part("b", {"episodes": frame("b", [3])})
    store.remove_part("a")
    assert list(store.parts()) == ["b"]
    assert rows(store.read("episodes")) == [("b", 3)]
    assert store.read("samples").shape == (0, 0)
    assert store.tables() == ["episodes"]
    assert glob_rows(store.root, "samples") == []
    with pytest.raises(StoreError, match="no part 'a'"):
        store.remove_part("a")


def test_read_order_is_sorted_by_part_key(tmp_path: Path) -> None:
    one = Store.create(tmp_path / "one")
    two = Store.create(tmp_path / "two")
    for key in ["c", "a", "b"]:
        one.write_part(key, {"episodes": frame(key, [ord(key)])})
    for key in ["b", "c", "a"]:
        two.write_part(key, {"episodes": frame(key, [ord(key)])})
    expected = ["a", "b", "c"]
    assert one.read("episodes")["part"].to_list() == expected
    assert two.read("episodes")["part"].to_list() == expected
    assert one.scan("episodes").collect()["part"].to_list() == expected


def test_read_some_columns_and_a_missing_one_names_the_file(store: Store) -> None:
    for key in ["b", "a"]:
        store.write_part(key, {"episodes": frame(key, [ord(key), 7])})
    full = store.read("episodes")
    some = store.read("episodes", columns=["part"])
    assert some.columns == ["part"] and some["part"].to_list() == full["part"].to_list()
    with pytest.raises(StoreError, match=r"\.parquet has no column\(s\) nope"):
        store.read("episodes", columns=["part", "nope"])


def test_glob_sees_exactly_the_live_rows(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1, 2]), "samples": frame("a", [1])})
    store.write_part("b", {"episodes": frame("b", [3])})
    store.write_part("a", {"episodes": frame("a", [4])})
    store.write_part("c", {"episodes": frame("c", [5]), "samples": frame("c", [6])})
    store.remove_part("b")
    for table in ("episodes", "samples"):
        assert glob_rows(store.root, table) == rows(store.read(table))
    assert glob_rows(store.root, "episodes") == [("a", 4), ("c", 5)]


def test_unchanged_rewrite_changes_nothing(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1, 2])}, {"sha256": "x"})
    before = snapshot(store.root)
    store.write_part("a", {"episodes": frame("a", [1, 2])}, {"sha256": "x"})
    assert snapshot(store.root) == before
    # A changed entry alone is a change: new generation, same rows.
    store.write_part("a", {"episodes": frame("a", [1, 2])}, {"sha256": "y"})
    assert store.manifest()["generation"] == 2
    assert store.parts()["a"]["sha256"] == "y"
    assert rows(store.read("episodes")) == [("a", 1), ("a", 2)]


# --------------------------------------------------------------------------- safety


def test_untrusted_keys_stay_inside_the_store(tmp_path: Path) -> None:
    store = Store.create(tmp_path / "store")
    keys = [
        "../../etc/passwd",
        "/etc/passwd",
        "..",
        "a/../../b",
        "nul\x00byte",
        "ünïcode ☃",
        "glob[*?]chars",
        "lone\udcffsurrogate",
    ]
    for i, key in enumerate(keys):
        # Tag rows with the index: polars cannot hold the lone surrogate (the store can).
        store.write_part(key, {"episodes": frame(f"k{i}", [i])}, {"source": key})
    # Nothing was created next to the store.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]
    root = store.root.resolve()
    for path in root.rglob("*"):
        assert path.resolve().is_relative_to(root)
        if path.suffix == ".parquet":
            assert PART_FILE.fullmatch(path.name), path.name
    assert set(store.parts()) == set(keys)
    assert store.parts()["../../etc/passwd"]["files"]["episodes"] == part_filename(
        "../../etc/passwd", 1
    )
    assert sorted(store.read("episodes")["v"].to_list()) == list(range(len(keys)))
    assert {e["source"] for e in store.parts().values()} == set(keys)
    store.remove_part("../../etc/passwd")
    assert "../../etc/passwd" not in store.parts()
    assert key_hash("a") != key_hash("b")


def test_schema_conflict_raises_before_touching_disk(store: Store) -> None:
    store.write_part("a", {"episodes": pl.DataFrame({"id": [1], "speed": [1]})})
    store.write_part("b", {"episodes": pl.DataFrame({"id": [2], "speed": [2]})})
    before = snapshot(store.root)
    with pytest.raises(StoreError) as info:
        store.write_part(
            "c",
            {
                "samples": frame("c", [1]),
                "episodes": pl.DataFrame({"id": [3], "speed": [2.5]}),
            },
        )
    message = str(info.value)
    assert "'episodes'" in message and "'speed'" in message
    assert "Float64" in message and "Int64" in message
    assert snapshot(store.root) == before
    # A missing column is a conflict too, and the replaced part itself does not count.
    with pytest.raises(StoreError, match=r"'speed'.*<absent>"):
        store.write_part("a", {"episodes": pl.DataFrame({"id": [1]})})
    assert snapshot(store.root) == before


def test_sole_part_may_change_schema_and_column_order_is_normalised(store: Store) -> None:
    store.write_part("a", {"episodes": pl.DataFrame({"id": [1], "speed": [1]})})
    store.write_part("a", {"episodes": pl.DataFrame({"id": [1], "speed": [1.5]})})
    assert store.read("episodes")["speed"].dtype == pl.Float64
    store.write_part("b", {"episodes": pl.DataFrame({"speed": [2.5], "id": [2]})})
    assert store.read("episodes").columns == ["id", "speed"]
    assert store.read("episodes").to_dicts() == [
        {"id": 1, "speed": 1.5},
        {"id": 2, "speed": 2.5},
    ]


def test_corrupt_parquet_names_the_file(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1])})
    store.write_part("b", {"episodes": frame("b", [2])})
    bad = store.root / "episodes" / store.parts()["b"]["files"]["episodes"]
    bad.write_bytes(b"this is not parquet" * 10)
    with pytest.raises(StoreError, match=re.escape(bad.name)):
        store.read("episodes")
    with pytest.raises(StoreError, match=re.escape(bad.name)):
        store.scan("episodes")


def test_byte_determinism_of_two_identical_stores(tmp_path: Path) -> None:
    def build(root: Path) -> Store:
        store = Store.create(root)
        store.write_part(
            "src-b",
            {
                "episodes": frame("src-b", [3, 1, 2]),
                "samples": pl.DataFrame({"t": [0.0, 0.02], "s": ["x", None]}),
            },
            {"sha256": "b"},
        )
        store.write_part("src-a", {"episodes": frame("src-a", [9])}, {"sha256": "a"})
        store.write_part("src-b", {"episodes": frame("src-b", [4])}, {"sha256": "b2"})
        store.write_part("gone", {"ratings": frame("gone", [1])})
        store.remove_part("gone")
        return store

    one, two = build(tmp_path / "one"), build(tmp_path / "two")
    snap_one, snap_two = snapshot(one.root), snapshot(two.root)
    assert snap_one == snap_two
    assert any(k.endswith(".parquet") for k in snap_one)
    manifest = snap_one["manifest.json"]
    assert manifest is not None and str(tmp_path).encode() not in manifest


# --------------------------------------------------------------------------- locking

HOLDER = """
import sys
from scpipeline.store import Store
store = Store(sys.argv[1])
with store.lock("holder-test"):
    print("locked", flush=True)
    sys.stdin.readline()
print("released", flush=True)
"""


def test_lock_held_by_another_process(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1])})
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(store.root)],
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None and child.stdin is not None
        assert child.stdout.readline().strip() == "locked"
        # Opening (and reading) while another process holds the lock works.
        other = Store(store.root)
        assert rows(other.read("episodes")) == [("a", 1)]
        with pytest.raises(StoreLocked) as info:
            with other.lock():
                pass
        message = str(info.value)
        assert f"pid {child.pid}" in message
        assert "holder-test" in message
        assert str(store.root) in message
        before = snapshot(store.root)
        with pytest.raises(StoreLocked):
            store.write_part("a", {"episodes": frame("a", [2])})
        with pytest.raises(StoreLocked):
            store.remove_part("a")
        assert snapshot(store.root) == before
        child.stdin.write("\n")
        child.stdin.flush()
        assert child.stdout.readline().strip() == "released"
    finally:
        if child.poll() is None:
            child.kill()
        child.wait(timeout=30)
    with store.lock("after"):
        store.write_part("a", {"episodes": frame("a", [2])})  # re-entrant inside lock()
    assert rows(store.read("episodes")) == [("a", 2)]


def test_lock_is_exclusive_between_store_objects(store: Store) -> None:
    other = Store(store.root)
    with store.lock("first"):
        with pytest.raises(StoreLocked, match=rf"pid {os.getpid()} \(owner 'first'\)"):
            with other.lock("second"):
                pass
    with other.lock("second"):
        pass
    assert (store.root / ".lock").read_bytes() == b""


# --------------------------------------------------------------------------- crashes

CRASHER = """
import os, sys
import polars as pl
import scpipeline.store as st

root, op, point = sys.argv[1:4]

def crash(name: str) -> None:
    if name == point:
        os._exit(17)

st._crash_point = crash
store = st.Store(root)

def frame(part, values):
    return pl.DataFrame({"part": [part] * len(values), "v": values},
                        schema={"part": pl.String, "v": pl.Int64})

if op == "stream":
    with store.part_writer("a") as w:
        w.append("episodes", frame("a", [5]))
        w.append("samples", frame("a", []))
        w.append("episodes", frame("a", [6, 7]))
        w.append("ratings", frame("a", [50]))
        w.set_entry({"sha256": "new"})
elif op == "midstream":
    with store.part_writer("a") as w:
        w.append("episodes", frame("a", [5]))
        w.append("ratings", frame("a", [50]))
        os._exit(17)  # killed between two appends: nothing was committed
elif op == "write":
    store.write_part(
        "a",
        {"episodes": frame("a", [5, 6, 7]), "samples": frame("a", []), "ratings": frame("a", [50])},
        {"sha256": "new"},
    )
else:
    store.remove_part("a")
os._exit(0)
"""

OLD_A: dict[str, list[tuple[str, int]]] = {
    "episodes": [("a", 1), ("a", 2)],
    "samples": [("a", 10), ("a", 11), ("a", 12)],
    "decisions": [("a", 100)],
    "ratings": [],
}
Rows = dict[str, list[tuple[str, int]]]
NEW_A: dict[str, Rows] = {
    "write": {
        "episodes": [("a", 5), ("a", 6), ("a", 7)],
        "samples": [],
        "decisions": [],
        "ratings": [("a", 50)],
    },
    "remove": {"episodes": [], "samples": [], "decisions": [], "ratings": []},
}
NEW_A["stream"] = NEW_A["write"]
B_ROWS = {"episodes": [("b", 3)], "samples": [("b", 13)], "decisions": [], "ratings": []}
POINTS = [
    "staged",
    "journal_tmp",
    "journal",
    "renamed_one",
    "renamed",
    "manifest_tmp",
    "manifest",
    "deleted_one",
    "deleted",
    "done",
]
BEFORE_COMMIT = {"staged", "journal_tmp"}


def seeded_store(root: Path) -> Store:
    store = Store.create(root)
    store.write_part(
        "a",
        {
            "episodes": frame("a", [1, 2]),
            "samples": frame("a", [10, 11, 12]),
            "decisions": frame("a", [100]),
        },
        {"sha256": "old"},
    )
    store.write_part("b", {"episodes": frame("b", [3]), "samples": frame("b", [13])})
    return store


def assert_consistent(store: Store, expect_a: dict[str, list[tuple[str, int]]]) -> None:
    for table, a_rows in expect_a.items():
        expected = sorted(a_rows + B_ROWS[table])
        assert rows(store.read(table)) == expected, table
        # Outside readers see the same rows: no second generation, no staged files.
        assert glob_rows(store.root, table) == expected, table
    assert not any((store.root / ".staging").iterdir())
    assert not any((store.root / ".journal").iterdir())
    assert not list(store.root.glob(".*.tmp"))


# A removal stages no files, so it has no first rename to crash after.
CASES = [
    (op, p)
    for op in ("write", "stream", "remove")
    for p in POINTS
    if (op, p) != ("remove", "renamed_one")
]


@pytest.mark.parametrize(("op", "point"), CASES)
def test_crash_at_every_step_leaves_old_or_new(tmp_path: Path, op: str, point: str) -> None:
    store = seeded_store(tmp_path / "store")
    result = run_child(CRASHER, str(store.root), op, point)
    assert result.returncode == 17, result.stderr  # the crash really happened at `point`
    if point in BEFORE_COMMIT:
        # Even unrecovered, the documented glob cannot reach the staged files.
        assert any((store.root / ".staging").iterdir())
        for table, a_rows in OLD_A.items():
            assert glob_rows(store.root, table) == sorted(a_rows + B_ROWS[table]), table
    reopened = Store(store.root)  # recovery runs here
    if point in BEFORE_COMMIT:
        assert_consistent(reopened, OLD_A)
        assert reopened.parts()["a"]["sha256"] == "old"
    else:
        assert_consistent(reopened, NEW_A[op])
        if op in ("write", "stream"):
            assert reopened.parts()["a"]["sha256"] == "new"
        else:
            assert "a" not in reopened.parts()
    # The recovered store keeps working, and a rewrite still replaces exactly part a.
    reopened.write_part("a", {"episodes": frame("a", [42])})
    assert rows(reopened.read("episodes")) == [("a", 42), ("b", 3)]
    assert glob_rows(reopened.root, "episodes") == [("a", 42), ("b", 3)]


@pytest.mark.parametrize(("point", "expect"), [("renamed", "old"), ("manifest", "new")])
def test_reader_is_consistent_before_recovery(tmp_path: Path, point: str, expect: str) -> None:
    """Before anyone recovers, ``read`` (which goes by the manifest) is already consistent."""
    store = seeded_store(tmp_path / "store")
    result = run_child(CRASHER, str(store.root), "write", point)
    assert result.returncode == 17, result.stderr
    # Holding the lock from another descriptor makes the next open skip recovery.
    fd = os.open(store.root / ".lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        unrecovered = Store(store.root)
        assert any((store.root / ".journal").iterdir())  # really not recovered
        expect_a = OLD_A if expect == "old" else NEW_A["write"]
        for table, a_rows in expect_a.items():
            assert rows(unrecovered.read(table)) == sorted(a_rows + B_ROWS[table]), table
    finally:
        os.close(fd)
    assert_consistent(Store(store.root), NEW_A["write"])


KILLER = """
import sys
import polars as pl
from scpipeline.store import Store
store = Store(sys.argv[1])
print("ready", flush=True)
n = 0
while True:
    n += 1
    values = list(range(n, n + 50))
    store.write_part("a", {
        "episodes": pl.DataFrame({"part": ["a"] * 50, "v": values}),
        "samples": pl.DataFrame({"part": ["a"] * 50, "v": values}),
    }, {"n": n})
"""


def test_sigkill_during_repeated_writes(tmp_path: Path) -> None:
    store = Store.create(tmp_path / "store")
    store.write_part("b", {"episodes": frame("b", [-1]), "samples": frame("b", [-1])})
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for delay in (0.05, 0.13, 0.29):
        child = subprocess.Popen(
            [sys.executable, "-c", KILLER, str(store.root)], env=env, stdout=subprocess.PIPE
        )
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b"ready"
        time.sleep(delay)
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
        reopened = Store(store.root)
        episodes, samples = reopened.read("episodes"), reopened.read("samples")
        a_values = episodes.filter(pl.col("part") == "a")["v"].to_list()
        n = reopened.parts().get("a", {}).get("n")
        # Whole and consistent: 50 rows of one generation, the same one in both tables.
        if n is not None:
            assert a_values == list(range(n, n + 50))
            assert samples.filter(pl.col("part") == "a")["v"].to_list() == a_values
        for table in ("episodes", "samples"):
            assert glob_rows(reopened.root, table) == rows(reopened.read(table))
        assert rows(episodes.filter(pl.col("part") == "b")) == [("b", -1)]


def test_crash_between_appends_leaves_the_old_part(tmp_path: Path) -> None:
    store = seeded_store(tmp_path / "store")
    result = run_child(CRASHER, str(store.root), "midstream", "none")
    assert result.returncode == 17, result.stderr
    assert any((store.root / ".staging").iterdir())  # the half-written part is staged only
    for table, a_rows in OLD_A.items():
        assert glob_rows(store.root, table) == sorted(a_rows + B_ROWS[table]), table
    reopened = Store(store.root)
    assert_consistent(reopened, OLD_A)
    assert reopened.parts()["a"]["sha256"] == "old"


# --------------------------------------------------------------------------- part_writer


def test_part_writer_round_trip_matches_write_part(tmp_path: Path) -> None:
    streamed, whole = Store.create(tmp_path / "s"), Store.create(tmp_path / "w")
    with streamed.part_writer("a") as w:
        w.append("episodes", frame("a", [1, 2]))
        w.append("samples", frame("a", []))  # empty: appends nothing
        w.append("episodes", pa.table({"part": ["a"], "v": pa.array([3], pa.int64())}))
        w.append("episodes", pd.DataFrame({"part": ["a"], "v": [4]}))
        w.append("ratings", frame("a", [7]))
        assert w.rows == {"episodes": 4, "ratings": 1}
        w.set_entry({"sha256": "x", "n": (1, 2)})
    whole.write_part(
        "a",
        {
            "episodes": frame("a", [1, 2, 3, 4]),
            "samples": frame("a", []),
            "ratings": frame("a", [7]),
        },
        {"sha256": "x", "n": (1, 2)},
    )
    for table in ("episodes", "ratings"):
        assert streamed.read(table).equals(whole.read(table)), table
        assert glob_rows(streamed.root, table) == rows(whole.read(table))
    entry, expected = streamed.parts()["a"], whole.parts()["a"]
    assert entry == expected  # same files (names), rows and entry
    assert entry["rows"] == {"episodes": 4, "ratings": 1}
    assert streamed.tables() == ["episodes", "ratings"]
    assert not any((streamed.root / ".staging").iterdir())


def test_part_writer_replaces_the_part_and_empty_tables_drop_rows(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1]), "samples": frame("a", [2])})
    store.write_part("b", {"episodes": frame("b", [3]), "samples": frame("b", [4])})
    with store.part_writer("a") as w:
        w.append("episodes", frame("a", [5]))
        w.append("episodes", frame("a", [6]))
    assert rows(store.read("episodes")) == [("a", 5), ("a", 6), ("b", 3)]
    assert rows(store.read("samples")) == [("b", 4)]
    assert glob_rows(store.root, "samples") == [("b", 4)]
    assert store.parts()["a"]["rows"] == {"episodes": 2}


def test_part_writer_byte_determinism_and_unchanged_rewrite(tmp_path: Path) -> None:
    def stream(store: Store, key: str, entry: dict[str, str]) -> None:
        with store.part_writer(key) as w:
            w.append("samples", pl.DataFrame({"t": [0.0, 0.02], "s": ["x", None]}))
            w.append("episodes", frame(key, [3, 1]))
            w.append("samples", pl.DataFrame({"t": [0.04], "s": ["y"]}))
            w.append("episodes", frame(key, [2]))
            w.set_entry(entry)

    def build(root: Path) -> Store:
        store = Store.create(root)
        stream(store, "src-b", {"sha256": "b"})
        store.write_part("src-a", {"episodes": frame("src-a", [9])}, {"sha256": "a"})
        stream(store, "src-c", {"sha256": "c"})
        return store

    one, two = build(tmp_path / "one"), build(tmp_path / "two")
    snap = snapshot(one.root)
    assert snap == snapshot(two.root)
    assert sum(k.endswith(".parquet") for k in snap) == 5
    # The same appends and entry again: nothing changes on disk (no new generation).
    stream(one, "src-b", {"sha256": "b"})
    assert snapshot(one.root) == snap
    # A changed entry alone is a change.
    stream(one, "src-b", {"sha256": "b2"})
    assert one.manifest()["generation"] == 4
    assert one.read("samples").height == 6


def test_part_writer_exception_changes_nothing(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1])}, {"sha256": "old"})
    before = snapshot(store.root)
    with pytest.raises(RuntimeError, match="boom"), store.part_writer("a") as w:
        w.append("episodes", frame("a", [2, 3]))
        w.set_entry({"sha256": "new"})
        raise RuntimeError("boom")
    assert snapshot(store.root) == before
    assert store.parts()["a"]["sha256"] == "old"
    # The lock was released: another object can write.
    Store(store.root).write_part("b", {"episodes": frame("b", [4])})


def test_part_writer_schema_conflict_same_message_as_write_part(store: Store) -> None:
    store.write_part("a", {"episodes": frame("a", [1])})
    bad = pl.DataFrame({"part": ["b"], "v": [1.5]})
    with pytest.raises(StoreError) as whole:
        store.write_part("b", {"episodes": bad})
    before = snapshot(store.root)
    with pytest.raises(StoreError) as streamed, store.part_writer("b") as w:
        w.append("episodes", bad)
    assert str(streamed.value) == str(whole.value)
    assert "column 'v'" in str(streamed.value) and "Float64" in str(streamed.value)
    assert snapshot(store.root) == before
    # Column order follows the other parts, as with write_part.
    with store.part_writer("b") as w:
        w.append("episodes", pl.DataFrame({"v": [2], "part": ["b"]}))
        w.append("episodes", pl.DataFrame({"v": [3], "part": ["b"]}))
    assert store.read("episodes").columns == ["part", "v"]
    assert rows(store.read("episodes")) == [("a", 1), ("b", 2), ("b", 3)]


def test_part_writer_later_append_must_keep_the_schema(store: Store) -> None:
    before = snapshot(store.root)
    with pytest.raises(StoreError, match=r"schema change in table 'episodes', column 'v'"):
        with store.part_writer("a") as w:
            w.append("episodes", frame("a", [1]))
            w.append("episodes", pl.DataFrame({"part": ["a"], "v": ["text"]}))
    with pytest.raises(StoreError, match="invalid table name"), store.part_writer("a") as w:
        w.append("Bad/Name", frame("a", [1]))
    with pytest.raises(StoreError, match="cannot write as Parquet"):
        with store.part_writer("a") as w:
            w.append("episodes", pl.DataFrame({"o": pl.Series([object()], dtype=pl.Object)}))
    assert snapshot(store.root) == before | {".staging": None}
    assert not any((store.root / ".staging").iterdir())


def test_part_writer_staging_survives_a_nested_write(store: Store) -> None:
    """Recovery run by another transaction of this object keeps an open writer's files."""
    with store.part_writer("a") as w:
        w.append("episodes", frame("a", [1]))
        store.write_part("b", {"episodes": frame("b", [2])})
        w.append("episodes", frame("a", [3]))
    assert rows(store.read("episodes")) == [("a", 1), ("a", 3), ("b", 2)]


def test_part_writer_holds_the_lock(store: Store) -> None:
    with store.part_writer("a") as w:
        w.append("episodes", frame("a", [1]))
        with pytest.raises(StoreLocked):
            Store(store.root).write_part("b", {"episodes": frame("b", [2])})
    assert rows(store.read("episodes")) == [("a", 1)]
