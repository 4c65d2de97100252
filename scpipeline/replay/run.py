"""Running replays: one batch in the core (:func:`replay_batch`), and every effective
episode of a store, in batches, possibly in worker processes, into the store
(:func:`replay`, ``scpipe replay``)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from scpipeline import __version__
from scpipeline.common import paramfile
from scpipeline.common.parallel import process_pool
from scpipeline.contract import vocabulary
from scpipeline.core import batch, geometry, metrics, realdata, rollout, types
from scpipeline.core.params import Params
from scpipeline.replay import batching, closedloop, inputs, paramset, rows
from scpipeline.store import PartWriter, Snapshot, Store

__all__ = [
    "POOL_MIN_EPISODES",
    "REACTIVE_TRAITS",
    "ReplaySummary",
    "batch_setting",
    "replay",
    "replay_batch",
    "replay_each",
]

REACTIVE_TRAITS = "v_des = mean logged truck speed spawn->switch-on; other traits mid-range"

#: How far past its last logged sample a replay against the logged truck may run on, s: the
#: truck continues at its last logged speed (``LoggedEpisodes.truck``), and the replay says
#: how long it did (``extrapolated_s``). A replay that outlasts this too is invalid.
EXTEND_S = 10.0

#: Effective episodes (per shard) from which ``replay(workers=N > 1)`` uses worker processes.
POOL_MIN_EPISODES = 1000
#: The memory budget of a replay, GB (``scpipe replay --memory-gb``): the episodes it
#: holds at a time (a group, :func:`group_episodes`) follow it, read from the store
#: :data:`LOAD_EPISODES` at a time.
MEMORY_GB = 1.0
#: What a replay's peak takes whatever its group (the libraries once imported, the part
#: writer's buffers, one append), MB, and what each episode of a group adds (its logs from
#: switch-on, its batch's arrays, its rows until they are appended), MB: measured on this
#: machine (docs/store.md, "Replay groups and memory").
BASE_MB = 350.0
EPISODE_MB = 0.25
#: The fewest episodes a group holds (below it the per-group reads and appends dominate).
MIN_GROUP_EPISODES = 50
LOAD_EPISODES = 300

#: The most episodes x algorithms :func:`replay_each` runs in one rollout. A small batch's
#: step costs numpy's fixed cost per call, paid once for all the algorithms; a large one's
#: is arithmetic, the same either way, and its logs would be held once per algorithm
#: (docs/performance.md, "Replay").
EACH_MAX_EPISODES = 1024

#: The fewest rows of one table a batch hands to the writer at a time.
MIN_SLICE_ROWS = 4096
#: With ``samples``, a batch takes this share of ``max_cells``: its per-step rows (about
#: 150 B each, one per padded cell and algorithm x HV mode) then stay near 300 MB.
SAMPLES_CELLS = 32
#: The most replay rows held before they go to the store (a group's go at its end anyway).
FLUSH_BYTES = 16 * 2**20

#: What every batch runs: ``(algorithms, hv_modes, params, samples, extend_s)``.
Job = tuple[tuple[str, ...], tuple[str, ...], Params, bool, float]
#: What a batch gives back: ``(replays rows, replay_samples rows or None, seconds per
#: "algorithm/mode")``, the rows with their episode's position in the inputs (``_pos``).
ChunkResult = tuple[pl.DataFrame, pl.DataFrame | None, dict[str, float]]


@dataclass(frozen=True)
class ReplaySummary:
    """What a replay wrote: episodes and replays, the invalid ones, the largest self-replay
    deviation (m), the parameter set (its hash and where it came from, ``params_said``)."""

    episodes: int
    replays: int
    invalid: int
    fidelity_max_m: float
    params_hash: str
    shard: tuple[int, int]
    params_said: str = ""
    #: Replays that ran on the logged truck's constant-speed extension (``extrapolated_s``).
    extrapolated: int = 0
    #: Time spent in each "algorithm/mode" (rollouts, metrics and rows, summed over the
    #: chunks, in whichever process ran them; a rollout of every algorithm at once,
    #: ``replay_each``, counted in equal shares), s; for benchmarks, not in :meth:`to_dict`
    #: (whose output is the same for the same inputs).
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "replays": self.replays,
            "invalid": self.invalid,
            "fidelity_max_m": self.fidelity_max_m,
            "params_hash": self.params_hash,
            "params": self.params_said,
            "extrapolated": self.extrapolated,
            "shard": list(self.shard),
        }


def _seed(episode_id: str) -> int:
    """The reactive driver's random seed of an episode (from its id alone)."""
    return int.from_bytes(hashlib.sha256(episode_id.encode()).digest()[:8], "little") >> 1


