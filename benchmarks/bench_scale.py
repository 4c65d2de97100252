"""How the Delta Lake store scales: ingest-like writes and a streaming shard read on
stores of 10^4 and 10^5 episodes.

    python benchmarks/bench_scale.py [--workdir /tmp/scpipe-bench-scale]
        [--episodes 10000,100000] [--parts 40] [--shards 8] [--reuse]

For each size a store is built afresh under ``--workdir`` with synthetic episodes (every
column of ``episodes``, ``samples`` and ``decisions`` of the registry; 600-1000 samples per
episode, about 800, and 160 decisions), in parts of 2,000 episodes, then compacted
(``Store.optimize``) and vacuumed (``--reuse``: a store built before is kept). Then, on it:

(a) ingest-like writes: ``--parts`` parts of 9 episodes each, streamed as ingest streams a
    log (``part_writer``, one ``append`` per episode and table), by one process, and by two
    processes at once (``--parts`` each); wall time per part, and a recount of the rows;
(b) a streaming read of one shard of ``--shards`` (its buckets, ``tables.shard_buckets``)
    of ``samples``, batch by batch (``Snapshot.batches``), in a fresh process: wall time,
    the share of the sample rows it read, and its peak RSS (``VmHWM``) beside the RSS of
    the same process once the libraries are imported.

The shard read must not grow with the store: peak RSS at most 1 GB at 10^5 episodes and
less than 20 % above the one at 10^4. Figures are printed with the load average (the
machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from scpipeline.contract import tables, vocabulary
from scpipeline.store import Store

BUILD_PART_EPISODES = 2_000
INGEST_PART_EPISODES = 9
RSS_LIMIT_MB = 1024.0
RSS_GROWTH = 0.20
REPO = Path(__file__).resolve().parents[1]


def _fill(name: str, n: int, rng: np.random.Generator, fixed: dict[str, Any]) -> pl.DataFrame:
    """``n`` rows of registry table ``name``: the ``fixed`` columns, random values in the
    others (by dtype)."""
    spec = tables.table(name)
    cols: dict[str, Any] = {}
    for c, t in spec.columns.items():
        if c in fixed:
            cols[c] = fixed[c]
        elif t == pl.Float64:
            cols[c] = rng.normal(size=n)
        elif t in (pl.Int64, pl.Int32):
            cols[c] = rng.integers(0, 9, n)
        elif t == pl.Boolean:
            cols[c] = rng.random(n) < 0.1
        else:
            cols[c] = rng.choice(["yield", "go", "none"], n)
    return pl.DataFrame(cols, schema=dict(spec.columns))


def synthetic(first: int, n: int, seed: int) -> tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]:
    """``episodes``, ``samples`` (600-1000 per episode) and ``decisions`` (160 per episode)
    rows of episodes ``first .. first + n - 1``."""
    rng = np.random.default_rng(seed)
    number = first + np.arange(n)
    ids = np.array([f"bench-{k // 20:05d}/{k % 20:02d}" for k in number], dtype=object)
    sessions = np.array([i.split("/")[0] for i in ids], dtype=object)
    episodes = _fill(
        "episodes",
        n,
        rng,
        {
            "episode_id": ids,
            "session_id": sessions,
            "subject_id": sessions,
            "episode_index": (number % 20).astype(np.int32),
            "algorithm": rng.choice(np.array(vocabulary.ALGORITHMS), n),
        },
    )
    steps = rng.integers(600, 1001, n)
    k = np.concatenate([np.arange(s) for s in steps]).astype(np.int32)
    samples = _fill("samples", int(steps.sum()), rng, {"episode_id": np.repeat(ids, steps), "k": k})
    per = 160
    decisions = _fill("decisions", n * per, rng, {"episode_id": np.repeat(ids, per)})
    return episodes, samples, decisions


def write_episodes(store: Store, key: str, first: int, n: int, per_append: int) -> None:
    """One part of ``n`` episodes, appended ``per_append`` episodes at a time."""
    frames = [
        synthetic(lo, min(per_append, first + n - lo), lo)
        for lo in range(first, first + n, per_append)
    ]
    write_frames(store, key, frames, {"kind": "bench", "first": first, "episodes": n})


def write_frames(
    store: Store,
    key: str,
    frames: list[tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]],
    entry: dict[str, Any],
) -> None:
    """One part streamed as ingest streams a log: each episode's samples and decisions as
    they come, its episodes row with them."""
    with store.part_writer(key) as w:
        for episodes, samples, decisions in frames:
            w.append("samples", samples)
            w.append("decisions", decisions)
            w.append("episodes", episodes)
        w.set_entry(entry)


def build(root: Path, n_episodes: int) -> dict[str, float]:
    """A fresh store of ``n_episodes``; build, optimize and vacuum times (s)."""
    if root.exists():
        shutil.rmtree(root)
    store = Store.create(root)
    t0 = time.perf_counter()
    for lo in range(0, n_episodes, BUILD_PART_EPISODES):
        n = min(BUILD_PART_EPISODES, n_episodes - lo)
        write_episodes(store, f"bench:{lo:07d}", lo, n, per_append=250)
        print(f"    built {lo + n}/{n_episodes} episodes", flush=True)
    t1 = time.perf_counter()
    store.optimize()
    t2 = time.perf_counter()
    store.vacuum(retention_hours=0, leftover_hours=0)
    t3 = time.perf_counter()
    return {"build_s": t1 - t0, "optimize_s": t2 - t1, "vacuum_s": t3 - t2}


def ingest_like(root: Path, who: str, first: int, parts: int) -> float:
    """``parts`` parts of 9 episodes, one append per episode and table; the wall time (s)
    of the writes alone (the rows are made before)."""
    store = Store(root)
    work = []
    for i in range(parts):
        lo = first + i * INGEST_PART_EPISODES
        frames = [synthetic(e, 1, e) for e in range(lo, lo + INGEST_PART_EPISODES)]
        work.append((f"ingest:{who}:{i:04d}", frames, {"kind": "bench", "first": lo}))
    t0 = time.perf_counter()
    for key, frames, entry in work:
        write_frames(store, key, frames, entry)
    return time.perf_counter() - t0


def child(args: list[str], timeout: float = 3600) -> dict[str, Any]:
    """Run this script's ``--child`` mode in a fresh process; its JSON answer."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, __file__, "--child", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=True,
    )
    answer: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return answer


