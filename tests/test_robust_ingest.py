"""Ingest of study recordings damaged here (tests/_recordings.py sessions, rewritten): the
order of one instant's messages, damage inside an episode, a chunk that fails its CRC."""

from __future__ import annotations

import math
import random
import struct
import sys
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType

from scpipeline.ingest import episodes
from scpipeline.ingest.episodes import EpisodeCutter, Quarantined
from scpipeline.ingest.pipeline import IngestSummary, ingest
from scpipeline.ingest.readers import Message, open_log
from scpipeline.store import Store

sys.path.insert(0, str(Path(__file__).parent))
import _jsonmcap
import _recordings as rec

Msg = tuple[str, int, dict[str, Any]]
TABLES = ("episodes", "samples", "decisions", "eeg_bandpower")


@pytest.fixture(scope="module")
def session() -> rec.Session:
    return rec.build_session()


@pytest.fixture(scope="module")
def reference(session: rec.Session, tmp_path_factory: pytest.TempPathFactory) -> Store:
    """The session as written, ingested: what every harmless rewrite must give."""
    folder = tmp_path_factory.mktemp("ref")
    root = folder / "store"
    summary = ingest([write_mcap(folder / "S01-1.mcap", session.messages)], root)
    assert summary.exit_code == 0 and summary.episodes == 3, summary.lines()
    return Store(root)


write_mcap = _jsonmcap.write_mcap


def ingest_into(tmp_path: Path, messages: list[Msg], **kw: Any) -> tuple[IngestSummary, Store]:
    path = write_mcap(tmp_path / "S01-1.mcap", messages, **kw)
    summary = ingest([path], tmp_path / "store")
    return summary, Store(tmp_path / "store")


def assert_same_tables(store: Store, reference: Store, only: set[str] | None = None) -> None:
    """Every table of ``store`` equals the reference's (for the episodes ``only``, if given)."""
    for table in TABLES:
        got, ref = store.read(table).drop("source", strict=False), reference.read(table)
        ref = ref.drop("source", strict=False)
        if only is not None:
            ref = ref.filter(pl.col("episode_id").is_in(sorted(only)))
        assert got.equals(ref, null_equal=True), table


def quarantined(store: Store) -> dict[str, str]:
    """location -> reason of the quarantine table."""
    q = store.read("quarantine")
    return dict(zip(q["location"].to_list(), q["reason"].to_list(), strict=True))


def episode_span(session: rec.Session, i: int) -> tuple[int, int]:
    """Log times (ns) of the ``spawn`` and ``done`` events of episode ``i``."""
    events = [ns for topic, ns, _ in session.messages if topic == "/episode/event"]
    return events[4 * i], events[4 * i + 3]


# ------------------------------------------------------------------------ one instant's order


def _events_last(messages: list[Msg]) -> list[Msg]:
    """The messages with each instant's events written after its other messages."""
    out: list[Msg] = []
    i = 0
    while i < len(messages):
        j = i
        while j < len(messages) and messages[j][1] == messages[i][1]:
            j += 1
        group = messages[i:j]
        out += [m for m in group if m[0] != "/episode/event"]
        out += [m for m in group if m[0] == "/episode/event"]
        i = j
    return out


def test_events_written_after_their_instant_give_the_same_episodes(
    session: rec.Session, reference: Store, tmp_path: Path
) -> None:
    summary, store = ingest_into(tmp_path, _events_last(session.messages))
    assert summary.exit_code == 0 and summary.episodes == 3, summary.lines()
    assert_same_tables(store, reference)


def test_an_unindexed_file_shuffled_within_2_s_gives_the_same_episodes(
    session: rec.Session, reference: Store, tmp_path: Path
) -> None:
    rng = random.Random(5)
    msgs = list(session.messages)
    shuffled: list[Msg] = []
    i = 0
    while i < len(msgs):
        j = i
        while j < len(msgs) and msgs[j][1] < msgs[i][1] + 2_000_000_000:
            j += 1
        block = msgs[i:j]
        rng.shuffle(block)
        shuffled += block
        i = j
    summary, store = ingest_into(tmp_path, shuffled, indexed=False, chunk_size=50_000)
    assert summary.exit_code == 0 and summary.episodes == 3, summary.lines()
    assert_same_tables(store, reference)


