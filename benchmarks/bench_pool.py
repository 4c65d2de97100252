"""What starting worker processes costs: pools of the project's kind against spawned ones.

    python benchmarks/bench_pool.py [--pools 5] [--workers 2] [--rounds 2]

Each measurement is a fresh process that imports what ``scpipe replay``, ``scpipe ingest``
and ``scpipe fit`` import, then makes ``--pools`` pools of ``--workers`` workers one after
the other and runs one task on each worker of each, which imports those modules (as a
real task does when its function is unpickled) and returns: with
:func:`scpipeline.common.parallel.process_pool` (workers forked from a fork server that
preloads the process's modules) and with a pool of spawned workers (each imports the
modules afresh: the pool the project used before). The two kinds alternate, ``--rounds``
times each. Printed: the wall time of the first pool and the mean of the others (made,
used, shut down), the whole process's wall time, and the CPU time the machine spent
meanwhile (every process, from ``/proc/stat``: the workers of a fork server are not the
measured process's children, so its own accounting misses them; other load counts too).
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


#: The modules of the commands' worker tasks.
MODULES = ("scpipeline.replay.run", "scpipeline.ingest.logs", "scpipeline.explore.fit")


def _task(_: int) -> int:
    """What a worker does first: import the modules of its task."""
    for name in MODULES:
        importlib.import_module(name)
    return len(sys.modules)


def _child(kind: str, pools: int, workers: int) -> None:
    for name in MODULES:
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
            list(pool.map(_task, range(workers)))
        times.append(time.perf_counter() - t0)
    print(json.dumps(times))


def _measure(kind: str, pools: int, workers: int) -> tuple[list[float], float, float]:
    ticks, t0 = _busy_ticks(), time.perf_counter()
    run = subprocess.run(
        [
            sys.executable,
            __file__,
            "--child",
            kind,
            "--pools",
            str(pools),
            "--workers",
            str(workers),
        ],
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
    ap.add_argument("--child", choices=("project", "spawn"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child, args.pools, args.workers)
        return
    print(
        f"{platform.node()}: {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; "
        f"{args.pools} pools of {args.workers} workers per process"
    )
    print(f"{'pool':>8} {'first pool s':>13} {'next pools s':>13} {'process s':>10} {'CPU s':>7}")
    for _ in range(args.rounds):
        for kind in ("project", "spawn"):
            times, wall, cpu = _measure(kind, args.pools, args.workers)
            rest = sum(times[1:]) / max(1, len(times) - 1)
            print(f"{kind:>8} {times[0]:13.2f} {rest:13.2f} {wall:10.2f} {cpu:7.1f}")


if __name__ == "__main__":
    main()
