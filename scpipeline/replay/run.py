"""Running replays: one batch in the core (:func:`replay_batch`), and every effective
episode of a store, in batches, possibly in worker processes, into the store
(:func:`replay`, ``scpipe replay``)."""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Callable, Sequence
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
from scpipeline.core import driver, geometry, metrics, realdata, rollout
from scpipeline.core.params import Params
from scpipeline.replay import batching, inputs, rows
from scpipeline.store import Store

__all__ = [
    "POOL_MIN_EPISODES",
    "REACTIVE_TRAITS",
    "ReplaySummary",
    "batch_setting",
    "replay",
    "replay_batch",
]

REACTIVE_TRAITS = "v_des = mean logged truck speed spawn->switch-on; other traits mid-range"

#: Effective episodes (per shard) from which ``replay(workers=N > 1)`` uses worker processes.
POOL_MIN_EPISODES = 1000

#: What a batch gives back: ``(replays rows, replay_samples rows or None, seconds per
#: "algorithm/mode")``, the rows with their episode's position in the inputs (``_pos``).
ChunkResult = tuple[pl.DataFrame, pl.DataFrame | None, dict[str, float]]


@dataclass(frozen=True)
class ReplaySummary:
    episodes: int
    replays: int
    invalid: int
    fidelity_max_m: float
    params_hash: str
    shard: tuple[int, int]
    #: Time spent in each "algorithm/mode" (rollouts, metrics and rows, summed over the
    #: chunks, in whichever process ran them), s; for benchmarks, not in :meth:`to_dict`
    #: (whose output is the same for the same inputs).
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "replays": self.replays,
            "invalid": self.invalid,
            "fidelity_max_m": self.fidelity_max_m,
            "params_hash": self.params_hash,
            "shard": list(self.shard),
        }


def _seed(episode_id: str) -> int:
    """The reactive driver's random seed of an episode (from its id alone)."""
    return int.from_bytes(hashlib.sha256(episode_id.encode()).digest()[:8], "little") >> 1


def batch_setting(inp: inputs.ReplayInputs, params: Params) -> tuple[geometry.Crossing, Params]:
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
    inp: inputs.ReplayInputs,
    algorithm: str,
    hv_mode: str,
    params: Params,
    *,
    record: bool = True,
    setting: tuple[geometry.Crossing, Params] | None = None,
) -> tuple[rollout.Rollout, metrics.Outcomes, geometry.Crossing]:
    """One batched rollout of ``algorithm`` against the logged episodes ``inp``.

    The AV starts from the logged AV state at switch-on; the truck follows its log
    (``hv_mode="log"``) or is the reactive driver (docs/model.md section 8) with the traits
    of :data:`REACTIVE_TRAITS`, seeded from the episode id.

    ``record=False``: outcomes only (no per-step arrays; see ``rollout(record=False)``).
    With ``hv_mode="log"`` the rollout tracks its deviation from the logged AV
    (``Rollout.av_deviation_m``, the fidelity of a self-replay).

    Real-data rows (their own Crossing) must share one :meth:`ReplayInputs.group_keys` key
    (``replay`` groups them): their params get the HV's cab and the real-data post-end time.
    ``setting``: :func:`batch_setting` of ``inp``, if the caller has it already.
    """
    n = inp.n
    crossing, params = setting if setting is not None else batch_setting(inp, params)
    start = rollout.Start(
        av_s=inp.av_s[:, 0],
        av_v=inp.av_v[:, 0],
        av_a=inp.av_a[:, 0],
        hv_s=inp.hv_s[:, 0],
        hv_v=inp.hv_v[:, 0],
        hv_a=inp.hv_a[:, 0],
        speed_limit_kmh=inp.speed_limit_kmh,
        switched_on=np.ones(n, dtype=bool),
    )
    hv_log = rollout.Trajectory(inp.hv_s, inp.hv_v, inp.hv_a, inp.valid)
    traits = driver.default_traits(inp.v_des, params.driver)
    seeds = np.array([_seed(e) for e in inp.episode_id], dtype=np.int64)
    r = rollout.rollout(
        crossing,
        start,
        algorithm=algorithm,
        hv_mode=hv_mode,
        params=params,
        hv_log=hv_log if hv_mode == "log" else None,
        traits=traits,
        seeds=seeds,
        record=record,
        av_reference=rollout.Trajectory(inp.av_s, inp.av_v, inp.av_a, inp.valid)
        if hv_mode == "log"
        else None,
    )
    return r, metrics.compute(r, crossing, params, inp.speed_limit_kmh), crossing


