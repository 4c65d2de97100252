"""Bounded Nelder-Mead that asks for its evaluations in batches (the population fit's
refinement, :mod:`scpipeline.explore.fit`).

The method is ``scipy.optimize.minimize(method="Nelder-Mead", bounds=..., options=
{"maxfev", "xatol", "fatol", "initial_simplex"})`` step for step: the same reflection,
expansion, contraction and shrink coefficients (1, 2, 1/2, 1/2), the same clipping to the
bounds, the same sorting, the same stopping tests and the same count of evaluations, so
it evaluates the same points in the same order and returns the same values (tested
against scipy). What differs is who evaluates: :func:`search` is a generator that yields
the points it needs as a batch and is sent their values, so that the points needed
together (the initial simplex, a shrink) are simulated together, and several searches can
advance in lockstep with their points in one batch (:func:`lockstep`).
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Sequence

import numpy as np

__all__ = ["Search", "lockstep", "search"]

#: A search: yields a batch of points (each (d,)), is sent their values.
Search = Generator[list[np.ndarray], list[float], None]

_RHO, _CHI, _PSI, _SIGMA = 1.0, 2.0, 0.5, 0.5


class _Budget:
    """The evaluations left; a batch beyond them is cut where scipy would stop."""

    def __init__(self, maxfev: int) -> None:
        self.left = maxfev

    def take(self, n: int) -> int:
        k = min(n, self.left)
        self.left -= k
        return k


def search(
    simplex: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    maxfev: int,
    xatol: float = 1e-4,
    fatol: float = 1e-4,
) -> Search:
    """Minimise over the box ``[lower, upper]`` from the initial ``simplex`` ((d + 1, d)),
    with at most ``maxfev`` evaluations; yields the batches of points to evaluate."""
    sim = np.asarray(simplex, dtype=float).copy()
    n = sim.shape[1]
    # A vertex beyond the upper bound is reflected into the box, then every one clipped.
    sim = np.clip(np.where(sim > upper, 2 * upper - sim, sim), lower, upper)
    fsim = np.full(n + 1, np.inf)
    budget = _Budget(maxfev)
    k = budget.take(n + 1)
    values = yield [sim[i] for i in range(k)]
    fsim[:k] = values
    sim, fsim = _sorted(sim, fsim)
    while budget.left > 0:
        if (
            np.max(np.abs(sim[1:] - sim[0])) <= xatol
            and np.max(np.abs(fsim[0] - fsim[1:])) <= fatol
        ):
            return
        xbar = np.add.reduce(sim[:-1], 0) / n
        xr = np.clip((1 + _RHO) * xbar - _RHO * sim[-1], lower, upper)
        budget.take(1)
        (fxr,) = yield [xr]
        if fxr < fsim[0]:
            xe = np.clip((1 + _RHO * _CHI) * xbar - _RHO * _CHI * sim[-1], lower, upper)
            if not budget.take(1):
                return
            (fxe,) = yield [xe]
            sim[-1], fsim[-1] = (xe, fxe) if fxe < fxr else (xr, fxr)
        elif fxr < fsim[-2]:
            sim[-1], fsim[-1] = xr, fxr
        else:
            if fxr < fsim[-1]:
                xc = np.clip((1 + _PSI * _RHO) * xbar - _PSI * _RHO * sim[-1], lower, upper)
                if not budget.take(1):
                    return
                (fxc,) = yield [xc]
                shrink = not fxc <= fxr
                if not shrink:
                    sim[-1], fsim[-1] = xc, fxc
            else:
                xcc = np.clip((1 - _PSI) * xbar + _PSI * sim[-1], lower, upper)
                if not budget.take(1):
                    return
                (fxcc,) = yield [xcc]
                shrink = not fxcc < fsim[-1]
                if not shrink:
                    sim[-1], fsim[-1] = xcc, fxcc
            if shrink:
                moved = [
                    np.clip(sim[0] + _SIGMA * (sim[j] - sim[0]), lower, upper)
                    for j in range(1, n + 1)
                ]
                k = budget.take(n)
                # Where the evaluations run out, the vertex whose evaluation was refused
                # has moved already (scipy moves it, then fails to evaluate it).
                for j in range(min(k + 1, n)):
                    sim[j + 1] = moved[j]
                if k:
                    values = yield moved[:k]
                    fsim[1 : k + 1] = values
                if k < n:
                    return
        sim, fsim = _sorted(sim, fsim)


def _sorted(sim: np.ndarray, fsim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(fsim)
    return np.take(sim, order, 0), np.take(fsim, order, 0)


def lockstep(
    searches: Sequence[Search],
    evaluate: Callable[[list[np.ndarray], list[int]], list[float]],
) -> None:
    """Run ``searches`` together: at each round the points every unfinished search asks
    for are evaluated in one call ``evaluate(points, owners)`` (the points of the searches
    in order, ``owners`` the index of the search of each), and each search is sent its own
    values."""
    pending: dict[int, list[np.ndarray]] = {}
    for k, s in enumerate(searches):
        try:
            pending[k] = next(s)
        except StopIteration:
            pass
    while pending:
        points = [x for k in pending for x in pending[k]]
        owners = [k for k in pending for _ in pending[k]]
        values = evaluate(points, owners)
        nxt: dict[int, list[np.ndarray]] = {}
        at = 0
        for k, asked in pending.items():
            mine, at = values[at : at + len(asked)], at + len(asked)
            try:
                nxt[k] = searches[k].send(mine)
            except StopIteration:
                pass
        pending = nxt
