"""Cost of the population fit (``scpipe fit``): the objective's rollouts per second and the
wall time of a fit for a given budget.

    python benchmarks/bench_fit.py [--replicates 1,4,8] [--budget design=2,refine=2,...]
                                   [--workers 2] [--subjects 24]

Part 1 evaluates the objective at the default parameters (one point, both ``rss.response``
modes: the whole design in the first, the RSS rows again in the second) on ``R`` replicate
studies of the paper's design, for each ``--replicates``, and prints the interactions
simulated per second (wall and CPU time of this process). Part 2 runs the whole fit
against the paper's Table 3 with ``--budget`` in ``--workers`` processes and prints its
wall time, its evaluations and the seconds per evaluation, from which a budget for a
given time can be scaled (the preset's: docs/model.md section 11). The machine may be
shared: the CPU time is given beside the wall time.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

from scpipeline.common import table3
from scpipeline.contract import paper, vocabulary
from scpipeline.core.params import Params
from scpipeline.explore import fit, fit_study


def objective_rate(replicates: list[int], n_subjects: int) -> None:
    """Rollouts per second of one evaluation (both modes) for each R."""
    design = fit_study.Design(n_subjects=n_subjects)
    target = table3.target_of(paper.TABLE3)
    space = fit.search_space()
    x = tuple((d.lo + d.hi) / 2 for d in space)
    print(f"objective: one point, both RSS modes, {n_subjects} subjects x 3 blocks x 3 algorithms")
    print(f"{'R':>4} {'rollouts':>9} {'wall s':>8} {'cpu s':>8} {'rollouts/s':>11}")
    for r in replicates:
        problem = fit._Problem(design, Params(), space, fit.RESPONSE_MODES, tuple(range(r)), target)
        per_study = n_subjects * 3 * (len(vocabulary.ALGORITHMS) + len(fit.RESPONSE_ALGORITHMS))
        t0, c0 = time.perf_counter(), time.process_time()
        fit._evaluate(problem, x, fit.RESPONSE_MODES, "bench")
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = per_study * r
        print(f"{r:>4} {n:>9} {wall:>8.1f} {cpu:>8.1f} {n / wall:>11.1f}")


def fit_time(budget: fit.Budget, workers: int, n_subjects: int) -> None:
    """Wall time of a whole fit against the paper's Table 3."""
    t0 = time.perf_counter()
    result = fit.fit(
        table3.target_of(paper.TABLE3),
        fit_study.Design(n_subjects=n_subjects),
        budget=budget,
        workers=workers,
    )
    wall = time.perf_counter() - t0
    n = result.evaluations
    heldout = budget.validation + budget.bootstrap
    print(f"fit: budget {budget.text()}, {workers} workers")
    print(
        f"  wall {wall:.1f} s; {n} evaluations, {heldout} held-out studies; "
        f"deviance {result.deviance:.1f}, p {result.p_value:.3f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--replicates", default="1,4,8")
    ap.add_argument(
        "--budget", default="design=2,refine=2,replicates=4,starts=1,validation=8,bootstrap=8"
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--subjects", type=int, default=paper.SUBJECTS)
    ap.add_argument("--skip-fit", action="store_true", help="Only part 1.")
    args = ap.parse_args()
    cpu = platform.processor() or platform.machine()
    print(f"{cpu}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    objective_rate([int(r) for r in args.replicates.split(",")], args.subjects)
    if not args.skip_fit:
        fit_time(fit.Budget.parse(args.budget), args.workers, args.subjects)


if __name__ == "__main__":
    main()