def _replay_chunk(
    args: tuple[inputs.LoggedEpisodes, Sequence[str], Sequence[str], Params, bool, np.ndarray],
) -> ChunkResult:
    """The :data:`ChunkResult` of one batch of episodes (padded here), each row's ``_pos``
    its episode's position in the whole inputs (``positions``)."""
    episodes, algorithms, hv_modes, params, samples, positions = args
    inp = episodes.take(np.arange(episodes.n))
    phash = paramfile.params_hash(params)
    frames = []
    sample_frames = []
    groups = batching.groups(inp.group_keys())
    # Each group's inputs, crossing and parameters, once for all algorithms and HV modes.
    subs = [inp if idx.size == inp.n else inp.take(idx) for idx in groups]
    settings = [batch_setting(sub, params) for sub in subs]
    seconds: dict[str, float] = {}
    for alg in algorithms:
        for mode in hv_modes:
            t0 = time.perf_counter()
            for idx, sub, setting in zip(groups, subs, settings, strict=True):
                r, out, crossing = replay_batch(
                    sub, alg, mode, params, record=samples, setting=setting
                )
                pos = positions[idx]
                table = pl.DataFrame(rows.replays(sub, alg, mode, r, out, crossing, phash))
                frames.append(table.with_columns(_pos=pl.Series(pos, dtype=pl.Int64)))
                if samples:
                    steps = rows.replay_samples(sub, alg, mode, r, crossing, setting[1])
                    at = pos[np.nonzero(r.valid)[0]]
                    sample_frames.append(steps.with_columns(_pos=pl.Series(at, dtype=pl.Int64)))
            seconds[f"{alg}/{mode}"] = time.perf_counter() - t0
    table = pl.concat(frames, how="vertical_relaxed")
    steps_table = pl.concat(sample_frames, how="vertical_relaxed") if samples else None
    return table, steps_table, seconds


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


def _effective_episodes(store: Store) -> int:
    """The store's episodes that are not failed (all shards)."""
    eps = store.read("episodes")
    failed = int(eps["failed"].fill_null(False).sum()) if "failed" in eps.columns else 0
    return eps.height - failed


def _run_batches(
    episodes: inputs.LoggedEpisodes,
    job: tuple[tuple[str, ...], tuple[str, ...], Params, bool],
    ranges: list[tuple[int, int]],
    order: np.ndarray,
    pool: ProcessPoolExecutor | None,
    progress: Callable[[str, int, int], None] | None,
) -> list[ChunkResult]:
    """The results of the batches ``ranges`` of the episodes in ``order``, here or in
    ``pool``; ``job``: ``(algorithms, hv_modes, params, samples)``."""
    # Each batch is padded when it runs; workers get their episodes' own steps.
    jobs = (
        (
            episodes.subset(order[a:b]) if pool is not None else episodes.select(order[a:b]),
            *job,
            order[a:b],
        )
        for a, b in ranges
    )
    done = pool.map(_replay_chunk, jobs) if pool is not None else map(_replay_chunk, jobs)
    results: list[ChunkResult] = []
    for k, res in enumerate(done, start=1):
        results.append(res)
        if progress:
            progress("replay", k, len(ranges))
    return results