def batch_setting(inp: inputs.LoggedEpisodes, params: Params) -> tuple[geometry.Crossing, Params]:
    """The crossing of a batch of replay inputs and the parameters it runs with: the
    paper's crossing for study episodes; for real-data rows (one group key) their own
    crossings, with the HV's cab and the real-data post-end time."""
    keys = set(inp.group_keys())
    if keys == {""}:
        return geometry.paper_crossing(inp.n, params.scenario), params

    if len(keys) != 1 or inp.crossings is None or inp.hv_cab is None:
        raise ValueError("replay_batch: mixed study/real-data rows (group them first)")
    crossing = geometry.concat([c for c in inp.crossings if c is not None])
    return crossing, realdata.real_params(params, inp.hv_cab[0])


def replay_batch(
    inp: inputs.LoggedEpisodes,
    algorithm: str,
    hv_mode: str,
    params: Params,
    *,
    record: bool = True,
    setting: tuple[geometry.Crossing, Params] | None = None,
    extend_s: float | None = None,
) -> tuple[types.Rollout, metrics.Outcomes, geometry.Crossing]:
    """One batched rollout of ``algorithm`` against the logged episodes ``inp``.

    The AV starts from the logged AV state at switch-on and the truck follows its log
    (``hv_mode="log"``); or the truck is the reactive driver (docs/model.md section 8),
    seeded from the episode id, with the traits of :data:`REACTIVE_TRAITS` (``reactive``),
    of its subject's identified driver (``identified``) or a synthetic study's own
    (``true``), from spawn (:mod:`scpipeline.replay.closedloop`; the rollout from
    switch-on).

    ``record=False``: outcomes only (no per-step arrays; see ``types.Options``).
    With ``hv_mode="log"`` the rollout tracks its deviation from the logged AV
    (``Rollout.av_deviation_m``, the fidelity of a self-replay).

    Real-data rows (their own Crossing) must share one :meth:`LoggedEpisodes.group_keys` key
    (``replay`` groups them): their params get the HV's cab and the real-data post-end time.
    ``setting``: :func:`batch_setting` of ``inp``, if the caller has it already.
    ``extend_s``: how far past its log the logged truck continues (default
    :data:`EXTEND_S`; ``LoggedEpisodes.truck``).
    """
    setting = setting if setting is not None else batch_setting(inp, params)
    return _rollout(inp, types.Decide(algorithm), hv_mode, setting, record, extend_s)


def replay_each(
    inp: inputs.LoggedEpisodes,
    algorithms: Sequence[str],
    hv_mode: str,
    params: Params,
    *,
    extend_s: float | None = None,
) -> list[tuple[types.Rollout, metrics.Outcomes]]:
    """Outcomes-only replays (``record=False``) of each of ``algorithms`` against ``inp``,
    in one rollout of the episodes once per algorithm (``types.DecideEach``; its crossing and
    parameters :func:`batch_setting`'s for those rows): each one's rollout and outcomes are
    those :func:`replay_batch` gives it, bit for bit (the reactive driver's seed is its
    episode's, whatever the batch)."""
    n, k = inp.n, len(algorithms)
    every = inp.take(np.tile(np.arange(n), k))
    av = types.DecideEach(np.repeat(np.asarray(algorithms), n))
    r, out, _ = _rollout(every, av, hv_mode, batch_setting(every, params), False, extend_s)
    parts = [slice(i * n, (i + 1) * n) for i in range(k)]
    return [(batch.take(r, rows), out.take(rows)) for rows in parts]


