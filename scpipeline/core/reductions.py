"""Per-episode reductions of a rollout, on which the outcome metrics are defined.

Every metric of :mod:`scpipeline.core.metrics` is a function of a few per-episode
reductions of the per-step records: the state at switch-on and at the end, the (interpolated)
times of entering and clearing the conflict area, and minima, maxima, sums and counts over
the valid steps, the steps up to the end, or the interaction steps (switch-on to end,
inclusive). :class:`Facts` holds them.

They are computed in two ways, which give the same bits:

- :func:`from_records`, from the (B, T) records of a :class:`~scpipeline.core.rollout.Rollout`
  (a log, or a rollout that recorded its steps);
- :class:`Online`, step by step inside the rollout loop, so that a rollout that only needs
  outcomes never holds (B, T) arrays (``rollout(record=False)``).

Both use the same per-element arithmetic, and their sums run in step order (sequentially,
not pairwise), so that they agree exactly; a test checks it on random batches of every
decider and HV source.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from scpipeline.contract.vocabulary import DEC_GO, DEC_YIELD, STOPPED_SPEED_MPS
from scpipeline.core import geometry, visibility
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params

if TYPE_CHECKING:
    from scpipeline.core.rollout import Rollout

__all__ = ["Facts", "Online", "from_records"]

#: Slack of the collision pre-test: footprints can only touch while each front bumper is
#: within its conflict range widened by this, m (covers the sampling of the area).
COLLISION_SLACK_M = 1.0
#: Below this speed a vehicle has no constant-speed arrival time (min time advantage), m/s:
#: the AEB's, whose arrival times the rollout passes on (``Online.update``).
#: Elements per chunk of the scattered geometry in :func:`from_records`.
_CHUNK = 16384


@dataclass(frozen=True)
class Facts:
    """Per-episode reductions (B,) of one rollout batch.

    Empty reductions keep their identity element: ``inf`` for minima, ``-inf`` for maxima
    (0 for the jerk, which is non-negative), ``nan`` for event times that never happen.
    """

    #: HV speed, AV arc length and AV speed at switch-on (at step 0 if never switched on).
    init_hv_v: np.ndarray
    init_av_s: np.ndarray
    init_av_v: np.ndarray
    #: AV/HV arc length and speed at the end (at step 0 if the interaction never ended).
    end_av_s: np.ndarray
    end_av_v: np.ndarray
    end_hv_s: np.ndarray
    end_hv_v: np.ndarray
    #: First valid time the front bumper reached the entry / the rear cleared the area, s.
    t_enter_av: np.ndarray
    t_enter_hv: np.ndarray
    t_clear_av: np.ndarray
    t_clear_hv: np.ndarray
    #: AEB on at a valid step.
    aeb_any: np.ndarray
    #: Largest HV speed from the start to the end (valid steps), m/s.
    hv_v_max_until_end: np.ndarray
    #: Minimum time advantage over the interaction steps with both vehicles outside.
    min_ta: np.ndarray
    min_ta_any: np.ndarray
    #: Footprints overlapped at a valid step.
    collision: np.ndarray
    #: Interaction steps, those with the AV in the blind zone, and F over them.
    inter_steps: np.ndarray
    hidden_steps: np.ndarray
    f_min: np.ndarray
    f_sum: np.ndarray
    #: Changes between go and yield in the interaction (AEB and no-decision steps skipped).
    switches: np.ndarray
    #: Largest deceleration (-a) of the AV and HV over the interaction steps, m/s^2.
    av_neg_a_max: np.ndarray
    hv_neg_a_max: np.ndarray
    #: Largest |jerk| over consecutive interaction steps (0 if none), m/s^3.
    jerk_max: np.ndarray
    jerk_any: np.ndarray

    def take(self, idx: np.ndarray) -> Facts:
        """The facts of the episodes ``idx``."""
        return Facts(**{f.name: getattr(self, f.name)[idx] for f in fields(Facts)})

    @staticmethod
    def concat(parts: list[Facts]) -> Facts:
        if len(parts) == 1:
            return parts[0]
        return Facts(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Facts)}
        )


def _crossing_time(
    first: np.ndarray, k: np.ndarray | int, x0: np.ndarray, x1: np.ndarray, dt: float
) -> np.ndarray:
    """Time of the first step ``k`` at which ``x <= 0`` (``x0``, ``x1``: x at ``k - 1`` and
    ``k``), interpolated linearly within the step; 0 if ``k == 0``, nan where not ``first``."""
    k = np.asarray(k)
    km1 = np.maximum(k - 1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where((k > 0) & (x0 > x1), x0 / (x0 - x1), 1.0)
    t = np.where(k > 0, (km1 + np.clip(frac, 0, 1)) * dt, 0.0)
    return np.where(first, t, np.nan)


def _first_reach_time(
    s: np.ndarray, threshold: np.ndarray, valid: np.ndarray, dt: float
) -> np.ndarray:
    """First valid time at which ``s`` (B, T) reaches ``threshold`` (B,).

    ``threshold - s <= 0`` exactly when ``s >= threshold`` (a float difference is zero
    only for equal operands), so the (B, T) difference is needed at two steps per row only.
    """
    hit = (s >= threshold[:, None]) & valid
    rows = np.arange(s.shape[0])
    k = np.argmax(hit, axis=1)
    km1 = np.maximum(k - 1, 0)
    return _crossing_time(hit.any(axis=1), k, threshold - s[rows, km1], threshold - s[rows, k], dt)


def _time_advantage(
    av_dist: np.ndarray, av_v: np.ndarray, hv_dist: np.ndarray, hv_v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(|t_AV - t_HV|, usable)`` of constant-speed arrival times, per element."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_av = np.where(av_v > STOPPED_SPEED_MPS, av_dist / av_v, np.inf)
        t_hv = np.where(hv_v > STOPPED_SPEED_MPS, hv_dist / hv_v, np.inf)
        ta = np.abs(t_av - t_hv)
    return ta, (av_dist > 0) & (hv_dist > 0) & np.isfinite(ta)


def _near_bounds(c: Crossing) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Arc-length ranges (B,) in which footprints on the two paths can touch."""
    slack = COLLISION_SLACK_M
    return (
        c.av_entry_s - slack,
        c.av_exit_s + c.av_length + slack,
        c.hv_entry_s - slack,
        c.hv_exit_s + c.hv_length + slack,
    )


