"""Closed-loop replays: an algorithm against a reactive truck driver, from spawn
(docs/model.md section 8.2).

The truck of a closed-loop replay is the reactive driver of docs/model.md section 8 with
the traits of its mode (:data:`DRIVER_MODES`): ``reactive``, the middle of every range with
``v_des`` the logged speed before switch-on; ``identified``, its subject's identified
driver (the store's ``driver_traits``, ``scpipe identify``); ``true``, a synthetic study's
own traits (``driver_truth``). The replay starts at spawn, when the AV appears: until
switch-on the truck stays on its log while the driver perceives the logged AV (which holds
its speed before switch-on whatever the algorithm) and decides, so that the driver's
awareness and pending decision at switch-on are simulated, not reset; from switch-on the
driver drives. The rollout handed back starts at switch-on, like every other replay's.
"""

from __future__ import annotations

import dataclasses
from typing import Final

import numpy as np

from scpipeline.core import driver, geometry, metrics, rollout, types
from scpipeline.core.params import Params
from scpipeline.replay import inputs

__all__ = [
    "DRIVER_MODES",
    "OWN_DRIVERS",
    "driver_traits",
    "from_switch_on",
    "missing_reasons",
    "replay",
    "speed_rmse",
    "store_modes",
]

#: The closed-loop truck modes, and those that need a driver of the store's own.
DRIVER_MODES: Final = ("reactive", "identified", "true")
OWN_DRIVERS: Final = {"identified": "driver_traits", "true": "driver_truth"}
_MISSING: Final = {
    "identified": "no identified driver of the episode's subject (scpipe identify)",
    "true": "no true driver traits of the episode (a synthetic study's truth)",
}


def driver_traits(inp: inputs.LoggedEpisodes, hv_mode: str, params: Params) -> driver.DriverTraits:
    """The traits of each episode's driver in ``hv_mode``; where the mode has none (NaN),
    the ``reactive`` ones (the replay is then flagged: :func:`missing_reasons`)."""
    mid = driver.default_traits(inp.v_des, params.driver)
    if hv_mode == "reactive":
        return mid
    own = inp.identified if hv_mode == "identified" else inp.truth
    have = _has(own)
    return driver.DriverTraits(
        **{
            f.name: np.where(have, getattr(own, f.name), getattr(mid, f.name))
            for f in dataclasses.fields(driver.DriverTraits)
        }
    )


def _has(traits: driver.DriverTraits) -> np.ndarray:
    """Episodes whose traits are all set (B,)."""
    return np.logical_and.reduce(
        [np.isfinite(getattr(traits, f.name)) for f in dataclasses.fields(driver.DriverTraits)]
    )


def missing_reasons(inp: inputs.LoggedEpisodes, hv_mode: str, reasons: np.ndarray) -> np.ndarray:
    """``reasons`` (B,) with the episodes that have no driver of ``hv_mode`` flagged."""
    if hv_mode not in _MISSING:
        return reasons
    own = inp.identified if hv_mode == "identified" else inp.truth
    return np.where((reasons == "") & ~_has(own), _MISSING[hv_mode], reasons)


def replay(
    inp: inputs.LoggedEpisodes,
    av: types.Decide | types.DecideEach,
    hv_mode: str,
    seeds: np.ndarray,
    setting: tuple[geometry.Crossing, Params],
    record: bool,
) -> tuple[types.Rollout, metrics.Outcomes, geometry.Crossing]:
    """The AV deciding by ``av`` against the driver of ``hv_mode`` (seeds (B,)), from spawn
    (module docstring); the outcomes, and the rollout from each episode's switch-on."""
    crossing, params = setting
    av_log, hv_log = inp.spawn_logs
    start = types.Start(
        av_s=av_log.s[:, 0],
        av_v=av_log.v[:, 0],
        av_a=av_log.a[:, 0],
        hv_s=hv_log.s[:, 0],
        hv_v=hv_log.v[:, 0],
        hv_a=hv_log.a[:, 0],
        speed_limit_kmh=inp.speed_limit_kmh,
        # Real-data rows start at switch-on (no lead).
        switched_on=inp.lead == 0,
    )
    truck = types.ReactiveTruck(
        driver_traits(inp, hv_mode, params),
        seeds,
        follow=hv_log,
        follow_steps=np.asarray(inp.lead, dtype=np.int64),
    )
    # The truck's speed error from the log, counted from switch-on (before it, the truck
    # is on the log).
    after = np.arange(hv_log.valid.shape[1])[None, :] >= inp.lead[:, None]
    reference = dataclasses.replace(hv_log, valid=hv_log.valid & after)
    r = rollout.rollout(
        crossing,
        start,
        av=av,
        hv=truck,
        params=params,
        options=types.Options(record=record, hv_reference=reference),
    )
    out = metrics.compute(r, crossing, params, inp.speed_limit_kmh)
    return (from_switch_on(r, inp.lead) if record else r), out, crossing


def speed_rmse(r: types.Rollout) -> np.ndarray:
    """The RMS difference of the truck's speed from the logged one from switch-on (m/s,
    (B,)), NaN for a rollout that did not compare them (:func:`replay` does)."""
    if r.hv_speed_sse is None or r.hv_speed_steps is None:
        return np.full(r.k_switch.shape[0], np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(r.hv_speed_steps > 0, np.sqrt(r.hv_speed_sse / r.hv_speed_steps), np.nan)


def from_switch_on(r: types.Rollout, lead: np.ndarray) -> types.Rollout:
    """A recorded rollout from spawn with each episode's first ``lead[i]`` steps dropped
    (its steps shifted, padded with absent values), its step indices and awareness time
    counted from switch-on."""
    lead = np.asarray(lead, dtype=np.int64)
    if not lead.any():
        return r
    n, t = r.valid.shape
    src = np.arange(t)[None, :] + lead[:, None]
    inside = src < t
    src = np.minimum(src, t - 1)
    rows = np.arange(n)[:, None]
    changes: dict[str, object] = {}
    columns = {**types.STEP_COLUMNS, **types.DECISION_COLUMNS}
    for name, col in columns.items():
        a = getattr(r, name)
        if a is None or a.ndim < 2 or a.shape[1] != t:
            continue
        mask = inside.reshape(inside.shape + (1,) * (a.ndim - 2))
        changes[name] = np.where(mask, a[rows, src], np.asarray(col.absent, dtype=a.dtype))
    changes["valid"] = np.where(inside, r.valid[rows, src], False)

    def shifted(k: np.ndarray) -> np.ndarray:
        return np.where(k >= 0, k - lead, k)

    for name in ("k_switch", "k_end", "k_done"):
        changes[name] = shifted(getattr(r, name))
    changes["hv_t_aware"] = r.hv_t_aware - lead * r.dt
    return dataclasses.replace(r, **changes)  # type: ignore[arg-type]


def store_modes(tables: list[str] | set[str]) -> tuple[str, ...]:
    """The truck modes a replay of a store runs by default: ``log``, ``reactive``, and the
    own drivers whose table the store holds (``tables``)."""
    return ("log", "reactive", *(m for m, t in OWN_DRIVERS.items() if t in tables))