def _rollout(
    inp: inputs.LoggedEpisodes,
    av: types.Decide | types.DecideEach,
    hv_mode: str,
    setting: tuple[geometry.Crossing, Params],
    record: bool,
    extend_s: float | None,
) -> tuple[types.Rollout, metrics.Outcomes, geometry.Crossing]:
    """:func:`replay_batch` with the AV's policy given."""
    crossing, params = setting
    if hv_mode in closedloop.DRIVER_MODES:
        seeds = np.array([_seed(e) for e in inp.episode_id], dtype=np.int64)
        return closedloop.replay(inp, av, hv_mode, seeds, setting, record)
    logged_av, logged_hv = inp.logs
    start = types.Start(
        av_s=logged_av.s[:, 0],
        av_v=logged_av.v[:, 0],
        av_a=logged_av.a[:, 0],
        hv_s=logged_hv.s[:, 0],
        hv_v=logged_hv.v[:, 0],
        hv_a=logged_hv.a[:, 0],
        speed_limit_kmh=inp.speed_limit_kmh,
        switched_on=np.ones(inp.n, dtype=bool),
    )
    hv: types.TruckSource
    if hv_mode == "log":
        hv = types.LogTruck(inp.truck(extend_steps(params, extend_s), params.scenario.dt))
        options = types.Options(record=record, av_reference=logged_av)
    else:
        raise ValueError(f"unknown hv mode {hv_mode!r} (expected log or reactive)")
    r = rollout.rollout(crossing, start, av=av, hv=hv, params=params, options=options)
    return r, metrics.compute(r, crossing, params, inp.speed_limit_kmh), crossing


def extend_steps(params: Params, extend_s: float | None = None) -> int:
    """The steps of ``extend_s`` (default :data:`EXTEND_S`) on the parameters' step grid."""
    return round((EXTEND_S if extend_s is None else extend_s) / params.scenario.dt)


def _replay_chunk(
    args: tuple[
        inputs.LoggedEpisodes, Sequence[str], Sequence[str], Params, bool, float, np.ndarray
    ],
) -> ChunkResult:
    """The :data:`ChunkResult` of one batch of episodes (each group's logs padded when it
    first runs), each row's ``_pos`` its episode's position in the whole inputs
    (``positions``)."""
    episodes, algorithms, hv_modes, params, samples, extend_s, positions = args
    job = (params, samples, extend_s)
    phash = paramfile.params_hash(params)
    frames = []
    sample_frames = []
    groups = batching.groups(episodes.group_keys())
    # Each group's episodes, crossing and parameters, once for all algorithms and HV modes.
    subs = [episodes if idx.size == episodes.n else episodes.take(idx) for idx in groups]
    settings = [batch_setting(sub, params) for sub in subs]
    seconds: dict[str, float] = {}
    for mode in hv_modes:
        for idx, sub, setting in zip(groups, subs, settings, strict=True):
            pos = positions[idx]
            for alg, r, out, spent in _group_replays(sub, algorithms, mode, job, setting):
                t0 = time.perf_counter()
                table = pl.DataFrame(rows.replays(sub, alg, mode, r, out, setting[0], phash))
                frames.append(table.with_columns(_pos=pl.Series(pos, dtype=pl.Int64)))
                if samples:
                    steps = rows.replay_samples(sub, alg, mode, r, setting[0], setting[1])
                    at = pos[np.nonzero(r.valid)[0]]
                    sample_frames.append(steps.with_columns(_pos=pl.Series(at, dtype=pl.Int64)))
                key = f"{alg}/{mode}"
                seconds[key] = seconds.get(key, 0.0) + spent + time.perf_counter() - t0
    table = pl.concat(frames, how="vertical_relaxed")
    steps_table = pl.concat(sample_frames, how="vertical_relaxed") if samples else None
    return table, steps_table, seconds


