"""A damaged store is refused, never read as a smaller one: every read checks the tables
against the commit point (``_parts``) and their Delta logs (scpipeline/store/verify.py).
Each test builds its damage at test time."""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import _recordings as rec
import polars as pl
import pytest
from _fake_store import make_fake_store
from deltalake import DeltaTable
from typer.testing import CliRunner

from scpipeline.app import tasks
from scpipeline.app.cli import app
from scpipeline.contract import tables
from scpipeline.store import Store, StoreError, verify

runner = CliRunner()


def samples(part: str, n: int) -> pl.DataFrame:
    """``n`` samples of part ``part`` (in ``k``) over 8 episodes, the same for every part
    (so the parts share their buckets, and ``optimize`` compacts them together)."""
    return tables.table("samples").frame(
        [{"episode_id": f"ep/{k % 8:02d}", "k": 1000 * ord(part) + k} for k in range(n)]
    )


def quarantine(part: str, n: int) -> pl.DataFrame:
    return tables.table("quarantine").frame(
        [{"source": part, "location": str(k), "reason": "test"} for k in range(n)]
    )


@pytest.fixture
def store(tmp_path: Path) -> Store:
    """Two parts, each in a partitioned and an unpartitioned table, then a rewrite of one."""
    s = Store.create(tmp_path / "store")
    for key, n in (("a", 40), ("b", 24)):
        s.write_part(key, {"samples": samples(key, n), "quarantine": quarantine(key, 3)})
    s.write_part("b", {"samples": samples("b", 30), "quarantine": quarantine("b", 2)})
    return s


def files(root: Path, table: str, where: pl.Expr | None = None) -> list[str]:
    """The table's files at its latest version (relative to the table), those whose log
    statistics match ``where`` (columns ``part``: the file's only part key, ``mixed``:
    whether it holds several writes, as after ``optimize``)."""
    dt = DeltaTable(str(root / table))
    adds = pl.DataFrame(dt.get_add_actions(flatten=True)).select(
        "path",
        pl.when(pl.col("min._part") == pl.col("max._part"))
        .then(pl.col("min._part").str.json_decode(pl.String))
        .alias("part"),
        (pl.col("min._txn") != pl.col("max._txn")).alias("mixed"),
    )
    return sorted(adds.filter(where if where is not None else pl.lit(True))["path"])


def drop_add(root: Path, table: str, path: str) -> None:
    """Remove the ``add`` action of ``path`` from the table's Delta log (the damage of a
    log edited or restored by hand): the file stays, the log no longer names it."""
    for log in sorted((root / table / "_delta_log").glob("*.json")):
        lines = log.read_text().splitlines()
        keep = [x for x in lines if json.loads(x).get("add", {}).get("path") != path]
        if len(keep) != len(lines):
            log.write_text("".join(f"{x}\n" for x in keep))
            return
    raise AssertionError(f"no add action of {path} in {table}'s log")


def every_read(s: Store, table: str) -> dict[str, Callable[[], object]]:
    """Each way of reading ``table``: whole, by partition, lazily, in batches, at a
    snapshot, as of an older version."""
    bucket = pl.col(tables.BUCKET).is_in(list(tables.shard_buckets(0, 2)))
    return {
        "read": lambda: s.read(table),
        "read where": lambda: s.read(table, where=bucket if table == "samples" else None),
        "scan": lambda: s.scan(table, ["k"] if table == "samples" else None).collect(),
        "batches": lambda: list(Store(s.root).snapshot(verify=False).batches(table)),
        "snapshot": lambda: Store(s.root).snapshot(),
        "as of": lambda: Store(s.root).snapshot(as_of=2).read(table),
    }


def assert_refused(s: Store, table: str, problem: str) -> None:
    for how, read in every_read(s, table).items():
        with pytest.raises(StoreError, match=rf"is damaged: table '{table}' .*{problem}") as err:
            read()
        assert "\n" not in str(err.value), how


def test_a_sound_store_reads_whole_every_way(store: Store) -> None:
    for table, want in (("samples", 70), ("quarantine", 5)):
        reads = every_read(store, table)
        assert store.read(table).height == want
        assert sum(b.height for b in reads["batches"]()) == want
        reads["snapshot"]()


