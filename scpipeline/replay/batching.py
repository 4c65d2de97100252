"""Which episodes replay together, and the order their rows are stored in.

A batch runs until its longest episode is done, so :func:`plan` cuts the episodes, sorted
by logged length, into batches of similar length; within a batch, :func:`groups` separates
the rows that need a rollout of their own (the study's and each kind of real-data row);
:func:`input_order` puts the rows of every batch back in the order of the inputs.
"""

from __future__ import annotations

import itertools

import numpy as np
import polars as pl

from scpipeline.contract import vocabulary

__all__ = ["groups", "input_order", "plan"]


def plan(length: np.ndarray, chunk: int, workers: int, max_cells: int) -> list[tuple[int, int]]:
    """Consecutive ranges of episodes sorted by logged ``length`` (ascending) to run as one
    batch each: the fewest, in a multiple of ``workers``, that hold about equal shares of
    the logged steps with none over ``chunk`` episodes or ``max_cells`` padded steps. (A
    batch costs a fixed overhead per step of its longest episode, so fewer are faster; the
    rollout's compaction of finished episodes keeps each one's cost near the sum of its
    episodes' steps.)"""
    n = int(length.size)
    if n == 0:
        return []
    w = max(workers, 1)
    work = np.cumsum(length)
    parts = -(-max(-(-n // max(chunk, 1)), 1) // w) * w
    while True:
        cuts = np.searchsorted(work, work[-1] * np.arange(1, parts) / parts, side="right")
        bounds = sorted({0, n, *(int(c) for c in cuts if 0 < c < n)})
        ranges = list(itertools.pairwise(bounds))
        if all(
            b - a <= chunk and (b - a) * (int(length[b - 1]) + 1) <= max_cells for a, b in ranges
        ):
            return ranges
        if len(ranges) >= n:  # one episode per batch: nothing smaller exists
            return ranges
        parts += w


def groups(keys: list[str]) -> list[np.ndarray]:
    """The positions of the rows of each distinct key (``ReplayInputs.group_keys``), the
    keys in the order they first appear."""
    return [np.array([j for j, k in enumerate(keys) if k == g]) for g in dict.fromkeys(keys)]


def input_order(table: pl.DataFrame) -> pl.DataFrame:
    """Rows sorted by algorithm, HV mode and the position ``_pos`` of their episode in the
    inputs (stable: the steps of one replay keep their order), whatever the batches; the
    ``_pos`` column is dropped."""
    modes = {m: i for i, m in enumerate(vocabulary.REPLAY_HV_MODES)}
    algs = {a: i for i, a in enumerate(vocabulary.ALGORITHMS)}
    return (
        table.with_columns(
            pl.col("algorithm").replace_strict(algs, return_dtype=pl.Int64).alias("_alg"),
            pl.col("hv_mode").replace_strict(modes, return_dtype=pl.Int64).alias("_mode"),
        )
        .sort(["_alg", "_mode", "_pos"], maintain_order=True)
        .drop(["_pos", "_alg", "_mode"])
    )
