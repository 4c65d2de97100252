"""Ingest of small study recordings (tests/_recordings.py) into the store."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from _shared import modules_loaded_by

from scpipeline.contract import outcomes, questionnaire, tables
from scpipeline.ingest.mapping import MappingError, load_mapping, parse_mapping
from scpipeline.ingest.pipeline import ProgressEvent, ingest
from scpipeline.store import Store

sys.path.insert(0, str(Path(__file__).parent))
import _jsonmcap
import _recordings as rec

FORMATS = ("mcap", "mcap-ros2", "ros1", "ros2")
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def session() -> rec.Session:
    return rec.build_session()


@pytest.fixture(scope="module")
def recordings(session: rec.Session, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return rec.write_formats(session, tmp_path_factory.mktemp("recordings"), FORMATS)


@pytest.fixture(scope="module")
def stores(recordings: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for fmt, path in recordings.items():
        root = tmp_path_factory.mktemp(f"store-{fmt}")
        summary = ingest([path], root)
        out[fmt] = (Store(root), summary)
    return out


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        if math.isinf(a) or math.isinf(b):
            return a == b
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9)
    return bool(a == b)


# ------------------------------------------------------------------------ formats, truth


def test_every_format_gives_the_same_episodes(stores: dict[str, Any]) -> None:
    frames = {}
    for fmt, (store, summary) in stores.items():
        assert summary.exit_code == 0, summary.lines()
        assert [f.status for f in summary.files] == ["ingested"]
        assert summary.episodes == 3
        assert summary.per_algorithm == {"nosc": 1, "rss": 1, "sc": 1}
        frames[fmt] = store.read("episodes").drop("source").sort("episode_id")
    ref = frames["mcap"]
    assert tuple(ref.columns) == tuple(c for c in tables.columns("episodes") if c != "source")
    for fmt in FORMATS[1:]:
        assert frames[fmt].equals(ref, null_equal=True), fmt
    for table in ("samples", "decisions", "eeg_bandpower"):
        base = stores["mcap"][0].read(table)
        for fmt in FORMATS[1:]:
            assert stores[fmt][0].read(table).equals(base, null_equal=True), (fmt, table)


def test_outcomes_agree_with_the_generating_rollout(
    stores: dict[str, Any], session: rec.Session
) -> None:
    store, summary = stores["mcap"]
    episodes = {r["episode_id"]: r for r in store.read("episodes").iter_rows(named=True)}
    assert not [w for w in summary.all_warnings if "core finds" in w]
    for truth in session.truth:
        row = episodes[truth["episode_id"]]
        for col in (*outcomes.COLUMNS, "speed_bin"):
            if col.startswith("late_seen_s"):
                # when the reactive driver noticed the AV is not in a log: never valid there
                assert row[col] in (None, False)
                continue
            assert same(row[col], truth[col]), (truth["episode_id"], col, row[col], truth[col])
        for col in ("t_switch_on_s", "t_end_s", "t_done_s", "t_spawn_s"):
            assert row[col] == pytest.approx(truth[col], abs=1e-9), col
        assert row["hv_off_path"] is False and row["av_off_path"] is False


def test_tables_follow_the_contract(stores: dict[str, Any], session: rec.Session) -> None:
    store, _ = stores["ros1"]
    samples = store.read("samples")
    assert tuple(samples.columns) == tables.columns("samples")
    assert tuple(store.read("decisions").columns) == tables.columns("decisions")
    eeg = store.read("eeg_bandpower")
    assert tuple(eeg.columns) == tables.columns("eeg_bandpower")
    # 3 stages x 2 channels x 3 bands per episode, all valid for clean synthetic EEG
    assert eeg.height == 3 * 3 * 2 * 3
    assert eeg["valid"].all()
    assert set(eeg["stage"]) == {"Baseline", "Interaction", "After"}
    first = samples.filter(pl.col("episode_id") == "S01-1/00")
    truth = session.truth[0]
    assert first.height == truth["k_done"] + 1
    at_switch = first.filter(pl.col("k") == truth["k_switch"])
    assert at_switch["t_s"][0] == pytest.approx(0.0)
    assert at_switch["hv_dist"][0] == pytest.approx(100.0, abs=0.5)
    dec = store.read("decisions").filter(pl.col("episode_id") == "S01-1/00")
    assert dec["t_s"].min() == pytest.approx(0.0)
    assert set(dec["decision"]) <= {"go", "yield", "aeb"}


# ------------------------------------------------------------------------ store behaviour


def test_second_ingest_is_unchanged_and_byte_identical(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    root = tmp_path / "store"
    first = ingest([recordings["mcap"]], root)
    assert first.files[0].status == "ingested"
    before = snapshot(root)
    second = ingest([recordings["mcap"]], root)
    assert second.files[0].status == "unchanged"
    assert second.episodes == 3 and second.per_algorithm == first.per_algorithm
    assert snapshot(root) == before


def test_changed_file_replaces_exactly_its_rows(tmp_path: Path) -> None:
    folder = tmp_path / "rec"
    a = rec.build_session("S01-1", "S01", rec.DEFAULT_PLAN[:2], seed=1)
    b = rec.build_session("S02-1", "S02", rec.DEFAULT_PLAN[:2], seed=2)
    rec.write_session(a, folder)
    path_b = rec.write_session(b, folder)
    root = tmp_path / "store"
    summary = ingest([folder], root)
    assert [f.status for f in summary.files] == ["ingested", "ingested"]
    store = Store(root)
    key_a = f"log:{(folder / 'S01-1.mcap').resolve()}"
    entry_a = store.parts()[key_a]
    path_b.unlink()
    b2 = rec.build_session("S02-1", "S02", rec.DEFAULT_PLAN[2:], seed=3)
    rec.write_session(b2, folder)
    summary = ingest([folder], root)
    assert [f.status for f in summary.files] == ["unchanged", "ingested"]
    assert store.parts()[key_a] == entry_a
    eps = store.read("episodes").sort("episode_id")
    assert eps["episode_id"].to_list() == ["S01-1/00", "S01-1/01", "S02-1/00"]
    assert eps.filter(pl.col("session_id") == "S02-1")["algorithm"].to_list() == ["rss"]
    assert set(store.read("samples")["episode_id"]) == set(eps["episode_id"])


def test_log_rows_stream_one_episode_at_a_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each episode's rows are appended as it is cut (one chunk each); a store failure in
    the middle of a file, after an episode's rows went to the tables, leaves that file's
    old rows whole and no row of the failed write behind, and the next ingest works."""
    import scpipeline.store as st

    folder = tmp_path / "rec"
    old = rec.build_session("S01-1", "S01", rec.DEFAULT_PLAN[:1], seed=1)
    path = rec.write_session(old, folder)
    root = tmp_path / "store"
    assert ingest([path], root).files[0].status == "ingested"
    store = Store(root)
    before = {t: store.read(t) for t in store.tables()}
    path.unlink()
    new = rec.build_session("S01-1", "S01", rec.DEFAULT_PLAN[:3], seed=2)
    rec.write_session(new, folder)

    appends: list[tuple[str, int]] = []
    real_append = st.PartWriter.append
    real_init = st.PartWriter.__init__

    def eager_init(self: st.PartWriter, store: Store, key: str, **_: Any) -> None:
        real_init(self, store, key, flush_rows=1)  # every append goes to its table at once

    def failing_append(self: st.PartWriter, table: str, data: Any) -> None:
        appends.append((table, len(data)))
        if len(appends) == 4:  # the second episode's samples: the first is already appended
            raise st.StoreError("disk full (simulated)")
        real_append(self, table, data)

    monkeypatch.setattr(st.PartWriter, "__init__", eager_init)
    monkeypatch.setattr(st.PartWriter, "append", failing_append)
    failed = ingest([path], root)
    assert failed.files[0].status == "failed"
    assert "cannot write to the store" in failed.files[0].reason
    assert {t: store.read(t) for t in store.tables()}.keys() == before.keys()
    for table, df in before.items():
        assert store.read(table).equals(df), table
        # The failed write's rows were appended, then deleted again.
        assert pl.read_delta(str(root / table)).height == df.height, table
    monkeypatch.setattr(st.PartWriter, "append", real_append)
    monkeypatch.setattr(st.PartWriter, "__init__", real_init)

    summary = ingest([path], root)
    assert summary.files[0].status == "ingested" and summary.episodes == 3
    samples = store.read("samples")
    assert samples.n_chunks() == 3  # one per episode
    assert samples["episode_id"].unique(maintain_order=True).to_list() == sorted(
        store.read("episodes")["episode_id"].to_list()
    )
    assert store.parts()[f"log:{path.resolve()}"]["rows"]["samples"] == samples.height