def _group_replays(
    sub: inputs.LoggedEpisodes,
    algorithms: Sequence[str],
    mode: str,
    job: tuple[Params, bool, float],
    setting: tuple[geometry.Crossing, Params],
) -> Iterator[tuple[str, types.Rollout, metrics.Outcomes, float]]:
    """Each algorithm's replays of one group of a batch against ``mode``: ``(algorithm,
    rollout, outcomes, seconds)``. Outcomes only (no ``samples``) of a small batch: all
    algorithms in one rollout (:func:`replay_each`), its time counted in equal shares."""
    params, samples, extend_s = job
    if not samples and len(algorithms) > 1 and sub.n * len(algorithms) <= EACH_MAX_EPISODES:
        t0 = time.perf_counter()
        each = replay_each(sub, algorithms, mode, params, extend_s=extend_s)
        share = (time.perf_counter() - t0) / len(algorithms)
        for alg, (r, out) in zip(algorithms, each, strict=True):
            yield alg, r, out, share
        return
    for alg in algorithms:
        t0 = time.perf_counter()
        r, out, _ = replay_batch(
            sub, alg, mode, params, record=samples, setting=setting, extend_s=extend_s
        )
        yield alg, r, out, time.perf_counter() - t0


def _warm() -> None:
    """A no-op run in each worker as the pool starts: importing this module is the work."""


def _one_of(names: Sequence[str]) -> str:
    return f"{', '.join(names[:-1])} or {names[-1]}"


def _check(algorithms: Sequence[str], hv_modes: Sequence[str], shard: tuple[int, int]) -> None:
    for a in algorithms:
        if a not in vocabulary.ALGORITHMS:
            raise ValueError(f"unknown algorithm {a!r} (expected {_one_of(vocabulary.ALGORITHMS)})")
    for m in hv_modes:
        if m not in vocabulary.REPLAY_HV_MODES:
            expected = _one_of(vocabulary.REPLAY_HV_MODES)
            raise ValueError(f"unknown hv mode {m!r} (expected {expected})")
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {i}/{n} is not valid (need 0 <= I < N)")


def _run_batches(
    episodes: inputs.LoggedEpisodes,
    job: Job,
    ranges: list[tuple[int, int]],
    order: np.ndarray,
    pool: ProcessPoolExecutor | None,
    done_inputs: Callable[[int], None],
) -> Iterator[ChunkResult]:
    """The results of the batches ``ranges`` of the episodes in ``order``, run here or in
    ``pool``, as they come; ``job``: ``(algorithms, hv_modes, params, samples)``;
    ``done_inputs(k)`` after each batch of ``k`` inputs."""
    # Each batch is padded when it runs; workers get their episodes' own steps.
    jobs = (
        (
            episodes.subset(order[a:b]) if pool is not None else episodes.take(order[a:b]),
            *job,
            order[a:b],
        )
        for a, b in ranges
    )
    done = pool.map(_replay_chunk, jobs) if pool is not None else map(_replay_chunk, jobs)
    for (a, b), res in zip(ranges, done, strict=True):
        yield res
        done_inputs(b - a)


@dataclass
class _Tally:
    """What the summary says, counted as the rows go to the store."""

    inputs: int = 0
    replays: int = 0
    invalid: int = 0
    extrapolated: int = 0
    fidelity_max_m: float = float("nan")
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)

    def add(self, table: pl.DataFrame, seconds: dict[str, float]) -> None:
        self.replays += table.height
        self.invalid += int((table["invalid_reason"] != "").sum())
        self.extrapolated += int((table["extrapolated_s"] > 0).sum())
        fid = table["fidelity_m"].drop_nans().drop_nulls()
        if fid.len():
            top = float(fid.max())  # type: ignore[arg-type]
            self.fidelity_max_m = (
                top if np.isnan(self.fidelity_max_m) else max(self.fidelity_max_m, top)
            )
        for key, x in seconds.items():
            self.seconds[key] = self.seconds.get(key, 0.0) + x


