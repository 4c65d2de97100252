"""Replay (scpipeline.replay): counterfactual rows, fidelity, shards and workers, the
outcomes-only path and ``replay_samples``, on a small simulated and ingested study."""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from _shared import StudyStore, arrays
from hypothesis import given, settings
from hypothesis import strategies as st

from scpipeline.contract import outcomes, tables
from scpipeline.core import metrics
from scpipeline.core.params import Params
from scpipeline.ingest.pipeline import ingest
from scpipeline.replay import (
    LoggedEpisodes,
    batching,
    inputs,
    load_episodes,
    replay,
    replay_batch,
    run,
)
from scpipeline.store import Store, delta
from scpipeline.synth import study

P = Params()
KEY = ["episode_id", "algorithm", "hv_mode"]


def _padded(episodes: LoggedEpisodes) -> dict[str, np.ndarray]:
    """The padded logs of a batch, (B, T) by trajectory field, and their ``valid``."""
    av, hv = episodes.logs
    return {
        **{f"av_{x}": getattr(av, x) for x in ("s", "v", "a")},
        **{f"hv_{x}": getattr(hv, x) for x in ("s", "v", "a")},
        "valid": av.valid,
    }


@pytest.fixture
def store_dir(study_store: StudyStore) -> Path:
    """The session's 2-subject study (seed 5), ingested, not replayed; read only."""
    return study_store.ingested


@pytest.fixture
def replayed(study_store: StudyStore) -> Path:
    """The same store after ``replay`` with the defaults; read only."""
    return study_store.replayed


