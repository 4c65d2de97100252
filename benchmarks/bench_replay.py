"""Throughput of `scpipe replay`: episode-replays per second, batched vs one at a time.

    python benchmarks/bench_replay.py [--workdir /tmp/scpipe-bench-replay] [--episodes 16000]
        [--store DIR] [--shard I/N] [--one 50] [--repeat 3] [--workers 1,2] [--per-call]
        [--algorithms sc,nosc,rss] [--hv-modes log,reactive]

The store (``--episodes`` simulated episodes, built once by ``_store_fixture.build_store`` and
cached under ``--workdir``; the default gives over 10,000 effective episodes, since episodes
whose truck overspeeds are ``failed`` and not replayed; or ``--store``, any store, e.g. one
of ``bench_scale.py``'s of 10^4 and 10^5 episodes) is replayed (``--shard``: one shard of
it; then also the share of the sample rows the shard reads, and ``scpipe replay --shard``
in its own process: wall time and peak RSS):

(a) the command: one ``replay(store)`` over every algorithm and HV mode, as ``scpipe
    replay`` runs (the logs are read once for all six), for each ``--workers``; its wall
    time is shared out among the algorithm x HV mode pairs in proportion to the time each
    spent in its chunks (``ReplaySummary.seconds``), giving each pair's replays/s (a small
    batch runs every algorithm in one rollout, ``run.replay_each``, whose time counts in
    equal shares: its algorithms' rates are then alike by construction);
(b) with ``--per-call``: ``replay(store, algorithms=(a,), hv_modes=(m,))`` alone per pair,
    end to end (each call reads the logs again), with the time split by wrapping
    ``load_episodes``, ``rollout.rollout``, ``metrics.compute``, ``rows.replays`` and
    ``Store.write_part`` (one process);
(c) one at a time: ``replay_batch`` + row building on batches of ONE episode for ``--one``
    episodes spread over the store, extrapolated to replays per second.

Also: ``load_episodes`` alone (best of ``--repeat``), the episode-steps the replays take
(the work a replay cannot avoid), and the fixture check (replaying the logged algorithm
with hv ``log`` reproduces the logged AV: ``fidelity_m`` < 1e-6). Wall and process CPU
times are reported, with the load average: the machine may be shared.
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import os
import platform
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _store_fixture

from scpipeline.common import paramfile
from scpipeline.contract import vocabulary
from scpipeline.core import metrics, rollout
from scpipeline.core.params import Params
from scpipeline.replay import inputs, rows, run
from scpipeline.store import Store

TARGET_RATE = 10_000.0
TARGET_RATIO = 100.0
FIDELITY_M = 1e-6


class Timers:
    """Accumulated wall time per wrapped function."""

    def __init__(self) -> None:
        self.t: defaultdict[str, float] = defaultdict(float)

    def wrap(self, key: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.t[key] += time.perf_counter() - t0

        return timed


@contextlib.contextmanager
def instrumented(timers: Timers, workers: int) -> Iterator[None]:
    """Time the stages of ``replay`` (patched module attributes, restored afterwards); with
    worker processes only the stages of this process (load, write)."""
    targets: list[tuple[Any, str, str]] = [
        (inputs, "load_episodes", "load"),
        (Store, "write_part", "write"),
    ]
    if workers == 1:
        targets += [
            (run, "_replay_chunk", "chunk"),
            (rollout, "rollout", "rollout"),
            (metrics, "compute", "metrics"),
            (rows, "replays", "rows"),
        ]
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in targets]
    try:
        for obj, name, key in targets:
            setattr(obj, name, timers.wrap(key, getattr(obj, name)))
        yield
    finally:
        for obj, name, fn in saved:
            setattr(obj, name, fn)


def batched(
    root: Path,
    alg: str,
    mode: str,
    params: Params,
    chunk: int,
    workers: int,
    shard: tuple[int, int] = (0, 1),
) -> tuple[run.ReplaySummary, dict[str, float]]:
    """One end-to-end ``replay`` call and its time split (s; with workers, the stages run
    in the worker processes and only load, write and the total are timed here)."""
    timers = Timers()
    c0, w0 = time.process_time(), time.perf_counter()
    with instrumented(timers, workers):
        summary = run.replay(
            root,
            algorithms=(alg,),
            hv_modes=(mode,),
            params=params,
            chunk=chunk,
            workers=workers,
            shard=shard,
        )
    t = {k: timers.t.get(k, 0.0) for k in ("load", "chunk", "rollout", "metrics", "rows", "write")}
    t["total"] = time.perf_counter() - w0
    t["cpu"] = time.process_time() - c0
    return summary, t


def one_at_a_time(
    episodes: inputs.LoggedEpisodes, alg: str, mode: str, params: Params, picks: np.ndarray
) -> tuple[float, float]:
    """(replays/s wall, replays/s CPU) of ``replay_batch`` + rows on batches of one,
    outcomes only as the command runs them."""
    phash = paramfile.params_hash(params)

    def replay_one(i: int) -> None:
        one = episodes.take(np.array([i]))
        r, out, crossing = run.replay_batch(one, alg, mode, params, record=False)
        pl.DataFrame(rows.replays(one, alg, mode, r, out, crossing, phash))

    replay_one(int(picks[0]))  # warm-up
    c0, w0 = time.process_time(), time.perf_counter()
    for i in picks:
        replay_one(int(i))
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return picks.size / wall, picks.size / cpu


def best_of(n: int, fn: Callable[[], Any]) -> tuple[float, Any]:
    best, result = np.inf, None
    for _ in range(n):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def command(
    root: Path,
    algorithms: list[str],
    modes: list[str],
    params: Params,
    chunk: int,
    workers: int,
    shard: tuple[int, int] = (0, 1),
) -> tuple[run.ReplaySummary, float, float]:
    """One ``replay(store)`` over all pairs, as ``scpipe replay`` runs: (summary, wall s,
    CPU s of this process)."""
    c0, w0 = time.process_time(), time.perf_counter()
    summary = run.replay(
        root,
        algorithms=algorithms,
        hv_modes=modes,
        params=params,
        chunk=chunk,
        workers=workers,
        shard=shard,
    )
    return summary, time.perf_counter() - w0, time.process_time() - c0


def arguments() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/scpipe-bench-replay"))
    ap.add_argument("--episodes", type=int, default=16_000, help="simulated episodes in store")
    ap.add_argument("--store", type=Path, help="replay this store instead of the fixture")
    ap.add_argument("--shard", default="0/1", help="replay this share I/N of the episodes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--one", type=int, default=50, help="episodes replayed one at a time")
    ap.add_argument("--repeat", type=int, default=3, help="best of N for load_episodes")
    default_chunk = inspect.signature(run.replay).parameters["chunk"].default
    ap.add_argument(
        "--chunk", type=int, default=default_chunk, help="replay's chunk (most episodes a batch)"
    )
    ap.add_argument("--workers", default="1,2", help="comma-separated worker processes")
    ap.add_argument("--per-call", action="store_true", help="also one replay() per pair")
    ap.add_argument("--algorithms", default=",".join(vocabulary.ALGORITHMS))
    ap.add_argument("--hv-modes", default=",".join(vocabulary.REPLAY_HV_MODES))
    ap.add_argument("--json", type=Path, help="also write the figures as JSON here")
    return ap.parse_args()


def fixture(args: argparse.Namespace) -> tuple[Path, dict[str, Any]]:
    """The benchmark store (built or cached, or ``--store``) and how it was built; prints a
    line on it."""
    if args.store is not None:
        if not Store.exists(args.store):
            raise SystemExit(f"bench_replay: no store at {args.store}")
        n = Store(args.store).read("episodes", columns=["episode_id"]).height
        print(f"store: {args.store} ({n} episodes; given, not built here)")
        return args.store, {"spec": {"core": _store_fixture.core_fingerprint()}}
    t0 = time.perf_counter()
    root = _store_fixture.build_store(args.workdir, args.episodes, args.seed)
    built = json.loads((root.parent / f"{root.name}.json").read_text())
    t_built = time.perf_counter() - t0
    eps = Store(root).read("episodes")
    print(
        f"store: {root} ({eps.height} simulated episodes, {built['samples']} samples; "
        f"built in {built['build_s']:.0f} s ({'cached' if t_built < 1 else 'now'}); "
        f"core {built['spec']['core']})"
    )
    return root, built


def command_run(
    root: Path,
    n_episodes: int,
    algorithms: list[str],
    modes: list[str],
    params: Params,
    chunk: int,
    workers: int,
    one: dict[str, tuple[float, float]],
    shard: tuple[int, int] = (0, 1),
) -> dict[str, Any]:
    """One ``replay(store)`` over all pairs with ``workers``: its figures, printed beside
    the one-at-a-time rates ``one``."""
    pairs = [f"{a}/{m}" for a in algorithms for m in modes]
    summary, wall, cpu = command(root, algorithms, modes, params, chunk, workers, shard)
    rep = Store(root).read("replays")
    own = rep.filter(
        (pl.col("logged_algorithm") == pl.col("algorithm")) & (pl.col("hv_mode") == "log")
    )["fidelity_m"]
    fid = float(own.max()) if own.len() else float("nan")  # type: ignore[arg-type]
    busy = sum(summary.seconds.values())
    per_pair = {
        key: n_episodes / (wall * summary.seconds[key] / busy) if busy else float("nan")
        for key in pairs
    }
    print(
        f"\nreplay(store) with workers={workers}, chunk={chunk}: {summary.replays:,} "
        f"replays ({summary.invalid} flagged invalid) in {wall:.1f} s wall = "
        f"{summary.replays / wall:,.0f} replays/s; chunks busy {busy:.1f} s; "
        f"load {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    print(f"  {'pair':14s} {'busy s':>7s} {'rep/s':>8s} {'1-by-1':>8s} {'ratio':>7s}")
    for key in pairs:
        print(
            f"  {key:14s} {summary.seconds[key]:7.2f} {per_pair[key]:8,.0f} "
            f"{one[key][0]:8,.1f} {per_pair[key] / one[key][0]:7.1f}"
        )
    return {
        "workers": workers,
        "replays": summary.replays,
        "invalid": summary.invalid,
        "wall_s": wall,
        "cpu_s": cpu,
        "rate": summary.replays / wall,
        "busy_s": busy,
        "seconds": summary.seconds,
        "per_pair": per_pair,
        "fidelity_max_m": fid,
        "load": os.getloadavg()[0],
    }


def per_call_runs(
    root: Path,
    algorithms: list[str],
    modes: list[str],
    params: Params,
    chunk: int,
    shard: tuple[int, int] = (0, 1),
) -> list[dict[str, Any]]:
    """``replay(store, algorithms=(a,), hv_modes=(m,))`` alone per pair, with its time split."""
    calls: list[dict[str, Any]] = []
    print("\nreplay(store, algorithms=(a,), hv_modes=(m,)) alone, end to end (1 process):")
    head = f"  {'pair':14s} {'rep/s':>7s} {'load':>5s} {'roll':>6s} {'metric':>6s}"
    print(f"{head} {'rows':>5s} {'write':>5s} {'other':>5s}")
    for alg in algorithms:
        for mode in modes:
            summary, t = batched(root, alg, mode, params, chunk, 1, shard)
            other = t["total"] - t["load"] - t["rollout"] - t["metrics"]
            other -= t["rows"] + t["write"]
            calls.append({"pair": f"{alg}/{mode}", "replays": summary.replays, **t})
            print(
                f"  {alg + '/' + mode:14s} {summary.replays / t['total']:7,.0f} "
                f"{t['load']:5.2f} {t['rollout']:6.2f} {t['metrics']:6.2f} "
                f"{t['rows']:5.2f} {t['write']:5.2f} {other:5.2f}",
                flush=True,
            )
    return calls


def verdict(
    runs: list[dict[str, Any]],
    one: dict[str, tuple[float, float]],
    pairs: list[str],
    built: dict[str, Any],
    n_one: int,
) -> None:
    """Print how the figures compare with the targets, and the fixture check."""
    print()
    print(
        "rep/s of a pair: its replays over its share of the command's wall time (the wall "
        "time split in proportion to the time each pair spent in its chunks: rollouts, "
        "metrics and rows; the shared read and write are split the same way); 1-by-1: "
        f"replay_batch + rows on batches of one episode ({n_one} episodes); ratio = "
        "rep/s / 1-by-1."
    )
    fids = [r["fidelity_max_m"] for r in runs if not np.isnan(r["fidelity_max_m"])]
    ok_fid = bool(fids) and max(fids) < FIDELITY_M
    ok_rate = all(min(r["per_pair"].values()) >= TARGET_RATE for r in runs)
    best = max(runs, key=lambda r: r["rate"]) if runs else None
    ok_ratio = best is not None and all(
        best["per_pair"][k] / one[k][0] >= TARGET_RATIO for k in pairs
    )
    if _store_fixture.core_fingerprint() != built["spec"]["core"]:
        print("WARNING: the core's sources changed during the run: figures mix core versions")
    print(
        f"fixture check (self-replay, hv log): max fidelity_m = "
        f"{max(fids) if fids else float('nan'):.2e} -> {'OK' if ok_fid else 'FAIL'} (< 1e-6)"
    )
    if best is not None:
        print(
            f"targets (best run, workers={best['workers']}): >= {TARGET_RATE:,.0f} replays/s "
            f"per algorithm and HV mode: {'met' if ok_rate else 'NOT met'} (lowest pair "
            f"{min(best['per_pair'].values()):,.0f}/s); >= {TARGET_RATIO:.0f}x one at a time: "
            f"{'met' if ok_ratio else 'NOT met'}"
        )


def shard_share(store: Store, shard: tuple[int, int]) -> str:
    """A line on the share of the store's sample rows that shard ``shard`` reads."""
    total = sum(e["rows"].get("samples", 0) for e in store.parts().values())
    mine = inputs.shard_where(shard)
    rows = store.scan("samples", ["k"], mine).select(pl.len()).collect().item()
    return (
        f"shard {shard[0]}/{shard[1]} reads {rows:,} of {total:,} sample rows "
        f"({100 * rows / max(total, 1):.1f} %)"
    )


