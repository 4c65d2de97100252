"""Throughput of `scpipe replay`: episode-replays per second, batched vs one at a time.

    python benchmarks/bench_replay.py [--workdir /tmp/scpipe-bench-replay] [--episodes 16000]
        [--one 50] [--repeat 3] [--algorithms sc,nosc,rss] [--hv-modes log,reactive]

The store (``--episodes`` simulated episodes, built once by ``_store_fixture.build_store`` and
cached under ``--workdir``; the default gives over 10,000 effective episodes, since episodes
whose truck overspeeds are ``failed`` and not replayed) is replayed in one run:

(a) batched: ``replay(store, algorithms=(a,), hv_modes=(m,))`` per algorithm and HV mode over
    every effective episode, end to end (read + prepare, rollout + metrics in chunks, rows,
    store write); the time is split by wrapping ``load_inputs``, ``rollout.rollout``,
    ``metrics.compute``, ``_rows`` and ``Store.write_part`` for that call;
(b) one at a time: ``replay_batch`` + row building on batches of ONE episode for ``--one``
    episodes spread over the store, extrapolated to replays per second.

Also: ``load_inputs`` alone (best of ``--repeat``) and the fixture check (replaying the
logged algorithm with hv ``log`` reproduces the logged AV: ``fidelity_m`` < 1e-6). Wall and
process CPU times are reported, with the load average: the machine may be shared.
"""

from __future__ import annotations

import argparse
import contextlib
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

import scpipeline.replay as R
from scpipeline import paramfile
from scpipeline.core import metrics, rollout
from scpipeline.core.params import Params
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
        (R, "load_inputs", "load"),
        (Store, "write_part", "write"),
    ]
    if workers == 1:
        targets += [
            (R, "_replay_chunk", "chunk"),
            (rollout, "rollout", "rollout"),
            (metrics, "compute", "metrics"),
            (R, "_rows", "rows"),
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
    root: Path, alg: str, mode: str, params: Params, chunk: int, workers: int
) -> tuple[R.ReplaySummary, dict[str, float]]:
    """One end-to-end ``replay`` call and its time split (s; with workers, the stages run
    in the worker processes and only load, write and the total are timed here)."""
    timers = Timers()
    c0, w0 = time.process_time(), time.perf_counter()
    with instrumented(timers, workers):
        summary = R.replay(
            root,
            algorithms=(alg,),
            hv_modes=(mode,),
            params=params,
            chunk=chunk,
            workers=workers,
        )
    t = {k: timers.t.get(k, 0.0) for k in ("load", "chunk", "rollout", "metrics", "rows", "write")}
    t["total"] = time.perf_counter() - w0
    t["cpu"] = time.process_time() - c0
    return summary, t


def one_at_a_time(
    inp: R.ReplayInputs, alg: str, mode: str, params: Params, picks: np.ndarray
) -> tuple[float, float]:
    """(replays/s wall, replays/s CPU) of ``replay_batch`` + rows on batches of one."""
    phash = paramfile.params_hash(params)

    def run(i: int) -> None:
        one = inp.take(np.array([i]))
        r, out, crossing = R.replay_batch(one, alg, mode, params)
        pl.DataFrame(R._rows(one, alg, mode, r, out, crossing, phash))

    run(int(picks[0]))  # warm-up
    c0, w0 = time.process_time(), time.perf_counter()
    for i in picks:
        run(int(i))
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return picks.size / wall, picks.size / cpu


