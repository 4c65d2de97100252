"""How the Delta Lake store scales: writes, a streaming shard read and a shard's replay on
stores of 10^4 and 10^5 episodes.

    python benchmarks/bench_scale.py [--workdir /tmp/scpipe-bench-scale]
        [--episodes 10000,100000] [--parts 10] [--shards 8] [--replay-max 10000] [--reuse]

For each size a store is built afresh under ``--workdir`` (``--reuse``: a store built
before is kept). Simulating 10^5 episodes would take hours on a shared machine, so the
builder simulates a template of 1,000 episodes once per core (kept under ``--workdir``)
(``_store_fixture.episode_frames``: real trajectories, which replay with fidelity 0) and
writes copies of its ``episodes`` and ``samples`` rows under new episode ids straight
through the store's write path (``Store.part_writer``, the path ingest takes), in parts of
5,000 episodes appended 1,000 at a time. Then, on the store, each in a fresh process:

(a) the build itself: wall time, rows written per second, peak RSS of the writer;
(b) ingest-like writes: ``--parts`` parts of 9 episodes each, streamed as ingest streams a
    log (one ``append`` per episode and table), by one process, and by two processes at once
    (``--parts`` each); wall time per part, and a recount of the parts;
(c) a streaming read of one shard of ``--shards`` (its buckets, ``tables.shard_buckets``)
    of ``samples``, batch by batch (``Snapshot.batches``): wall time, rows/s, the share of
    the sample rows it read, and its peak RSS;
(d) up to ``--replay-max`` episodes: ``scpipe replay --shard 0/N`` itself (the CLI, in
    its own process): wall time and peak RSS.

Peak RSS is the process's ``ru_maxrss`` (``resource.getrusage``; for the replay, the
child's, from ``os.wait4``) beside ``VmHWM``. Every measured process is started from this
small parent, which builds nothing: ``ru_maxrss`` carries the parent's size over
``exec``. The shard read must not grow with the store: peak RSS at most 1 GB at the
largest size and less than 20 % above the one at the smallest, and so must the shard's
replay. Figures are printed with the load average (the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
TEMPLATE_EPISODES = 1_000
BUILD_PART_EPISODES = 5_000
INGEST_PART_EPISODES = 9
RSS_LIMIT_MB = 1024.0
RSS_GROWTH = 0.20
EPISODES_PER_SESSION = 20


class Template:
    """The template's rows, and how to copy them under the ids of other episode numbers."""

    def __init__(self, cache: Path) -> None:
        """Simulated once per core (``cache``/template-<core>-*.parquet), then read back."""
        import numpy as np
        import polars as pl

        sys.path.insert(0, str(Path(__file__).parent))
        import _store_fixture

        from scpipeline.contract import vocabulary
        from scpipeline.core.params import Params

        n = TEMPLATE_EPISODES
        stem = f"template-{_store_fixture.FIXTURE_VERSION}-{_store_fixture.core_fingerprint()}"
        files = cache / f"{stem}-episodes.parquet", cache / f"{stem}-samples.parquet"
        if all(f.exists() for f in files):
            self.episodes, self.samples = (pl.read_parquet(f) for f in files)
        else:
            rng = np.random.default_rng(0)
            self.episodes, self.samples = _store_fixture.episode_frames(
                0,
                rng.uniform(15.0, 75.0, n),
                rng.choice(np.array(vocabulary.SPEED_LIMITS_KMH, dtype=float), n),
                rng.choice(np.array(vocabulary.ALGORITHMS), n),
                Params(),
            )
            for df, f in zip((self.episodes, self.samples), files, strict=True):
                df.write_parquet(f.with_suffix(".tmp"))
                f.with_suffix(".tmp").rename(f)
        # Template episode t's samples are rows offset[t] .. offset[t] + count[t] - 1 (both
        # frames are sorted by episode id).
        ids = self.episodes["episode_id"]
        rank = {e: i for i, e in enumerate(ids.to_list())}
        owner = np.array([rank[e] for e in self.samples["episode_id"].to_list()])
        self.count = np.bincount(owner, minlength=n)
        self.offset = np.concatenate([[0], np.cumsum(self.count)[:-1]])

    def copy(self, first: int, n: int) -> tuple[Any, Any]:
        """``episodes`` and ``samples`` rows of episodes ``first .. first + n - 1`` (template
        episode ``j % 1000`` under episode number ``first + j``), sorted by episode id."""
        import numpy as np
        import polars as pl

        number = first + np.arange(n)
        session = np.char.add(
            "bench-", np.char.zfill((number // EPISODES_PER_SESSION).astype(str), 6)
        )
        index = number % EPISODES_PER_SESSION
        sid = np.char.add("session-", session)
        eid = np.char.add(np.char.add(sid, "/"), np.char.zfill(index.astype(str), 2))
        take = np.arange(n) % TEMPLATE_EPISODES
        eps = self.episodes[take].with_columns(
            pl.Series("episode_id", eid.astype(object), dtype=pl.String),
            pl.Series("session_id", sid.astype(object), dtype=pl.String),
            pl.Series("subject_id", session.astype(object), dtype=pl.String),
            pl.Series("episode_index", index, dtype=pl.Int32),
        )
        pick = np.concatenate(
            [np.arange(self.offset[t], self.offset[t] + self.count[t]) for t in take]
        )
        owner = np.repeat(np.arange(n), self.count[take])
        smp = self.samples[pick].with_columns(
            pl.Series("episode_id", eid.astype(object)[owner], dtype=pl.String)
        )
        return eps, smp


def build(root: Path, n_episodes: int) -> dict[str, Any]:
    """A fresh store of ``n_episodes`` template copies; wall time and rows written."""
    from scpipeline.store import Store

    t_template = time.perf_counter()
    template = Template(root.parent)
    t0 = time.perf_counter()
    if root.exists():
        shutil.rmtree(root)
    store = Store.create(root)
    rows = 0
    for lo in range(0, n_episodes, BUILD_PART_EPISODES):
        n = min(BUILD_PART_EPISODES, n_episodes - lo)
        with store.part_writer(f"bench:{lo:07d}") as w:
            for first in range(lo, lo + n, TEMPLATE_EPISODES):
                eps, smp = template.copy(first, min(TEMPLATE_EPISODES, lo + n - first))
                w.append("samples", smp)
                w.append("episodes", eps)
                rows += smp.height + eps.height
            w.set_entry({"kind": "bench", "first": lo, "episodes": n})
        print(f"    built {lo + n}/{n_episodes} episodes", file=sys.stderr, flush=True)
    elapsed = time.perf_counter() - t0
    return {
        "template_s": t0 - t_template,
        "build_s": elapsed,
        "rows": rows,
        "rows_per_s": rows / elapsed,
        **_rss(),
    }


def ingest_like(root: Path, who: str, first: int, parts: int) -> dict[str, Any]:
    """``parts`` parts of 9 episodes, one append per episode and table; the wall time (s)
    of the writes alone (the rows are made before)."""
    from scpipeline.store import Store

    template = Template(root.parent)
    store = Store(root)
    work = []
    for i in range(parts):
        lo = first + i * INGEST_PART_EPISODES
        frames = [template.copy(e, 1) for e in range(lo, lo + INGEST_PART_EPISODES)]
        work.append((f"ingest:{who}:{i:04d}", frames, {"kind": "bench", "first": lo}))
    t0 = time.perf_counter()
    for key, frames, entry in work:
        with store.part_writer(key) as w:
            for eps, smp in frames:
                w.append("samples", smp)
                w.append("episodes", eps)
            w.set_entry(entry)
    return {"seconds": time.perf_counter() - t0, **_rss()}


def child(args: list[str], timeout: float = 7200) -> dict[str, Any]:
    """Run this script's ``--child`` mode in a fresh process; its JSON answer."""
    out = subprocess.run(
        [sys.executable, __file__, "--child", *args],
        env=_env(),
        stdout=subprocess.PIPE,
        text=True,
        timeout=timeout,
        check=True,
    )
    answer: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return answer


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def shard_read(root: Path, shard: int, shards: int) -> dict[str, Any]:
    """Stream the shard's sample rows batch by batch (in this process)."""
    from scpipeline.contract import tables
    from scpipeline.store import Store

    base = _rss()
    t0 = time.perf_counter()
    snap = Store(root).snapshot()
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
        "rows_per_s": rows / elapsed,
        "base_maxrss_mb": base["maxrss_mb"],
        "checksum": speed,
        **_rss(),
    }


def _rss() -> dict[str, float]:
    """This process's peak RSS in MB: ``ru_maxrss`` and ``VmHWM``."""
    out = {"maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            out["hwm_mb"] = int(line.split()[1]) / 1024.0
    return out


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants (e.g. a replay's worker processes)."""
    out = [pid]
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            for child in Path(f"/proc/{pid}/task/{task}/children").read_text().split():
                out += _tree(int(child))
    except OSError:  # gone meanwhile
        pass
    return out


def _hwm_mb(pid: int) -> float | None:
    """A live process's ``VmHWM`` in MB (its own peak: unlike ``ru_maxrss`` it does not
    carry the size of the process that started it over ``exec``)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def replay_shard(root: Path, shards: int, shard: int = 0, *args: str) -> dict[str, Any]:
    """``scpipe replay --shard I/N [args]`` in its own process: wall time, its
    ``ru_maxrss`` (meaningful when this process is small: it carries over ``exec``), and
    the ``VmHWM`` of it and of its largest worker process (read every 0.2 s)."""
    cmd = [sys.executable, "-m", "scpipeline.app.cli", "replay", "--store", str(root), *args]
    hwm: dict[int, float] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(
            [*cmd, "--shard", f"{shard}/{shards}"],
            env=_env(),
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
        )
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            for q in _tree(proc.pid):
                h = _hwm_mb(q)
                if h is not None:
                    hwm[q] = max(hwm.get(q, 0.0), h)
            time.sleep(0.2)
        elapsed = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        output = out.read()
    if proc.returncode != 0:
        raise RuntimeError(f"scpipe replay failed ({proc.returncode}): {output[-2000:]}")
    from scpipeline.store import Store

    entry = Store(root).parts().get(f"replay:{shard}/{shards}", {})
    workers = [h for q, h in hwm.items() if q != proc.pid]
    return {
        "seconds": elapsed,
        "maxrss_mb": usage.ru_maxrss / 1024.0,
        "hwm_mb": hwm.get(proc.pid, float("nan")),
        "workers_hwm_mb": max(workers, default=0.0),
        "replay_rows": entry.get("rows", {}).get("replays", 0),
    }


def run_size(
    workdir: Path, n_episodes: int, parts: int, shards: int, replay_max: int, reuse: bool
) -> dict[str, Any]:
    from scpipeline.store import Store

    root = workdir / f"store-{n_episodes}"
    print(f"store of {n_episodes} episodes at {root}", flush=True)
    out: dict[str, Any] = {"episodes": n_episodes}
    if reuse and Store.exists(root):
        out["build"] = None
    else:
        out["build"] = child(["build", str(root), str(n_episodes)])
    store = Store(root)
    out["sample_rows"] = sum(
        e["rows"].get("samples", 0) for k, e in store.parts().items() if k.startswith("bench:")
    )
    out["files"] = len(list((root / "samples").rglob("*.parquet")))
    # Episode numbers (and part keys) new to the store, so that every write commits.
    done = len([k for k in store.parts() if k.startswith("ingest:")])
    first = n_episodes + INGEST_PART_EPISODES * done
    run = f"{first}"
    one = child(["write", str(root), f"one-{run}", str(first), str(parts)])
    first += parts * INGEST_PART_EPISODES
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--child", "write", str(root), who, str(lo), str(parts)],
            env=_env(),
            stdout=subprocess.PIPE,
            text=True,
        )
        for who, lo in ((f"a-{run}", first), (f"b-{run}", first + parts * INGEST_PART_EPISODES))
    ]
    for p in procs:
        p.communicate(timeout=7200)
        if p.returncode != 0:
            raise RuntimeError("a writer process failed")
    two = time.perf_counter() - t0
    keys = [k for k in Store(root).parts() if k.startswith("ingest:") and run in k]
    out.update(
        one_writer_s_per_part=one["seconds"] / parts,
        one_writer_rss=one,
        two_writers_s_per_part=two / (2 * parts),
        ingest_parts_committed=len(keys),
        ingest_parts_expected=3 * parts,
        episodes_after=Store(root).read("episodes", columns=["episode_id"]).height,
    )
    out["shard_read"] = child(["read", str(root), "0", str(shards)])
    out["replay"] = replay_shard(root, shards) if n_episodes <= replay_max else None
    return out


def report(results: list[dict[str, Any]], shards: int) -> int:
    print(
        f"\nload average {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores"
    )
    for r in results:
        b, s, rp, w = r["build"], r["shard_read"], r["replay"], r["one_writer_rss"]
        print(
            f"{r['episodes']:>7} episodes, {r['sample_rows']:,} sample rows, "
            f"{r['files']} samples files"
        )
        if b:
            print(
                f"    build (write path, parts of {BUILD_PART_EPISODES}): {b['build_s']:.1f} s, "
                f"{b['rows_per_s']:,.0f} rows/s; peak RSS {b['maxrss_mb']:.0f} MB "
                f"(VmHWM {b['hwm_mb']:.0f} MB); template {b['template_s']:.1f} s"
            )
        print(
            f"    ingest-like parts of 9 episodes: {r['one_writer_s_per_part']:.2f} s/part "
            f"(1 writer), {r['two_writers_s_per_part']:.2f} s/part (2 writers at once); "
            f"{r['ingest_parts_committed']}/{r['ingest_parts_expected']} parts committed, "
            f"{r['episodes_after']} episodes; the writer's peak RSS "
            f"{w['maxrss_mb']:.0f} MB (VmHWM {w['hwm_mb']:.0f} MB)"
        )
        print(
            f"    shard 0/{shards} of samples: {s['rows']:,} rows ({100 * s['share']:.1f} %) of "
            f"{s['episodes']} episodes in {s['seconds']:.1f} s ({s['rows_per_s']:,.0f} rows/s); "
            f"peak RSS {s['maxrss_mb']:.0f} MB (VmHWM {s['hwm_mb']:.0f} MB; "
            f"{s['base_maxrss_mb']:.0f} MB with the libraries imported)"
        )
        if rp:
            print(
                f"    scpipe replay --shard 0/{shards}: {rp['seconds']:.1f} s, "
                f"{rp['replay_rows']:,} replay rows; peak RSS {rp['maxrss_mb']:.0f} MB "
                f"(VmHWM {rp['hwm_mb']:.0f} MB)"
            )
    ok = _verdict("shard read", [(r["episodes"], r["shard_read"]["maxrss_mb"]) for r in results])
    replayed = [(r["episodes"], r["replay"]["maxrss_mb"]) for r in results if r["replay"]]
    if replayed:
        ok = _verdict(f"scpipe replay --shard 0/{shards}", replayed) and ok
    return 0 if ok else 1


def _verdict(what: str, peaks: list[tuple[int, float]]) -> bool:
    """Print whether the peak RSS at the largest store is within the limit and grew less
    than the allowed share over the smallest; whether it is."""
    (n0, p0), (n1, p1) = peaks[0], peaks[-1]
    ok = p1 <= RSS_LIMIT_MB and (len(peaks) < 2 or p1 < p0 * (1 + RSS_GROWTH))
    growth = f" ({100 * (p1 / p0 - 1):+.0f} % from {n0:,} to {n1:,} episodes)" if n1 != n0 else ""
    print(
        f"{what} peak RSS: {' -> '.join(f'{p:.0f} MB' for _, p in peaks)}{growth} "
        f"(target: <= {RSS_LIMIT_MB:.0f} MB and < +{100 * RSS_GROWTH:.0f} %): "
        f"{'met' if ok else 'NOT met'}"
    )
    return ok


def main(argv: list[str]) -> int:
    if argv[:1] == ["--child"]:
        mode, root = argv[1], Path(argv[2])
        if mode == "build":
            answer = build(root, int(argv[3]))
        elif mode == "write":
            answer = ingest_like(root, argv[3], int(argv[4]), int(argv[5]))
        else:
            answer = shard_read(root, int(argv[3]), int(argv[4]))
        print(json.dumps(answer))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/scpipe-bench-scale"))
    ap.add_argument("--episodes", default="10000,100000")
    ap.add_argument("--parts", type=int, default=10)
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument(
        "--replay-max", type=int, default=10_000, help="Replay a shard up to this many episodes."
    )
    ap.add_argument("--reuse", action="store_true", help="Keep a store built before.")
    args = ap.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    sizes = [int(x) for x in args.episodes.split(",")]
    results = [
        run_size(args.workdir, n, args.parts, args.shards, args.replay_max, args.reuse)
        for n in sizes
    ]
    (args.workdir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return report(results, args.shards)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