def command_alone(
    root: Path,
    shard: tuple[int, int],
    algorithms: list[str],
    modes: list[str],
    runs: list[dict[str, Any]],
) -> dict[str, Any]:
    """``scpipe replay --shard`` in its own process, with the fastest run's workers: wall
    time and peak RSS (``VmHWM``: of a process that did nothing else, unlike this one, and
    of its largest worker); printed."""
    from bench_scale import replay_shard

    workers = max(runs, key=lambda r: r["rate"])["workers"] if runs else 1
    extra = ["--algorithms", ",".join(algorithms), "--hv", ",".join(modes)]
    out = replay_shard(root, shard[1], shard[0], *extra, "--workers", str(workers))
    print(
        f"scpipe replay --shard {shard[0]}/{shard[1]} --workers {workers} in its own process: "
        f"{out['seconds']:.1f} s, {out['replay_rows']:,} replay rows, peak RSS (VmHWM) "
        f"{out['hwm_mb']:.0f} MB, its largest worker {out['workers_hwm_mb']:.0f} MB",
        flush=True,
    )
    return {"workers": workers, **out}


def main() -> None:
    args = arguments()
    algorithms = [a for a in args.algorithms.split(",") if a]
    modes = [m for m in args.hv_modes.split(",") if m]
    pairs = [f"{a}/{m}" for a in algorithms for m in modes]
    params = Params()
    load0 = os.getloadavg()
    print(
        f"machine: {platform.machine()} {platform.system()}, os.cpu_count={os.cpu_count()}, "
        f"usable cpus={len(os.sched_getaffinity(0))}, python {platform.python_version()}, "
        f"numpy {np.__version__}, polars {pl.__version__}"
    )
    print(f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    root, built = fixture(args)
    store = Store(root)
    i, n = (int(x) for x in args.shard.split("/"))
    shard = (i, n)
    mine = inputs.shard_where(shard)
    eps = store.read("episodes", columns=["failed"], where=mine, ordered=False)
    n_failed = int(eps["failed"].fill_null(False).sum())

    t_load, episodes = best_of(args.repeat, lambda: inputs.load_episodes(store, params, shard))
    steps = int(episodes.length.sum())
    print(
        f"effective episodes (not failed): {episodes.n} ({n_failed} failed); load_episodes "
        f"{t_load:.2f} s best of {args.repeat} ({episodes.n / t_load:,.0f} episodes/s); "
        f"logged steps from switch-on: {steps:,} ({steps / episodes.n:.0f} per episode, "
        f"longest {int(episodes.length.max())})"
    )
    if shard != (0, 1):
        print(shard_share(store, shard))
    elif episodes.n < 10_000:
        print(f"WARNING: fewer than 10,000 effective episodes ({episodes.n}); raise --episodes")
    picks = np.linspace(0, episodes.n - 1, min(args.one, episodes.n)).round().astype(np.int64)

    print("\none at a time (replay_batch + rows on batches of one episode, outcomes only):")
    one: dict[str, tuple[float, float]] = {}
    for alg in algorithms:
        for mode in modes:
            one[f"{alg}/{mode}"] = one_at_a_time(episodes, alg, mode, params, picks)
            print(f"  {alg}/{mode}: {one[f'{alg}/{mode}'][0]:,.1f} replays/s", flush=True)

    runs = [
        command_run(root, episodes.n, algorithms, modes, params, args.chunk, int(w), one, shard)
        for w in args.workers.split(",")
        if w
    ]
    calls = (
        per_call_runs(root, algorithms, modes, params, args.chunk, shard) if args.per_call else []
    )
    alone = command_alone(root, shard, algorithms, modes, runs)
    verdict(runs, one, pairs, built, picks.size)
    load1 = os.getloadavg()
    print(f"load average at end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if args.json:
        facts = {
            "cpu_count": os.cpu_count(),
            "numpy": np.__version__,
            "polars": pl.__version__,
            "load_start": load0,
            "load_end": load1,
            "episodes_effective": episodes.n,
            "logged_steps": steps,
            "load_episodes_s": t_load,
        }
        out = {
            "facts": facts,
            "one_at_a_time": one,
            "runs": runs,
            "per_call": calls,
            "command_alone": alone,
        }
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
