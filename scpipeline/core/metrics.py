"""Outcome metrics of an episode (MODEL.md section 7).

Each metric is a function in :data:`REGISTRY` returning ``(value, valid)`` arrays (B,);
:func:`compute` evaluates all of them on a :class:`~scpipeline.core.rollout.Rollout`.
Averages elsewhere skip rows whose ``valid`` is False.

Event times (entering, clearing) are interpolated linearly inside the integration step in
which they happen. "TTA" is always the paper's time-to-arrive, never time-to-accident.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from scpipeline.core import geometry, visibility
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.core.rollout import DEC_GO, DEC_YIELD, Rollout, kmh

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
    rows = np.arange(x.shape[0])
    k = np.argmax(hit, axis=1)
    km1 = np.maximum(k - 1, 0)
    return _crossing_time(hit, k, x[rows, km1], x[rows, k], dt)


def _first_reach_time(
    s: np.ndarray, threshold: np.ndarray, valid: np.ndarray, dt: float
) -> np.ndarray:
    """:func:`_first_crossing_time` of ``x = threshold[:, None] - s`` without forming ``x``.

    ``threshold - s <= 0`` exactly when ``s >= threshold`` (a float difference is zero
    only for equal operands), so the (B, T) difference is needed at two steps per row only.
    """
    hit = (s >= threshold[:, None]) & valid
    rows = np.arange(s.shape[0])
    k = np.argmax(hit, axis=1)
    km1 = np.maximum(k - 1, 0)
    return _crossing_time(hit, k, threshold - s[rows, km1], threshold - s[rows, k], dt)


def _crossing_time(
    hit: np.ndarray, k: np.ndarray, x0: np.ndarray, x1: np.ndarray, dt: float
) -> np.ndarray:
    any_hit = hit.any(axis=1)
    km1 = np.maximum(k - 1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where((k > 0) & (x0 > x1), x0 / (x0 - x1), 1.0)
    t = np.where(k > 0, (km1 + np.clip(frac, 0, 1)) * dt, 0.0)
    return np.where(any_hit, t, np.nan)


def _reduce_rows(
    ufunc: np.ufunc, x: np.ndarray, rows: np.ndarray, n: int, empty: float
) -> np.ndarray:
    """``ufunc`` reduced over the values ``x`` of each row (``rows`` sorted), ``empty`` for
    rows without values. Each row's result depends on that row's values only (never on the
    other episodes of the batch), so a batch of N equals N batches of one, also for sums."""
    out = np.full(n, empty)
    counts = np.bincount(rows, minlength=n)
    has = np.flatnonzero(counts)
    if has.size:
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[has]
        out[has] = ufunc.reduceat(x, starts)
    return out


#: Elements per chunk for the per-step visibility in the metrics: keeps the temporaries
#: in cache and below the allocator's mmap threshold (fresh 40 MB temporaries page-fault).
_CHUNK = 16384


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
    def has_interaction(self) -> np.ndarray:
        return np.asarray(self.interaction.any(axis=1))

    @cached_property
    def flat_idx(self) -> np.ndarray:
        """Flat (row-major) indices of the interaction steps: sorted, so each episode's
        steps form one run (the per-step metrics below work on these only)."""
        return np.flatnonzero(self.interaction)

    @cached_property
    def flat_rows(self) -> np.ndarray:
        return self.flat_idx // max(self.r.n_steps, 1)

    def gather(self, a: np.ndarray) -> np.ndarray:
        """The interaction steps of a (B, T) array, flat (cached per array: several
        metrics gather the same records)."""
        cache: dict[int, tuple[np.ndarray, np.ndarray]] = self.__dict__.setdefault("_gathered", {})
        hit = cache.get(id(a))
        if hit is None or hit[0] is not a:
            hit = (a, a.reshape(-1)[self.flat_idx])
            cache[id(a)] = hit
        return hit[1]

    def per_episode(self, ufunc: np.ufunc, x: np.ndarray, empty: float) -> np.ndarray:
        """``ufunc`` reduced over each episode's interaction steps (``empty`` if none)."""
        return _reduce_rows(ufunc, x, self.flat_rows, self.n, empty)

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
        # Distances at one step per row: (entry - s)[i, k] == entry[i] - s[i, k].
        k = np.maximum(self.r.k_end, 0)
        i = self.rows
        av_d = self.c.av_entry_s - self.r.av_s[i, k]
        hv_d = self.c.hv_entry_s - self.r.hv_s[i, k]
        return av_d, self.r.av_v[i, k], hv_d, self.r.hv_v[i, k]

    @cached_property
    def t_enter(self) -> tuple[np.ndarray, np.ndarray]:
        dt = self.r.dt
        return (
            _first_reach_time(self.r.av_s, self.c.av_entry_s, self.r.valid, dt),
            _first_reach_time(self.r.hv_s, self.c.hv_entry_s, self.r.valid, dt),
        )

    @cached_property
    def t_clear(self) -> tuple[np.ndarray, np.ndarray]:
        dt = self.r.dt
        return (
            _first_reach_time(self.r.av_s, self.c.av_exit_s + self.c.av_length, self.r.valid, dt),
            _first_reach_time(self.r.hv_s, self.c.hv_exit_s + self.c.hv_length, self.r.valid, dt),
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
        """``(F, in_blind_zone)`` on the interaction steps only (flat, see :attr:`flat_idx`;
        the metrics that use them ignore the other steps), computed in chunks."""
        av_s, hv_s, rows = self.gather(self.r.av_s), self.gather(self.r.hv_s), self.flat_rows
        f = np.empty(av_s.shape)
        hidden = np.empty(av_s.shape, dtype=bool)
        c, cab, vis = self.c, self.p.cab, self.p.visibility
        for lo in range(0, av_s.size, _CHUNK):
            sl = slice(lo, lo + _CHUNK)
            r = rows[sl]
            ax, ay, ac, as_ = c.av_path.frame_at(av_s[sl], r)
            hx, hy, hc, hs = c.hv_path.frame_at(hv_s[sl], r)
            f[sl], _, hidden[sl] = visibility.observe(
                ax, ay, ac, as_, c.av_length[r], c.av_width[r], hx, hy, hc, hs, cab, vis
            )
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
    # On the interaction steps only (the min ignores the others); same per-step arithmetic.
    rows = ctx.flat_rows
    av_v, hv_v = ctx.gather(ctx.r.av_v), ctx.gather(ctx.r.hv_v)
    av_dist = ctx.c.av_entry_s[rows] - ctx.gather(ctx.r.av_s)
    hv_dist = ctx.c.hv_entry_s[rows] - ctx.gather(ctx.r.hv_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_av = np.where(av_v > 1e-9, av_dist / av_v, np.inf)
        t_hv = np.where(hv_v > 1e-9, hv_dist / hv_v, np.inf)
        ta = np.abs(t_av - t_hv)
    use = (av_dist > 0) & (hv_dist > 0) & np.isfinite(ta)
    val = ctx.per_episode(np.minimum, np.where(use, ta, np.inf), np.inf)
    return val, np.asarray(np.bincount(rows[use], minlength=ctx.n) > 0)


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
    # The test runs on the near steps only (flat), with the same per-step arithmetic.
    idx = np.flatnonzero(near)
    rows = idx // max(r.n_steps, 1)
    hit = np.zeros(ctx.n, dtype=bool)
    for lo in range(0, idx.size, _CHUNK):
        i, b = idx[lo : lo + _CHUNK], rows[lo : lo + _CHUNK]
        ax, ay, ac, as_ = c.av_path.frame_at(r.av_s.reshape(-1)[i], b)
        hx, hy, hc, hs = c.hv_path.frame_at(r.hv_s.reshape(-1)[i], b)
        over = geometry.rectangles_overlap(
            ax,
            ay,
            ac,
            as_,
            c.av_length[b],
            c.av_width[b],
            hx,
            hy,
            hc,
            hs,
            c.hv_length[b],
            c.hv_width[b],
        )
        hit[b[over]] = True
    return hit, np.ones(ctx.n, dtype=bool)


@metric("blind_zone_time_s")
def _bz_time(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    hidden_steps = np.bincount(ctx.flat_rows[ctx.visibility[1]], minlength=ctx.n)
    return hidden_steps * ctx.r.dt, ctx.r.k_switch >= 0


@metric("f_min")
def _f_min(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    any_step = ctx.has_interaction
    f_min = ctx.per_episode(np.minimum, ctx.visibility[0], np.inf)
    return np.where(any_step, f_min, np.nan), any_step


@metric("f_mean")
def _f_mean(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    # Summed over each episode's own interaction steps, so that the value does not depend
    # (even in the last bit) on how long the other episodes of the batch are.
    cnt = ctx.interaction.sum(axis=1)
    total = _reduce_rows(np.add, ctx.visibility[0], ctx.flat_rows, ctx.n, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / cnt
    return mean, cnt > 0


@metric("decision_switches")
def _switches(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    # Go/yield values in the interaction, in step order per episode; a switch is a pair of
    # consecutive such values of one episode that differ.
    d = ctx.gather(ctx.r.decision)
    use = (d == DEC_GO) | (d == DEC_YIELD)
    vals, rows = d[use], ctx.flat_rows[use]
    switch = (rows[1:] == rows[:-1]) & (vals[1:] != vals[:-1])
    count = np.bincount(rows[1:][switch], minlength=ctx.n).astype(np.int64)
    return count, ctx.r.k_switch >= 0


@metric("av_peak_decel_mps2")
def _peak_decel(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    a = ctx.per_episode(np.maximum, -ctx.gather(ctx.r.av_a), -np.inf)
    return np.maximum(a, 0.0), ctx.has_interaction


@metric("av_peak_jerk_mps3")
def _peak_jerk(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    if ctx.r.n_steps < 2:
        return np.zeros(ctx.n), np.zeros(ctx.n, dtype=bool)
    # Pairs of consecutive interaction steps of one episode (each episode's interaction
    # steps are one run of consecutive steps, consecutive in flat_idx too).
    a, rows, idx = ctx.gather(ctx.r.av_a), ctx.flat_rows, ctx.flat_idx
    pair = (rows[1:] == rows[:-1]) & (idx[1:] == idx[:-1] + 1)
    jerk = np.abs(a[1:][pair] - a[:-1][pair]) / ctx.r.dt
    pair_rows = rows[1:][pair]
    # max(0, max over pairs) is the masked (B, T) max with 0 elsewhere (jerk >= 0).
    j = np.maximum(_reduce_rows(np.maximum, jerk, pair_rows, ctx.n, 0.0), 0.0)
    return j, np.asarray(np.bincount(pair_rows, minlength=ctx.n) > 0)


@metric("hv_peak_decel_mps2")
def _hv_peak_decel(ctx: _Context) -> tuple[np.ndarray, np.ndarray]:
    a = ctx.per_episode(np.maximum, -ctx.gather(ctx.r.hv_a), -np.inf)
    return np.maximum(a, 0.0), ctx.has_interaction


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
    # A driver who notices the AV only after the end never saw it coming: not valid.
    return t, ~np.isnan(t) & ctx.r.ended & (t >= 0)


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


#: Target (B, T) elements per block of rows in :func:`compute`.
_BLOCK_ELEMENTS = 1 << 16


def _rows(r: Rollout, rows: slice) -> Rollout:
    """The rollout of a block of episodes (views)."""
    n = r.av_s.shape[0]
    changes = {
        f.name: getattr(r, f.name)[rows]
        for f in dataclasses.fields(r)
        if isinstance(getattr(r, f.name), np.ndarray) and getattr(r, f.name).shape[:1] == (n,)
    }
    return dataclasses.replace(r, **changes)


def compute(
    r: Rollout, crossing: Crossing, params: Params, speed_limit_kmh: np.ndarray
) -> Outcomes:
    """All metrics of :data:`REGISTRY` for a rollout batch."""
    limit = np.asarray(speed_limit_kmh, dtype=float) * np.ones(r.av_s.shape[0])
    n = int(r.av_s.shape[0])
    # Every metric is per episode: evaluate on blocks of rows so that the (B, T)
    # temporaries stay small (in cache, no page faults of fresh large arrays). Row slices of
    # the C-contiguous records are C-contiguous, so the per-row reductions are unchanged.
    rows_per_block = max(1, _BLOCK_ELEMENTS // max(r.n_steps, 1))
    parts: list[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]] = []
    for lo in range(0, max(n, 1), rows_per_block):
        rows = slice(lo, min(lo + rows_per_block, n))
        sub = (r, crossing) if rows_per_block >= n else (_rows(r, rows), crossing.take(rows))
        ctx = _Context(sub[0], sub[1], params, limit[rows])
        part_values: dict[str, np.ndarray] = {}
        part_valid: dict[str, np.ndarray] = {}
        for name, fn in REGISTRY.items():
            part_values[name], part_valid[name] = fn(ctx)
        parts.append((part_values, part_valid))
    if len(parts) == 1:
        values, valid = parts[0]
    else:
        values = {k: np.concatenate([p[0][k] for p in parts]) for k in REGISTRY}
        valid = {k: np.concatenate([p[1][k] for p in parts]) for k in REGISTRY}
    bins = speed_bin(values["initial_speed_kmh"], params)
    bins = np.where(valid["initial_speed_kmh"], bins, "")
    return Outcomes(values=values, valid=valid, speed_bin=bins)
