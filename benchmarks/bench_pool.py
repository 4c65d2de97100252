"""What starting worker processes costs: pools of the project's kind against spawned ones.

    python benchmarks/bench_pool.py [--pools 5] [--workers 2] [--rounds 2] [--task core|store]

Each measurement is a fresh process that imports the modules of a kind of task, then makes
``--pools`` pools of ``--workers`` workers one after the other and runs one task on each
worker of each, which imports those modules (as a real task does when its function is
unpickled) and returns: with :func:`scpipeline.common.parallel.process_pool` (workers
forked from a fork server that preloads numpy, scipy and the core) and with a pool of
spawned workers (each imports everything afresh: the pool the project used before). Tasks:
``core``, a rollout worker's modules (the fit, calibration, identification); ``store``,
a replay's and an ingest's (polars, the store: imported by each worker in both kinds).
The two kinds of pool alternate, ``--rounds`` times each, for each task. Printed: the wall
time of the first pool and the mean of the others (made, used, shut down), the whole
process's wall time, and the CPU time the machine spent meanwhile (every process, from
``/proc/stat``: the workers of a fork server are not the measured process's children, so
its own accounting misses them; other load counts too).
"""

from __future__ import annotations

import argparse
import importlib
import json
import multiprocessing
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def _busy_ticks() -> int:
    """The machine's busy CPU time so far, in clock ticks (Linux's /proc/stat)."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in fields[:8])
    return user + nice + system + irq + softirq + steal


#: The modules of the commands' worker tasks, by kind.
MODULES = {
    "core": ("scpipeline.core.rollout", "scpipeline.core.metrics", "scipy.optimize"),
    "store": ("scpipeline.replay.run", "scpipeline.ingest.logs"),
}


def _task(task: str) -> int:
    """What a worker does first: import the modules of its task."""
    for name in MODULES[task]:
        importlib.import_module(name)
    return len(sys.modules)


def _child(kind: str, task: str, pools: int, workers: int) -> None:
    for name in MODULES[task]:
        importlib.import_module(name)
    from scpipeline.common import parallel

    times = []
    for _ in range(pools):
        t0 = time.perf_counter()
        if kind == "project":
            pool = parallel.process_pool(workers)
        else:
            context = multiprocessing.get_context("spawn")
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=context)
        with pool:
            list(pool.map(_task, [task] * workers))
        times.append(time.perf_counter() - t0)
    print(json.dumps(times))


def _measure(kind: str, task: str, pools: int, workers: int) -> tuple[list[float], float, float]:
    ticks, t0 = _busy_ticks(), time.perf_counter()
    args = ["--child", kind, "--task", task, "--pools", str(pools), "--workers", str(workers)]
    run = subprocess.run(
        [sys.executable, __file__, *args],
        capture_output=True,
        text=True,
        check=True,
    )
    wall = time.perf_counter() - t0
    cpu = (_busy_ticks() - ticks) / os.sysconf("SC_CLK_TCK")
    return json.loads(run.stdout), wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--pools", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--task", choices=tuple(MODULES), action="append")
    ap.add_argument("--child", choices=("project", "spawn"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    tasks = args.task or list(MODULES)
    if args.child:
        _child(args.child, tasks[0], args.pools, args.workers)
        return
    print(
        f"{platform.node()}: {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; "
        f"{args.pools} pools of {args.workers} workers per process"
    )
    head = f"{'task':>6} {'pool':>8} {'first pool s':>13} {'next pools s':>13}"
    print(f"{head} {'process s':>10} {'CPU s':>7}")
    for task in tasks:
        for _ in range(args.rounds):
            for kind in ("project", "spawn"):
                times, wall, cpu = _measure(kind, task, args.pools, args.workers)
                rest = sum(times[1:]) / max(1, len(times) - 1)
                row = f"{task:>6} {kind:>8} {times[0]:13.2f} {rest:13.2f}"
                print(f"{row} {wall:10.2f} {cpu:7.1f}")


if __name__ == "__main__":
    main()
