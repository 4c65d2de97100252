"""Worker processes: the pool behind ``--workers``, and batched outcomes across processes.

Workers are never forked from the process that asks for them: by then it has usually
started polars' (and Arrow's) thread pools, and a child forked while one of those threads
holds a lock can hang for ever. They are forked from a *fork server* instead
(``multiprocessing``'s ``forkserver`` method): a fresh process started with the first pool
a process makes, which imports the modules of :data:`PRELOAD` that the process has
imported (:func:`process_pool`) and runs nothing else. Those are the libraries and rooms
whose import starts no thread a fork could catch holding a lock: numpy and scipy (their
OpenBLAS threads are stopped around a fork), the core and this module. polars is not
among them: it starts threads of its own when it is imported (a cleaner of spilled files,
jemalloc's), and so do pyarrow and deltalake (pandas imports pyarrow); a worker imports
them, and the modules that use them, itself. A rollout worker (the fit, calibration,
identification, :func:`outcomes`) then starts with what it needs loaded, where a spawned
one imported numpy, scipy and the core afresh in every pool. A worker takes the
environment of the process that made its pool, as a spawned one did (the fork server's is
that of the moment it started), its working folder and ``sys.path``.
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
import sys
from collections.abc import Iterable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Final

import numpy as np

from scpipeline.core import batch, metrics, rollout, types
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params

__all__ = ["PRELOAD", "outcomes", "process_pool", "server_preload"]


#: What a fork server may import (module docstring): these modules, and the modules of
#: these rooms of the project, when the process that starts it has imported them.
PRELOAD: Final = (
    "numpy",
    "scipy.fft",
    "scipy.optimize",
    "scipy.signal",
    "scipy.special",
    "scipy.stats",
    "scpipeline.common.parallel",
)
_PRELOAD_ROOMS: Final = ("scpipeline.core.",)


def process_pool(workers: int, *, preload: Iterable[str] = ()) -> ProcessPoolExecutor:
    """A pool of ``workers`` processes forked from this process's fork server (module
    docstring). The server, started with the first pool, imports the modules of
    :data:`PRELOAD` imported so far (and what they import), and those of ``preload``
    (modules of :data:`PRELOAD` the pool's tasks will need, which this process has not
    imported: the server imports them once instead of every worker); a worker imports any
    other module it needs itself. A server already running keeps what it has."""
    wanted = set(preload)
    if not wanted <= set(PRELOAD):
        raise ValueError(f"not a module a fork server may import: {sorted(wanted - set(PRELOAD))}")
    context = multiprocessing.get_context("forkserver")
    # Read when the server starts, once.
    context.set_forkserver_preload(sorted(wanted.union(server_preload())))
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=context,
        initializer=_adopt_environment,
        initargs=(dict(os.environ),),
    )


def server_preload() -> list[str]:
    """What a fork server started now would import: the modules of :data:`PRELOAD` and
    of its rooms that this process has imported, sorted."""
    loaded = list(sys.modules)
    return sorted(n for n in loaded if n in PRELOAD or n.startswith(_PRELOAD_ROOMS))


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
