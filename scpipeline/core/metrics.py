"""Outcome metrics of an episode (MODEL.md section 7).

Each metric is a function in :data:`REGISTRY` returning ``(value, valid)`` arrays (B,);
:func:`compute` evaluates all of them on a :class:`~scpipeline.core.rollout.Rollout`.
Averages elsewhere skip rows whose ``valid`` is False.

Event times (entering, clearing) are interpolated linearly inside the integration step in
which they happen. "TTA" is always the paper's time-to-arrive, never time-to-accident.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from scpipeline.core import geometry
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.core.rollout import DEC_GO, DEC_YIELD, Rollout, kmh, visibility_now

__all__ = ["METRIC_NAMES", "REGISTRY", "Outcomes", "compute", "speed_bin"]

SPEED_BINS = ("Low", "LowMid", "Mid", "High")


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
    out[ok] = np.asarray(SPEED_BINS, dtype=object)[idx[ok]]
    return out


def _first_crossing_time(x: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """First time (s) at which ``x`` (B, T) becomes <= 0 on valid steps, interpolated
    within the step; nan if never (or already <= 0 at step 0: then 0)."""
    hit = (x <= 0) & valid
    any_hit = hit.any(axis=1)
    k = np.argmax(hit, axis=1)
    rows = np.arange(x.shape[0])
    km1 = np.maximum(k - 1, 0)
    x0 = x[rows, km1]
    x1 = x[rows, k]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where((k > 0) & (x0 > x1), x0 / (x0 - x1), 1.0)
    t = np.where(k > 0, (km1 + np.clip(frac, 0, 1)) * dt, 0.0)
    return np.where(any_hit, t, np.nan)


@dataclass
class _Context:
    """Quantities shared by several metrics, computed once per batch."""

    r: Rollout
    c: Crossing
    p: Params
    speed_limit_kmh: np.ndarray

    @property
    def n(self) -> int:
        return int(self.r.av_s.shape[0])

    @cached_property
    def rows(self) -> np.ndarray:
        return np.arange(self.n)

    @cached_property
    def steps(self) -> np.ndarray:
        return np.arange(self.r.n_steps)[None, :]

    @cached_property
    def av_dist(self) -> np.ndarray:
        return self.c.av_distance(self.r.av_s)

    @cached_property
    def hv_dist(self) -> np.ndarray:
        return self.c.hv_distance(self.r.hv_s)

    @cached_property
    def interaction(self) -> np.ndarray:
        """Steps from switch-on to the end (inclusive), (B, T)."""
        k_end = np.where(self.r.ended, self.r.k_end, self.r.k_done)
        return (
            self.r.valid
            & (self.steps >= np.maximum(self.r.k_switch, 0)[:, None])
            & (self.steps <= k_end[:, None])
            & (self.r.k_switch >= 0)[:, None]
        )

    @cached_property
    def until_end(self) -> np.ndarray:
        k_end = np.where(self.r.ended, self.r.k_end, self.r.k_done)
        return self.r.valid & (self.steps <= k_end[:, None])

    @cached_property
    def at_end(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        k = np.maximum(self.r.k_end, 0)
        i = self.rows
        return self.av_dist[i, k], self.r.av_v[i, k], self.hv_dist[i, k], self.r.hv_v[i, k]

    @cached_property
    def t_enter(self) -> tuple[np.ndarray, np.ndarray]:
        dt = self.r.dt
        return (
            _first_crossing_time(self.av_dist, self.r.valid, dt),
            _first_crossing_time(self.hv_dist, self.r.valid, dt),
        )

    @cached_property
    def t_clear(self) -> tuple[np.ndarray, np.ndarray]:
        dt = self.r.dt
        av_left = (self.c.av_exit_s + self.c.av_length)[:, None] - self.r.av_s
        hv_left = (self.c.hv_exit_s + self.c.hv_length)[:, None] - self.r.hv_s
        return (
            _first_crossing_time(av_left, self.r.valid, dt),
            _first_crossing_time(hv_left, self.r.valid, dt),
        )

    @cached_property
    def leader_is_av(self) -> np.ndarray:
        """At the end: the AV reached first (ties: the one that entered earlier, then AV)."""
        t_av, t_hv = self.t_enter
        av_in, _, hv_in, _ = self.at_end
        av_reached = av_in <= 0
        hv_reached = hv_in <= 0
        both = av_reached & hv_reached
        earlier = np.where(np.isnan(t_hv), True, np.where(np.isnan(t_av), False, t_av <= t_hv))
        return np.where(both, earlier, av_reached)

    @cached_property
    def visibility(self) -> tuple[np.ndarray, np.ndarray]:
        f, _, hidden = visibility_now(self.c, self.r.av_s, self.r.hv_s, self.p)
        return f, hidden

    @cached_property
    def tta(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(tta, full_stop, lag_distance, lag_speed)`` of the lagging vehicle at the end."""
        av_d, av_v, hv_d, hv_v = self.at_end
        lead_av = self.leader_is_av
        lag_d = np.where(lead_av, hv_d, av_d)
        lag_v = np.where(lead_av, hv_v, av_v)
        both = (av_d <= 0) & (hv_d <= 0)
        full_stop = (lag_v < self.p.metrics.full_stop_speed) & ~both
        with np.errstate(divide="ignore", invalid="ignore"):
            tta = np.where(both, 0.0, np.maximum(lag_d, 0.0) / lag_v)
        tta = np.where(full_stop, -1.0, tta)
        return tta, full_stop, np.maximum(lag_d, 0.0), lag_v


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
    k = np.maximum(ctx.r.k_switch, 0)
    return ctx.r.hv_v[ctx.rows, k] * 3.6, ctx.r.k_switch >= 0