def _overlap(c: Crossing, av_s: np.ndarray, hv_s: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Footprint overlap at scattered points: arc lengths (N,) on episodes ``rows`` (N,)."""
    ax, ay, ac, as_ = c.av_path.frame_at(av_s, rows)
    hx, hy, hc, hs = c.hv_path.frame_at(hv_s, rows)
    return geometry.rectangles_overlap(
        ax,
        ay,
        ac,
        as_,
        c.av_length[rows],
        c.av_width[rows],
        hx,
        hy,
        hc,
        hs,
        c.hv_length[rows],
        c.hv_width[rows],
    )


def observe_rows(
    c: Crossing, av_s: np.ndarray, hv_s: np.ndarray, rows: np.ndarray, p: Params
) -> tuple[np.ndarray, np.ndarray]:
    """``(F, in_blind_zone)`` at scattered points: arc lengths (N,) on episodes ``rows``.

    Element by element the arithmetic of ``rollout.visibility_now`` (the same bits)."""
    fast = visibility.observe_paper(c, av_s, hv_s, p.cab, p.visibility)
    if fast is not None:
        return fast[0], fast[2]
    ax, ay, ac, as_ = c.av_path.frame_at(av_s, rows)
    hx, hy, hc, hs = c.hv_path.frame_at(hv_s, rows)
    f, _, hidden = visibility.observe(
        ax, ay, ac, as_, c.av_length[rows], c.av_width[rows], hx, hy, hc, hs, p.cab, p.visibility
    )
    return f, hidden


#: Below this share of interaction episodes in a step, :class:`Online` evaluates the
#: visibility on those episodes only (gathers), else on the whole batch.
SUBSET_SHARE = 0.6


def _reduce_rows(
    ufunc: np.ufunc, x: np.ndarray, rows: np.ndarray, n: int, empty: float
) -> np.ndarray:
    """``ufunc`` (an order-independent min or max) over the values ``x`` of each row
    (``rows`` sorted), ``empty`` for rows without values."""
    out = np.full(n, empty)
    counts = np.bincount(rows, minlength=n)
    has = np.flatnonzero(counts)
    if has.size:
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[has]
        out[has] = ufunc.reduceat(x, starts)
    return out


def from_records(r: Rollout, c: Crossing, p: Params) -> Facts:
    """:class:`Facts` from the (B, T) records of a rollout (its episodes ``c``)."""
    n, n_steps, dt = int(r.av_s.shape[0]), r.n_steps, r.dt
    rows = np.arange(n)
    steps = np.arange(n_steps)[None, :]
    k_end = np.where(r.ended, r.k_end, r.k_done)
    until_end = r.valid & (steps <= k_end[:, None])
    inter = until_end & (steps >= np.maximum(r.k_switch, 0)[:, None]) & (r.k_switch >= 0)[:, None]
    # The per-step metrics run on the interaction steps only, flat and in row-major order:
    # each episode's steps form one run.
    flat_idx = np.flatnonzero(inter)
    flat_rows = flat_idx // max(n_steps, 1)

    def gather(a: np.ndarray) -> np.ndarray:
        return a.reshape(-1)[flat_idx]

    def per_episode(ufunc: np.ufunc, x: np.ndarray, empty: float) -> np.ndarray:
        return _reduce_rows(ufunc, x, flat_rows, n, empty)

    ks, ke = np.maximum(r.k_switch, 0), np.maximum(r.k_end, 0)
    av_s, hv_s, av_v, hv_v = gather(r.av_s), gather(r.hv_s), gather(r.av_v), gather(r.hv_v)

    # Visibility on the interaction steps, in chunks (small temporaries).
    f = np.empty(av_s.shape)
    hidden = np.empty(av_s.shape, dtype=bool)
    for lo in range(0, av_s.size, _CHUNK):
        sl = slice(lo, lo + _CHUNK)
        f[sl], hidden[sl] = observe_rows(c, av_s[sl], hv_s[sl], flat_rows[sl], p)
    # The sum of F in step order (0 added at the other steps changes no bit).
    f_steps = np.zeros((n, n_steps))
    f_steps.reshape(-1)[flat_idx] = f
    f_sum = np.cumsum(f_steps, axis=1)[:, -1] if n_steps else np.zeros(n)

    ta, use = _time_advantage(
        c.av_entry_s[flat_rows] - av_s, av_v, c.hv_entry_s[flat_rows] - hv_s, hv_v
    )

    # Collision: the separating-axis test on the steps where the footprints can touch.
    av_lo, av_hi, hv_lo, hv_hi = _near_bounds(c)
    near = (
        r.valid
        & (r.av_s >= av_lo[:, None])
        & (r.av_s <= av_hi[:, None])
        & (r.hv_s >= hv_lo[:, None])
        & (r.hv_s <= hv_hi[:, None])
    )
    idx = np.flatnonzero(near)
    near_rows = idx // max(n_steps, 1)
    collision = np.zeros(n, dtype=bool)
    for lo in range(0, idx.size, _CHUNK):
        i, b = idx[lo : lo + _CHUNK], near_rows[lo : lo + _CHUNK]
        over = _overlap(c, r.av_s.reshape(-1)[i], r.hv_s.reshape(-1)[i], b)
        collision[b[over]] = True

    # Go/yield values in the interaction, in step order per episode; a switch is a pair of
    # consecutive such values of one episode that differ.
    d = gather(r.decision)
    dec_use = (d == DEC_GO) | (d == DEC_YIELD)
    vals, vrows = d[dec_use], flat_rows[dec_use]
    switch = (vrows[1:] == vrows[:-1]) & (vals[1:] != vals[:-1])

    # Pairs of consecutive interaction steps of one episode.
    a = gather(r.av_a)
    pair = (flat_rows[1:] == flat_rows[:-1]) & (flat_idx[1:] == flat_idx[:-1] + 1)
    jerk = np.abs(a[1:][pair] - a[:-1][pair]) / dt
    pair_rows = flat_rows[1:][pair]

    return Facts(
        init_hv_v=r.hv_v[rows, ks],
        init_av_s=r.av_s[rows, ks],
        init_av_v=r.av_v[rows, ks],
        end_av_s=r.av_s[rows, ke],
        end_av_v=r.av_v[rows, ke],
        end_hv_s=r.hv_s[rows, ke],
        end_hv_v=r.hv_v[rows, ke],
        t_enter_av=_first_reach_time(r.av_s, c.av_entry_s, r.valid, dt),
        t_enter_hv=_first_reach_time(r.hv_s, c.hv_entry_s, r.valid, dt),
        t_clear_av=_first_reach_time(r.av_s, c.av_exit_s + c.av_length, r.valid, dt),
        t_clear_hv=_first_reach_time(r.hv_s, c.hv_exit_s + c.hv_length, r.valid, dt),
        aeb_any=(r.aeb & r.valid).any(axis=1),
        hv_v_max_until_end=np.where(until_end, r.hv_v, -np.inf).max(axis=1, initial=-np.inf),
        min_ta=per_episode(np.minimum, np.where(use, ta, np.inf), np.inf),
        min_ta_any=np.bincount(flat_rows[use], minlength=n) > 0,
        collision=collision,
        inter_steps=inter.sum(axis=1),
        hidden_steps=np.bincount(flat_rows[hidden], minlength=n),
        f_min=per_episode(np.minimum, f, np.inf),
        f_sum=f_sum,
        switches=np.bincount(vrows[1:][switch], minlength=n).astype(np.int64),
        av_neg_a_max=per_episode(np.maximum, -a, -np.inf),
        hv_neg_a_max=per_episode(np.maximum, -gather(r.hv_a), -np.inf),
        jerk_max=np.maximum(_reduce_rows(np.maximum, jerk, pair_rows, n, 0.0), 0.0),
        jerk_any=np.bincount(pair_rows, minlength=n) > 0,
    )


class Online:
    """:class:`Facts` accumulated step by step in the rollout loop (no (B, T) arrays).

    :meth:`update` takes the state of step ``j`` (in step order, every recorded step once)
    and the episode flags of that step; :meth:`result` returns the facts. The arithmetic
    per element is that of :func:`from_records`.
    """

    def __init__(self, c: Crossing, dt: float) -> None:
        n = c.n
        self.c, self.dt, self.n = c, dt, n
        self.thresholds = (
            c.av_entry_s,
            c.hv_entry_s,
            c.av_exit_s + c.av_length,
            c.hv_exit_s + c.hv_length,
        )
        self.near = _near_bounds(c)
        self.t_event = [np.full(n, np.nan) for _ in range(4)]
        self.found = [np.zeros(n, dtype=bool) for _ in range(4)]
        self.aeb_any = np.zeros(n, dtype=bool)
        self.hv_vmax = np.full(n, -np.inf)
        self.min_ta = np.full(n, np.inf)
        self.min_ta_any = np.zeros(n, dtype=bool)
        self.collision = np.zeros(n, dtype=bool)
        self.inter_steps = np.zeros(n, dtype=np.int64)
        self.hidden_steps = np.zeros(n, dtype=np.int64)
        self.f_min = np.full(n, np.inf)
        self.f_sum = np.zeros(n)
        self.switches = np.zeros(n, dtype=np.int64)
        self.last_dec = np.full(n, -1, dtype=np.int8)
        self.av_neg = np.full(n, -np.inf)
        self.hv_neg = np.full(n, -np.inf)
        self.jerk_max = np.zeros(n)
        self.jerk_any = np.zeros(n, dtype=bool)
        self.j = 0
        self.prev: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    #: The per-episode accumulators (B,), single or in lists/tuples, that :meth:`take`
    #: slices (every attribute but the crossing, ``dt``, ``n`` and the step count ``j``).
    _PER_EPISODE = (
        "thresholds",
        "near",
        "t_event",
        "found",
        "aeb_any",
        "hv_vmax",
        "min_ta",
        "min_ta_any",
        "collision",
        "inter_steps",
        "hidden_steps",
        "f_min",
        "f_sum",
        "switches",
        "last_dec",
        "av_neg",
        "hv_neg",
        "jerk_max",
        "jerk_any",
        "init",
        "end",
        "prev",
    )

    def take(self, idx: np.ndarray) -> Online:
        """The accumulators of the episodes ``idx`` (a rollout dropping finished ones)."""
        new = object.__new__(Online)
        new.c, new.dt, new.n, new.j = self.c.take(idx), self.dt, int(idx.size), self.j
        for name in self._PER_EPISODE:
            if not hasattr(self, name):  # init/end: set at the first update
                continue
            x = getattr(self, name)
            if x is None:
                setattr(new, name, None)
            elif isinstance(x, np.ndarray):
                setattr(new, name, x[idx])
            else:
                setattr(new, name, type(x)(a[idx] for a in x))
        unknown = set(vars(self)) - set(vars(new))
        if unknown:  # a new accumulator must be listed above
            raise AssertionError(f"Online.take: attributes not taken: {sorted(unknown)}")
        return new

    def update(
        self,
        state: dict[str, np.ndarray],
        av_dist: np.ndarray,
        hv_dist: np.ndarray,
        valid: np.ndarray,
        switched_at: np.ndarray,
        ended_at: np.ndarray,
        visibility_fn: Callable[[np.ndarray | None], tuple[np.ndarray, np.ndarray]],
        arrival_gap: np.ndarray | None = None,
    ) -> None:
        """Step ``j`` (the number of earlier updates).

        ``state``: the recorded arrays of step ``j`` (``av_s av_v av_a hv_s hv_v hv_a dec
        aeb``); ``av_dist``/``hv_dist``: distances to the entry at step ``j``; ``valid``: step
        ``j`` belongs to the episode; ``switched_at``/``ended_at``: the step at which the
        decider switched on / the interaction ended, -1 if not (yet); ``visibility_fn``:
        ``(F, in_blind_zone)`` of step ``j`` for the episodes ``rows`` (None: all of them),
        called only if needed; ``arrival_gap``: ``|t_AV - t_HV|`` of the AEB's constant-speed
        arrival times at step ``j`` if the caller has it (:func:`dynamics.aeb_trigger_gap`:
        where both distances are positive, the time advantage's own arithmetic).
        """
        j, dt = self.j, self.dt
        av_s, av_v, av_a = state["av_s"], state["av_v"], state["av_a"]
        hv_s, hv_v = state["hv_s"], state["hv_v"]
        if j == 0:
            self.init = [hv_v.copy(), av_s.copy(), av_v.copy()]
            self.end = [av_s.copy(), av_v.copy(), hv_s.copy(), hv_v.copy()]
        else:
            on = switched_at == j
            if on.any():
                o = np.flatnonzero(on)
                for store, x in zip(self.init, (hv_v, av_s, av_v), strict=True):
                    store[o] = x[o]
        at_end = ended_at == j
        if j > 0 and at_end.any():
            e = np.flatnonzero(at_end)
            for store, x in zip(self.end, (av_s, av_v, hv_s, hv_v), strict=True):
                store[e] = x[e]
        until = valid & ((ended_at < 0) | at_end)
        inter = until & (switched_at >= 0)

        # Entering and clearing times (first valid step at or beyond the threshold).
        prev = self.prev
        for i, (s, thr) in enumerate(zip((av_s, hv_s, av_s, hv_s), self.thresholds, strict=True)):
            new = (s >= thr) & valid & ~self.found[i]
            if not new.any():
                continue
            self.found[i] |= new
            m = np.flatnonzero(new)
            if prev is None:
                self.t_event[i][m] = 0.0
            else:
                s_prev = prev[0] if i % 2 == 0 else prev[1]
                k = np.full(m.size, j)
                self.t_event[i][m] = _crossing_time(
                    np.ones(m.size, dtype=bool), k, thr[m] - s_prev[m], thr[m] - s[m], dt
                )

        self.aeb_any |= state["aeb"] & valid
        self.hv_vmax = np.maximum(self.hv_vmax, np.where(until, hv_v, -np.inf))

        # Collision pre-test, then the separating-axis test on the few near episodes.
        av_lo, av_hi, hv_lo, hv_hi = self.near
        near = valid & (av_s >= av_lo) & (av_s <= av_hi) & (hv_s >= hv_lo) & (hv_s <= hv_hi)
        near &= ~self.collision  # already known
        if near.any():
            b = np.flatnonzero(near)
            over = _overlap(self.c, av_s[b], hv_s[b], b)
            self.collision[b[over]] = True

        if inter.any():
            if arrival_gap is None:
                ta, use = _time_advantage(av_dist, av_v, hv_dist, hv_v)
            else:
                ta, use = arrival_gap, (av_dist > 0) & (hv_dist > 0) & np.isfinite(arrival_gap)
            use &= inter
            self.min_ta = np.minimum(self.min_ta, np.where(use, ta, np.inf))
            self.min_ta_any |= use

            self.inter_steps += inter
            if inter.all():
                f, hidden = visibility_fn(None)
                self.hidden_steps += hidden
                self.f_min = np.minimum(self.f_min, f)
                self.f_sum = self.f_sum + f
            elif np.count_nonzero(inter) >= SUBSET_SHARE * inter.size:
                f, hidden = visibility_fn(None)
                self.hidden_steps += inter & hidden
                self.f_min = np.minimum(self.f_min, np.where(inter, f, np.inf))
                self.f_sum = self.f_sum + np.where(inter, f, 0.0)
            else:  # the interaction episodes only
                b = np.flatnonzero(inter)
                f, hidden = visibility_fn(b)
                self.hidden_steps[b] += hidden
                self.f_min[b] = np.minimum(self.f_min[b], f)
                self.f_sum[b] = self.f_sum[b] + f

            d = state["dec"]
            use = inter & ((d == DEC_GO) | (d == DEC_YIELD))
            self.switches += use & (self.last_dec >= 0) & (d != self.last_dec)
            self.last_dec = np.where(use, d, self.last_dec)

            self.av_neg = np.maximum(self.av_neg, np.where(inter, -av_a, -np.inf))
            self.hv_neg = np.maximum(self.hv_neg, np.where(inter, -state["hv_a"], -np.inf))
            if prev is not None:
                pair = inter & prev[3]
                if pair.any():
                    jerk = np.abs(av_a - prev[2]) / dt
                    self.jerk_max = np.maximum(self.jerk_max, np.where(pair, jerk, 0.0))
                    self.jerk_any |= pair
        self.prev = (av_s, hv_s, av_a, inter)
        self.j = j + 1

    def result(self) -> Facts:
        t = self.t_event
        return Facts(
            init_hv_v=self.init[0],
            init_av_s=self.init[1],
            init_av_v=self.init[2],
            end_av_s=self.end[0],
            end_av_v=self.end[1],
            end_hv_s=self.end[2],
            end_hv_v=self.end[3],
            t_enter_av=t[0],
            t_enter_hv=t[1],
            t_clear_av=t[2],
            t_clear_hv=t[3],
            aeb_any=self.aeb_any,
            hv_v_max_until_end=self.hv_vmax,
            min_ta=self.min_ta,
            min_ta_any=self.min_ta_any,
            collision=self.collision,
            inter_steps=self.inter_steps,
            hidden_steps=self.hidden_steps,
            f_min=self.f_min,
            f_sum=self.f_sum,
            switches=self.switches,
            av_neg_a_max=self.av_neg,
            hv_neg_a_max=self.hv_neg,
            jerk_max=self.jerk_max,
            jerk_any=self.jerk_any,
        )
