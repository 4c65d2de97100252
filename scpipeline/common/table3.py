"""Table 3's cells counted from per-episode outcomes, and how far two Table 3s are apart.

One counting rule for the population fit (:mod:`scpipeline.explore.fit`, from rollout
outcomes) and the report's replication section (from the ``episodes`` table): per algorithm,
the effective interactions per speed bin, danger cases in Low+LowMid and in Mid+High, full
stops (effective interactions only), and the failed interactions. docs/model.md section 11.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Final

import numpy as np
from numpy.typing import ArrayLike

from scpipeline.contract import paper, vocabulary

__all__ = ["EXPECTED_FLOOR", "cells", "pearson_residuals", "poisson_deviance", "target_of"]

#: Expected counts are floored at this in the deviance and the residuals (a cell the model
#: never produces would otherwise make one observation infinitely unlikely).
EXPECTED_FLOOR: Final = 0.5

Cells = dict[tuple[str, str], float]


def cells(
    algorithm: ArrayLike,
    speed_bin: ArrayLike,
    danger: ArrayLike,
    full_stop: ArrayLike,
    failed: ArrayLike,
    algorithms: Sequence[str] = vocabulary.ALGORITHMS,
) -> Cells:
    """The Table 3 counts ``{(algorithm, cell): count}`` of a set of episodes (arrays (B,);
    ``danger``, ``full_stop`` and ``failed`` boolean, False where not valid)."""
    alg = np.asarray(algorithm).astype(str)
    bins = np.asarray(speed_bin).astype(str)
    dng = np.asarray(danger, dtype=bool)
    stop = np.asarray(full_stop, dtype=bool)
    fail = np.asarray(failed, dtype=bool)
    low = np.isin(bins, ("Low", "LowMid"))
    high = np.isin(bins, ("Mid", "High"))
    out: Cells = {}
    for a in algorithms:
        eff = (alg == a) & ~fail
        for b in vocabulary.SPEED_BINS:
            out[(a, f"total_{vocabulary.SPEED_BIN_KEYS[b]}")] = float(np.sum(eff & (bins == b)))
        out[(a, "danger_low_lowmid")] = float(np.sum(eff & dng & low))
        out[(a, "danger_mid_high")] = float(np.sum(eff & dng & high))
        out[(a, "full_stop")] = float(np.sum(eff & stop))
        out[(a, "failed")] = float(np.sum((alg == a) & fail))
    return out


def target_of(table: Mapping[str, paper.Table3Row] = paper.TABLE3) -> Cells:
    """A Table 3 (the paper's by default) as cells."""
    return {
        (alg, cell): float(getattr(row, cell))
        for alg, row in table.items()
        for cell in paper.TABLE3_CELLS
    }


def poisson_deviance(observed: Mapping[tuple[str, str], float], expected: Cells) -> float:
    """``D = 2 * sum(o * ln(o / e) - (o - e))`` over the observed cells, ``e`` floored at
    :data:`EXPECTED_FLOOR` (``o ln(o/e)`` is 0 for ``o = 0``)."""
    total = 0.0
    for key, o in observed.items():
        e = max(float(expected.get(key, 0.0)), EXPECTED_FLOOR)
        term = o * math.log(o / e) if o > 0 else 0.0
        total += term - (o - e)
    return 2.0 * total


def pearson_residuals(observed: Mapping[tuple[str, str], float], expected: Cells) -> Cells:
    """``(o - e) / sqrt(e)`` per observed cell, ``e`` floored at :data:`EXPECTED_FLOOR`."""
    out: Cells = {}
    for key, o in observed.items():
        e = max(float(expected.get(key, 0.0)), EXPECTED_FLOOR)
        out[key] = (o - e) / math.sqrt(e)
    return out
