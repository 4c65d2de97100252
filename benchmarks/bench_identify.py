"""Time of ``scpipe identify``: per subject and for a whole study.

    python benchmarks/bench_identify.py --store DIR [--workers 1,2] [--subject S01]
    python benchmarks/bench_identify.py --subjects 24 --seed 0 [--workers 1,2]

With ``--store`` it identifies the drivers of that store (a copy of it: the store itself is
not written); otherwise it first simulates and ingests a compact study of ``--subjects``
subjects (not timed). For each number of worker processes: the wall-clock time of the whole
identification and of its stages (load, trace fit, search, write), the CPU time of this
process and of its finished worker processes, and the time per subject. ``--subject``
also times one subject alone (the cost of re-identifying one subject). The machine may be
shared: the CPU times and the load average are printed beside the wall-clock ones.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from scpipeline.replay import identify


def _cpu() -> float:
    """CPU seconds of this process and its finished children."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _study(root: Path, subjects: int, seed: int) -> Path:
    from scpipeline.ingest.pipeline import ingest
    from scpipeline.synth import study

    study.simulate_study(root / "study", n_subjects=subjects, seed=seed, formats=("mcap",))
    ingest([root / "study"], root / "store")
    return root / "store"


def _time(store: Path, workers: int, subjects: list[str] | None) -> None:
    t0, c0 = time.perf_counter(), _cpu()
    summary = identify.identify(store, workers=workers, subjects=subjects)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in summary.seconds.items())
    who = "all" if subjects is None else ",".join(subjects)
    print(
        f"subjects {who:>4} workers {workers}: {summary.subjects} identified in {wall:.1f} s "
        f"wall ({wall / max(summary.subjects, 1):.2f} s per subject), CPU {cpu:.1f} s; {stages}; "
        f"load {os.getloadavg()[0]:.1f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path)
    ap.add_argument("--subjects", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--subject", action="append")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-identify-") as tmp:
        root = Path(tmp)
        if args.store is not None:
            store = root / "store"
            shutil.copytree(args.store, store)
        else:
            store = _study(root, args.subjects, args.seed)
        print(f"{os.cpu_count()} CPUs")
        for w in (int(x) for x in args.workers.split(",")):
            _time(store, w, None)
        if args.subject:
            _time(store, 1, args.subject)


if __name__ == "__main__":
    main()
