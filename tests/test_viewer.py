"""`whatif --mcap` (scpipeline.viewer): the MCAP round trip on a small simulated study,
the scene geometry against the core's model, the layout and hostile episode ids."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
import zstandard
from matplotlib.path import Path as MplPath
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory
from typer.testing import CliRunner

from scpipeline.app.cli import app
from scpipeline.contract import vocabulary
from scpipeline.core import visibility
from scpipeline.core.params import CabParams, Params
from scpipeline.ingest.pipeline import ingest
from scpipeline.ingest.truth import ingest_truth
from scpipeline.replay import identify, load_episodes, replay, replay_batch
from scpipeline.store import Store
from scpipeline.synth import study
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


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1-subject study, ingested with its true drivers, its driver identified, and
    replayed (every algorithm and HV mode, no samples)."""
    root = tmp_path_factory.mktemp("viewer")
    study.simulate_study(root / "study", n_subjects=1, seed=3, formats=("mcap",))
    ingest([root / "study"], root / "store")
    ingest_truth(root / "study" / "truth.parquet", root / "store")
    identify.identify(root / "store")
    replay(root / "store")
    return root / "store"


@pytest.fixture(scope="module")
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
    """Logged messages at ns since spawn; returns the switch-on time (s from spawn)."""
    s = Store(store_dir).read("samples").filter(pl.col("episode_id") == eid).sort("k")
    t_s = s["t_s"].to_numpy()
    t, x, y = _xy(topics["/logged/av/tf"])
    assert t[0] == 0
    np.testing.assert_array_equal(t, np.rint((t_s - t_s[0]) * 1e9).astype(np.int64))
    np.testing.assert_array_equal(x, s["av_x"].to_numpy())
    np.testing.assert_array_equal(y, s["av_y"].to_numpy())
    assert min(m[0] for msgs in topics.values() for m in msgs) == 0
    return float(t_s[np.flatnonzero(t_s >= -1e-9)[0]] - t_s[0])


def test_round_trip_of_fresh_replays(store_dir: Path, episode: str, tmp_path: Path) -> None:
    path = mcapfile.write_episode_mcap(store_dir, episode, tmp_path / "ep.mcap", P)
    topics, meta = read_mcap(path)
    expected = _expected_runs(store_dir, episode)
    assert len(expected) == len(vocabulary.ALGORITHMS) * len(vocabulary.REPLAY_HV_MODES)
    runs_in_file = sorted({"/".join(t.split("/")[:4]) for t in topics if t.startswith("/replay/")})
    assert runs_in_file == expected
    for prefix in ["/logged", *expected]:
        for suffix in ("scene", "av/tf", "hv/tf", "series"):
            assert f"{prefix}/{suffix}" in topics, (prefix, suffix)
    assert "/crossing/scene" in topics
    assert meta["episode_id"] == episode and "/replay/sc/log=core" in meta["runs"]
    t_on = _check_time_axis(store_dir, episode, topics)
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


def test_round_trip_of_stored_replay_samples(store_dir: Path, tmp_path: Path) -> None:
    d = tmp_path / "store"
    shutil.copytree(store_dir, d)
    replay(d, algorithms=["sc", "rss"], samples=True)
    eid = str(Store(d).read("episodes").sort("episode_id")["episode_id"][1])
    topics, meta = read_mcap(mcapfile.write_episode_mcap(d, eid, tmp_path / "x.mcap", P))
    expected = _expected_runs(d, eid)
    assert expected == sorted(
        f"/replay/{a}/{m}" for a in ("rss", "sc") for m in vocabulary.REPLAY_HV_MODES
    )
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
    # A byte of a compressed chunk may already fail its decompression, before the CRC.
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
        "set_whatif",
        lambda store, where: {"episodes": [{"episode_id": e} for e in HOSTILE]},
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
    where = "algorithm = 'sc'"
    res = runner.invoke(
        app, ["whatif", "--store", str(store_dir), "--where", where, "--mcap", str(folder)]
    )
    assert res.exit_code == 0, res.output
    eps = Store(store_dir).read("episodes").filter(pl.col("algorithm") == "sc")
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
    for panel, config in data["configById"].items():
        for p in config.get("paths", []):
            topic, field = p["value"].split(".")
            assert topic in topics and field in series, (panel, p["value"])
        for topic in config.get("topics", {}):
            assert topic in topics, (panel, topic)
    colors = [p["color"] for p in data["configById"]["Plot!av_speed"]["paths"]]
    assert len(set(colors)) == 7


def test_preview_draws_the_scene(store_dir: Path, episode: str, tmp_path: Path) -> None:
    png = preview.preview_episode(store_dir, episode, tmp_path / "p.png", P)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
