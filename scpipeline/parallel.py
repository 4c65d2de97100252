"""Worker processes for the commands that take ``--workers``.

Workers are started with the ``spawn`` method, never ``fork``: the parent has usually
started polars' (and Arrow's) thread pools by then, and a child forked while one of those
threads holds a lock can hang for ever. Spawned workers import what they need afresh
(about a second each), so the pool pays off for jobs of several seconds.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

__all__ = ["process_pool"]


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
