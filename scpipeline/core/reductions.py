"""Per-episode reductions of a rollout, on which the outcome metrics are defined.

Every metric of :mod:`scpipeline.core.metrics` is a function of a few per-episode
reductions of the per-step records: the state at switch-on and at the end, the (interpolated)
times of entering and clearing the conflict area, and minima, maxima, sums and counts over
the valid steps, the steps up to the end, or the interaction steps (switch-on to end,
inclusive). :class:`~scpipeline.core.types.Facts` holds them.

They are computed in two ways, which give the same bits:

- :func:`from_records`, from the (B, T) records of a :class:`~scpipeline.core.types.Rollout`
  (a log, or a rollout that recorded its steps);
- :class:`Online`, step by step inside the rollout loop (from each recorded step,
  :class:`~scpipeline.core.types.Row`), so that a rollout that only needs outcomes
  never holds (B, T) arrays (``Options(record=False)``).

Both use the same per-element arithmetic, and their sums run in step order (sequentially,
not pairwise), so that they agree exactly; a test checks it on random batches of every
decider and HV source.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scpipeline.contract.vocabulary import DEC_GO, DEC_YIELD, STOPPED_SPEED_MPS
from scpipeline.core import batch, geometry, visibility
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.core.types import Facts, Rollout, Row

__all__ = ["Online", "from_records", "observe_rows"]

#: Slack of the collision pre-test: footprints can only touch while each front bumper is
#: within its conflict range widened by this, m (covers the sampling of the area).
COLLISION_SLACK_M = 1.0
#: Elements per chunk of the scattered geometry in :func:`from_records`.
_CHUNK = 16384


def _crossing_time(
    first: np.ndarray, k: np.ndarray | int, x0: np.ndarray, x1: np.ndarray, dt: float
) -> np.ndarray:
    """Time of the first step ``k`` at which ``x <= 0`` (``x0``, ``x1``: x at ``k - 1`` and
    ``k``), interpolated linearly within the step; 0 if ``k == 0``, nan where not ``first``."""
    k = np.asarray(k)
    km1 = np.maximum(k - 1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where((k > 0) & (x0 > x1), x0 / (x0 - x1), 1.0)
    t = np.where(k > 0, (km1 + frac.clip(0, 1)) * dt, 0.0)  # np.clip's ufunc, less dispatch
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

    Element by element the arithmetic of :func:`visibility.on_paths` (the same bits)."""
    l_front = None if c.hv_l_front is None else c.hv_l_front[rows]
    fast = visibility.observe_paper(c, av_s, hv_s, p.cab, p.visibility, l_front)
    if fast is not None:
        return fast[0], fast[2]
    ax, ay, ac, as_ = c.av_path.frame_at(av_s, rows)
    hx, hy, hc, hs = c.hv_path.frame_at(hv_s, rows)
    al, aw = c.av_length[rows], c.av_width[rows]
    f, _, hidden = visibility.observe(
        ax, ay, ac, as_, al, aw, hx, hy, hc, hs, p.cab, p.visibility, l_front
    )
    return f, hidden


#: Steps whose F :class:`Online` evaluates together (those the rollout gave no F for):
#: one evaluation on the block's interaction points instead of one per step.
VIS_BLOCK = 16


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


@dataclass(frozen=True)
class _Steps:
    """The steps of (B, T) records that the reductions run over.

    ``until_end``: valid steps up to the end (B, T); ``inter``: the interaction steps among
    them (switch-on to end, inclusive). ``flat_idx``/``flat_rows``: the interaction steps
    as flat indices into (B, T), in row-major order (each episode's steps form one run),
    and their rows."""

    until_end: np.ndarray
    inter: np.ndarray
    flat_idx: np.ndarray
    flat_rows: np.ndarray

    def gather(self, a: np.ndarray) -> np.ndarray:
        """The values of a (B, T) record at the interaction steps, flat."""
        return a.reshape(-1)[self.flat_idx]


