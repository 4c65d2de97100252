"""`whatif --mcap` (scpipeline.viewer): the MCAP round trip on a small simulated study,
the scene geometry against the core's model, the layout and hostile episode ids."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
import zstandard
from _shared import StudyStore
from matplotlib.path import Path as MplPath
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory
from typer.testing import CliRunner

from scpipeline.app.cli import app
from scpipeline.contract import vocabulary
from scpipeline.core import visibility
from scpipeline.core.params import CabParams, Params
from scpipeline.replay import load_episodes, replay, replay_batch
from scpipeline.store import Store
from scpipeline.viewer import layout, mcapfile, preview, runs, scene

P = Params()
REPO = Path(__file__).resolve().parents[1]
HOSTILE = [
    "../../escaped",
    "/abs/olute",
    "..",
    ".",
    "",
    "a/b",
    "a_b",
    "a\\b",
    "x/../../y",
    "é/\x00",
]


@pytest.fixture
def store_dir(study_store: StudyStore) -> Path:
    """The session's 2-subject study, ingested and replayed (every algorithm and HV mode,
    no samples); read only (tests/conftest.py)."""
    return study_store.replayed


@pytest.fixture
def episode(store_dir: Path) -> str:
    return str(Store(store_dir).read("episodes").sort("episode_id")["episode_id"][0])


def read_mcap(path: Path) -> tuple[dict[str, list[tuple[int, Any]]], dict[str, str]]:
    """Every message by topic, decoded with its channel's schema (protobuf or JSON),
    read with chunk and data-section CRCs checked; and the ``scpipeline`` metadata."""
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    topics: dict[str, list[tuple[int, Any]]] = {}
    meta: dict[str, str] = {}
    with path.open("rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                assert schema is not None and schema.encoding == "jsonschema"
                value: Any = json.loads(message.data)
            else:
                assert channel.message_encoding == "protobuf" and schema is not None
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for("protobuf", schema)
                value = decoders[channel.id](message.data)
            topics.setdefault(channel.topic, []).append((message.log_time, value))
    with path.open("rb") as f:
        seeking = make_reader(f, validate_crcs=True)
        for record in seeking.iter_metadata():
            if record.name == "scpipeline":
                meta = dict(record.metadata)
        assert seeking.get_summary() is not None
    return topics, meta


def _xy(messages: list[tuple[int, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.array([m[0] for m in messages])
    x = np.array([m[1].translation.x for m in messages])
    y = np.array([m[1].translation.y for m in messages])
    return t, x, y


def _expected_runs(store_dir: Path, eid: str) -> list[str]:
    reps = Store(store_dir).read("replays").filter(pl.col("episode_id") == eid)
    return sorted(
        f"/replay/{a}/{m}" for a, m in zip(reps["algorithm"], reps["hv_mode"], strict=True)
    )


def _check_time_axis(store_dir: Path, eid: str, topics: dict[str, list[tuple[int, Any]]]) -> float:
    """Logged messages at the recording's own log time (its session time of spawn plus the
    time since spawn); returns that time of switch-on (s)."""
    s = Store(store_dir).read("samples").filter(pl.col("episode_id") == eid).sort("k")
    ep = Store(store_dir).read("episodes").filter(pl.col("episode_id") == eid)
    spawn = float(ep["t_spawn_s"][0])
    assert spawn > 1.0  # a session time, not 0 (nor 1970)
    t_s = s["t_s"].to_numpy()
    t, x, y = _xy(topics["/logged/av/tf"])
    np.testing.assert_array_equal(t, np.rint((spawn + t_s - t_s[0]) * 1e9).astype(np.int64))
    np.testing.assert_array_equal(x, s["av_x"].to_numpy())
    np.testing.assert_array_equal(y, s["av_y"].to_numpy())
    assert {m[1].parent_frame_id for m in topics["/logged/av/tf"]} == {"logged/origin"}
    assert min(m[0] for msgs in topics.values() for m in msgs) == t[0]
    return spawn + float(t_s[np.flatnonzero(t_s >= -1e-9)[0]] - t_s[0])


def _check_origins(topics: dict[str, list[tuple[int, Any]]], prefixes: list[str]) -> None:
    """Each run's origin placed once in ``world``, each beside the last (none overlaid)."""
    xs = []
    for prefix in prefixes:
        (msg,) = [m[1] for m in topics[f"{prefix}/origin/tf"]]
        assert (msg.parent_frame_id, msg.child_frame_id) == ("world", f"{prefix[1:]}/origin")
        xs.append(msg.translation.x)
    assert len(set(xs)) == len(xs) and min(np.diff(sorted(xs))) >= 120.0