def _copy(store_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(store_dir, dst)
    return dst


def test_replays_fill_every_algorithm_and_mode_with_exact_self_replays(
    study_store: StudyStore,
) -> None:
    summary = study_store.replay_summary  # of replay(study_store.replayed)
    reps = Store(study_store.replayed).read("replays")
    eps = Store(study_store.replayed).read("episodes")
    assert summary.episodes == eps.height == 18
    assert reps.height == summary.replays == 18 * 3 * 2
    assert set(reps.columns) >= set(outcomes.COLUMNS) | {"fidelity_m", "params_hash"}
    counts = reps.group_by(["algorithm", "hv_mode"]).len()
    assert counts.height == 6 and (counts["len"] == 18).all()
    # The time each algorithm and HV mode took (for benchmarks; not in to_dict).
    assert sorted(summary.seconds) == sorted(
        f"{a}/{m}" for a in ("sc", "nosc", "rss") for m in ("log", "reactive")
    )
    assert all(x > 0 for x in summary.seconds.values())
    assert "seconds" not in summary.to_dict()
    own = reps.filter(
        (pl.col("algorithm") == pl.col("logged_algorithm")) & (pl.col("hv_mode") == "log")
    )
    assert own.height == 18
    assert (own["fidelity_m"] < 1e-6).all()
    # Only self-replays have a fidelity.
    assert (
        reps.filter(pl.col("algorithm") != pl.col("logged_algorithm"))["fidelity_m"].is_nan().all()
    )
    # The self-replay reproduces the logged outcomes.
    joined = own.join(eps, on="episode_id", suffix="_log")
    for name in ("danger", "full_stop", "leader", "collision"):
        assert joined[name].to_list() == joined[f"{name}_log"].to_list(), name
    # Times agree to the logs' precision (positions within 1e-6 m).
    np.testing.assert_allclose(joined["tta_s"], joined["tta_s_log"], rtol=1e-9, atol=1e-9)


@pytest.mark.slow
def test_shards_and_workers_give_the_same_rows(
    store_dir: Path, replayed: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(run, "POOL_MIN_EPISODES", 0)  # workers even for 18
    whole = replayed  # one process, the default chunks
    ref = Store(whole).read("replays").drop("version").sort(KEY)
    sharded = _copy(store_dir, tmp_path / "b")
    replay(sharded, shard=(0, 2))
    replay(sharded, shard=(1, 2), workers=2, chunk=4)
    got = Store(sharded).read("replays").drop("version").sort(KEY)
    assert got.equals(ref)
    # Rows come in episode order whatever the chunks and workers (chunks group episodes
    # by logged length).
    other = _copy(store_dir, tmp_path / "c")
    replay(other, chunk=3, workers=2)
    first = Store(whole).read("replays").drop("version")
    assert Store(other).read("replays").drop("version").equals(first)
    eps = Store(whole).read("episodes").filter(~pl.col("failed"))["episode_id"].to_list()
    assert (
        first.filter(pl.col("algorithm") == "sc", pl.col("hv_mode") == "log")[
            "episode_id"
        ].to_list()
        == eps
    )


def test_outcomes_only_replays_equal_recorded_replays(store_dir: Path) -> None:
    inp = load_episodes(Store(store_dir), P, (0, 1))
    logged_av = inp.logs[0]
    for alg in ("sc", "nosc", "rss"):
        for mode in ("log", "reactive"):
            r1, o1, _ = replay_batch(inp, alg, mode, P, record=True)
            r2, o2, _ = replay_batch(inp, alg, mode, P, record=False)
            assert r1.n_steps > 0 and r2.n_steps == 0
            for name in metrics.METRIC_NAMES:
                a, b = np.asarray(o1.values[name]), np.asarray(o2.values[name])
                same = (a == b).all() if a.dtype == object else np.array_equal(a, b, equal_nan=True)
                assert same and np.array_equal(o1.valid[name], o2.valid[name]), (alg, mode, name)
            if mode == "log":
                assert r1.av_deviation_m is not None and r2.av_deviation_m is not None
                np.testing.assert_array_equal(r1.av_deviation_m, r2.av_deviation_m)
                # The online deviation is the largest gap over the steps valid in both.
                t = min(r1.n_steps, logged_av.s.shape[1])
                both = r1.valid[:, :t] & logged_av.valid[:, :t]
                gap = np.where(both, np.abs(r1.av_s[:, :t] - logged_av.s[:, :t]), 0.0)
                np.testing.assert_array_equal(r1.av_deviation_m, gap.max(axis=1))
            else:
                assert r1.av_deviation_m is None


@pytest.mark.parametrize("mode", ["log", "reactive", "true"])
def test_every_algorithm_in_one_rollout_equals_its_own_replays(store_dir: Path, mode: str) -> None:
    # ("true": the store holds no true drivers, so each episode's falls back to the
    # reactive traits, per episode)
    inp = load_episodes(Store(store_dir), P, (0, 1))
    algorithms = ("sc", "nosc", "rss")
    together = run.replay_each(inp, algorithms, mode, P)
    assert len(together) == len(algorithms)
    for alg, (r, out) in zip(algorithms, together, strict=True):
        alone, o_alone, _ = replay_batch(inp, alg, mode, P, record=False)
        assert r.k_switch.shape == (inp.n,)
        mine, theirs = arrays(r), arrays(alone)
        assert sorted(mine) == sorted(theirs)
        for name, a in mine.items():
            assert np.array_equal(a, theirs[name], equal_nan=a.dtype.kind == "f"), (alg, name)
        for name in metrics.METRIC_NAMES:
            a, b = np.asarray(out.values[name]), np.asarray(o_alone.values[name])
            same = (a == b).all() if a.dtype == object else np.array_equal(a, b, equal_nan=True)
            assert same and np.array_equal(out.valid[name], o_alone.valid[name]), (alg, name)
        assert (out.speed_bin == o_alone.speed_bin).all()


def test_a_replay_with_each_algorithm_on_its_own_stores_the_same_rows(
    store_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[int] = []
    each = run.replay_each

    def counted(inp: LoggedEpisodes, *args: Any, **kwargs: Any) -> Any:
        calls.append(inp.n)
        return each(inp, *args, **kwargs)

    monkeypatch.setattr(run, "replay_each", counted)
    together = replay(_copy(store_dir, tmp_path / "together"))
    assert calls  # the default: a small batch's algorithms in one rollout
    calls.clear()
    monkeypatch.setattr(run, "EACH_MAX_EPISODES", 0)
    alone = replay(_copy(store_dir, tmp_path / "alone"))
    assert not calls and alone.replays == together.replays > 0
    a = Store(tmp_path / "alone" / "store").read("replays").sort(KEY)
    b = Store(tmp_path / "together" / "store").read("replays").sort(KEY)
    assert a.height == b.height == alone.replays
    assert a.equals(b, null_equal=True)


def test_samples_hold_every_valid_step_of_every_replay(store_dir: Path, tmp_path: Path) -> None:
    d = _copy(store_dir, tmp_path)
    replay(d, algorithms=["sc", "rss"], hv_modes=["reactive"], samples=True)
    s = Store(d)
    samples, reps = s.read("replay_samples"), s.read("replays")
    assert tuple(samples.columns) == tables.columns("replay_samples")
    inp = load_episodes(s, P, (0, 1))
    r, _, _ = replay_batch(inp, "sc", "reactive", P)
    sc = samples.filter(pl.col("algorithm") == "sc")
    assert sc.height == int(r.valid.sum())
    # The first step of each replay is the switch-on state recorded in `replays`.
    first = sc.filter(pl.col("k") == 0).join(
        reps.filter(pl.col("algorithm") == "sc"), on=["episode_id", "algorithm", "hv_mode"]
    )
    assert first.height == inp.n
    np.testing.assert_allclose(first["av_dist"], first["av_switch_on_dist_m"], atol=1e-9)
    assert set(samples["decision"].unique()) <= {"none", "go", "yield", "aeb"}
    assert samples["visibility"].is_between(0.0, 1.0).all()
    # Blind-zone steps have F = 0.
    assert (samples.filter(pl.col("in_blind_zone"))["visibility"] == 0.0).all()
    # A replay without --samples drops the per-step table of its part.
    replay(d, algorithms=["sc"], hv_modes=["reactive"])
    assert Store(d).read("replay_samples").height == 0


def test_ragged_episodes_pad_each_batch_to_its_own_longest_log(store_dir: Path) -> None:
    s = Store(store_dir)
    episodes = load_episodes(s, P)
    whole = _padded(episodes)
    # The logs a replay from switch-on reads: each episode's steps from its switch-on.
    on = episodes.length - episodes.lead
    assert (episodes.lead > 0).all()
    assert whole["av_s"].shape[1] == int(on.max()) + 1
    # Every row ends with an invalid step (the end of its log is seen in any batch).
    assert not whole["valid"][:, -1].any()
    np.testing.assert_array_equal(whole["valid"].sum(axis=1), on)
    short = np.argsort(on)[:3]
    part = episodes.take(short)
    assert isinstance(part, LoggedEpisodes) and part.episode_id == [
        episodes.episode_id[i] for i in short
    ]
    padded = _padded(part)
    valid = padded["valid"]
    assert valid.shape[1] == int(on[short].max()) + 1
    t = valid.shape[1]
    for name in inputs.TRAJECTORY:
        got, full = padded[name], whole[name][short]
        # The same valid steps; padding repeats each row's last sample.
        np.testing.assert_array_equal(np.where(valid, got, 0), np.where(valid, full[:, :t], 0))
        last = got[np.arange(3), on[short] - 1]
        np.testing.assert_array_equal(got[:, -1], last)
    # Episodes taken apart (with their own steps) and put together again are the same.
    half = episodes.n // 2
    again = LoggedEpisodes.concat(
        episodes.subset(np.arange(half)), episodes.take(np.arange(half, episodes.n))
    )
    assert again.episode_id == episodes.episode_id
    for name, a in _padded(again).items():
        np.testing.assert_array_equal(a, whole[name], err_msg=name)


@pytest.mark.parametrize("extend_s", [0.0, run.EXTEND_S])
def test_one_episode_replays_as_in_the_batch(
    store_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, extend_s: float
) -> None:
    """`whatif` replays one episode alone: the same outcomes, invalid flags and time on the
    truck's extension as the episode's rows of a whole-store replay (a log that runs out,
    or a replay that runs on past the logged truck, is seen either way)."""
    d = _copy(store_dir, tmp_path)
    monkeypatch.setattr(run, "EXTEND_S", extend_s)
    replay(d, algorithms=["nosc"], hv_modes=["log"])
    rows = Store(d).read("replays")
    past = rows.filter(
        pl.col("invalid_reason").str.starts_with("logged truck")
        if extend_s == 0
        else pl.col("extrapolated_s") > 0
    )
    assert past.height, "the study should have a replay that outlasts its log"
    if extend_s > 0:  # extended, none runs out
        assert not rows["invalid_reason"].str.starts_with("logged truck").any()
    assert Store(d).parts()["replay:0/1"]["extend_s"] == extend_s
    picks = past["episode_id"].to_list()[:1] + rows["episode_id"].to_list()[:1]
    for eid in picks:
        one = load_episodes(Store(d), P, only=[eid])
        r, out, _ = replay_batch(one, "nosc", "log", P, record=False, extend_s=extend_s)
        row = rows.filter(pl.col("episode_id") == eid).row(0, named=True)
        assert bool(r.log_exhausted[0]) == row["invalid_reason"].startswith("logged truck")
        for name in ("tta_s", "danger", "full_stop", "collision"):
            want = row[name]
            got = out.values[name][0]
            assert (got == want) or (np.isnan(got) and want is not None and np.isnan(want)), name
        logged_steps = int(one.length[0] - one.lead[0])  # from switch-on, as the replay
        steps = max(int(r.k_done[0]) - (logged_steps - 1), 0)
        assert row["extrapolated_s"] == pytest.approx(steps * r.dt, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 2000), min_size=1, max_size=300),
    chunk=st.integers(1, 400),
    workers=st.integers(1, 3),
    cells=st.integers(2000, 200_000),
)
def test_batches_cover_every_episode_within_the_limits(
    lengths: list[int], chunk: int, workers: int, cells: int
) -> None:
    length = np.sort(np.array(lengths))
    ranges = batching.plan(length, chunk, workers, cells)
    # Consecutive, in order, covering every episode once.
    assert ranges[0][0] == 0 and ranges[-1][1] == length.size
    assert all(b == c for (_, b), (c, _) in itertools.pairwise(ranges))
    assert all(a < b for a, b in ranges)
    for a, b in ranges:  # within the limits, unless a single episode is already over them
        assert b - a == 1 or (b - a <= chunk and (b - a) * (length[b - 1] + 1) <= cells)
    # Generous limits: one batch per worker, with equal shares of the steps.
    even = batching.plan(np.full(100, 50), 10_000, workers, 10**9)
    sizes = [b - a for a, b in even]
    assert len(sizes) == workers and max(sizes) - min(sizes) <= 1


@pytest.mark.slow
def test_episode_groups_give_the_rows_of_one_load(
    store_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = _copy(store_dir, tmp_path / "a")
    # One algorithm (against every truck mode): how the episodes are grouped, read and
    # streamed does not depend on it (test_shards_and_workers_give_the_same_rows has all).
    whole_summary = replay(whole, algorithms=["sc"], samples=True)
    ref = Store(whole)
    # Groups of 5 inputs, each read 2 episodes at a time, their rows streamed into the
    # part in small appends (several Delta appends before the commit).
    monkeypatch.setattr(run, "group_episodes", lambda gb: 5)
    monkeypatch.setattr(run, "LOAD_EPISODES", 2)
    monkeypatch.setattr(run, "FLUSH_BYTES", 1)  # every batch's rows at once
    grouped = _copy(store_dir, tmp_path / "b")
    before = Store(grouped).versions().get("replays", -1)
    summary = replay(grouped, algorithms=["sc"], samples=True)
    assert len(inputs.episode_groups(Store(grouped), (0, 1), 5)) == 4  # 18 episodes
    assert Store(grouped).versions()["replays"] >= before + 4  # an append per group at least
    for table in ("replays", "replay_samples"):
        assert Store(grouped).read(table).equals(ref.read(table)), table
    assert summary.to_dict() == whole_summary.to_dict()


@pytest.mark.slow
def test_each_group_goes_to_the_store_before_the_next_is_loaded(
    store_dir: Path, replayed: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = replayed
    # No byte bound reached: the rows of a group wait for no other group's (one algorithm
    # and truck mode: the groups are the same for every one).
    monkeypatch.setattr(run, "group_episodes", lambda gb: 5)
    monkeypatch.setattr(run, "FLUSH_BYTES", 2**40)
    grouped = _copy(store_dir, tmp_path / "b")
    before = Store(grouped).versions().get("replays", -1)
    replay(grouped, algorithms=["rss"], hv_modes=["reactive"])
    history = delta.history(delta.join(str(grouped), "replays"))
    writes = [h for h in history if h["operation"] == "WRITE" and h["version"] > before]
    assert len(writes) == 4  # one append per group, none at the commit
    ref = (
        Store(whole)
        .read("replays")
        .filter(pl.col("algorithm") == "rss", pl.col("hv_mode") == "reactive")
    )
    assert Store(grouped).read("replays").equals(ref)


def test_episode_groups_are_even_bounded_and_in_load_order(store_dir: Path) -> None:
    store = Store(store_dir)
    for shard in ((0, 1), (1, 3)):
        loaded = load_episodes(store, P, shard).episode_id
        for most in (1, 4, 7, 100):
            groups = inputs.episode_groups(store, shard, most)
            sizes = [len(g) for g in groups]
            assert [e for g in groups for e in g] == loaded  # each once, in load order
            assert max(sizes) <= most and max(sizes) - min(sizes) <= 1
            assert len(groups) == -(-len(loaded) // most)  # as few as the bound allows


def test_load_group_is_one_load_of_its_episodes(store_dir: Path) -> None:
    store = Store(store_dir)
    group = inputs.episode_groups(store, (0, 1), 100)[0][3:14]
    one = load_episodes(store, P, only=group)
    for piece in (1, 4, 11):
        pieces = inputs.load_group(store, P, (0, 1), group, piece)
        assert pieces.episode_id == one.episode_id == group
        a, b = _padded(one), _padded(pieces)
        for name in (*inputs.TRAJECTORY, "valid"):
            assert np.array_equal(a[name], b[name]), (piece, name)
        for name in ("v_des", "speed_limit_kmh"):
            assert np.array_equal(getattr(one, name), getattr(pieces, name)), (piece, name)


def test_a_shard_reads_only_its_buckets(store_dir: Path) -> None:
    eps = Store(store_dir).read("episodes").filter(~pl.col("failed"))
    for i in range(3):
        loaded = inputs.load_episodes(Store(store_dir), P, (i, 3))
        mine = {e for e in eps["episode_id"] if tables.bucket_of(e) % 3 == i}
        assert set(loaded.episode_id) == mine


def test_every_episode_is_in_exactly_one_shard(store_dir: Path) -> None:
    store = Store(store_dir)
    eps = store.read("episodes").filter(~pl.col("failed"))["episode_id"].to_list()
    for n in range(1, 6):
        buckets = [b for i in range(n) for b in tables.shard_buckets(i, n)]
        assert sorted(buckets) == list(range(tables.N_BUCKETS)), n
        loaded = [list(inputs.load_episodes(store, P, (i, n)).episode_id) for i in range(n)]
        every = [e for shard in loaded for e in shard]
        assert sorted(every) == sorted(eps), n  # each once: no episode lost or doubled


@pytest.mark.slow
@pytest.mark.parametrize("n", [3, 5])
def test_the_shards_replays_are_the_one_shard_replay(
    store_dir: Path, replayed: Path, tmp_path: Path, n: int
) -> None:
    # One algorithm against the reactive truck (its noise is seeded by episode, so a shard
    # that drew another's streams would show): test_shards_and_workers_give_the_same_rows
    # covers every algorithm and truck mode, for two shards.
    whole = replayed
    key = [*KEY, "av_replaces"]
    ref = (
        Store(whole)
        .read("replays")
        .filter(pl.col("algorithm") == "sc", pl.col("hv_mode") == "reactive")
        .sort(key)
    )
    sharded = _copy(store_dir, tmp_path / "b")
    per_shard = [
        replay(sharded, shard=(i, n), algorithms=["sc"], hv_modes=["reactive"]).episodes
        for i in range(n)
    ]
    got = Store(sharded)
    assert sorted(k for k in got.parts() if k.startswith("replay:")) == [
        f"replay:{i}/{n}" for i in range(n)
    ]
    assert sum(per_shard) == Store(whole).read("episodes").filter(~pl.col("failed")).height
    assert got.read("replays").sort(key).equals(ref)


@pytest.mark.slow
def test_two_replay_shard_processes_at_once_lose_nothing(
    store_dir: Path, replayed: Path, tmp_path: Path
) -> None:
    whole = replayed
    ref = Store(whole).read("replays").drop("version").sort(KEY)
    shared = _copy(store_dir, tmp_path / "b")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    cmd = [sys.executable, "-m", "scpipeline.app.cli", "replay", "--store", str(shared)]
    procs = [
        subprocess.Popen([*cmd, "--shard", f"{i}/2"], env=env, stdout=subprocess.DEVNULL)
        for i in range(2)
    ]
    assert [p.wait(timeout=600) for p in procs] == [0, 0]
    got = Store(shared)
    assert sorted(k for k in got.parts() if k.startswith("replay:")) == ["replay:0/2", "replay:1/2"]
    assert got.read("replays").drop("version").sort(KEY).equals(ref)


def test_a_log_ingested_again_leaves_its_replays_stale_until_replayed(tmp_path: Path) -> None:
    """A recording ingested again in a new version: its episodes' replays are stale (made
    from the old log): whatif leaves them out, the report names them as needing a replay,
    and the next replay brings them back."""
    from scpipeline.replay import whatif
    from scpipeline.report import build

    study.simulate_study(tmp_path / "study", n_subjects=1, seed=5, formats=("mcap",))
    ingest([tmp_path / "study"], tmp_path / "store")
    store = tmp_path / "store"
    replay(store, algorithms=["sc"], hv_modes=["log"])
    (log,) = sorted((tmp_path / "study").rglob("*.mcap"))
    study.simulate_study(tmp_path / "other", n_subjects=1, seed=6, formats=("mcap",))
    (other,) = sorted((tmp_path / "other").rglob("*.mcap"))
    shutil.copyfile(other, log)
    (report,) = ingest([log], store).files
    assert report.status == "ingested", report
    eid = str(Store(store).read("episodes").sort("episode_id")["episode_id"][0])
    answer = whatif.episode_whatif(store, eid)
    assert answer["replays"] == []
    assert [r["algorithm"] for r in answer["stale"]] == ["sc"]
    assert "needs a replay" in answer["stale"][0]["why"]
    res = build.build_report(store, tmp_path / "report", sections=["counterfactuals"])
    gone = pl.read_csv(res.out_dir / "tables" / "excluded_replays.csv")
    n = Store(store).read("episodes").height
    assert gone.height == n and gone["why"].str.contains("needs a replay").all()
    assert "need a replay" in (res.out_dir / "summary.md").read_text()
    assert "every stored replay is stale" in (res.out_dir / "index.html").read_text()
    replay(store, algorithms=["sc"], hv_modes=["log"])
    again = whatif.episode_whatif(store, eid)
    assert again["stale"] == [] and len(again["replays"]) == 1


def test_the_group_follows_the_memory_budget(store_dir: Path) -> None:
    """Twice the budget above the fixed part holds twice the episodes; a budget that holds
    too few is refused in one line before anything is read."""
    one = run.group_episodes(1.0)
    assert one == run.group_episodes() >= run.MIN_GROUP_EPISODES
    free = 1024.0 - run.BASE_MB
    assert run.group_episodes((run.BASE_MB + 2 * free) / 1024.0) in (2 * one, 2 * one + 1)
    assert run.group_episodes(0.5) < one < run.group_episodes(2.0)
    with pytest.raises(ValueError, match=r"memory budget of 0.1 GB \(--memory-gb\)"):
        replay(store_dir / "no-such-store", memory_gb=0.1)