def shard_read(root: Path, shard: int, shards: int) -> dict[str, Any]:
    """Stream the shard's sample rows batch by batch (in this process)."""
    base_mb = _rss_mb()
    store = Store(root)
    t0 = time.perf_counter()
    snap = store.snapshot()
    mine = tables.shard_buckets(shard, shards)
    columns = ["episode_id", "k", "av_speed", "hv_dist"]
    rows, speed, episodes = 0, 0.0, set()
    for batch in snap.batches("samples", columns, buckets=mine):
        rows += batch.height
        speed += float(batch["av_speed"].sum())
        episodes.update(batch["episode_id"].unique().to_list())
    elapsed = time.perf_counter() - t0
    total = sum(e["rows"].get("samples", 0) for e in snap.parts().values())
    return {
        "rows": rows,
        "share": rows / total,
        "episodes": len(episodes),
        "seconds": elapsed,
        "rss_base_mb": base_mb,
        "rss_peak_mb": _rss_mb(),
        "checksum": speed,
    }


def _rss_mb() -> float:
    """This process's peak RSS in MB (``VmHWM``: unlike ``ru_maxrss``, it does not carry
    the forking parent's size over ``exec``)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_size(
    workdir: Path, n_episodes: int, parts: int, shards: int, reuse: bool
) -> dict[str, Any]:
    root = workdir / f"store-{n_episodes}"
    print(f"store of {n_episodes} episodes at {root}", flush=True)
    out: dict[str, Any] = {"episodes": n_episodes}
    if reuse and Store.exists(root):
        out.update(build_s=float("nan"), optimize_s=float("nan"), vacuum_s=float("nan"))
    else:
        out.update(build(root, n_episodes))
    store = Store(root)
    out["sample_rows"] = sum(
        e["rows"].get("samples", 0) for k, e in store.parts().items() if k.startswith("bench:")
    )
    out["files"] = {t: len(list((root / t).rglob("*.parquet"))) for t in ("samples", "_parts")}
    # Episode numbers (and part keys) new to the store, so that every write commits.
    done = len([k for k in store.parts() if k.startswith("ingest:")])
    first = n_episodes + INGEST_PART_EPISODES * done
    run = f"{first}"
    one = child(["write", str(root), f"one-{run}", str(first), str(parts)])["seconds"]
    first += parts * INGEST_PART_EPISODES
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--child", "write", str(root), who, str(lo), str(parts)],
            env=env,
            stdout=subprocess.PIPE,
            text=True,
        )
        for who, lo in ((f"a-{run}", first), (f"b-{run}", first + parts * INGEST_PART_EPISODES))
    ]
    for p in procs:
        p.communicate(timeout=3600)
        if p.returncode != 0:
            raise RuntimeError("a writer process failed")
    two = time.perf_counter() - t0
    keys = [k for k in Store(root).parts() if k.startswith("ingest:") and run in k]
    eps = Store(root).read("episodes", columns=["episode_id"]).height
    out.update(
        one_writer_s_per_part=one / parts,
        two_writers_s_per_part=two / (2 * parts),
        ingest_parts_committed=len(keys),
        episodes_after=eps,
    )
    out["shard_read"] = child(["read", str(root), "0", str(shards)])
    return out


def report(results: list[dict[str, Any]]) -> int:
    print(f"\nload average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for r in results:
        s = r["shard_read"]
        print(
            f"{r['episodes']:>7} episodes, {r['sample_rows']:,} sample rows: build "
            f"{r['build_s']:.0f} s, optimize {r['optimize_s']:.0f} s ({r['files']['samples']} "
            f"samples files after)\n"
            f"    ingest-like parts of 9 episodes: {r['one_writer_s_per_part']:.2f} s/part "
            f"(1 writer), {r['two_writers_s_per_part']:.2f} s/part (2 writers at once); "
            f"{r['ingest_parts_committed']} parts committed, {r['episodes_after']} episodes\n"
            f"    shard 0 of samples: {s['rows']:,} rows ({100 * s['share']:.1f} %) of "
            f"{s['episodes']} episodes in {s['seconds']:.1f} s; peak RSS {s['rss_peak_mb']:.0f}"
            f" MB (libraries imported: {s['rss_base_mb']:.0f} MB)"
        )
    peaks = [r["shard_read"]["rss_peak_mb"] for r in results]
    ok = peaks[-1] <= RSS_LIMIT_MB and (len(peaks) < 2 or peaks[-1] < peaks[0] * (1 + RSS_GROWTH))
    print(
        f"shard read peak RSS: {' -> '.join(f'{p:.0f} MB' for p in peaks)} "
        f"(target: <= {RSS_LIMIT_MB:.0f} MB and < +{100 * RSS_GROWTH:.0f} %): "
        f"{'met' if ok else 'NOT met'}"
    )
    return 0 if ok else 1


def main(argv: list[str]) -> int:
    if argv[:1] == ["--child"]:
        mode, root = argv[1], Path(argv[2])
        if mode == "write":
            seconds = ingest_like(root, argv[3], int(argv[4]), int(argv[5]))
            print(json.dumps({"seconds": seconds}))
        else:
            print(json.dumps(shard_read(root, int(argv[3]), int(argv[4]))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/scpipe-bench-scale"))
    ap.add_argument("--episodes", default="10000,100000")
    ap.add_argument("--parts", type=int, default=40)
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--reuse", action="store_true", help="Keep a store built before.")
    args = ap.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    sizes = [int(x) for x in args.episodes.split(",")]
    results = [run_size(args.workdir, n, args.parts, args.shards, args.reuse) for n in sizes]
    (args.workdir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return report(results)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