def _store_rows(w: PartWriter, result: ChunkResult, offset: int, tally: _Tally) -> None:
    """One batch's rows into the part being written, each with its place in the stored
    order (its input's position: ``offset`` + its position in its group)."""
    table, steps, seconds = result
    table, own = rows.split_drivers(table)
    tally.add(table, seconds)
    for name, frame, per_step in (
        ("replays", table, False),
        ("replay_samples", steps, True),
        ("replay_drivers", own, False),
    ):
        if frame is None or frame.height == 0:
            continue
        frame = frame.with_columns(pl.col("_pos") + offset)
        order = batching.order_keys(frame, per_step)
        frame = frame.drop("_pos")
        # In slices of about the writer's buffer, so that no Delta append is larger (but
        # not of a few rows each: every append is a commit).
        n = max(MIN_SLICE_ROWS, int(FLUSH_BYTES * frame.height / max(frame.estimated_size(), 1)))
        for a in range(0, frame.height, n):
            w.append(name, frame.slice(a, n), order=order.slice(a, n))


def _replay_groups(
    snap: Snapshot,
    groups: list[list[str]],
    shard: tuple[int, int],
    job: Job,
    plan: Callable[[np.ndarray], list[tuple[int, int]]],
    pool: ProcessPoolExecutor | None,
    w: PartWriter,
    progress: Callable[[str, int, int], None] | None,
) -> _Tally:
    """Every episode group of the shard (``groups``: :func:`inputs.episode_groups` of
    ``snap``) loaded, replayed and handed to the part writer ``w`` in turn, so that memory
    holds one group's logs and rows (and the writer's buffers), whatever the size of the
    shard."""
    params = job[2]
    total = sum(len(g) for g in groups)
    tally = _Tally()
    n_done = 0

    def done_inputs(k: int) -> None:
        nonlocal n_done
        n_done += k
        if progress:  # in episodes: a run of few batches would show only 1/1
            progress("replay", min(n_done, total), total)

    for group in groups:
        episodes = inputs.load_group(snap, params, shard, group, LOAD_EPISODES, job[1])
        # A batch runs until its longest episode is done, so batches hold episodes of
        # similar logged length (a stable sort), each padded to its own longest; every
        # row's position says where it goes in the stored order.
        order = np.argsort(episodes.length, kind="stable")
        # Against the logged truck a replay may run on past the log (its extension): a
        # batch's steps are its longest log's and the extension.
        steps = episodes.length[order] + (extend_steps(params, job[4]) if "log" in job[1] else 0)
        batches = _run_batches(episodes, job, plan(steps), order, pool, done_inputs)
        for result in batches:
            _store_rows(w, result, tally.inputs, tally)
        tally.inputs += episodes.n
        del episodes, batches  # before the next group is loaded, not after
        # The group's rows go to the store now, while its logs are freed: a Delta append
        # takes a few times the memory of its rows, and the rows of every group together
        # grow with the shard.
        w.flush()
    if progress and n_done < total:  # episodes without samples replay nothing
        progress("replay", total, total)
    return tally