@pytest.mark.parametrize("table", ["samples", "quarantine"])
def test_a_file_missing_from_the_log_is_refused_by_every_read(store: Store, table: str) -> None:
    drop_add(store.root, table, files(store.root, table, pl.col("part") == "a")[0])
    # The file is still on disk and the log is readable: only the counts tell.
    assert DeltaTable(str(store.root / table)).version() > 0
    assert_refused(store, table, r"rows of part '[ab]', the part table records \d+")


@pytest.mark.parametrize(
    ("harm", "problem"),
    [
        (lambda f: f.unlink(), "is missing"),
        (lambda f: f.write_bytes(f.read_bytes()[:-10]), "bytes, its log records"),
        (lambda f: f.write_bytes(b"x" * f.stat().st_size), "is not a Parquet file"),
    ],
    ids=["removed", "truncated", "overwritten"],
)
def test_a_damaged_file_is_refused_by_every_read(
    store: Store, harm: Callable[[Path], object], problem: str
) -> None:
    harm(store.root / "samples" / files(store.root, "samples", pl.col("part") == "a")[-1])
    assert_refused(store, "samples", problem)
    assert store.read("quarantine").height == 5  # the sound table still reads


def test_a_log_that_lost_its_last_commits_or_a_lost_table_is_refused(store: Store) -> None:
    logs = sorted((store.root / "quarantine" / "_delta_log").glob("*.json"))
    for log in logs[-2:]:  # b's rewrite and the cleanup after it: b's record names the first
        log.unlink()
    with pytest.raises(StoreError, match=r"table 'quarantine' ends at version \d+, the part"):
        Store(store.root).read("quarantine")
    shutil.rmtree(store.root / "samples")
    with pytest.raises(StoreError, match=r"damaged: table 'samples' is missing"):
        Store(store.root).read("samples")


def test_compacted_tables_are_checked_from_their_log(
    store: Store, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After ``optimize`` a file holds many writes; their counts still come from the log
    (no data read) unless leftovers were compacted with them."""
    counted: list[int] = []
    real = verify.count_txns

    def spy(table: str, mixed: pl.DataFrame, txns: list[str]) -> dict[str, int]:
        counted.append(mixed.height)
        return real(table, mixed, txns)

    monkeypatch.setattr(verify, "count_txns", spy)
    store.optimize()
    assert store.read("samples").height == 70 and counted == []
    # An uncommitted write's rows compacted with the committed ones: counted exactly.
    w = store.prepared_writer("c")
    w.append("quarantine", quarantine("c", 4))
    w.prepare()
    store.optimize()
    assert Store(store.root).read("quarantine").height == 5 and counted == [1]
    # And a compacted file gone from the log is damage, as any other.
    drop_add(store.root, "samples", files(store.root, "samples", pl.col("mixed"))[0])
    with pytest.raises(StoreError, match=r"'samples' at version \d+ has \d+ rows in its compacted"):
        Store(store.root).read("samples")


def test_a_store_without_its_part_table_is_refused_never_made_again(store: Store) -> None:
    shutil.rmtree(store.root / "_parts")
    for open_ in (Store, Store.create, Store.exists):
        with pytest.raises(StoreError, match=r"damaged: its part table _parts .* missing beside"):
            open_(store.root)
    assert not (store.root / "_parts").exists()
    # An empty folder (or one with other files) is still a place for a new store.
    (store.root.parent / "empty").mkdir()
    assert not Store.exists(store.root.parent / "empty")
    assert Store.create(store.root.parent / "empty").parts() == {}


# --------------------------------------------------------------------------- commands


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small store of the report's kind (episodes, samples, replays, ...)."""
    return make_fake_store(tmp_path_factory.mktemp("study") / "store", n_subjects=3)


def damaged_copy(study: Path, tmp_path: Path, table: str) -> Path:
    root = tmp_path / "damaged"
    shutil.copytree(study, root)
    drop_add(root, table, files(root, table)[0])
    return root


@pytest.mark.parametrize("table", ["episodes", "samples", "replays"])
def test_every_command_over_a_damaged_table_exits_2_with_one_line(
    study: Path, tmp_path: Path, table: str
) -> None:
    root = damaged_copy(study, tmp_path, table)
    episode = Store(study).read("episodes")["episode_id"][0]
    commands = {
        "replay": ["replay", "--store", str(root), "--shard", "0/4"],
        "report": ["report", "--store", str(root), "--out", str(tmp_path / "report")],
        "whatif": ["whatif", "--store", str(root), episode],
        "episodes": ["episodes", "--store", str(root)],
    }
    for name, args in commands.items():
        if name == "episodes" and table == "samples":
            continue  # it reads no samples
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (name, res.output)
        errors = [x for x in res.output.splitlines() if x.startswith("error: ")]
        assert len(errors) == 1, (name, res.output)
        assert f"is damaged: table '{table}'" in errors[0], name
        assert "Traceback" not in res.output
    assert not (tmp_path / "report" / "index.html").exists()


def scramble_inside(path: Path) -> None:
    """Damage a Parquet file's pages, keeping its size, its footer and its end marker (the
    damage the store's checks cannot see): its read fails."""
    data = bytearray(path.read_bytes())
    footer = int.from_bytes(data[-8:-4], "little") + 8
    data[4 : len(data) - footer] = b"\xff" * (len(data) - footer - 4)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("table", ["episodes", "replays"])
def test_a_file_damaged_inside_ends_report_and_episodes_with_one_error_line(
    study: Path, tmp_path: Path, table: str
) -> None:
    root = tmp_path / "damaged"
    shutil.copytree(study, root)
    for name in files(root, table):
        scramble_inside(root / table / name)
    for args in (
        ["report", "--store", str(root), "--out", str(tmp_path / "report")],
        ["episodes", "--store", str(root)],
    ):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args[0], res.output)
        errors = [x for x in res.output.splitlines() if x.startswith("error: ")]
        assert len(errors) == 1 and f"table '{table}'" in errors[0], (args[0], res.output)
        assert "Traceback" not in res.output
    assert not (tmp_path / "report" / "index.html").exists()