def _damaged_session() -> rec.Session:
    """Seven interactions of different lengths, with an episode that lacks its 'end'
    marker and one with a gap in /av/state between them (both quarantined), and a last one
    whose log ends 3 s after spawn, before the interaction does."""
    plan = [
        rec.Interaction(algo, speed, limit)
        for algo, speed, limit in (
            ("sc", 36.0, 40.0),
            ("nosc", 45.0, 50.0),
            ("rss", 28.0, 30.0),
            ("sc", 20.0, 20.0),
            ("rss", 52.0, 50.0),
            ("nosc", 18.0, 20.0),
            ("sc", 66.0, 70.0),
        )
    ]
    sess = rec.build_session("S05-1", "S05", plan, seed=5)
    spawn4 = next(
        ns
        for topic, ns, d in sess.messages
        if topic == "/episode/event" and d["kind"] == "spawn" and d["episode_index"] == 4
    )
    sess.messages[:] = [
        (topic, ns, d)
        for topic, ns, d in sess.messages
        if not (topic == "/episode/event" and d["kind"] == "end" and d["episode_index"] == 2)
        and not (topic == "/av/state" and spawn4 + 1e9 <= ns <= spawn4 + 2e9)
    ]
    events6 = [
        (i, d)
        for i, (topic, _, d) in enumerate(sess.messages)
        if topic == "/episode/event" and d["episode_index"] == 6
    ]
    spawn6 = next(sess.messages[i][1] for i, d in events6 if d["kind"] == "spawn")
    for i, d in events6:
        if d["kind"] in ("end", "done"):
            at = spawn6 + (2 if d["kind"] == "end" else 3) * 10**9
            sess.messages[i] = ("/episode/event", at, {**d, "stamp": at / 1e9})
    sess.messages.sort(key=lambda m: m[1])
    return sess