def group_episodes(memory_gb: float = MEMORY_GB) -> int:
    """The episodes a replay holds at a time within ``memory_gb`` GB (see
    :data:`BASE_MB`, :data:`EPISODE_MB`); ``ValueError`` when the budget does not hold
    :data:`MIN_GROUP_EPISODES`."""
    n = int((memory_gb * 1024.0 - BASE_MB) // EPISODE_MB)
    if not math.isfinite(memory_gb) or n < MIN_GROUP_EPISODES:
        least = (BASE_MB + MIN_GROUP_EPISODES * EPISODE_MB) / 1024.0
        raise ValueError(
            f"a memory budget of {memory_gb:g} GB (--memory-gb) is too small for a replay: "
            "it needs at least "
            f"{math.ceil(least * 100) / 100:g} GB ({BASE_MB:.0f} MB whatever the group, "
            f"{EPISODE_MB:g} MB per episode of a group of {MIN_GROUP_EPISODES} or more)"
        )
    return n


def replay(
    store_dir: Path | str,
    *,
    algorithms: Sequence[str] = vocabulary.ALGORITHMS,
    hv_modes: Sequence[str] | None = None,
    params: Params | None = None,
    shard: tuple[int, int] = (0, 1),
    workers: int = 1,
    chunk: int = 8000,
    samples: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    max_cells: int = 12_000_000,
    memory_gb: float = MEMORY_GB,
) -> ReplaySummary:
    """Replay every effective episode of the store (this shard) and store the results in
    the ``replays`` table (part ``replay:<i>/<n>``; other shardings' parts are removed
    when it is committed; shards of one sharding write different parts, so they may run
    at once).

    Rollouts are outcomes only (no per-step arrays) unless ``samples``: then the per-step
    arrays of every replay go into ``replay_samples`` too.

    The shard's episodes are loaded in groups (as many as ``memory_gb`` GB hold:
    :func:`group_episodes`; ``--samples`` adds its per-step rows) and run in batches
    (:func:`batching.plan`) of at most ``chunk`` episodes and ``max_cells`` padded
    episode-steps (12 M: about 600 MB of logged inputs; 1/:data:`SAMPLES_CELLS` of that
    with ``samples``, whose rows are per step), at least one per worker; ``hv_modes``
    (default: ``log``, ``reactive`` and the drivers the store holds, ``identified`` and
    ``true``: :func:`closedloop.store_modes`); each group's rows
    go into the part once the group is done (or sooner, at the writer's byte bound), each
    with its place in the stored order. The grouping and batching change no result
    (tested).

    ``params``: the parameter set (default: the store's recorded set,
    :func:`scpipeline.replay.paramset.choose`; the summary says which); the part's entry
    records it whole (``params_toml``); each row the write of the log part it read
    (``log_txn``).
    """
    group = group_episodes(memory_gb)
    store = Store(store_dir)
    hv_modes = closedloop.store_modes(store.tables()) if hv_modes is None else hv_modes
    _check(algorithms, hv_modes, shard)
    i, n = shard
    snap = store.snapshot()  # the replay reads one state of the store throughout
    if params is None:
        chosen = paramset.choose(snap)
        params, said = chosen.params, chosen.said
    else:
        said = f"parameters: as given; hash {paramfile.params_hash(params)}"
    groups = inputs.episode_groups(snap, shard, group)
    # Worker processes pay off on large shards only (a spawned worker takes a second or
    # two to start); they start while this process reads the logs.
    big = sum(len(g) for g in groups) >= POOL_MIN_EPISODES
    pool = process_pool(workers) if workers > 1 and big else None
    phash = paramfile.params_hash(params)
    try:
        for _ in range(workers if pool is not None else 0):
            pool.submit(_warm)  # type: ignore[union-attr]
        cells = max_cells // SAMPLES_CELLS if samples else max_cells
        n_batch = workers if pool is not None else 1

        def plan(lengths: np.ndarray) -> list[tuple[int, int]]:
            return batching.plan(lengths, chunk, n_batch, cells)

        job: Job = (tuple(algorithms), tuple(hv_modes), params, samples, EXTEND_S)
        with store.part_writer(f"replay:{i}/{n}", flush_bytes=FLUSH_BYTES) as w:
            tally = _replay_groups(snap, groups, shard, job, plan, pool, w, progress)
            for key in list(store.parts()):
                if key.startswith("replay:") and not key.endswith(f"/{n}"):
                    store.remove_part(key, missing_ok=True)
            entry = {
                "kind": "replay",
                "params_hash": phash,
                "params_toml": paramfile.dumps(params, comments=False),
                "extend_s": job[4],
                "version": __version__,
            }
            w.set_entry({**entry, "episodes": tally.inputs})
    finally:
        if pool is not None:
            pool.shutdown()
    return ReplaySummary(
        episodes=tally.inputs,
        replays=tally.replays,
        invalid=tally.invalid,
        fidelity_max_m=tally.fidelity_max_m,
        params_hash=phash,
        shard=shard,
        params_said=said,
        extrapolated=tally.extrapolated,
        seconds={
            f"{a}/{m}": tally.seconds.get(f"{a}/{m}", 0.0) for a in algorithms for m in hv_modes
        },
    )
