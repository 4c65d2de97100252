"""Outcome metrics of an episode (docs/model.md section 9).

Each metric is a function in :data:`REGISTRY` returning ``(value, valid)`` arrays (B,);
:func:`compute` evaluates all of them on a :class:`~scpipeline.core.types.Rollout`.
Averages elsewhere skip rows whose ``valid`` is False. The metrics are functions of the
per-episode reductions of :mod:`scpipeline.core.reductions` (the (B, T) records are reduced
there, from the records or online in the rollout loop).

Event times (entering, clearing) are interpolated linearly inside the integration step in
which they happen. "TTA" is always the paper's time-to-arrive, never time-to-accident.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from scpipeline.contract import outcomes, vocabulary
from scpipeline.core import batch, reductions, types
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.core.types import Facts, Rollout

__all__ = ["METRIC_NAMES", "REGISTRY", "Outcomes", "compute", "facts", "speed_bin"]


def speed_bin(v_kmh: np.ndarray, params: Params) -> np.ndarray:
    """Speed-bin label per initial speed (km/h): Low, LowMid, Mid, High, or "" if outside.

    Edges from ``metrics.speed_bin_edges_kmh`` (left-closed, the last bin closed on both
    ends); with ``metrics.bins_open_ended`` speeds below the first edge count as Low and
    above the last as High.
    """
    e = params.metrics.speed_bin_edges_kmh
    v = np.asarray(v_kmh, dtype=float)
    idx = np.searchsorted(np.asarray(e), v, side="right") - 1
    idx = np.where(v == e[-1], len(e) - 2, idx)
    if params.metrics.bins_open_ended:
        idx = np.clip(idx, 0, len(e) - 2)
    out = np.full(v.shape, "", dtype=object)
    ok = (idx >= 0) & (idx <= len(e) - 2) & np.isfinite(v)
    out[ok] = np.asarray(vocabulary.SPEED_BINS, dtype=object)[idx[ok]]
    return out


@dataclass
class _Context:
    """What the metrics are computed from: the per-episode reductions and markers."""

    f: Facts
    r: Rollout
    c: Crossing
    p: Params
    speed_limit_kmh: np.ndarray

    @property
    def n(self) -> int:
        return int(self.r.k_switch.shape[0])

    @cached_property
    def has_interaction(self) -> np.ndarray:
        return np.asarray(self.f.inter_steps > 0)

    @cached_property
    def at_end(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Distances to the entry and speeds at the end: ``(av_d, av_v, hv_d, hv_v)``."""
        c, f = self.c, self.f
        return c.av_entry_s - f.end_av_s, f.end_av_v, c.hv_entry_s - f.end_hv_s, f.end_hv_v

    @cached_property
    def leader_is_av(self) -> np.ndarray:
        """At the end: the AV reached first (ties: the one that entered earlier, then AV)."""
        t_av, t_hv = self.f.t_enter_av, self.f.t_enter_hv
        av_in, _, hv_in, _ = self.at_end
        av_reached = av_in <= 0
        hv_reached = hv_in <= 0
        both = av_reached & hv_reached
        earlier = np.where(np.isnan(t_hv), True, np.where(np.isnan(t_av), False, t_av <= t_hv))
        return np.where(both, earlier, av_reached)

    @cached_property
    def tta(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(tta, full_stop, lag_distance, lag_speed)`` of the lagging vehicle at the end."""
        av_d, av_v, hv_d, hv_v = self.at_end
        lead_av = self.leader_is_av
        lag_d = np.where(lead_av, hv_d, av_d)
        lag_v = np.where(lead_av, hv_v, av_v)
        both = (av_d <= 0) & (hv_d <= 0)
        stopped = (lag_v < self.p.metrics.full_stop_speed) & ~both
        with np.errstate(divide="ignore", invalid="ignore"):
            tta = np.where(both, 0.0, np.maximum(lag_d, 0.0) / lag_v)
        tta = np.where(stopped, -1.0, tta)
        return tta, stopped, np.maximum(lag_d, 0.0), lag_v

    @cached_property
    def full_stop(self) -> np.ndarray:
        """The lagging vehicle stopped at the end (TTA = -1); with ``metrics.full_stop_rule``
        ``courtesy`` only where AEB never engaged (a stop forced by AEB is a danger case)."""
        stop = self.tta[1] & self.r.ended
        if self.p.metrics.full_stop_rule == "courtesy":
            stop = stop & ~self.f.aeb_any
        return stop


MetricFn = Callable[[_Context], tuple[np.ndarray, np.ndarray]]
REGISTRY: dict[str, MetricFn] = {}


def metric(name: str) -> Callable[[MetricFn], MetricFn]:
    def register(fn: MetricFn) -> MetricFn:
        REGISTRY[name] = fn
        return fn

    return register


def _ok(ctx: _Context) -> np.ndarray:
    return ctx.r.ended.copy()


@metric("initial_speed_kmh")
def _initial_speed(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.f.init_hv_v * 3.6, ctx.r.k_switch >= 0


@metric("leader")
def _leader(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    lead = np.where(ctx.leader_is_av, "av", "hv").astype(object)
    return np.where(ctx.r.ended, lead, "none").astype(object), _ok(ctx)


@metric("tta_s")
def _tta(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.tta[0], _ok(ctx)


@metric("full_stop")
def _full_stop(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.full_stop.copy(), _ok(ctx)


@metric("full_stop_by")
def _full_stop_by(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """The vehicle that made the full stop: the lagging one (the AV leads: the truck)."""
    by = np.where(ctx.leader_is_av, "hv", "av").astype(object)
    return np.where(ctx.full_stop, by, "none").astype(object), _ok(ctx)


@metric("lag_distance_m")
def _lag_distance(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.tta[2], _ok(ctx)


@metric("lag_speed_mps")
def _lag_speed(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.tta[3], _ok(ctx)


@metric("aeb")
def _aeb(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.f.aeb_any.copy(), ctx.r.k_switch >= 0


@metric("danger")
def _danger(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    tta = ctx.tta[0]
    close = (tta >= 0) & (tta < ctx.p.aeb.tta_threshold_s) & ctx.r.ended
    return ctx.f.aeb_any | close, _ok(ctx)


@metric("failed")
def _failed(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """The HV exceeded the limit by ``failed_overspeed_kmh`` before the end."""
    limit = types.kmh(ctx.speed_limit_kmh + ctx.p.scenario.failed_overspeed_kmh) * np.ones(ctx.n)
    return ctx.f.hv_v_max_until_end > limit, np.ones(ctx.n, dtype=bool)


@metric("pet_s")
def _pet(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """Post-encroachment time (Allen 1978): lagger's entry minus leader's exit."""
    av_in, hv_in = ctx.f.t_enter_av, ctx.f.t_enter_hv
    av_out, hv_out = ctx.f.t_clear_av, ctx.f.t_clear_hv
    av_first = np.where(np.isnan(hv_in), True, np.where(np.isnan(av_in), False, av_in <= hv_in))
    lead_out = np.where(av_first, av_out, hv_out)
    lag_in = np.where(av_first, hv_in, av_in)
    pet = lag_in - lead_out
    valid = ~np.isnan(pet) & ~(np.isnan(av_in) & np.isnan(hv_in))
    pet = np.where(np.isnan(lag_in) & ~np.isnan(lead_out), np.inf, pet)
    return pet, valid


@metric("min_ta_s")
def _min_ta(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """Minimum time advantage |t_AV - t_HV| of constant-speed arrival times, both outside."""
    return ctx.f.min_ta, ctx.f.min_ta_any


@metric("collision")
def _collision(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """Footprints overlap at any valid step (separating-axis test)."""
    return ctx.f.collision.copy(), np.ones(ctx.n, dtype=bool)


@metric("blind_zone_time_s")
def _bz_time(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.f.hidden_steps * ctx.r.dt, ctx.r.k_switch >= 0


@metric("f_min")
def _f_min(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    any_step = ctx.has_interaction
    return np.where(any_step, ctx.f.f_min, np.nan), any_step


@metric("f_mean")
def _f_mean(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    # Summed in step order over each episode's own interaction steps, so that the value
    # does not depend (even in the last bit) on the other episodes of the batch.
    cnt = ctx.f.inter_steps
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = ctx.f.f_sum / cnt
    return mean, cnt > 0


@metric("f_end")
def _f_end(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """F of the AV as the truck driver sees it at the end (positions at the end step)."""
    ok = _ok(ctx) & (ctx.r.k_switch >= 0)
    f = np.full(ctx.n, np.nan)
    rows = np.flatnonzero(ok)
    if rows.size:
        f[rows] = reductions.observe_rows(
            ctx.c, ctx.f.end_av_s[rows], ctx.f.end_hv_s[rows], rows, ctx.p
        )[0]
    return f, ok


@metric("decision_switches")
def _switches(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.f.switches.copy(), ctx.r.k_switch >= 0


@metric("av_peak_decel_mps2")
def _peak_decel(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return np.maximum(ctx.f.av_neg_a_max, 0.0), ctx.has_interaction


@metric("av_peak_jerk_mps3")
def _peak_jerk(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.f.jerk_max.copy(), ctx.f.jerk_any.copy()


@metric("hv_peak_decel_mps2")
def _hv_peak_decel(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return np.maximum(ctx.f.hv_neg_a_max, 0.0), ctx.has_interaction


@metric("av_clear_time_s")
def _av_clear(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    t = ctx.f.t_clear_av - np.maximum(ctx.r.k_switch, 0) * ctx.r.dt
    return t, ~np.isnan(t) & (ctx.r.k_switch >= 0)


@metric("interaction_time_s")
def _duration(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return (ctx.r.k_end - ctx.r.k_switch) * ctx.r.dt, _ok(ctx) & (ctx.r.k_switch >= 0)


@metric("late_seen_s")
def _late_seen(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """Time from the driver noticing the AV to the end (reactive driver only)."""
    t = ctx.r.k_end * ctx.r.dt - ctx.r.hv_t_aware
    # A driver who notices the AV only after the end never saw it coming: not valid.
    return t, ~np.isnan(t) & ctx.r.ended & (t >= 0)


@metric("av_yielded")
def _av_yielded(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """The AV let the HV reach the conflict area first."""
    return ctx.r.ended & ~ctx.leader_is_av, _ok(ctx)


if tuple(REGISTRY) != outcomes.METRIC_NAMES:  # the contract's columns, in its order
    raise RuntimeError(f"metrics {tuple(REGISTRY)} differ from the contract's")
METRIC_NAMES = outcomes.METRIC_NAMES


@dataclass(frozen=True)
class Outcomes:
    """Per-episode metric values and validity flags, keyed by metric name."""

    values: dict[str, np.ndarray]
    valid: dict[str, np.ndarray]
    speed_bin: np.ndarray

    def take(self, idx: np.ndarray | slice) -> Outcomes:
        """The outcomes of the episodes ``idx``."""
        return Outcomes(
            values={k: v[idx] for k, v in self.values.items()},
            valid={k: v[idx] for k, v in self.valid.items()},
            speed_bin=self.speed_bin[idx],
        )

    def row(self, i: int) -> dict[str, object]:
        """One episode's outcomes as plain Python values (invalid values become None)."""
        out: dict[str, object] = {}
        for name, v in self.values.items():
            val = v[i]
            ok = bool(self.valid[name][i])
            if isinstance(val, np.generic):
                val = val.item()
            out[name] = val if ok else None
            out[f"{name}_valid"] = ok
        out["speed_bin"] = self.speed_bin[i] or None
        return out


#: Target (B, T) elements per block of rows in :func:`compute`.
_BLOCK_ELEMENTS = 1 << 16


def facts(r: Rollout, crossing: Crossing, params: Params) -> Facts:
    """The per-episode reductions of a rollout: those it accumulated online
    (``Options(record=False)``), else from its records, in blocks of rows so that the
    (B, T) temporaries stay small (in cache, no page faults of fresh large arrays)."""
    if r.facts is not None:
        return r.facts
    n = int(r.av_s.shape[0])
    rows_per_block = max(1, _BLOCK_ELEMENTS // max(r.n_steps, 1))
    if rows_per_block >= n:
        return reductions.from_records(r, crossing, params)
    parts = []
    for lo in range(0, n, rows_per_block):
        rows = slice(lo, min(lo + rows_per_block, n))
        parts.append(reductions.from_records(batch.take(r, rows), crossing.take(rows), params))
    return batch.concat(parts)


def compute(
    r: Rollout, crossing: Crossing, params: Params, speed_limit_kmh: np.ndarray
) -> Outcomes:
    """All metrics of :data:`REGISTRY` for a rollout batch."""
    n = int(r.k_switch.shape[0])
    limit = np.asarray(speed_limit_kmh, dtype=float) * np.ones(n)
    ctx = _Context(facts(r, crossing, params), r, crossing, params, limit)
    values: dict[str, np.ndarray] = {}
    valid: dict[str, np.ndarray] = {}
    for name, fn in REGISTRY.items():
        values[name], valid[name] = fn(ctx)
    bins = speed_bin(values["initial_speed_kmh"], params)
    bins = np.where(valid["initial_speed_kmh"], bins, "")
    return Outcomes(values=values, valid=valid, speed_bin=bins)