@metric("leader")
def _leader(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    lead = np.where(ctx.leader_is_av, "av", "hv").astype(object)
    return np.where(ctx.r.ended, lead, "none").astype(object), _ok(ctx)


@metric("tta_s")
def _tta(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.tta[0], _ok(ctx)


@metric("full_stop")
def _full_stop(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.tta[1] & ctx.r.ended, _ok(ctx)


@metric("lag_distance_m")
def _lag_distance(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.tta[2], _ok(ctx)


@metric("lag_speed_mps")
def _lag_speed(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return ctx.tta[3], _ok(ctx)


@metric("aeb")
def _aeb(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return (ctx.r.aeb & ctx.r.valid).any(axis=1), ctx.r.k_switch >= 0


@metric("danger")
def _danger(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    tta = ctx.tta[0]
    close = (tta >= 0) & (tta < ctx.p.aeb.tta_threshold_s) & ctx.r.ended
    return REGISTRY["aeb"](ctx)[0] | close, _ok(ctx)


@metric("failed")
def _failed(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    limit = kmh(ctx.speed_limit_kmh + ctx.p.scenario.failed_overspeed_kmh) * np.ones(ctx.n)
    over = (ctx.r.hv_v > limit[:, None]) & ctx.until_end
    return over.any(axis=1), np.ones(ctx.n, dtype=bool)


@metric("pet_s")
def _pet(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """Post-encroachment time (Allen 1978): lagger's entry minus leader's exit."""
    av_in, hv_in = ctx.t_enter
    av_out, hv_out = ctx.t_clear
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
    with np.errstate(divide="ignore", invalid="ignore"):
        t_av = np.where(ctx.r.av_v > 1e-9, ctx.av_dist / ctx.r.av_v, np.inf)
        t_hv = np.where(ctx.r.hv_v > 1e-9, ctx.hv_dist / ctx.r.hv_v, np.inf)
        ta = np.abs(t_av - t_hv)
    use = ctx.interaction & (ctx.av_dist > 0) & (ctx.hv_dist > 0) & np.isfinite(ta)
    val = np.where(use, ta, np.inf).min(axis=1)
    return val, use.any(axis=1)


@metric("collision")
def _collision(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """Footprints overlap at any valid step.

    Footprints on two crossing paths can only touch while each vehicle is within its
    conflict range (front past the entry, rear not past the far edge); the separating-axis
    test runs on those steps only, with 1 m of slack for the sampling of the area.
    """
    c, r = ctx.c, ctx.r
    slack = 1.0
    near = (
        r.valid
        & (r.av_s >= (c.av_entry_s - slack)[:, None])
        & (r.av_s <= (c.av_exit_s + c.av_length + slack)[:, None])
        & (r.hv_s >= (c.hv_entry_s - slack)[:, None])
        & (r.hv_s <= (c.hv_exit_s + c.hv_length + slack)[:, None])
    )
    hit = np.zeros(ctx.n, dtype=bool)
    rows_with = np.flatnonzero(near.any(axis=1))
    if rows_with.size:
        sub = c.take(rows_with)
        av_s = r.av_s[rows_with]
        hv_s = r.hv_s[rows_with]
        ax, ay, ac, as_ = sub.av_path.frame(av_s)
        hx, hy, hc, hs = sub.hv_path.frame(hv_s)
        over = geometry.rectangles_overlap(
            ax,
            ay,
            ac,
            as_,
            sub.av_length[:, None],
            sub.av_width[:, None],
            hx,
            hy,
            hc,
            hs,
            sub.hv_length[:, None],
            sub.hv_width[:, None],
        )
        hit[rows_with] = (over & near[rows_with]).any(axis=1)
    return hit, np.ones(ctx.n, dtype=bool)


@metric("blind_zone_time_s")
def _bz_time(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    hidden = ctx.visibility[1] & ctx.interaction
    return hidden.sum(axis=1) * ctx.r.dt, ctx.r.k_switch >= 0


@metric("f_min")
def _f_min(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    f = np.where(ctx.interaction, ctx.visibility[0], np.inf)
    return np.where(ctx.interaction.any(axis=1), f.min(axis=1), np.nan), ctx.interaction.any(axis=1)


@metric("f_mean")
def _f_mean(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    m = ctx.interaction
    cnt = m.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(m, ctx.visibility[0], 0.0).sum(axis=1) / cnt
    return mean, cnt > 0


@metric("decision_switches")
def _switches(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    d = ctx.r.decision
    use = ctx.interaction & ((d == DEC_GO) | (d == DEC_YIELD))
    # Compare each go/yield value with the previous go/yield value in the interaction.
    vals = np.where(use, d, -9)
    prev = np.full(ctx.n, -9)
    count = np.zeros(ctx.n, dtype=np.int64)
    for k in range(d.shape[1]):
        cur = vals[:, k]
        has = cur != -9
        count += has & (prev != -9) & (cur != prev)
        prev = np.where(has, cur, prev)
    return count, ctx.r.k_switch >= 0


@metric("av_peak_decel_mps2")
def _peak_decel(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    a = np.where(ctx.interaction, -ctx.r.av_a, -np.inf).max(axis=1)
    return np.maximum(a, 0.0), ctx.interaction.any(axis=1)


@metric("av_peak_jerk_mps3")
def _peak_jerk(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    jerk = np.abs(np.diff(ctx.r.av_a, axis=1)) / ctx.r.dt
    m = ctx.interaction[:, 1:] & ctx.interaction[:, :-1]
    j = np.where(m, jerk, 0.0).max(axis=1) if jerk.shape[1] else np.zeros(ctx.n)
    return j, m.any(axis=1) if m.shape[1] else np.zeros(ctx.n, dtype=bool)


@metric("hv_peak_decel_mps2")
def _hv_peak_decel(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    a = np.where(ctx.interaction, -ctx.r.hv_a, -np.inf).max(axis=1)
    return np.maximum(a, 0.0), ctx.interaction.any(axis=1)


@metric("av_clear_time_s")
def _av_clear(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    t = ctx.t_clear[0] - np.maximum(ctx.r.k_switch, 0) * ctx.r.dt
    return t, ~np.isnan(t) & (ctx.r.k_switch >= 0)


@metric("interaction_time_s")
def _duration(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    return (ctx.r.k_end - ctx.r.k_switch) * ctx.r.dt, _ok(ctx) & (ctx.r.k_switch >= 0)


@metric("late_seen_s")
def _late_seen(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """Time from the driver noticing the AV to the end (reactive driver only)."""
    t = ctx.r.k_end * ctx.r.dt - ctx.r.hv_t_aware
    return t, ~np.isnan(t) & ctx.r.ended


@metric("av_yielded")
def _av_yielded(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    """The AV let the HV reach the conflict area first."""
    return ctx.r.ended & ~ctx.leader_is_av, _ok(ctx)


METRIC_NAMES = tuple(REGISTRY)


@dataclass(frozen=True)
class Outcomes:
    """Per-episode metric values and validity flags, keyed by metric name."""

    values: dict[str, np.ndarray]
    valid: dict[str, np.ndarray]
    speed_bin: np.ndarray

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


def compute(
    r: Rollout, crossing: Crossing, params: Params, speed_limit_kmh: np.ndarray
) -> Outcomes:
    """All metrics of :data:`REGISTRY` for a rollout batch."""
    ctx = _Context(r, crossing, params, np.asarray(speed_limit_kmh, dtype=float))
    values: dict[str, np.ndarray] = {}
    valid: dict[str, np.ndarray] = {}
    for name, fn in REGISTRY.items():
        values[name], valid[name] = fn(ctx)
    bins = speed_bin(values["initial_speed_kmh"], params)
    bins = np.where(valid["initial_speed_kmh"], bins, "")
    return Outcomes(values=values, valid=valid, speed_bin=bins)