def _tables(results: list[ChunkResult], samples: bool) -> dict[str, pl.DataFrame]:
    """The ``replays`` (and with ``samples`` the ``replay_samples``) table of all batches,
    in the order of the inputs."""
    frames = [t for t, _, _ in results]
    table = pl.concat(frames, how="vertical_relaxed") if frames else pl.DataFrame()
    if table.height:
        table = batching.input_order(table)
    out = {"replays": table}
    if samples:
        parts = [s for _, s, _ in results if s is not None]
        samples_table = pl.concat(parts, how="vertical_relaxed") if parts else pl.DataFrame()
        if samples_table.height:
            samples_table = batching.input_order(samples_table)
        out["replay_samples"] = samples_table
    return out


def _write(
    store: Store, shard: tuple[int, int], out: dict[str, pl.DataFrame], phash: str, n_eps: int
) -> None:
    """Store the shard's tables as part ``replay:<i>/<n>``; other shardings' parts go."""
    i, n = shard
    with store.lock("replay"):
        for key in list(store.parts()):
            if key.startswith("replay:") and not key.endswith(f"/{n}"):
                store.remove_part(key)
        store.write_part(
            f"replay:{i}/{n}",
            out,
            {"kind": "replay", "params_hash": phash, "version": __version__, "episodes": n_eps},
        )


def replay(
    store_dir: Path,
    *,
    algorithms: Sequence[str] = vocabulary.ALGORITHMS,
    hv_modes: Sequence[str] = vocabulary.REPLAY_HV_MODES,
    params: Params | None = None,
    shard: tuple[int, int] = (0, 1),
    workers: int = 1,
    chunk: int = 8000,
    samples: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    max_cells: int = 12_000_000,
) -> ReplaySummary:
    """Replay every effective episode of the store (this shard) and store the results in
    the ``replays`` table (part ``replay:<i>/<n>``; other shardings' parts are removed).

    Rollouts are outcomes only (no per-step arrays) unless ``samples``: then the per-step
    arrays of every replay go into ``replay_samples`` too.

    Episodes run in batches (:func:`batching.plan`) of at most ``chunk`` episodes and
    ``max_cells`` padded episode-steps (12 M: about 600 MB of logged inputs; a quarter of
    that with ``samples``, whose records hold more per step), at least one per worker.
    The batching changes no result (tested)."""
    params = params or Params()
    _check(algorithms, hv_modes, shard)
    store = Store(store_dir)
    # Worker processes pay off on large stores only (a spawned worker takes a second or
    # two to start); they start while this process reads the logs.
    big = _effective_episodes(store) >= POOL_MIN_EPISODES * shard[1]
    pool = process_pool(workers) if workers > 1 and big else None
    try:
        for _ in range(workers if pool is not None else 0):
            pool.submit(_warm)  # type: ignore[union-attr]
        episodes = inputs.load_episodes(store, params, shard)
        # A batch runs until its longest episode is done, so batches hold episodes of
        # similar logged length (a stable sort), each padded to its own longest; the rows
        # are put back in episode order afterwards.
        order = np.argsort(episodes.length, kind="stable")
        cells = max_cells // 4 if samples else max_cells
        ranges = batching.plan(
            episodes.length[order], chunk, workers if pool is not None else 1, cells
        )
        job = (tuple(algorithms), tuple(hv_modes), params, samples)
        results = _run_batches(episodes, job, ranges, order, pool, progress)
    finally:
        if pool is not None:
            pool.shutdown()
    phash = paramfile.params_hash(params)
    seconds = {f"{a}/{m}": 0.0 for a in algorithms for m in hv_modes}
    for _, _, sec in results:
        for key, x in sec.items():
            seconds[key] += x
    out = _tables(results, samples)
    _write(store, shard, out, phash, episodes.n)
    table = out["replays"]
    fid = table["fidelity_m"].drop_nans().drop_nulls() if table.height else pl.Series([])
    invalid = int((table["invalid_reason"] != "").sum()) if table.height else 0
    return ReplaySummary(
        episodes=episodes.n,
        replays=table.height,
        invalid=invalid,
        fidelity_max_m=float(fid.max()) if fid.len() else float("nan"),  # type: ignore[arg-type]
        params_hash=phash,
        shard=shard,
        seconds=seconds,
    )