def best_of(n: int, fn: Callable[[], Any]) -> tuple[float, Any]:
    best, result = np.inf, None
    for _ in range(n):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/scpipe-bench-replay"))
    ap.add_argument("--episodes", type=int, default=16_000, help="simulated episodes in store")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--one", type=int, default=50, help="episodes replayed one at a time")
    ap.add_argument("--repeat", type=int, default=3, help="best of N for load_inputs")
    ap.add_argument("--chunk", type=int, default=2000, help="replay's chunk (episodes)")
    ap.add_argument("--workers", type=int, default=1, help="replay's worker processes")
    ap.add_argument("--algorithms", default=",".join(R.ALGORITHMS))
    ap.add_argument("--hv-modes", default=",".join(R.HV_MODES))
    ap.add_argument("--json", type=Path, help="also write the figures as JSON here")
    args = ap.parse_args()
    algorithms = [a for a in args.algorithms.split(",") if a]
    modes = [m for m in args.hv_modes.split(",") if m]
    params = Params()
    load0 = os.getloadavg()
    print(
        f"machine: {platform.machine()} {platform.system()}, os.cpu_count={os.cpu_count()}, "
        f"usable cpus={len(os.sched_getaffinity(0))}, python {platform.python_version()}, "
        f"numpy {np.__version__}, polars {pl.__version__}"
    )
    print(f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")

    t0 = time.perf_counter()
    root = _store_fixture.build_store(args.workdir, args.episodes, args.seed)
    built = json.loads((root.parent / f"{root.name}.json").read_text())
    t_built = time.perf_counter() - t0
    store = Store(root)
    eps = store.read("episodes")
    n_failed = int(eps["failed"].fill_null(False).sum())
    print(
        f"store: {root} ({eps.height} simulated episodes, {built['samples']} samples; "
        f"built in {built['build_s']:.0f} s ({'cached' if t_built < 1 else 'now'}); "
        f"core {built['spec']['core']})"
    )
    del eps

    t_load, inp = best_of(args.repeat, lambda: R.load_inputs(store, params))
    print(
        f"effective episodes (not failed): {inp.n} ({n_failed} failed); "
        f"load_inputs {t_load:.2f} s best of {args.repeat} ({inp.n / t_load:,.0f} episodes/s); "
        f"padded to {inp.av_s.shape[1]} steps"
    )
    if inp.n < 10_000:
        print(f"WARNING: fewer than 10,000 effective episodes ({inp.n}); raise --episodes")
    picks = np.linspace(0, inp.n - 1, min(args.one, inp.n)).round().astype(np.int64)

    rows: list[dict[str, Any]] = []
    for alg in algorithms:
        for mode in modes:
            summary, t = batched(root, alg, mode, params, args.chunk, args.workers)
            fid = float("nan")
            if mode == "log":
                rep = store.read("replays")
                own = rep.filter(pl.col("logged_algorithm") == alg)["fidelity_m"]
                fid = float(own.max()) if own.len() else float("nan")  # type: ignore[arg-type]
            one_wall, one_cpu = one_at_a_time(inp, alg, mode, params, picks)
            n = summary.replays
            row = {
                "algorithm": alg,
                "hv_mode": mode,
                "replays": n,
                "invalid": summary.invalid,
                "rate_wall": n / t["total"],
                "rate_cpu": n / t["cpu"],
                "one_wall": one_wall,
                "one_cpu": one_cpu,
                "fidelity_max_m": fid,
                **{f"t_{k}": v for k, v in t.items()},
            }
            rows.append(row)
            print(
                f"  {alg:4s} {mode:8s} {n} replays in {t['total']:.1f} s "
                f"({row['rate_wall']:,.0f}/s); one at a time {one_wall:,.1f}/s; "
                f"load {os.getloadavg()[0]:.2f}",
                flush=True,
            )

    print()
    print(f"replay(workers={args.workers}, chunk={args.chunk})")
    head = (
        f"{'alg':4s} {'hv':8s} {'replays':>7s} {'rep/s':>7s} {'rep/s':>7s} {'1-by-1':>7s} "
        f"{'ratio':>6s} {'load':>5s} {'roll':>6s} {'metric':>6s} {'rows':>5s} {'write':>5s} "
        f"{'other':>5s} {'core%':>5s} {'fid max':>8s}"
    )
    print(
        f"{'':13s} {'':>7s} {'wall':>7s} {'cpu':>7s} {'rep/s':>7s} {'':>6s} {'(wall seconds)':>30s}"
    )
    print(head)
    for r in rows:
        core = r["t_rollout"] + r["t_metrics"]
        other = r["t_total"] - r["t_load"] - core - r["t_rows"] - r["t_write"]
        fid_s = "-" if np.isnan(r["fidelity_max_m"]) else f"{r['fidelity_max_m']:.1e}"
        print(
            f"{r['algorithm']:4s} {r['hv_mode']:8s} {r['replays']:7d} {r['rate_wall']:7,.0f} "
            f"{r['rate_cpu']:7,.0f} {r['one_wall']:7,.1f} {r['rate_wall'] / r['one_wall']:6.1f} "
            f"{r['t_load']:5.2f} {r['t_rollout']:6.2f} {r['t_metrics']:6.2f} {r['t_rows']:5.2f} "
            f"{r['t_write']:5.2f} {other:5.2f} {100 * core / r['t_total']:5.1f} {fid_s:>8s}"
        )
    print()
    print(
        "rep/s: episode-replays per second of one replay(store, algorithms=(a,), hv_modes=(m,))"
        " call, end to end; 1-by-1: replay_batch + rows on batches of one episode "
        f"({picks.size} episodes); ratio = rep/s / 1-by-1 (wall); core% = rollout + metrics "
        "share of the end-to-end time; other = prepare/chunking/concat and replay_batch's own "
        "set-up (seeds, traits)."
    )
    if args.workers > 1:
        print(
            "with worker processes the rollout, metrics and rows stages run in the workers and"
            " are not split out: 'other' is everything but load and write, core% is not measured"
        )
    fids = [r["fidelity_max_m"] for r in rows if not np.isnan(r["fidelity_max_m"])]
    ok_fid = bool(fids) and max(fids) < FIDELITY_M
    ok_rate = all(r["rate_wall"] >= TARGET_RATE for r in rows)
    ok_ratio = all(r["rate_wall"] / r["one_wall"] >= TARGET_RATIO for r in rows)
    load1 = os.getloadavg()
    if _store_fixture.core_fingerprint() != built["spec"]["core"]:
        print("WARNING: the core's sources changed during the run: figures mix core versions")
    print(
        f"fixture check (self-replay, hv log): max fidelity_m = "
        f"{max(fids) if fids else float('nan'):.2e} -> {'OK' if ok_fid else 'FAIL'} (< 1e-6)"
    )
    print(
        f"targets: >= {TARGET_RATE:,.0f} replays/s per algorithm and HV mode: "
        f"{'met' if ok_rate else 'NOT met'}; >= {TARGET_RATIO:.0f}x one at a time: "
        f"{'met' if ok_ratio else 'NOT met'}"
    )
    print(f"load average at end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if args.json:
        facts = {
            "cpu_count": os.cpu_count(),
            "numpy": np.__version__,
            "polars": pl.__version__,
            "load_start": load0,
            "load_end": load1,
            "episodes_effective": inp.n,
            "load_inputs_s": t_load,
        }
        args.json.write_text(json.dumps({"facts": facts, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
