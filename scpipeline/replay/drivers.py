"""The identified truck drivers: the traits :mod:`scpipeline.replay.identify` estimates,
their bounds and prior, and the per-episode traits of a store's ``driver_traits`` rows
(the ``identified`` truck of a replay) or ``driver_truth`` rows (the ``true`` truck of a
synthetic study).

A subject's driver (docs/model.md section 8.2) is the reactive driver of section 8 with
its ``tau_detect``, ``rho``, ``g_crit`` and ``g_0``, per speed-limit block (as the model
draws them) its ``a_run`` and ``b_yield``, and per episode its ``v_des`` (``limit (1 +
delta)`` but for the episode's own deviation, as the model draws it). The
bounds are the population's ranges (``delta``: its mean +- 3 sd), the prior centre the
middle of each, the prior sd its half-width (weak: the population itself is narrower).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import polars as pl

from scpipeline.core import driver as drv
from scpipeline.core.params import DriverParams

__all__ = [
    "BLOCK_TRAITS",
    "SUBJECT_TRAITS",
    "TRAITS",
    "Trait",
    "episode_traits",
    "nan_traits",
    "truth_traits",
]


@dataclass(frozen=True)
class Trait:
    """One identified trait: its column in ``driver_traits``, the field of
    :class:`~scpipeline.core.driver.DriverTraits` it sets (``delta`` sets ``v_des``), whether
    it is per subject or per speed-limit block, and its unit."""

    column: str
    field: str
    level: str
    unit: str

    def bounds(self, d: DriverParams) -> tuple[float, float]:
        """The population's range of the trait (``delta``: mean +- 3 sd)."""
        if self.column == "delta":
            half = 3.0 * max(d.delta_sd, 0.01)
            return (d.delta_mean - half, d.delta_mean + half)
        lo, hi = getattr(d, self.column)
        return (float(lo), float(hi))

    def prior(self, d: DriverParams) -> tuple[float, float]:
        """The prior's centre and sd: the middle of the bounds and their half-width."""
        lo, hi = self.bounds(d)
        return ((lo + hi) / 2, max((hi - lo) / 2, 1e-9))


#: The traits, per subject then per block.
SUBJECT_TRAITS: Final = (
    Trait("delta", "v_des", "subject", "1 (v_des = limit (1 + delta))"),
    Trait("tau_detect_s", "tau_detect", "subject", "s"),
    Trait("rho_s", "rho", "subject", "s"),
    Trait("g_crit_s", "g_crit", "subject", "s"),
    Trait("g_0_s", "g_0", "subject", "s"),
)
BLOCK_TRAITS: Final = (
    Trait("a_run_mps2", "a_run", "block", "m/s^2"),
    Trait("b_yield_mps2", "b_yield", "block", "m/s^2"),
)
TRAITS: Final = SUBJECT_TRAITS + BLOCK_TRAITS


def nan_traits(n: int) -> drv.DriverTraits:
    """Traits of ``n`` episodes without a driver (all NaN)."""
    nan = np.full(n, np.nan)
    return drv.DriverTraits(*(nan.copy() for _ in range(7)))


def episode_traits(table: pl.DataFrame, episode_id: list[str]) -> drv.DriverTraits:
    """The identified traits of each episode (its ``driver_traits`` row: the episode's
    ``v_des``, its subject's traits and its block's ``a_run`` and ``b_yield``; NaN where
    there is none)."""
    return _joined(table, episode_id, _COLUMNS)


def truth_traits(table: pl.DataFrame, episode_id: list[str]) -> drv.DriverTraits:
    """The simulator's own traits of each episode (``driver_truth``; NaN where none)."""
    return _joined(table, episode_id, _COLUMNS)


def _joined(
    table: pl.DataFrame, episode_id: list[str], columns: dict[str, str]
) -> drv.DriverTraits:
    """The traits of each episode from the row of ``table`` with its id (``columns``: the
    column of each :class:`~scpipeline.core.driver.DriverTraits` field); NaN where none."""
    n = len(episode_id)
    if table.height == 0 or n == 0:
        return nan_traits(n)
    wanted = table.select("episode_id", *columns.values()).unique("episode_id", keep="first")
    got = pl.DataFrame({"episode_id": pl.Series(episode_id, dtype=pl.String)}).join(
        wanted, on="episode_id", how="left", maintain_order="left"
    )
    return drv.DriverTraits(
        **{f: got[c].cast(pl.Float64).fill_null(np.nan).to_numpy() for f, c in columns.items()}
    )


#: The column of each trait, in ``driver_traits`` and ``driver_truth`` alike.
_COLUMNS: Final = {
    "v_des": "v_des_mps",
    "tau_detect": "tau_detect_s",
    "rho": "rho_s",
    "g_crit": "g_crit_s",
    "g_0": "g_0_s",
    "a_run": "a_run_mps2",
    "b_yield": "b_yield_mps2",
}
