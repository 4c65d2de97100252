"""Cost of the population fit (``scpipe fit``): the design stage's rollouts per CPU-second
and the time of a whole fit for a given budget, batched and (``--unbatched``) the earlier
path beside it.

    python benchmarks/bench_fit.py [--points 16] [--replicates 16] [--unbatched]
                                   [--budget design=16,refine=40,...] [--workers 2]
                                   [--free NAME ...] [--skip-fit] [--subjects 24]

Part 1 evaluates the design stage of the fit (the base point and ``--points`` Sobol points,
each in both ``rss.response`` modes, on ``--replicates`` studies of the paper's design) in
this process and prints the interactions simulated per wall- and CPU-second
(``time.process_time``). Part 2 runs the whole fit against the paper's Table 3 with
``--budget`` in ``--workers`` processes and prints its wall and CPU time (this process and
its workers), its evaluations and its deviance. With ``--unbatched`` each part also runs
the earlier path (``fit_study.Design(batched=False)``: the replicates of one candidate in
one rollout per algorithm, each study's run-up its own, one candidate at a time); both
paths give the same trace, which is checked. The defaults of ``--free`` and ``--budget``
are those of the preset's earlier fit (docs/model.md section 11.1). The machine may be
shared: the load is printed, and the CPU time beside the wall time.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from scpipeline.common import table3
from scpipeline.contract import paper
from scpipeline.explore import fit, fit_study

#: The free parameters and budget of the preset's earlier fit.
EARLIER_FREE = (
    "study.run_up_m",
    "driver.a_run_mps2",
    "driver.b_yield_mps2",
    "driver.delta_mean",
    "driver.delta_sd",
)
EARLIER_BUDGET = "design=16,refine=40,replicates=16,starts=1,validation=16,bootstrap=48"


@dataclass
class _Counting:
    """A design that counts the interactions it simulates (in this process only)."""

    design: fit_study.Design
    episodes: int = field(default=0)

    @property
    def algorithms(self) -> tuple[str, ...]:
        return self.design.algorithms

    @property
    def batched(self) -> bool:
        return self.design.batched

    def simulate_studies(self, studies: Sequence[fit_study.Study]) -> list[table3.Cells]:
        blocks = 3 * self.design.n_subjects
        self.episodes += sum(blocks * len(s.algorithms or self.algorithms) for s in studies)
        return self.design.simulate_studies(studies)


def _cpu() -> float:
    """CPU seconds of this process and its reaped workers."""
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + kids.ru_utime + kids.ru_stime


def _timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    t0, c0 = time.perf_counter(), _cpu()
    out = fn()
    return out, time.perf_counter() - t0, _cpu() - c0


def _trace(evals: Sequence[fit.Evaluation]) -> list[tuple[Any, ...]]:
    return [(e.x, e.readings, e.deviance, e.expected) for e in evals]


def design_rate(points: int, replicates: int, free: list[str], paths: list[bool], n: int) -> None:
    """Rollouts per CPU-second of the design stage, for each path (batched or not)."""
    target = table3.target_of(paper.TABLE3)
    budget = fit.Budget(design=points, replicates=replicates)
    print(
        f"design stage: base + {points} points x {replicates} replicates, "
        f"{n} subjects x 3 blocks, free {', '.join(free)}, 1 process"
    )
    print(f"{'path':>10} {'rollouts':>9} {'wall s':>8} {'cpu s':>8} {'/wall-s':>8} {'/cpu-s':>8}")
    traces = []
    for batched in paths:
        design = _Counting(fit_study.Design(n_subjects=n, batched=batched))
        evals, wall, cpu = _timed(
            lambda d=design: fit.design_stage(target, d, free=free, budget=budget)  # type: ignore[misc]
        )
        traces.append(_trace(evals))
        k = design.episodes
        name = "batched" if batched else "unbatched"
        print(f"{name:>10} {k:>9} {wall:>8.1f} {cpu:>8.1f} {k / wall:>8.0f} {k / cpu:>8.0f}")
    if len(traces) == 2:
        print(f"  same candidates, cells and deviances: {traces[0] == traces[1]}")


def fit_time(budget: fit.Budget, free: list[str], workers: int, paths: list[bool], n: int) -> None:
    """Wall and CPU time of a whole fit against the paper's Table 3, for each path."""
    target = table3.target_of(paper.TABLE3)
    print(f"fit: budget {budget.text()}, free {', '.join(free)}, {workers} workers")
    results = []
    for batched in paths:
        design = fit_study.Design(n_subjects=n, batched=batched)
        r, wall, cpu = _timed(
            lambda d=design: fit.fit(target, d, free=free, budget=budget, workers=workers)  # type: ignore[misc]
        )
        results.append(r)
        name = "batched" if batched else "unbatched"
        print(
            f"  {name:>9}: wall {wall:.1f} s, cpu {cpu:.1f} s; {r.evaluations} evaluations, "
            f"{budget.validation + budget.bootstrap} held-out studies; "
            f"deviance {r.deviance:.2f}, p {r.p_value:.3f}"
        )
    if len(results) == 2:
        a, b = results
        same = _trace(a.trace) == _trace(b.trace) and (a.deviance, a.p_value) == (
            b.deviance,
            b.p_value,
        )
        print(f"  same trace, deviance and p-value: {same}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--points", type=int, default=16, help="Sobol points of part 1.")
    ap.add_argument("--replicates", type=int, default=16, help="Replicates of part 1.")
    ap.add_argument("--budget", default=EARLIER_BUDGET, help="Budget of part 2.")
    ap.add_argument("--free", action="append", help="A free parameter (default: the preset's).")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--subjects", type=int, default=paper.SUBJECTS)
    ap.add_argument("--unbatched", action="store_true", help="Also run the earlier path.")
    ap.add_argument("--skip-design", action="store_true", help="Only part 2.")
    ap.add_argument("--skip-fit", action="store_true", help="Only part 1.")
    args = ap.parse_args()
    free = list(args.free or EARLIER_FREE)
    paths = [True, False] if args.unbatched else [True]
    cpu = platform.processor() or platform.machine()
    print(f"{cpu}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    if not args.skip_design:
        design_rate(args.points, args.replicates, free, paths, args.subjects)
    if not args.skip_fit:
        fit_time(fit.Budget.parse(args.budget), free, args.workers, paths, args.subjects)
    print(f"load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