def test_a_done_and_the_next_spawn_at_one_instant_both_keep_their_episode(
    tmp_path: Path,
) -> None:
    sess = rec.build_session(free_s=0.0, pause_s=0.0, eeg=False)
    msgs = list(sess.messages)
    events = [k for k, m in enumerate(msgs) if m[0] == "/episode/event"]
    done, spawn = msgs[events[3]], msgs[events[4]]
    assert spawn[1] - done[1] == 20_000_000  # one step apart as written
    del msgs[events[3]]
    moved = (done[0], spawn[1], {**done[2], "stamp": spawn[2]["stamp"]})
    msgs.insert(events[4], moved)  # at the spawn's instant, written after it
    summary, store = ingest_into(tmp_path, msgs)
    assert summary.episodes == 3 and summary.quarantined == 0, summary.lines()
    row = store.read("episodes").filter(pl.col("episode_id") == "S01-1/00").row(0, named=True)
    assert row["t_done_s"] <= spawn[2]["stamp"] + 1e-9


def test_the_order_of_one_instant_is_the_documented_one(monkeypatch: pytest.MonkeyPatch) -> None:
    cutter = EpisodeCutter("x")
    seen: list[str] = []
    monkeypatch.setattr(cutter, "_step", lambda msg: seen.append(msg.data.get("kind") or msg.topic))
    instant = [
        Message("/av/state", 5, {}),
        Message("/episode/event", 5, {"kind": "switch_on"}),
        Message("/episode/event", 5, {"kind": "spawn"}),
        Message("/hv/state", 5, {}),
        Message("/episode/event", 5, {"kind": "done"}),
        Message("/hv/geometry", 5, {}),
        Message("/episode/event", 5, {"kind": "end"}),
    ]
    for msg in instant:
        assert list(cutter.feed(msg)) == []
    assert seen == []  # held until a later log time, or the end
    list(cutter.finish())
    assert seen == ["/hv/geometry", "end", "done", "spawn", "switch_on", "/av/state", "/hv/state"]
    assert episodes.TIE_ORDER == ("/hv/geometry", "end", "done", "spawn", "switch_on")