def _modes(store: Path) -> set[str]:
    """The truck modes of a store's replays."""
    return set(Store(store).read("replays")["hv_mode"].unique().to_list())


def test_round_trip_of_fresh_replays(store_dir: Path, episode: str, tmp_path: Path) -> None:
    path = mcapfile.write_episode_mcap(store_dir, episode, tmp_path / "ep.mcap", P)
    topics, meta = read_mcap(path)
    expected = _expected_runs(store_dir, episode)
    modes = _modes(store_dir)  # log and reactive, and the drivers the store holds
    assert {"log", "reactive"} <= modes <= set(vocabulary.REPLAY_HV_MODES)
    assert len(expected) == len(vocabulary.ALGORITHMS) * len(modes)
    runs_in_file = sorted({"/".join(t.split("/")[:4]) for t in topics if t.startswith("/replay/")})
    assert runs_in_file == expected
    for prefix in ["/logged", *expected]:
        for suffix in ("scene", "av/tf", "hv/tf", "series"):
            assert f"{prefix}/{suffix}" in topics, (prefix, suffix)
    assert "/crossing/scene" in topics
    assert meta["episode_id"] == episode and "/replay/sc/log=core" in meta["runs"]
    t_on = _check_time_axis(store_dir, episode, topics)
    _check_origins(topics, ["/logged", *expected])
    inp = load_episodes(Store(store_dir), P, only=[episode], drivers_of=("identified", "true"))
    for prefix in expected:
        _, alg, mode = prefix.strip("/").split("/")
        r, _, crossing = replay_batch(inp, alg, mode, P, record=True)
        k = np.flatnonzero(r.valid[0])
        for who, s in (("av", r.av_s), ("hv", r.hv_s)):
            path_ = crossing.av_path if who == "av" else crossing.hv_path
            ex, ey, _, _ = path_.frame(s[0:1, k])
            t, x, y = _xy(topics[f"{prefix}/{who}/tf"])
            np.testing.assert_allclose(x, ex[0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(y, ey[0], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(t, np.rint((t_on + k * r.dt) * 1e9).astype(np.int64))
        series = [m[1] for m in topics[f"{prefix}/series"]]
        assert set(series[0]) == set(mcapfile.SERIES_SCHEMA["required"])
        labels = vocabulary.decision_labels(r.decision[0, k])
        assert [m["decision"] for m in series] == list(labels)
        np.testing.assert_allclose([m["av_speed_kmh"] for m in series], r.av_v[0, k] * 3.6)


def _metadata(path: Path) -> dict[str, dict[str, str]]:
    """Every metadata record of an MCAP file, by name."""
    with path.open("rb") as f:
        return {r.name: dict(r.metadata) for r in make_reader(f).iter_metadata()}


_TITLE = re.compile(r"v0 = (?P<v0>[\d.]+|n/a)(?: km/h)?, TTA = (?P<tta>.+?)(?P<danger>, danger)?$")


def _printed_table(output: str) -> dict[str, dict[str, str]]:
    """``{column: {row: cell}}`` of the table ``scpipe whatif ID`` prints."""
    lines = output.splitlines()
    head = lines[1].split()
    rows = {}
    for line in lines[2 : 2 + len(mcapfile.whatif.SHOWN)]:
        name, *cells = line.split()
        rows[name] = cells
    return {col: {k: v[i] for k, v in rows.items() if i < len(v)} for i, col in enumerate(head)}


def test_figure_titles_and_mcap_runs_are_the_table_beside_them(
    store_dir: Path, episode: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One ``whatif`` prints the table, draws the figure and writes the MCAP file: every
    number of every column title and every run of the file is the table's (the stored
    replays'), and the file's events decode with their schema at the recording's time."""
    from matplotlib.axes import Axes

    titles: list[str] = []
    real_set_title = Axes.set_title

    def record(ax: Axes, label: str, *args: Any, **kw: Any) -> Any:
        titles.append(label)
        return real_set_title(ax, label, *args, **kw)

    monkeypatch.setattr(Axes, "set_title", record)
    png, mcap = tmp_path / "w.png", tmp_path / "w.mcap"
    res = CliRunner().invoke(
        app, ["whatif", "--store", str(store_dir), episode, "--plot", str(png), "--mcap", str(mcap)]
    )
    assert res.exit_code == 0, res.output
    printed = _printed_table(res.output)
    res = CliRunner().invoke(app, ["whatif", "--store", str(store_dir), episode, "--json"])
    answer = json.loads(res.output)
    columns = [("logged", answer["logged"])] + [
        (f"{r['algorithm']}/{r['hv_mode']}", r) for r in answer["replays"]
    ]
    assert len(titles) == len(columns) == 7
    for (name, row), title in zip(columns, titles, strict=True):
        cell = printed[name]
        if row.get("invalid_reason"):
            assert f"INVALID: {row['invalid_reason']}"[:30] in " ".join(title.split())
            assert cell["tta_s"] == "yes" or cell["invalid"].startswith("yes")
            continue
        # a column's title has its lines; a row's (one row per run) the same parts on one line
        m = _TITLE.search(re.split(r"\n|; ", title)[1])
        assert m is not None, title
        assert m["v0"] == f"{row['initial_speed_kmh']:.1f}"
        if cell["tta_s"] == "-1.00":
            stop = "full stop" if cell["full_stop"] == "yes" else "stopped"
            assert m["tta"] == f"none ({stop})"
        elif cell["tta_s"] == "-":
            assert m["tta"] == "n/a"
        else:
            assert m["tta"] == f"{cell['tta_s']} s" == f"{row['tta_s']:.2f} s"
        assert bool(m["danger"]) == (cell["danger"] == "yes") == bool(row["danger"])
    records = _metadata(mcap)
    topics, _ = read_mcap(mcap)
    events = [m for _, m in topics[layout.EVENTS_TOPIC]]
    t_spawn = float(answer["logged"]["t_spawn_s"])
    for name, row in columns[1:]:
        rec = records[f"run:/replay/{name}"]
        for field in mcapfile.RUN_FIELDS:
            want = row.get(field)
            if isinstance(want, float):
                assert float(rec[field]) == want or (math.isnan(want) and rec[field] == "nan")
            elif isinstance(want, bool):
                assert rec[field] == ("true" if want else "false"), (name, field)
            else:
                assert rec[field] == ("" if want is None else str(want)), (name, field)
        assert rec["invalid"] == ("true" if row["invalid"] else "false")
        assert rec["invalid_reason"] == (row.get("invalid_reason") or "")
        mine = [e for e in events if e.name == f"/replay/{name}"]
        texts = [e.message.split(": ", 1)[1] for e in mine]
        assert texts[0] == "switch-on" and texts.count("switch-on") == 1
        assert ("AEB engaged" in texts) == bool(row["aeb"]), name
        assert any(t.startswith("end: ") for t in texts) == (row["leader"] in ("av", "hv")), name
        stamps = [e.timestamp.seconds + e.timestamp.nanos * 1e-9 for e in mine]
        assert stamps == sorted(stamps) and min(stamps) >= t_spawn > 1.0  # not 1970's clock
        assert len(topics[f"/replay/{name}/markers"]) == len(mine)


def test_round_trip_of_stored_replay_samples(store_dir: Path, tmp_path: Path) -> None:
    d = tmp_path / "store"
    shutil.copytree(store_dir, d)
    replay(d, algorithms=["sc", "rss"], samples=True)
    eid = str(Store(d).read("episodes").sort("episode_id")["episode_id"][1])
    topics, meta = read_mcap(mcapfile.write_episode_mcap(d, eid, tmp_path / "x.mcap", P))
    expected = _expected_runs(d, eid)
    assert expected == sorted(f"/replay/{a}/{m}" for a in ("rss", "sc") for m in _modes(d))
    assert (
        sorted({"/".join(t.split("/")[:4]) for t in topics if t.startswith("/replay/")}) == expected
    )
    assert all(f"{p}=replay_samples" in meta["runs"] for p in expected)
    t_on = _check_time_axis(d, eid, topics)
    stored = Store(d).read("replay_samples").filter(pl.col("episode_id") == eid)
    for prefix in expected:
        _, alg, mode = prefix.strip("/").split("/")
        rows = stored.filter((pl.col("algorithm") == alg) & (pl.col("hv_mode") == mode)).sort("k")
        assert rows.height > 0
        for who in ("av", "hv"):
            t, x, y = _xy(topics[f"{prefix}/{who}/tf"])
            np.testing.assert_allclose(x, rows[f"{who}_x"].to_numpy(), rtol=0, atol=1e-9)
            np.testing.assert_allclose(y, rows[f"{who}_y"].to_numpy(), rtol=0, atol=1e-9)
            expect_t = np.rint((t_on + rows["t_s"].to_numpy()) * 1e9).astype(np.int64)
            np.testing.assert_array_equal(t, expect_t)
        series = [m[1] for m in topics[f"{prefix}/series"]]
        assert [m["decision"] for m in series] == rows["decision"].to_list()


def test_a_damaged_file_fails_its_crc_check(store_dir: Path, episode: str, tmp_path: Path) -> None:
    path = mcapfile.write_episode_mcap(store_dir, episode, tmp_path / "ep.mcap", P)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    # a flipped byte inside a compressed chunk fails zstd's own check before the CRC's
    with pytest.raises((McapError, ValueError, zstandard.ZstdError)):
        read_mcap(bad)


def test_hostile_ids_stay_in_the_folder(
    store_dir: Path, episode: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    names = [mcapfile.mcap_name(e) for e in HOSTILE]
    assert len(set(names)) == len(HOSTILE)
    for name in names:
        assert "/" not in name and "\\" not in name and "\x00" not in name
        assert not name.startswith(".") and name.endswith(".mcap")
    # The logged run alone: this test is about file names, not the runs.
    full = runs.episode_scene(store_dir, episode, P)
    real = dataclasses.replace(full, runs=full.runs[:1])
    monkeypatch.setattr(
        mcapfile.whatif,
        "select_episodes",
        lambda store, where: pl.DataFrame({"episode_id": HOSTILE}),
    )
    monkeypatch.setattr(
        mcapfile,
        "episode_scene",
        lambda store, eid, params: dataclasses.replace(real, episode_id=eid),
    )
    outer = tmp_path / "outer"
    folder = outer / "files" / "here"
    written = mcapfile.write_set_mcaps(store_dir, "true", folder, P)
    assert len(written) == len(HOSTILE)
    assert sorted(p.name for p in folder.iterdir()) == sorted(names)
    everything = sorted(p for p in outer.rglob("*") if p.is_file())
    assert everything == sorted(folder.resolve() / n for n in names)
    assert not (tmp_path / "escaped").exists() and not Path("/abs/olute").exists()
    # The id a file holds is the original, hostile one.
    _, meta = read_mcap(folder / names[0])
    assert meta["episode_id"] == HOSTILE[0]


def test_cli_writes_one_file_or_one_per_episode(
    store_dir: Path, episode: str, tmp_path: Path
) -> None:
    runner = CliRunner()
    out = tmp_path / "one.mcap"
    res = runner.invoke(app, ["whatif", "--store", str(store_dir), episode, "--mcap", str(out)])
    assert res.exit_code == 0, res.output
    assert f"mcap: {out}" in res.output and out.stat().st_size > 0
    folder = tmp_path / "set"
    where = "algorithm = 'sc' AND speed_limit_kmh = 20"  # two episodes
    res = runner.invoke(
        app, ["whatif", "--store", str(store_dir), "--where", where, "--mcap", str(folder)]
    )
    assert res.exit_code == 0, res.output
    eps = Store(store_dir).read("episodes")
    eps = eps.filter(pl.col("algorithm") == "sc", pl.col("speed_limit_kmh") == 20)
    assert eps.height == 2
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        mcapfile.mcap_name(e) for e in eps["episode_id"]
    )
    res = runner.invoke(app, ["whatif", "--store", str(store_dir), "no/such", "--mcap", str(out)])
    assert res.exit_code == 2 and "no episode 'no/such'" in res.output


def test_blind_zone_is_the_models_region() -> None:
    for cab in (CabParams(), CabParams(w=2.2, w_e=0.6, cab_length=1.9, h_sm=1.5)):
        outline = scene.blind_zone_outline(cab)
        u, v = np.meshgrid(np.linspace(-4, 9, 261), np.linspace(-9, 7, 321))
        u, v = u.ravel() + 1e-4, v.ravel() + 1e-4  # off the grid of corner coordinates
        inside = MplPath(outline).contains_points(np.column_stack([u, v]))
        np.testing.assert_array_equal(inside, visibility.in_blind_zone(u, v, cab))
        in_bands = np.zeros(u.size, dtype=bool)
        for u0, u1, v0, v1 in scene.blind_zone_bands(cab):
            in_bands |= (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
        np.testing.assert_array_equal(in_bands, inside)
    # to_world undoes the core's truck frame.
    c, s = np.cos(0.7), np.sin(0.7)
    wx, wy = scene.to_world(3.0, -2.0, c, s, outline)
    pu, pv = visibility.truck_frame(3.0, -2.0, c, s, wx, wy)
    np.testing.assert_allclose(np.column_stack([pu, pv]), outline, atol=1e-12)


def test_conflict_area_and_colours() -> None:
    from scpipeline.core import geometry
    from scpipeline.viz import style

    c = P.scenario.lane_width
    area = scene.conflict_area(geometry.paper_crossing(1, P.scenario))
    np.testing.assert_allclose(sorted(map(tuple, area)), [(0, -c), (0, 0), (c, -c), (c, 0)])
    assert scene.run_color("sc", "log") == style.COLORS["sc"]
    assert scene.run_color("rss", "reactive") not in style.COLORS.values()
    assert scene.run_color("sc", "") == scene.LOGGED_COLOR


def test_layout_file_is_the_generated_layout_and_names_written_topics(
    store_dir: Path, episode: str, tmp_path: Path
) -> None:
    committed = (REPO / layout.LAYOUT_FILE).read_text()
    assert committed == layout.layout_json()
    data = json.loads(committed)
    assert set(data) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(data["layout"])) == sorted(data["configById"])
    topics, _ = read_mcap(mcapfile.write_episode_mcap(store_dir, episode, tmp_path / "e.mcap", P))
    series = topics["/logged/series"][0][1]
    # The layout names every run a file can hold; this store's replays are of these modes.
    held = set(Store(store_dir).read("replays")["hv_mode"].unique().to_list())
    absent = [p for p, _, _, mode in layout.run_names() if mode and mode not in held]

    def written(topic: str) -> bool:
        return topic in topics or any(topic.startswith(f"{p}/") for p in absent)

    for panel, config in data["configById"].items():
        for p in config.get("paths", []):
            topic, field = p["value"].split(".")
            assert written(topic) and field in series, (panel, p["value"])
        for topic in config.get("topics", {}):
            assert written(topic), (panel, topic)
    assert any(t.startswith("/replay/") for t in topics) and len(absent) < len(layout.run_names())
    colors = [p["color"] for p in data["configById"]["Plot!av_speed"]["paths"]]
    # the logged run and each algorithm against the log and the reactive truck (the
    # identified and true drivers share the log run's colour)
    assert len(set(colors)) == 1 + 2 * len(vocabulary.ALGORITHMS)


def test_preview_draws_the_scene(store_dir: Path, episode: str, tmp_path: Path) -> None:
    png = preview.preview_episode(store_dir, episode, tmp_path / "p.png", P)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