def _steps(r: Rollout) -> _Steps:
    n_steps = r.n_steps
    steps = np.arange(n_steps)[None, :]
    k_end = np.where(r.ended, r.k_end, r.k_done)
    until_end = r.valid & (steps <= k_end[:, None])
    inter = until_end & (steps >= np.maximum(r.k_switch, 0)[:, None]) & (r.k_switch >= 0)[:, None]
    flat_idx = np.flatnonzero(inter)
    return _Steps(until_end, inter, flat_idx, flat_idx // max(n_steps, 1))


def _visibility_of_steps(
    r: Rollout, c: Crossing, p: Params, st: _Steps
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(F, in_blind_zone)`` at the interaction steps (flat, in chunks: small
    temporaries) and the sum of F per episode in step order (0 added at the other steps
    changes no bit)."""
    av_s, hv_s = st.gather(r.av_s), st.gather(r.hv_s)
    f = np.empty(av_s.shape)
    hidden = np.empty(av_s.shape, dtype=bool)
    for lo in range(0, av_s.size, _CHUNK):
        sl = slice(lo, lo + _CHUNK)
        f[sl], hidden[sl] = observe_rows(c, av_s[sl], hv_s[sl], st.flat_rows[sl], p)
    n, n_steps = r.av_s.shape[0], r.n_steps
    f_steps = np.zeros((n, n_steps))
    f_steps.reshape(-1)[st.flat_idx] = f
    f_sum = np.cumsum(f_steps, axis=1)[:, -1] if n_steps else np.zeros(n)
    return f, hidden, f_sum


def _collisions(r: Rollout, c: Crossing) -> np.ndarray:
    """Footprints overlapped at a valid step: the separating-axis test on the steps where
    the footprints can touch (:func:`_near_bounds`)."""
    n, n_steps = r.av_s.shape[0], r.n_steps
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
    return collision


def _switches(d: np.ndarray, flat_rows: np.ndarray, n: int) -> np.ndarray:
    """Changes between go and yield per episode: the go/yield values ``d`` of the
    interaction steps in step order per episode; a switch is a pair of consecutive such
    values of one episode that differ."""
    dec_use = (d == DEC_GO) | (d == DEC_YIELD)
    vals, vrows = d[dec_use], flat_rows[dec_use]
    switch = (vrows[1:] == vrows[:-1]) & (vals[1:] != vals[:-1])
    return np.bincount(vrows[1:][switch], minlength=n).astype(np.int64)


def _jerk(a: np.ndarray, st: _Steps, dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Largest |jerk| over pairs of consecutive interaction steps of one episode (0 if
    none) and whether there is such a pair, from the AV accelerations ``a`` at them."""
    pair = (st.flat_rows[1:] == st.flat_rows[:-1]) & (st.flat_idx[1:] == st.flat_idx[:-1] + 1)
    jerk = np.abs(a[1:][pair] - a[:-1][pair]) / dt
    pair_rows = st.flat_rows[1:][pair]
    jerk_max = np.maximum(_reduce_rows(np.maximum, jerk, pair_rows, n, 0.0), 0.0)
    return jerk_max, np.bincount(pair_rows, minlength=n) > 0


def from_records(r: Rollout, c: Crossing, p: Params) -> Facts:
    """:class:`Facts` from the (B, T) records of a rollout (its episodes ``c``)."""
    n, dt = int(r.av_s.shape[0]), r.dt
    rows = np.arange(n)
    st = _steps(r)

    def per_episode(ufunc: np.ufunc, x: np.ndarray, empty: float) -> np.ndarray:
        return _reduce_rows(ufunc, x, st.flat_rows, n, empty)

    ks, ke = np.maximum(r.k_switch, 0), np.maximum(r.k_end, 0)
    f, hidden, f_sum = _visibility_of_steps(r, c, p, st)
    av_s, hv_s = st.gather(r.av_s), st.gather(r.hv_s)
    fr = st.flat_rows
    ta, use = _time_advantage(
        c.av_entry_s[fr] - av_s, st.gather(r.av_v), c.hv_entry_s[fr] - hv_s, st.gather(r.hv_v)
    )
    a = st.gather(r.av_a)
    jerk_max, jerk_any = _jerk(a, st, dt, n)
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
        hv_v_max_until_end=np.where(st.until_end, r.hv_v, -np.inf).max(axis=1, initial=-np.inf),
        min_ta=per_episode(np.minimum, np.where(use, ta, np.inf), np.inf),
        min_ta_any=np.bincount(fr[use], minlength=n) > 0,
        collision=_collisions(r, c),
        inter_steps=st.inter.sum(axis=1),
        hidden_steps=np.bincount(fr[hidden], minlength=n),
        f_min=per_episode(np.minimum, f, np.inf),
        f_sum=f_sum,
        switches=_switches(st.gather(r.decision), fr, n),
        av_neg_a_max=per_episode(np.maximum, -a, -np.inf),
        hv_neg_a_max=per_episode(np.maximum, -st.gather(r.hv_a), -np.inf),
        jerk_max=jerk_max,
        jerk_any=jerk_any,
    )


@dataclass
class Online:
    """:class:`Facts` accumulated step by step in the rollout loop (no (B, T) arrays).

    :meth:`update` takes every recorded step once, in step order, into the arrays of
    ``facts`` (in place, from their identity elements); :meth:`result` returns them. The
    arithmetic per element is that of :func:`from_records`. Each field holds one value per
    episode (B,), or a group of such (tuples, the facts), so that :func:`batch.take`
    selects episodes (a rollout dropping finished ones takes its online reductions with the
    rest of its state).
    """

    dt: float = field(metadata=batch.SHARED)
    #: Arc lengths of the events (AV entry, HV entry, AV clear, HV clear), m, (4, B): the
    #: four tested in one operation per step.
    thresholds: np.ndarray = field(metadata=batch.axis(1))
    #: Arc-length ranges in which the footprints can touch (:func:`_near_bounds`), m.
    near: tuple[np.ndarray, ...]
    #: Whether each event has happened (4, B).
    found: np.ndarray = field(metadata=batch.axis(1))
    #: The last go/yield value of the interaction (-1: none yet).
    last_dec: np.ndarray
    #: The reductions so far (the state at switch-on and at the end: that of step 0 until
    #: then, set at the first update).
    facts: Facts
    #: The previous step's AV and HV arc lengths, AV acceleration and interaction flags.
    prev: tuple[np.ndarray, ...] | None = None
    #: The number of steps accumulated.
    j: int = field(default=0, metadata=batch.SHARED)
    #: The interaction steps whose F is not accumulated yet (:meth:`_flush`), the first
    #: ``n_pending`` rows of (VIS_BLOCK, B) blocks: the arc lengths (AV, HV), the
    #: interaction flags, and F and the blind-zone flags where the rollout gave them
    #: (``given``, per row); the episodes' crossing and the parameters to evaluate the
    #: others with.
    pending: tuple[np.ndarray, ...] = field(default=(), metadata=batch.axis(1))
    given: np.ndarray = field(
        default_factory=lambda: np.zeros(VIS_BLOCK, dtype=bool), metadata=batch.SHARED
    )
    n_pending: int = field(default=0, metadata=batch.SHARED)
    crossing: Crossing | None = None
    params: Params | None = field(default=None, metadata=batch.SHARED)

    @staticmethod
    def start(c: Crossing, dt: float) -> Online:
        """No step accumulated yet, for the episodes of ``c``."""
        n = c.n

        def full(value: float, dtype: type = float) -> np.ndarray:
            return np.full(n, value, dtype=dtype)

        return Online(
            pending=(
                np.empty((VIS_BLOCK, n)),
                np.empty((VIS_BLOCK, n)),
                np.zeros((VIS_BLOCK, n), dtype=bool),
                np.empty((VIS_BLOCK, n)),
                np.zeros((VIS_BLOCK, n), dtype=bool),
            ),
            dt=dt,
            thresholds=np.stack(
                [c.av_entry_s, c.hv_entry_s, c.av_exit_s + c.av_length, c.hv_exit_s + c.hv_length]
            ),
            near=_near_bounds(c),
            found=np.zeros((4, n), dtype=bool),
            last_dec=full(-1, np.int8),
            facts=Facts(
                init_hv_v=full(np.nan),
                init_av_s=full(np.nan),
                init_av_v=full(np.nan),
                end_av_s=full(np.nan),
                end_av_v=full(np.nan),
                end_hv_s=full(np.nan),
                end_hv_v=full(np.nan),
                t_enter_av=full(np.nan),
                t_enter_hv=full(np.nan),
                t_clear_av=full(np.nan),
                t_clear_hv=full(np.nan),
                aeb_any=full(False, bool),
                hv_v_max_until_end=full(-np.inf),
                min_ta=full(np.inf),
                min_ta_any=full(False, bool),
                collision=full(False, bool),
                inter_steps=full(0, np.int64),
                hidden_steps=full(0, np.int64),
                f_min=full(np.inf),
                f_sum=full(0.0),
                switches=full(0, np.int64),
                av_neg_a_max=full(-np.inf),
                hv_neg_a_max=full(-np.inf),
                jerk_max=full(0.0),
                jerk_any=full(False, bool),
            ),
        )

    def update(self, row: Row, c: Crossing, p: Params) -> None:
        """Accumulate step ``j`` (the number of earlier updates), recorded as ``row``, of
        the episodes of ``c``.

        The interaction steps are those from the decider's switch-on to the end
        (``row.k_switch``, ``row.k_end``: -1 if not yet). F is taken from
        ``row.visibility`` when the rollout computed it at this step, else computed for
        the episodes that need it; the time advantage from ``row.arrival_gap`` when given
        (:func:`dynamics.aeb_trigger_gap`: where both distances are positive, the time
        advantage's own arithmetic)."""
        j, f = self.j, self.facts
        self._snapshots(row, j)
        until = row.valid & ((row.k_end < 0) | (row.k_end == j))
        inter = until & (row.k_switch >= 0)
        self._event_times(row, j)
        f.aeb_any[...] |= row.aeb & row.valid
        # Selections by a mask true everywhere are left out (the same values).
        vmax = f.hv_v_max_until_end
        hv_v = (
            row.hv_v
            if np.count_nonzero(until) == until.size
            else np.where(until, row.hv_v, -np.inf)
        )
        np.maximum(vmax, hv_v, out=vmax)
        self._collisions(row, c)
        n_inter = int(np.count_nonzero(inter))
        if n_inter:
            self._interaction(row, inter, n_inter, c, p)
        self.prev = (row.av_s, row.hv_s, row.av_a, inter)
        self.j = j + 1

    def _snapshots(self, row: Row, j: int) -> None:
        """The state at switch-on and at the end (that of step 0 until then)."""
        f = self.facts
        init = ((f.init_hv_v, row.hv_v), (f.init_av_s, row.av_s), (f.init_av_v, row.av_v))
        end = (
            (f.end_av_s, row.av_s),
            (f.end_av_v, row.av_v),
            (f.end_hv_s, row.hv_s),
            (f.end_hv_v, row.hv_v),
        )
        if j == 0:
            for store, x in (*init, *end):
                store[:] = x
            return
        for pairs, at in ((init, row.k_switch == j), (end, row.k_end == j)):
            if np.count_nonzero(at):
                idx = np.flatnonzero(at)
                for store, x in pairs:
                    store[idx] = x[idx]

    def _event_times(self, row: Row, j: int) -> None:
        """Entering and clearing times: the first valid step at or beyond each threshold,
        interpolated within the step."""
        prev, f = self.prev, self.facts
        positions = (row.av_s, row.hv_s, row.av_s, row.hv_s)
        at = np.empty(self.found.shape)  # the position each threshold is tested against
        at[0::2], at[1::2] = row.av_s, row.hv_s
        news = (at >= self.thresholds) & row.valid & ~self.found
        if not np.count_nonzero(news):
            return
        self.found |= news
        times = (f.t_enter_av, f.t_enter_hv, f.t_clear_av, f.t_clear_hv)
        for i, (s, thr, new) in enumerate(zip(positions, self.thresholds, news, strict=True)):
            m = np.flatnonzero(new)
            if not m.size:
                continue
            if prev is None:
                times[i][m] = 0.0
            else:
                s_prev = prev[0] if i % 2 == 0 else prev[1]
                k = np.full(m.size, j)
                times[i][m] = _crossing_time(
                    np.ones(m.size, dtype=bool), k, thr[m] - s_prev[m], thr[m] - s[m], self.dt
                )

    def _collisions(self, row: Row, c: Crossing) -> None:
        """The collision pre-test, then the separating-axis test on the few near episodes
        not yet known to have collided."""
        av_s, hv_s = row.av_s, row.hv_s
        av_lo, av_hi, hv_lo, hv_hi = self.near
        near = (av_s >= av_lo) & (av_s <= av_hi)
        if not np.count_nonzero(near):  # the AV is seldom near the area: no more tests
            return
        near &= row.valid & (hv_s >= hv_lo) & (hv_s <= hv_hi)
        collision = self.facts.collision
        near &= ~collision
        if np.count_nonzero(near):
            b = np.flatnonzero(near)
            over = _overlap(c, av_s[b], hv_s[b], b)
            collision[b[over]] = True

    def _interaction(
        self, row: Row, inter: np.ndarray, n_inter: int, c: Crossing, p: Params
    ) -> None:
        """The reductions over the interaction steps ``inter`` (``n_inter`` of them): time
        advantage, visibility, decision switches, decelerations and jerk."""
        f, every = self.facts, n_inter == inter.size
        if row.arrival_gap is None:
            ta, use = _time_advantage(row.av_dist, row.av_v, row.hv_dist, row.hv_v)
        else:
            gap = row.arrival_gap
            ta, use = gap, (row.av_dist > 0) & (row.hv_dist > 0) & np.isfinite(gap)
        if not every:  # (a mask true everywhere selects the same values)
            use &= inter
        np.minimum(f.min_ta, np.where(use, ta, np.inf), out=f.min_ta)
        f.min_ta_any[...] |= use

        f.inter_steps[...] += inter
        self._visibility(row, inter, n_inter, c, p)

        d = row.decision
        use = (d == DEC_GO) | (d == DEC_YIELD)
        if not every:
            use &= inter
        f.switches[...] += use & (self.last_dec >= 0) & (d != self.last_dec)
        self.last_dec = np.where(use, d, self.last_dec)

        for acc, a in ((f.av_neg_a_max, row.av_a), (f.hv_neg_a_max, row.hv_a)):
            np.maximum(acc, -a if every else np.where(inter, -a, -np.inf), out=acc)
        prev = self.prev
        if prev is not None:
            pair = inter & prev[3]
            if np.count_nonzero(pair):
                jerk = np.abs(row.av_a - prev[2]) / self.dt
                np.maximum(f.jerk_max, np.where(pair, jerk, 0.0), out=f.jerk_max)
                f.jerk_any[...] |= pair

    def _visibility(
        self, row: Row, inter: np.ndarray, n_inter: int, c: Crossing, p: Params
    ) -> None:
        """Blind-zone steps, minimum and sum of F over the interaction steps ``inter``
        (``n_inter`` of them, at least one): the step joins the pending block, with its F
        if the rollout computed it (``row.visibility``), else its arc lengths; a full block
        is accumulated (:meth:`_flush`)."""
        av_s, hv_s, flags, f_now, hidden_now = self.pending
        i = self.n_pending
        flags[i] = inter
        if row.visibility is None:
            av_s[i], hv_s[i] = row.av_s, row.hv_s
        else:
            f_now[i], _, hidden_now[i] = row.visibility
        self.given[i] = row.visibility is not None
        self.n_pending, self.crossing, self.params = i + 1, c, p
        if i + 1 == VIS_BLOCK:
            self._flush()

    def _flush(self) -> None:
        """Accumulate the pending steps' F: evaluated at their interaction points not
        given F, at once (:func:`observe_rows`, element by element the arithmetic of one
        step's evaluation); then the blind-zone steps and minimum over the block, and the
        sum step by step in step order (as one step at a time: adding 0 where a step is
        not an interaction step changes no bit, the sum being a sum of F >= 0)."""
        n = self.n_pending
        if not n:
            return
        assert self.crossing is not None and self.params is not None
        av_s, hv_s, flags, f_now, hidden_now = (x[:n] for x in self.pending)
        todo = flags & ~self.given[:n, None]
        if np.count_nonzero(todo):
            steps, rows = np.nonzero(todo)  # row-major: step by step
            f_now[steps, rows], hidden_now[steps, rows] = observe_rows(
                self.crossing, av_s[todo], hv_s[todo], rows, self.params
            )
        acc = self.facts
        np.add(acc.hidden_steps, (flags & hidden_now).sum(axis=0), out=acc.hidden_steps)
        np.minimum(acc.f_min, np.where(flags, f_now, np.inf).min(axis=0), out=acc.f_min)
        for step_f in np.where(flags, f_now, 0.0):
            np.add(acc.f_sum, step_f, out=acc.f_sum)
        self.n_pending = 0

    def result(self) -> Facts:
        """The facts of the steps accumulated so far (at least one): the accumulators
        themselves, which further updates would change."""
        assert self.j > 0
        self._flush()
        return self.facts