def test_batched_derivation_gives_the_rows_of_one_episode_at_a_time(tmp_path: Path) -> None:
    """A recording's episodes derived in batches (of 2, and of 64, the default: here all of
    the file's at once) give the store and summary of deriving them one at a time, damaged
    episodes included."""
    path = rec.write_session(_damaged_session(), tmp_path / "rec")
    one = ingest([path], tmp_path / "one", batch=1)
    assert one.exit_code == 1 and one.episodes == 5 and one.quarantined == 2, one.lines()
    a = _tables(tmp_path / "one")
    for batch in (2, 64):
        many = ingest([path], tmp_path / f"many-{batch}", batch=batch)
        assert {**one.as_dict(), "store": ""} == {**many.as_dict(), "store": ""}, batch
        b = _tables(tmp_path / f"many-{batch}")
        assert a.keys() == b.keys()
        for table, df in a.items():
            keys = [c for c, t in df.schema.items() if t != pl.List]
            assert df.sort(keys).equals(b[table].sort(keys), null_equal=True), (batch, table)


def test_truncated_file_keeps_complete_episodes(
    recordings: dict[str, Path], session: rec.Session, tmp_path: Path
) -> None:
    data = recordings["mcap"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    root = tmp_path / "store"
    summary = ingest([cut], root)
    assert summary.exit_code == 1
    report = summary.files[0]
    assert report.status == "ingested"
    assert 1 <= report.episodes < 3
    store = Store(root)
    kept = store.read("episodes")["episode_id"].to_list()
    assert kept == [t["episode_id"] for t in session.truth[: len(kept)]]
    q = store.read("quarantine")
    assert q.height == report.quarantined >= 2
    assert set(q["source"]) == {str(cut.resolve())}
    reasons = " | ".join(q["reason"])
    assert "incomplete" in reasons and "truncated" in reasons
    for line in summary.problems:
        assert line.startswith(f"{cut.resolve()}: ")
        assert len(line.split(": ")) >= 3


def _tables(root: Path) -> dict[str, pl.DataFrame]:
    store = Store(root)
    return {t: store.read(t) for t in store.tables()}


@pytest.fixture(scope="module")
def other_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recording of another session (other episode ids than ``recordings``)."""
    other = rec.build_session("S02-1", "S02", rec.DEFAULT_PLAN[:2], seed=4)
    return rec.write_session(other, tmp_path_factory.mktemp("other"), "mcap")


@pytest.mark.slow
def test_workers_give_the_store_and_summary_of_one_worker(
    recordings: dict[str, Path], other_recording: Path, tmp_path: Path
) -> None:
    # The same session in three formats among another session: the second and third
    # copies are refused (checks that depend on the files before them, settled in order).
    files = [recordings["mcap"], recordings["ros1"], other_recording, recordings["ros2"]]
    one = ingest(files, tmp_path / "one", workers=1)
    two = ingest(files, tmp_path / "two", workers=2)
    assert [f.status for f in one.files] == ["ingested", "refused", "ingested", "refused"]
    assert f"was read from {recordings['mcap']} in this run" in one.files[1].reason
    a, b = one.as_dict(), two.as_dict()
    assert a.pop("store") != b.pop("store")
    assert a == b
    assert Store(tmp_path / "one").parts() == Store(tmp_path / "two").parts()
    ta, tb = _tables(tmp_path / "one"), _tables(tmp_path / "two")
    assert ta.keys() == tb.keys() and len(ta) >= 4
    for t in ta:
        assert ta[t].equals(tb[t]), t
        # Refused copies were decoded (and appended) by the workers, then deleted again.
        assert pl.read_delta(str(tmp_path / "two" / t)).height == ta[t].height, t
    again = ingest(files, tmp_path / "two", workers=2)
    assert [f.status for f in again.files] == ["unchanged", "refused", "unchanged", "refused"]
    assert "give --replace" in again.files[1].reason
    assert Store(tmp_path / "two").manifest()["generation"] == 2


def test_two_ingest_processes_on_one_store_lose_nothing(
    recordings: dict[str, Path], other_recording: Path, tmp_path: Path
) -> None:
    files = [recordings["mcap"], other_recording]
    serial = tmp_path / "serial"
    ingest(files, serial)
    shared = tmp_path / "shared"
    Store.create(shared)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "scpipeline.app.cli", "ingest"]
    procs = [
        subprocess.Popen([*cmd, str(f), "--store", str(shared)], env=env, cwd=tmp_path)
        for f in files
    ]
    assert [p.wait(timeout=600) for p in procs] == [0, 0]
    ta, tb = _tables(serial), _tables(shared)
    assert ta.keys() == tb.keys()
    for t in ta:
        assert ta[t].equals(tb[t]), t  # read order is by part key, whoever committed first


def test_two_ingest_processes_of_one_recording_store_it_once(
    recordings: dict[str, Path], tmp_path: Path
) -> None:
    """One recording in two formats, ingested at once by two processes (no lock): one goes
    in, the other is refused (exit 2), whichever commits first."""
    files = [recordings["mcap"], recordings["ros1"]]
    shared = tmp_path / "shared"
    Store.create(shared)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "scpipeline.app.cli", "ingest", "--json"]
    procs = [
        subprocess.Popen(
            [*cmd, str(f), "--store", str(shared)], env=env, cwd=tmp_path, stdout=subprocess.PIPE
        )
        for f in files
    ]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert sorted(p.returncode for p in procs) == [0, 2]
    statuses = sorted(json.loads(o)["files"][0]["status"] for o in outs)
    assert statuses == ["ingested", "refused"]
    episodes = Store(shared).read("episodes")
    assert episodes.height == 3 and episodes["episode_id"].n_unique() == 3
    (source,) = set(episodes["source"].to_list())
    assert list(Store(shared).parts()) == [f"log:{source}"]
    for t in Store(shared).tables():
        assert pl.read_delta(str(shared / t)).height == Store(shared).read(t).height, t


@pytest.mark.parametrize("replace", [False, True])
def test_a_copy_committed_during_the_ingest_is_seen_at_the_commit(
    recordings: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, replace: bool
) -> None:
    """Another ingest commits a copy after this one checked the store and before it
    commits: the check made inside the commit sees it. Without ``replace`` this commit is
    undone (refused, none of its rows left); with it, the copy is removed."""
    root = tmp_path / "store"
    mine, copy = recordings["ros1"], recordings["mcap"]
    real_commit = Store.commit_prepared
    raced: list[str] = []

    def racing_commit(self: Store, record: Any, *args: Any, **kwargs: Any) -> bool:
        if not raced:
            raced.append(record.key)
            assert ingest([copy], root).exit_code == 0  # "another process", just in time
        return real_commit(self, record, *args, **kwargs)

    monkeypatch.setattr(Store, "commit_prepared", racing_commit)
    summary = ingest([mine], root, replace=replace)
    assert raced == [f"log:{mine}"]
    store = Store(root)
    sources = set(store.read("episodes")["source"].to_list())
    if replace:
        assert summary.exit_code == 0 and summary.files[0].status == "ingested"
        assert summary.files[0].warnings == [f"replaces {copy} (its 3 episodes)"]
        assert sources == {str(mine)} and list(store.parts()) == [f"log:{mine}"]
    else:
        assert summary.exit_code == 2 and summary.files[0].status == "refused"
        assert f"already in the store from {copy}" in summary.files[0].reason
        assert sources == {str(copy)} and list(store.parts()) == [f"log:{copy}"]
    assert store.read("episodes").height == 3
    for t in store.tables():
        assert pl.read_delta(str(root / t)).height == store.read(t).height, t


def test_dry_run_writes_nothing(recordings: dict[str, Path], tmp_path: Path) -> None:
    root = tmp_path / "store"
    summary = ingest([recordings["mcap"]], root, dry_run=True)
    assert summary.episodes == 3 and summary.dry_run
    assert not root.exists()
    ingest([recordings["ros1"]], root)
    before = snapshot(root)
    # The same session in another format: would replace the stored one, and writes nothing.
    summary = ingest([recordings["mcap"]], root, dry_run=True, replace=True)
    assert summary.files[0].status == "ingested"
    assert summary.files[0].warnings == [f"would replace {recordings['ros1']} (its 3 episodes)"]
    assert snapshot(root) == before


def test_csv_problems_reach_quarantine(recordings: dict[str, Path], tmp_path: Path) -> None:
    header = "subject_id,episode_id," + ",".join(questionnaire.ITEMS)
    ratings = tmp_path / "ratings.csv"
    ratings.write_text(
        "\n".join(
            [
                header,
                "S01,S01-1/00," + ",".join(["5"] * 8),  # row 2: fine
                "S01,S01-1/01,5,5,11,5,5,5,5,5",  # row 3: worried out of range
                "S01,S01-1/99," + ",".join(["5"] * 8),  # row 4: unknown episode
                "S01,S01-1/02,5,5,5,5,5,5,5",  # row 5: a cell short
            ]
        )
        + "\n"
    )
    subjects = rec.write_subjects(tmp_path / "subjects.csv", ["S01"])
    root = tmp_path / "store"
    summary = ingest([recordings["mcap"]], root, ratings=ratings, subjects=subjects)
    assert summary.exit_code == 1
    statuses = {f.kind: f.status for f in summary.files}
    assert statuses == {"log": "ingested", "subjects": "ingested", "ratings": "ingested"}
    store = Store(root)
    assert store.read("subjects")["subject_id"].to_list() == ["S01"]
    assert tuple(store.read("ratings").columns) == tables.columns("ratings")
    assert store.read("ratings")["episode_id"].to_list() == ["S01-1/00"]
    q = store.read("quarantine").filter(pl.col("source") == str(ratings.resolve()))
    locations = set(q["location"])
    assert {"row 3, column worried", "row 4, column episode_id"} <= locations
    assert any(loc.startswith("row 5") for loc in locations)
    assert any(
        p.startswith(f"{ratings.resolve()}: row 3, column worried: ") for p in summary.problems
    )
    # unchanged on a second run (same file, same known episodes)
    again = ingest([recordings["mcap"]], root, ratings=ratings, subjects=subjects)
    assert {f.kind: f.status for f in again.files} == dict.fromkeys(statuses, "unchanged")


def test_non_study_files_are_skipped(tmp_path: Path) -> None:
    ping = ("demo/Ping", "jsonschema", b"{}", "json")
    _jsonmcap.write_raw_mcap(
        tmp_path / "other.mcap",
        {"/ping": ping, "/tf": ping},
        [("/ping", 1, b'{"a": 1}'), ("/tf", 1, b'{"a": 1}')],
    )
    (tmp_path / "table.csv").write_text("a,b\n1,2\n")
    (tmp_path / ".hidden.mcap").write_bytes(b"junk")
    events: list[ProgressEvent] = []
    root = tmp_path / "store"
    summary = ingest([tmp_path], root, progress=events.append)
    reasons = {Path(f.path).name: (f.status, f.reason) for f in summary.files}
    assert reasons["other.mcap"] == (
        "skipped",
        "not a study log: no /episode/event topic; topics found: /ping, /tf",
    )
    assert reasons["table.csv"][0] == "skipped"
    assert reasons["table.csv"][1].startswith("not a log: csv")
    assert ".hidden.mcap" not in reasons
    assert summary.exit_code == 0
    assert Store(root).parts() == {}
    assert [e.kind for e in events] == ["start", "end", "start", "end"]
    assert events[-1].bytes_done == events[-1].bytes_total


# ------------------------------------------------------------------------ mapping


def _state_rules(topic: str, lab: str) -> str:
    """The mapping of a vehicle's state from the lab's topic ``lab``."""
    return f"""
[topics."{topic}"]
from = "{lab}"
passthrough = false
[topics."{topic}".fields]
stamp = {{ from = "time_ms", unit = "ms" }}
x = {{ from = "pose.x_cm", unit = "cm" }}
y = {{ from = "pose.y_cm", unit = "cm" }}
heading = {{ from = "pose.yaw_deg", unit = "deg" }}
speed = {{ from = "v_kmh", unit = "km/h" }}
accel = "a"
"""


MAPPING = (
    "\nversion = 1\n"
    + _state_rules("/hv/state", "/sim/truck")
    + _state_rules("/av/state", "/sim/car")
    + """
[topics."/episode/event"]
from = "/sim/marker"
[topics."/episode/event".fields]
stamp = { from = "time_ms", unit = "ms" }
session_id = "session"
subject_id = "driver"
episode_index = "trial"
algorithm = "controller"
speed_limit_kmh = { from = "limit_mps", unit = "m/s" }
[topics."/episode/event".fields.kind]
from = "what"
values = { appear = "spawn", algo_on = "switch_on", reached = "end", finished = "done" }
"""
)


def _lab_log(sess: rec.Session, path: Path, rate_hz: float = 20.0) -> Path:
    """The session as a lab's recorder would write it: other names, units and rate."""
    per: dict[str, list[dict[str, Any]]] = {"/hv/state": [], "/av/state": []}
    events = []
    for topic, _, d in sess.messages:
        if topic in per:
            per[topic].append(d)
        elif topic == "/episode/event":
            events.append(d)
    out: list[tuple[str, float, dict[str, Any]]] = []
    for topic, lab in (("/hv/state", "/sim/truck"), ("/av/state", "/sim/car")):
        arr = {k: np.array([d[k] for d in per[topic]]) for k in ("stamp", "x", "y", "speed")}
        arr["accel"] = np.array([d["accel"] for d in per[topic]])
        t = arr["stamp"]
        # resample each contiguous run (the AV exists only from spawn to done) at rate_hz
        breaks = np.flatnonzero(np.diff(t) > 0.05) + 1
        for run in np.split(np.arange(t.size), breaks):
            t0, t1 = t[run[0]], t[run[-1]]
            grid = np.arange(math.ceil(t0 * rate_hz), math.floor(t1 * rate_hz) + 1) / rate_hz
            for g in grid:
                vals = {k: float(np.interp(g, t[run], arr[k][run])) for k in arr}
                out.append(
                    (
                        lab,
                        g,
                        {
                            "time_ms": g * 1000.0,
                            "pose": {
                                "x_cm": vals["x"] * 100,
                                "y_cm": vals["y"] * 100,
                                "yaw_deg": 0.0 if topic == "/hv/state" else 90.0,
                            },
                            "v_kmh": vals["speed"] * 3.6,
                            "a": vals["accel"],
                        },
                    )
                )
    names = {"spawn": "appear", "switch_on": "algo_on", "end": "reached", "done": "finished"}
    for e in events:
        out.append(
            (
                "/sim/marker",
                e["stamp"],
                {
                    "time_ms": e["stamp"] * 1000.0,
                    "session": e["session_id"],
                    "driver": e["subject_id"],
                    "trial": e["episode_index"],
                    "controller": e["algorithm"],
                    "limit_mps": e["speed_limit_kmh"] / 3.6,
                    "what": names[e["kind"]],
                },
            )
        )
    for i in range(0, 600, 10):  # extra topics nothing maps
        out.append(("/sim/camera_info", i / 10.0, {"width": 640, "height": 480}))
        out.append(("/diagnostics", i / 10.0, {"cpu": 0.5}))
    out.sort(key=lambda m: m[1])
    spec = ("lab/Any", "jsonschema", b"{}", "json")
    return _jsonmcap.write_raw_mcap(
        path,
        {topic: spec for topic, _, _ in out},
        [(topic, round(float(stamp) * 1e9), json.dumps(d).encode()) for topic, stamp, d in out],
    )


def test_mapping_reads_a_lab_log(session: rec.Session, tmp_path: Path) -> None:
    log = _lab_log(session, tmp_path / "lab.mcap")
    mapping = tmp_path / "lab.toml"
    mapping.write_text(MAPPING)
    root = tmp_path / "store"
    summary = ingest([log], root, mapping=mapping)
    assert summary.exit_code == 0, summary.lines()
    assert summary.episodes == 3
    assert any("no /hv/geometry" in w for w in summary.all_warnings)
    eps = {r["episode_id"]: r for r in Store(root).read("episodes").iter_rows(named=True)}
    for truth in session.truth:
        row = eps[truth["episode_id"]]
        assert row["leader"] == truth["leader"]
        assert row["speed_limit_kmh"] == pytest.approx(
            {"sc": 40.0, "nosc": 50.0, "rss": 30.0}[row["algorithm"]]
        )
        assert row["initial_speed_kmh"] == pytest.approx(truth["initial_speed_kmh"], abs=0.2)
        assert row["tta_s"] == pytest.approx(truth["tta_s"], abs=0.1)
        assert row["t_end_s"] == pytest.approx(truth["t_end_s"], abs=0.05)
        assert row["hv_off_path"] is False and row["av_off_path"] is False
    # without the mapping the lab's log is not a study log
    plain = ingest([log], tmp_path / "store2")
    assert plain.files[0].status == "refused"  # given by name, and no study log
    assert "/sim/marker" in plain.files[0].reason


def test_the_example_mapping_is_valid() -> None:
    m = load_mapping(REPO / "data_schema" / "mapping.example.toml")
    assert m.source_for("/episode/event")


@pytest.mark.parametrize(
    ("doc", "key"),
    [
        ({"topics": {"/hv/stat": {"from": "/x"}}}, 'topics."/hv/stat"'),
        (
            {"topics": {"/hv/state": {"fields": {"speed": {"from": "v", "unit": "ms"}}}}},
            'topics."/hv/state".fields.speed.unit',
        ),
        (
            {"topics": {"/hv/state": {"fields": {"sped": "v"}}}},
            'topics."/hv/state".fields.sped',
        ),
        ({"topics": {"/hv/state": {"form": "/x"}}}, 'topics."/hv/state".form'),
        ({"stamp_origin": "later"}, "stamp_origin"),
    ],
)
def test_mapping_errors_name_the_key(doc: dict[str, Any], key: str) -> None:
    with pytest.raises(MappingError) as info:
        parse_mapping(doc, source="m.toml")
    assert info.value.key == key
    assert str(info.value).startswith(f"m.toml: {key}: ")


def test_the_ingest_of_logs_does_not_load_the_csv_readers() -> None:
    # pandas (about half a second to import) and the CSV readers are imported when a CSV
    # is ingested; an ingest of logs, the common case, never needs them.
    loaded = modules_loaded_by("import scpipeline.ingest.pipeline")
    assert "scpipeline.ingest.pipeline" in loaded
    assert not {m for m in loaded if m.split(".")[0] == "pandas"}
    assert "scpipeline.ingest.questionnaires" not in loaded
