"""Worker processes: the pool behind ``--workers``, and batched outcomes across processes.

Workers are never forked from the process that asks for them: by then it has usually
started polars' (and Arrow's) thread pools, and a child forked while one of those threads
holds a lock can hang for ever. They are forked from a *fork server* instead
(``multiprocessing``'s ``forkserver`` method): a fresh, single-threaded process started on
the first pool a process makes, which imports this project's modules the process has
imported (:func:`process_pool`) and runs nothing else. A worker then starts in a few
milliseconds with those modules loaded, where a spawned one imported them afresh (about
two seconds each: numpy, polars, scipy, ...), and a process that makes many pools (a test
worker, ``scpipe demo``) pays for the imports once. A worker takes the environment of the
process that made its pool, as a spawned one did (the fork server's is that of the
moment it started), its working folder and ``sys.path``.
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
import sys
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from scpipeline.core import batch, metrics, rollout, types
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params

__all__ = ["outcomes", "process_pool"]


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` processes forked from this process's fork server (module
    docstring). The server, started with the first pool, preloads the modules of this
    project imported so far (and whatever they import); a worker imports any other module
    it needs itself."""
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(_preload())  # read when the server starts, once
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=context,
        initializer=_adopt_environment,
        initargs=(dict(os.environ),),
    )


def _preload() -> list[str]:
    """The modules of this project imported by this process, sorted (a module run as
    ``__main__`` is imported by each worker itself, as ``multiprocessing`` does)."""
    return sorted(n for n in list(sys.modules) if n == "scpipeline" or n.startswith("scpipeline."))


def _adopt_environment(environment: dict[str, str]) -> None:
    """Make a worker's environment that of the process that made its pool."""
    if dict(os.environ) != environment:
        os.environ.clear()
        os.environ.update(environment)


@dataclass(frozen=True)
class _Block:
    """The per-episode inputs of one block of episodes (:func:`batch.take` selects them)."""

    crossing: Crossing
    start: types.Start
    av: types.AVPolicy
    hv: types.TruckSource


def _block(args: tuple[_Block, Params, int | None]) -> metrics.Outcomes:
    b, params, max_steps = args
    options = types.Options(record=False, max_steps=max_steps)
    r = rollout.rollout(b.crossing, b.start, av=b.av, hv=b.hv, params=params, options=options)
    return metrics.compute(r, b.crossing, params, b.start.speed_limit_kmh)


def _concat(parts: list[metrics.Outcomes]) -> metrics.Outcomes:
    if len(parts) == 1:
        return parts[0]
    keys = parts[0].values.keys()
    return metrics.Outcomes(
        values={k: np.concatenate([p.values[k] for p in parts]) for k in keys},
        valid={k: np.concatenate([p.valid[k] for p in parts]) for k in keys},
        speed_bin=np.concatenate([p.speed_bin for p in parts]),
    )


def outcomes(
    crossing: Crossing,
    start: types.Start,
    *,
    av: types.AVPolicy,
    hv: types.TruckSource,
    params: Params,
    max_steps: int | None = None,
    workers: int = 1,
    pool: Executor | None = None,
) -> metrics.Outcomes:
    """The outcome metrics of an outcomes-only rollout of the batch, in ``workers``
    contiguous blocks of episodes run in ``pool`` (a new :func:`process_pool` if None;
    in this process if ``workers`` is 1).

    Each episode's result depends on that episode only, so the values are those of one
    outcomes-only rollout of the whole batch, whatever the number of workers (tested).
    The reactive driver's defaults (traits from the start speed, seeds ``0..B-1``) are
    fixed for the whole batch before it is split.
    """
    n = start.n
    if isinstance(hv, types.ReactiveTruck):
        hv = hv.filled(start, params.driver)
    blocks = max(1, min(workers, n))
    edges = np.linspace(0, n, blocks + 1).round().astype(int)
    whole = _Block(crossing, start, av, hv)
    jobs = [
        (batch.take(whole, slice(int(lo), int(hi))), params, max_steps)
        for lo, hi in itertools.pairwise(edges)
    ]
    if blocks == 1:
        return _block(jobs[0])
    if pool is not None:
        return _concat(list(pool.map(_block, jobs)))
    with process_pool(blocks) as own:
        return _concat(list(own.map(_block, jobs)))