def test_the_dag_tasks_fail_on_a_damaged_store(study: Path, tmp_path: Path) -> None:
    root = damaged_copy(study, tmp_path, "episodes")
    (tmp_path / "raw").mkdir()
    cfg = tasks.Config(raw=tmp_path / "raw", store=root, reports=tmp_path / "reports", shards=2)
    with pytest.raises(StoreError, match="is damaged: table 'episodes'"):
        tasks.replay_shard(cfg, [0, 2])
    with pytest.raises(StoreError, match="is damaged: table 'episodes'"):
        tasks.build_report(cfg, "run-1")
    assert not any((tmp_path / "reports").glob("run-1*"))


def test_a_full_disk_under_scpipe_ingest_is_one_line_on_stderr(tmp_path: Path) -> None:
    """The file-size limit (RLIMIT_FSIZE) stands in for a full disk: delta-rs's writer
    threads panic on it, and none of their report reaches the terminal."""
    first = rec.write_session(rec.build_session(), tmp_path / "a", "mcap")
    second = rec.write_session(rec.build_session("S02-1", "S02", seed=4), tmp_path / "b", "mcap")
    store = tmp_path / "store"
    scpipe = [sys.executable, "-m", "scpipeline.app.cli"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    ok = subprocess.run(
        [*scpipe, "ingest", str(first), "--store", str(store)], env=env, check=False
    )
    assert ok.returncode == 0

    def limited() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit: EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, resource.RLIM_INFINITY))

    full = subprocess.run(
        [*scpipe, "ingest", str(second), "--store", str(store)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
        preexec_fn=limited,
        timeout=600,
    )
    assert full.returncode == 1, full.stderr
    assert "panicked" not in full.stderr and "Traceback" not in full.stderr, full.stderr
    noise = [x for x in full.stderr.splitlines() if x.strip() and not x.startswith("ingest:")]
    assert noise == [], full.stderr  # only the progress line
    (line,) = [x for x in full.stdout.splitlines() if x.startswith("failed")]
    assert "no space left on device" in line and str(second) in line
    assert {e["path"] for e in Store(store).parts().values() if "path" in e} == {str(first)}


_EXITS_AFTER_A_FULL_DISK = """
import atexit, errno, os, sys
from scpipeline.store import errors

# Registered before the failure, so run after the store's own exit handler: a Rust thread
# that begins its panic report while the process exits, after the last drain.
atexit.register(os.write, 2, b"\\nthread 'tokio-runtime-worker' (7) panicked at "
                b"src/buffered.rs:369:41:\\nAlready shut down\\nnote: run with "
                b"`RUST_BACKTRACE=1` environment variable to display a backtrace\\n")
os.write(2, b"before\\n")
try:
    with errors.translated("writing part 'x'"):
        os.write(2, b"from the failed write\\n")
        raise OSError(errno.ENOSPC, "No space left on device")
except errors.StoreError as exc:
    print(exc, file=sys.stderr)
"""


def test_a_panic_report_begun_while_the_process_exits_never_reaches_stderr() -> None:
    """After a full disk, delta-rs's upload threads may panic at any moment until the
    process has gone, also after the store wrote back its scratch file at exit: fd 2 is
    not put back on the terminal then, where the report (or its rest) would land."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    done = subprocess.run(
        [sys.executable, "-c", _EXITS_AFTER_A_FULL_DISK],
        env=env,
        capture_output=True,
        check=False,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr == (
        b"before\nwriting part 'x': no space left on device (or the file size limit was reached)\n"
    )


def test_rust_panic_reports_are_taken_out_of_stderr_and_nothing_else() -> None:
    from scpipeline.store import errors

    text = (
        b"a line of ours\n"
        b"\n"
        b"thread 'tokio-rt-worker' (28186) panicked at src/buffered.rs:369:41:\n"
        b"Already shut down\n"
        b"stack backtrace:\n"
        b"note: Some details are omitted, run with `RUST_BACKTRACE=full`.\n"
        b"another line\n"
        b"thread '<unnamed>' panicked at src/x.rs:1:2:\n"
        b"boom\n"
        b"note: run with `RUST_BACKTRACE=1` environment variable to display a backtrace\n"
    )
    assert errors.without_panics(text) == b"a line of ours\nanother line\n"
    assert errors.without_panics(b"thread 'x' is fine\n") == b"thread 'x' is fine\n"


def test_a_panic_report_cut_between_two_drains_is_taken_out_of_both() -> None:
    """A thread may still be writing its report (the backtrace takes a while) when the
    scratch file is drained, e.g. dropped at a failed write: its rest, in the next drain,
    is not forwarded, and what follows the report is, wherever the report was cut."""
    from scpipeline.store import errors

    report = [
        b"\n",
        b"thread 'tokio-rt-worker' panicked at src/buffered.rs:369:41:\n",
        b"Already shut down\n",
        b"stack backtrace:\n",
        b"   0: rust_begin_unwind\n",
        b"note: Some details are omitted, run with `RUST_BACKTRACE=full` for a verbose"
        b" backtrace.\n",
    ]
    after = b"ingest: files 1/1 in 0:02\n"
    text = b"".join(report)
    start = len(b"before\n" + report[0])  # cut before the panicked-at line: a report to come
    for cut in range(start + 1, len(b"before\n" + text)):  # at every byte of the report
        for forward_first in (False, True):
            f = errors.PanicFilter()
            whole = b"before\n" + text + after
            first = f.feed(whole[:cut], forward=forward_first)
            second = f.feed(whole[cut:])
            assert first == (b"before\n" if forward_first else b""), cut
            assert second == after, (cut, second)
    # A report without a note (Rust's after its first panic) hides nothing written later.
    f = errors.PanicFilter()
    assert f.feed(b"thread 'x' panicked at src/x.rs:1:2:\n") == b""
    assert f.feed(b"boom\n") == b""
    assert f.feed(b"ingest: files 2/2\n") == b"ingest: files 2/2\n"
    assert f.feed(b"one more line\n") == b"one more line\n"
    # At the last drain, a line held because it might have begun a report is written out
    # when it did not; a report's first line, still being written, is not.
    f = errors.PanicFilter()
    assert f.feed(b"done\nthr") == b"done\n"
    assert f.cut and f.end() == b"thr"
    assert not f.cut
    for first_line in (b"thread 'x' panicked at src/x", b"thread 'tokio-rt-worker' pan"):
        f = errors.PanicFilter()
        assert f.feed(b"done\n\n" + first_line) == b"done\n"
        assert f.end() == b"" and f.cut