def test_a_late_message_is_taken_before_the_messages_of_the_log_time_it_came_in(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Messages of one log time without a rank keep their arrival order; one of an earlier
    log time arriving among them (an out-of-order write) is taken first."""
    cutter = EpisodeCutter("x")
    seen: list[tuple[str, int]] = []
    monkeypatch.setattr(cutter, "_step", lambda msg: seen.append((msg.topic, msg.log_time_ns)))
    for msg in [
        Message("/hv/state", 10, {}),
        Message("/av/state", 10, {}),
        Message("/hv/controls", 7, {}),
        Message("/av/decision", 10, {}),
        Message("/hv/state", 20, {}),
        Message("/hv/controls", 20, {}),
    ]:
        assert list(cutter.feed(msg)) == []
    first = [("/hv/controls", 7), ("/hv/state", 10), ("/av/state", 10), ("/av/decision", 10)]
    assert seen == first  # the log time 20 is held until a later one, or the end
    list(cutter.finish())
    assert seen == [*first, ("/hv/state", 20), ("/hv/controls", 20)]


# ------------------------------------------------------------------------ damage in an episode


def test_a_gap_in_the_hv_state_quarantines_its_episode(
    session: rec.Session, reference: Store, tmp_path: Path
) -> None:
    t0, _ = episode_span(session, 1)
    a, b = t0 + 3_000_000_000, t0 + 8_000_000_000  # 5 s without /hv/state
    msgs = [m for m in session.messages if not (m[0] == "/hv/state" and a < m[1] < b)]
    summary, store = ingest_into(tmp_path, msgs)
    assert summary.exit_code == 1 and summary.episodes == 2
    reason = quarantined(store)[f"episode S01-1/01 (t={t0 / 1e9:.2f} s)"]
    assert reason.startswith("a gap of 5.0") and "in /hv/state" in reason
    assert "(more than 0.2 s): not interpolated across" in reason
    assert_same_tables(store, reference, only={"S01-1/00", "S01-1/02"})


def test_the_longest_gap_is_a_parameter(session: rec.Session, tmp_path: Path) -> None:
    t0, _ = episode_span(session, 0)
    a, b = t0 + 3_000_000_000, t0 + 3_500_000_000  # 0.5 s without /av/state
    msgs = [m for m in session.messages if not (m[0] == "/av/state" and a < m[1] < b)]
    path = write_mcap(tmp_path / "gap.mcap", msgs)
    for max_gap, kept in ((episodes.MAX_GAP_S, 2), (1.0, 3)):
        with open_log(path) as log:
            out = list(EpisodeCutter("gap", max_gap_s=max_gap).run(log.messages()))
        assert sum(not isinstance(o, Quarantined) for o in out) == kept, out
    (bad,) = [
        o for o in EpisodeCutter("gap").run(open_log(path).messages()) if isinstance(o, Quarantined)
    ]
    assert "in /av/state" in bad.reason


def test_conflicting_copies_quarantine_identical_copies_do_not(
    session: rec.Session, reference: Store, tmp_path: Path
) -> None:
    t0, t1 = episode_span(session, 2)
    msgs: list[Msg] = []
    conflict_done = False
    for m in session.messages:
        msgs.append(m)
        if t0 <= m[1] <= t1:  # episode 2: every message twice, as a recorder may write
            msgs.append((m[0], m[1], dict(m[2])))
        elif m[0] == "/av/state" and not conflict_done and m[1] > episode_span(session, 0)[0]:
            msgs.append((m[0], m[1], {**m[2], "x": m[2]["x"] + 1.0}))  # episode 0: conflict
            conflict_done = True
    summary, store = ingest_into(tmp_path, msgs)
    assert summary.episodes == 2
    reasons = quarantined(store)
    (reason,) = [r for loc, r in reasons.items() if loc.startswith("episode S01-1/00")]
    assert reason.startswith("conflicting /av/state messages at t=")
    assert reason.endswith("one stamp, different values")
    assert_same_tables(store, reference, only={"S01-1/01", "S01-1/02"})


@pytest.mark.parametrize(("kind", "field"), [("spawn", "speed_limit_kmh"), ("done", "stamp")])
def test_a_non_finite_event_field_is_refused(
    session: rec.Session, reference: Store, tmp_path: Path, kind: str, field: str
) -> None:
    msgs: list[Msg] = []
    for m in session.messages:
        if m[0] == "/episode/event" and m[2]["kind"] == kind and m[2]["episode_index"] == 1:
            m = (m[0], m[1], {**m[2], field: math.nan})
        msgs.append(m)
    summary, store = ingest_into(tmp_path, msgs)
    assert summary.exit_code == 1 and summary.episodes == 2
    (reason,) = [r for loc, r in quarantined(store).items() if "S01-1/01" in loc]
    assert reason == f"the {kind!r} event's field {field!r} is not finite (nan): refused"
    assert_same_tables(store, reference, only={"S01-1/00", "S01-1/02"})


def test_a_gap_in_the_controls_leaves_them_empty_there(
    session: rec.Session, reference: Store, tmp_path: Path
) -> None:
    t0, _ = episode_span(session, 0)
    a, b = t0 + 2_000_000_000, t0 + 3_000_000_000
    msgs = [m for m in session.messages if not (m[0] == "/hv/controls" and a < m[1] < b)]
    summary, store = ingest_into(tmp_path, msgs)
    assert summary.exit_code == 0 and summary.episodes == 3
    assert any("a gap of 1.0" in w and "in /hv/controls" in w for w in summary.all_warnings)
    samples = store.read("samples").filter(pl.col("episode_id") == "S01-1/00")
    ref = reference.read("samples").filter(pl.col("episode_id") == "S01-1/00")
    t_switch = reference.read("episodes")["t_switch_on_s"][0]
    inside = (pl.col("t_s") + t_switch > a / 1e9 + 1e-9) & (pl.col("t_s") + t_switch < b / 1e9)
    assert samples.filter(inside)["hv_throttle"].null_count() == samples.filter(inside).height > 0
    controls = ["hv_throttle", "hv_brake", "hv_steering"]
    outside, ref_outside = samples.filter(~inside), ref.filter(~inside)
    assert outside.drop(controls).equals(ref_outside.drop(controls), null_equal=True)
    for c in controls:  # interpolated around the gap, the same values up to rounding
        assert np.allclose(outside[c].to_numpy(), ref_outside[c].to_numpy(), equal_nan=True)


# ------------------------------------------------------------------------ field types, ranges


def _with_message_of(session: rec.Session, topic: str, i: int, change: dict[str, Any]) -> list[Msg]:
    """The session with the first ``topic`` message inside episode ``i`` changed."""
    t0, t1 = episode_span(session, i)
    msgs: list[Msg] = []
    done = False
    for m in session.messages:
        if not done and m[0] == topic and t0 < m[1] < t1:
            m, done = (m[0], m[1], {**m[2], **change}), True
        msgs.append(m)
    assert done
    return msgs


@pytest.mark.parametrize(
    ("topic", "field", "value", "why"),
    [
        ("/av/decision", "decision", {"x": 1}, "{'x': 1}, not one of go, yield, aeb"),
        ("/av/decision", "accel_cmd", "fast", "'fast', not a number"),
        ("/av/decision", "u_av", [1.0, 2.0], "[1.0, 2.0], not 4 numbers"),
        ("/av/decision", "algorithm", "xyz", "'xyz', not one of sc, nosc, rss"),
        ("/hv/state", "speed", -5.0, "-5, outside [0, 100] m/s"),
        ("/av/state", "accel", 1e6, "1e+06, outside [-50, 50] m/s^2"),
        ("/av/state", "x", True, "True, not a number"),
        ("/hv/controls", "throttle", 7.0, "7, outside [0, 1]"),
    ],
)
def test_a_field_of_the_wrong_type_or_out_of_range_quarantines_its_episode(
    session: rec.Session,
    reference: Store,
    tmp_path: Path,
    topic: str,
    field: str,
    value: Any,
    why: str,
) -> None:
    summary, store = ingest_into(tmp_path, _with_message_of(session, topic, 1, {field: value}))
    assert summary.exit_code == 1 and summary.episodes == 2, summary.lines()
    ((where, reason),) = quarantined(store).items()
    assert where.startswith("episode S01-1/01 ")
    assert reason.startswith(f"the {topic} message at t=")
    assert reason.endswith(f": field {field!r} is {why}: refused")
    assert_same_tables(store, reference, only={"S01-1/00", "S01-1/02"})


@pytest.mark.parametrize(
    ("field", "value", "why"),
    [
        ("algorithm", "SCX", "'SCX', not one of sc, nosc, rss"),
        ("speed_limit_kmh", 0.0, "0 km/h, outside (0, 200] km/h"),
        ("speed_limit_kmh", 1e6, "1e+06 km/h, outside (0, 200] km/h"),
        ("episode_index", 2**40, f"{2**40}, outside [0, 2147483647]"),
        ("episode_index", 1.5, "1.5, not a whole number"),
        ("session_id", 12, "12, not text"),
        ("subject_id", "S\udc80", "'S\\udc80', not storable text (UTF-8)"),
    ],
)
def test_a_spawn_event_field_out_of_its_rule_quarantines_the_episode(
    session: rec.Session, reference: Store, tmp_path: Path, field: str, value: Any, why: str
) -> None:
    msgs = [
        (t, ns, {**d, field: value})
        if t == "/episode/event" and d["kind"] == "spawn" and d["episode_index"] == 1
        else (t, ns, d)
        for t, ns, d in session.messages
    ]
    summary, store = ingest_into(tmp_path, msgs)
    assert summary.exit_code == 1 and summary.episodes == 2, summary.lines()
    ((_, reason),) = quarantined(store).items()
    assert reason == f"the 'spawn' event's field {field!r} is {why}: refused"
    assert_same_tables(store, reference, only={"S01-1/00", "S01-1/02"})


def test_algorithm_and_decision_names_are_case_normalised(
    session: rec.Session, reference: Store, tmp_path: Path
) -> None:
    """``SC``, ``NoSC``, `` RSS`` and ``YIELD`` are the vocabulary's names: not a fourth
    algorithm, and the decisions still count."""
    written = {"sc": "SC", "nosc": "NoSC", "rss": " RSS"}
    msgs = []
    for t, ns, d in session.messages:
        if "algorithm" in d:
            d = {**d, "algorithm": written[d["algorithm"]]}
        if t == "/av/decision":
            d = {**d, "decision": d["decision"].upper()}
        msgs.append((t, ns, d))
    summary, store = ingest_into(tmp_path, msgs)
    assert summary.exit_code == 0 and summary.per_algorithm == {"nosc": 1, "rss": 1, "sc": 1}
    assert_same_tables(store, reference)


def test_a_value_that_cannot_be_stored_quarantines_its_episodes_not_the_file(
    session: rec.Session, reference: Store, tmp_path: Path
) -> None:
    """EEG channel names that are no storable text (a lone surrogate) in the first two
    episodes' EEG: those two are quarantined, the third is stored as ever."""
    _, done1 = episode_span(session, 1)
    msgs = [
        (t, ns, {**d, "channels": ["Fz\udc80", "Cz"]})
        if t == "/eeg" and ns < done1 - 10**9
        else (t, ns, d)
        for t, ns, d in session.messages
    ]
    summary, store = ingest_into(tmp_path, msgs)
    assert summary.exit_code == 1 and summary.episodes == 1, summary.lines()
    reasons = quarantined(store)
    assert [w.split(" (")[0] for w in reasons] == ["episode S01-1/00", "episode S01-1/01"]
    assert all(r.startswith("cannot be stored: UnicodeEncodeError: ") for r in reasons.values())
    assert_same_tables(store, reference, only={"S01-1/02"})


# ------------------------------------------------------------------------ a chunk fails its CRC


def test_a_flipped_digit_quarantines_its_chunk_and_episode(
    session: rec.Session, reference: Store, tmp_path: Path
) -> None:
    path = write_mcap(
        tmp_path / "S01-1.mcap",
        session.messages,
        compression=CompressionType.NONE,
        chunk_size=20_000,
    )
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    t0, t1 = episode_span(session, 1)
    inside = [
        c
        for c in summary.chunk_indexes
        if t0 + 2e9 < c.message_start_time and c.message_end_time < t1 - 2e9
    ]
    chunk = inside[len(inside) // 2]
    start, end = chunk.chunk_start_offset, chunk.chunk_start_offset + chunk.chunk_length
    data = bytearray(path.read_bytes())
    at = data.index(b'"speed": ', start) + len(b'"speed": ')
    assert at < end and chr(data[at]).isdigit()
    data[at] = ord(str((int(chr(data[at])) + 8) % 10))
    path.write_bytes(bytes(data))
    result = ingest([path], tmp_path / "store")
    store = Store(tmp_path / "store")
    assert result.exit_code == 1 and result.episodes == 2
    reasons = quarantined(store)
    crc = reasons[f"chunk at byte {start}"]
    assert crc.startswith(f"bytes {start}-{end} (uncompressed) fail the chunk's CRC")
    (why,) = [r for loc, r in reasons.items() if loc.startswith("episode S01-1/01")]
    assert why.startswith("a gap of")
    assert_same_tables(store, reference, only={"S01-1/00", "S01-1/02"})


def test_chunk_times_are_what_the_test_assumes(tmp_path: Path, session: rec.Session) -> None:
    """Sanity: the chunk index's times are log times of this session (ns)."""
    path = write_mcap(tmp_path / "s.mcap", session.messages, chunk_size=20_000)
    with path.open("rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None and len(s.chunk_indexes) > 10
    assert min(c.message_start_time for c in s.chunk_indexes) == session.messages[0][1]
    assert struct.calcsize("<BQ") == 9


def test_the_data_schema_states_the_rule_ingest_applies() -> None:
    """data_schema/README.md (generated from the log schema) says what the code does."""
    from scpipeline.contract import export
    from scpipeline.ingest.readers import base

    text = export.readme_text()
    part = text.split("## Order and gaps", 1)[1].split("##", 1)[0]
    assert f"more than {episodes.MAX_GAP_S:g} s in `/hv/state` or `/av/state`" in part
    assert f"up to {base.WINDOW_S:g} s late" in part
    names = [f"`{n}`" for n in episodes.TIE_ORDER]
    where = [part.index(n) for n in names]
    assert where == sorted(where)
    readme = Path(__file__).resolve().parents[1] / "data_schema" / "README.md"
    assert readme.read_text() == text
