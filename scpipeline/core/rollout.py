"""The rollout loop every command uses (PIPELINE.md, "One core, three uses").

State arrays are batched over episodes ``(B,)``; the loop advances all episodes by one
integration step at a time and records per-step arrays ``(B, T)``, or, with
``record=False``, only accumulates what the outcome metrics need
(:mod:`scpipeline.core.reductions`). The AV is driven by a
decider (``sc``, ``nosc``, ``rss``, or ``log``: follow a given trajectory); the HV by a
source (``log``: its logged trajectory, non-reactive; ``reactive``: the truck-driver model;
``constant``: constant speed). A single episode is a batch of one.

Protocol (MODEL.md section 7): before switch-on the AV holds its speed; the decider switches
on when the HV is ``switch_on_distance_m`` from the conflict area (or at the start, for a
replay that starts there); the interaction ends when either vehicle reaches the area; the
rollout goes on ``post_end_s`` after that, then the episode is done.

Order within one step ``k -> k+1``: observe state ``k``; AEB check; decision (every
``decision_period_s`` from switch-on); HV and AV update; end check on state ``k+1``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import ClassVar, Protocol

import numpy as np

from scpipeline.contract import vocabulary
from scpipeline.contract.vocabulary import DEC_AEB, DEC_GO, DEC_NONE, DEC_YIELD
from scpipeline.core import driver as drv
from scpipeline.core import dynamics, game, rss, visibility
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.core.reductions import Facts, Online, observe_rows

__all__ = [
    "Rollout",
    "Start",
    "Trajectory",
    "kmh",
    "rollout",
]


def kmh(v_kmh: np.ndarray | float) -> np.ndarray:
    """km/h to m/s."""
    return np.asarray(v_kmh, dtype=float) / 3.6


@dataclass(frozen=True)
class Start:
    """Initial state per episode (B,): arc lengths (m), speeds (m/s), accelerations (m/s^2).

    ``switched_on``: the decider is already on at the start (a replay from switch-on).
    """

    av_s: np.ndarray
    av_v: np.ndarray
    av_a: np.ndarray
    hv_s: np.ndarray
    hv_v: np.ndarray
    hv_a: np.ndarray
    speed_limit_kmh: np.ndarray
    switched_on: np.ndarray

    @property
    def n(self) -> int:
        return int(self.av_s.shape[0])

    def take(self, idx: np.ndarray) -> Start:
        """The start states of the episodes ``idx``."""
        return Start(**{f.name: np.asarray(getattr(self, f.name))[idx] for f in fields(self)})


@dataclass(frozen=True)
class Trajectory:
    """A given trajectory (B, T) at the rollout's step: arc length, speed, acceleration and
    a validity mask (False beyond the end of the log). The rollout reads one column per
    step: column-major (Fortran-order) arrays read fastest."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    valid: np.ndarray

    def take(self, idx: np.ndarray | slice) -> Trajectory:
        """The trajectories of the episodes ``idx`` (rows)."""
        return Trajectory(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


class Decider(Protocol):
    """An AV decision algorithm: ``init`` its memory, then ``select`` at decision steps."""

    def init(self, n: int) -> object: ...

    def select(
        self, memory: object, obs: _Obs
    ) -> tuple[object, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray]:
        """Returns (memory, accel_cmd, decision code, u_av (B,4) or None, u_hv or None,
        rss rule code (-1 for the game))."""
        ...


@dataclass(frozen=True)
class _Obs:
    """What a decider sees at one decision step (B,)."""

    av_dist: np.ndarray
    av_speed: np.ndarray
    hv_dist: np.ndarray
    hv_speed: np.ndarray
    av_vmax: np.ndarray
    hv_vmax: np.ndarray
    f_now: np.ndarray
    av_length: np.ndarray
    hv_length: np.ndarray
    av_conflict: np.ndarray
    hv_conflict: np.ndarray
    av_cleared: np.ndarray
    hv_cleared: np.ndarray
    visibility_fn: game.VisibilityFn


def _flat(u: np.ndarray) -> np.ndarray:
    """(B, 2, 2) -> (B, 4) in the order (Y,Y), (Y,N), (N,Y), (N,N)."""
    # The reverse of the row-major cell order (0,0), (0,1), (1,0), (1,1); one copy.
    return np.ascontiguousarray(u.reshape(u.shape[0], 4)[:, ::-1])


class GameDecider:
    """SC or noSC: the game of :mod:`scpipeline.core.game` with one preset."""

    def __init__(self, algorithm: str, params: Params, record: bool = False) -> None:
        self.game, self.use_visibility = game.preset(params.game, algorithm)
        #: The utilities are returned for the decision record only.
        self.record = record
        #: The game reads F at the present positions only with visibility_at="current"
        #: (game.utilities; "predicted" evaluates F at predicted positions instead).
        self.uses_f_now = self.use_visibility and self.game.visibility_at == "current"

    def init(self, n: int) -> object:
        return None

    def settled_command(self, av_speed: np.ndarray, av_vmax: np.ndarray) -> np.ndarray:
        """The command once a vehicle has cleared the area (:func:`game.settled_command`):
        the rollout skips the game for those episodes unless it records the utilities."""
        return game.settled_command(av_speed, av_vmax, self.game)

    def select(
        self, memory: object, obs: _Obs
    ) -> tuple[object, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray]:
        inp = game.GameInputs(
            av_dist=obs.av_dist,
            av_speed=obs.av_speed,
            hv_dist=obs.hv_dist,
            hv_speed=obs.hv_speed,
            av_vmax=obs.av_vmax,
            hv_vmax=obs.hv_vmax,
            av_conflict=obs.av_conflict,
            hv_conflict=obs.hv_conflict,
            av_length=obs.av_length,
            hv_length=obs.hv_length,
            av_cleared=obs.av_cleared,
            hv_cleared=obs.hv_cleared,
        )
        res = game.decide(
            inp, self.game, self.use_visibility, obs.visibility_fn, obs.f_now, full=self.record
        )
        code = np.where(res.av_yields, DEC_YIELD, DEC_GO)
        n = obs.av_dist.shape[0]
        if res.u_av is None or res.u_hv is None:
            return memory, res.accel_cmd, code, None, None, np.full(n, -1)
        return memory, res.accel_cmd, code, _flat(res.u_av), _flat(res.u_hv), np.full(n, -1)


class RSSDecider:
    """RSS with ad-rss-lib's intersection semantics and proper response (section 6)."""

    def __init__(self, params: Params) -> None:
        self.params = params.rss
        self.uses_f_now = False  # RSS has no visibility model

    def init(self, n: int) -> object:
        return rss.initial_memory(n)

    def select(
        self, memory: object, obs: _Obs
    ) -> tuple[object, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray]:
        assert isinstance(memory, rss.RSSMemory)
        memory, check, must_brake = rss.step(
            memory,
            obs.av_dist,
            obs.av_speed,
            obs.hv_dist,
            obs.hv_speed,
            self.params,
            av_length=obs.av_length,
            hv_length=obs.hv_length,
            av_conflict_length=obs.av_conflict,
            hv_conflict_length=obs.hv_conflict,
        )
        cmd = rss.decide(must_brake, obs.av_speed, obs.av_vmax, self.params)
        code = np.where(must_brake, DEC_YIELD, DEC_GO)
        return memory, cmd, code, None, None, np.asarray(check.rule_code)


@dataclass(frozen=True)
class Rollout:
    """Per-step arrays (B, T) and per-episode markers (B,) of one batched rollout.

    ``valid[b, k]``: step ``k`` belongs to episode ``b`` (up to and including the step at
    which it is done). ``k_switch``/``k_end``/``k_done``: step indices (-1 if never).
    ``ended``: the interaction ended (either vehicle reached the conflict area).
    ``hv_t_aware``: when the reactive driver noticed the AV (nan if never / not reactive).
    Decision arrays ``dec_*`` are filled on decision steps only (``dec_step``).

    A rollout run with ``record=False`` holds no per-step arrays (they have 0 columns);
    ``facts`` then holds the per-episode reductions the metrics need, accumulated online.
    """

    dt: float
    av_s: np.ndarray
    av_v: np.ndarray
    av_a: np.ndarray
    av_cmd: np.ndarray
    hv_s: np.ndarray
    hv_v: np.ndarray
    hv_a: np.ndarray
    decision: np.ndarray
    aeb: np.ndarray
    valid: np.ndarray
    k_switch: np.ndarray
    k_end: np.ndarray
    k_done: np.ndarray
    ended: np.ndarray
    log_exhausted: np.ndarray
    hv_t_aware: np.ndarray
    dec_step: np.ndarray
    dec_u_av: np.ndarray | None = None
    dec_u_hv: np.ndarray | None = None
    dec_rule: np.ndarray | None = None
    dec_f: np.ndarray | None = None
    facts: Facts | None = None
    av_deviation_m: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        """Recorded steps (0 for ``record=False``)."""
        return int(self.av_s.shape[1])

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n_steps) * self.dt


def _take_memory(memory: object, idx: np.ndarray) -> object:
    """The memory of a sub-batch (a dataclass of (B,) arrays, or None)."""
    if memory is None:
        return None
    return type(memory)(**{f.name: getattr(memory, f.name)[idx] for f in fields(memory)})  # type: ignore[arg-type]


def _put_memory(memory: object, idx: np.ndarray, sub: object) -> object:
    """``memory`` with the sub-batch ``idx`` replaced by ``sub``."""
    if memory is None:
        return None
    out = {}
    for f in fields(memory):  # type: ignore[arg-type]
        a = getattr(memory, f.name).copy()
        a[idx] = getattr(sub, f.name)
        out[f.name] = a
    return type(memory)(**out)


def _make_decider(algorithm: str, params: Params, record: bool = False) -> Decider | None:
    if algorithm in ("sc", "nosc"):  # the game, with or without its social terms
        return GameDecider(algorithm, params, record)
    if algorithm == "rss":
        return RSSDecider(params)
    if algorithm == vocabulary.LOG_DECIDER:
        return None
    raise ValueError(f"unknown algorithm {algorithm!r} (expected one of {vocabulary.DECIDERS})")


def visibility_now(
    crossing: Crossing, av_s: np.ndarray, hv_s: np.ndarray, params: Params
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(F, theta, in_blind_zone)`` for AV/HV arc lengths (B,) or (B, T)."""
    fast = visibility.observe_paper(crossing, av_s, hv_s, params.cab, params.visibility)
    if fast is not None:
        return fast
    ax, ay, ac, as_ = crossing.av_path.frame(av_s, broadcast=False)
    hx, hy, hc, hs = crossing.hv_path.frame(hv_s, broadcast=False)
    al = crossing.av_length if av_s.ndim == 1 else crossing.av_length[:, None]
    aw = crossing.av_width if av_s.ndim == 1 else crossing.av_width[:, None]
    return visibility.observe(
        ax, ay, ac, as_, al, aw, hx, hy, hc, hs, params.cab, params.visibility
    )


def timeline_order(crossing: Crossing, start: Start) -> np.ndarray | None:
    """The episodes sorted by the time either vehicle would reach the conflict area at its
    start speed (stable; None if they already are in that order)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_av = np.where(start.av_v > 0, crossing.av_distance(start.av_s) / start.av_v, np.inf)
        t_hv = np.where(start.hv_v > 0, crossing.hv_distance(start.hv_s) / start.hv_v, np.inf)
    key = np.nan_to_num(np.minimum(t_av, t_hv), nan=np.inf)
    if key.size < 2 or bool(np.all(key[1:] >= key[:-1])):
        return None
    return np.argsort(key, kind="stable")


def _deviation(
    dev: np.ndarray,
    ref: Trajectory | None,
    k: int,
    av_s: np.ndarray,
    valid: np.ndarray,
    rows: np.ndarray | None,
) -> np.ndarray:
    """``dev`` updated with step ``k``: the largest |av_s - ref.s| where both are valid
    (``rows``: the reference's rows of the working episodes, None for all)."""
    assert ref is not None
    if k >= ref.s.shape[1]:
        return dev
    both = valid & _step(ref.valid, k, rows)
    return np.maximum(dev, np.where(both, np.abs(av_s - _step(ref.s, k, rows)), 0.0))


def _step(x: np.ndarray, k: int, rows: np.ndarray | None) -> np.ndarray:
    """Column ``k`` of a (B, T) array for the working episodes ``rows`` (None: all), as a
    contiguous copy (cheapest from a column-major array, as replays pass their logs)."""
    return x[:, k].copy() if rows is None else x[rows, k]


#: Compaction of outcomes-only rollouts: when this share of the working episodes (and at
#: least COMPACT_MIN of them) are done, they are dropped from the working arrays.
COMPACT_SHARE = 0.125
COMPACT_MIN = 16


def _vis_fn(
    crossing: Crossing,
    av_s: np.ndarray,
    hv_s: np.ndarray,
    params: Params,
    known: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
) -> Callable[[np.ndarray | None], tuple[np.ndarray, np.ndarray]]:
    """``(F, in_blind_zone)`` at these positions for the episodes ``rows`` (None: all), on
    demand (from ``known`` if computed for the whole batch)."""

    def fn(rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        if known is not None:
            f, _, hidden = known
            return (f, hidden) if rows is None else (f[rows], hidden[rows])
        if rows is None:
            f, _, hidden = visibility_now(crossing, av_s, hv_s, params)
            return f, hidden
        return observe_rows(crossing, av_s[rows], hv_s[rows], rows, params)

    return fn


class _Recorder:
    """The per-step records (B,) of a rollout, assembled into C-contiguous (B, T) arrays.

    Steps are staged row-wise in a small (stage, B) buffer and written ``stage`` columns at
    a time into preallocated (B, block) arrays: writing single columns of a (B, T) array
    touches one cache line per episode per step, and np.stack of the per-step list at the
    end was a large share of the run time. Blocks of columns bound the memory when
    ``max_steps`` is large but the episodes finish early.
    """

    DTYPES: ClassVar[dict[str, type]] = {
        "av_s": float,
        "av_v": float,
        "av_a": float,
        "av_cmd": float,
        "hv_s": float,
        "hv_v": float,
        "hv_a": float,
        "dec": np.int8,
        "aeb": np.bool_,
    }
    STAGE = 64

    def __init__(self, n: int, max_steps: int) -> None:
        self.n = n
        self.block = max_steps if max_steps <= 1024 else 256
        self.count = 0
        self.stage: dict[str, np.ndarray] = {
            k: np.empty((self.STAGE, n), dtype=d) for k, d in self.DTYPES.items()
        }
        self.blocks: dict[str, list[np.ndarray]] = {k: [] for k in self.DTYPES}

    def add(self, values: dict[str, np.ndarray]) -> None:
        row = self.count % self.STAGE
        for key, x in values.items():
            self.stage[key][row] = x
        self.count += 1
        if row == self.STAGE - 1:
            self._flush()

    def _flush(self) -> None:
        """Write the staged steps since the last flush into the column blocks."""
        hi = self.count
        lo = hi - ((hi - 1) % self.STAGE + 1)
        while lo < hi:
            if lo % self.block == 0 and len(self.blocks["av_s"]) * self.block <= lo:
                for key, dtype in self.DTYPES.items():
                    self.blocks[key].append(np.empty((self.n, self.block), dtype=dtype))
            end = min(hi, (lo // self.block + 1) * self.block)
            r0 = lo % self.STAGE
            c0 = lo % self.block
            for key in self.DTYPES:
                self.blocks[key][-1][:, c0 : c0 + end - lo] = self.stage[key][r0 : r0 + end - lo].T
            lo = end

    def result(self) -> dict[str, np.ndarray]:
        if self.count % self.STAGE:
            self._flush()
        out = {}
        for key, blocks in self.blocks.items():
            a = blocks[0] if len(blocks) == 1 else np.concatenate(blocks, axis=1)
            # C-contiguous (B, T), as np.stack gave (later row reductions depend on it).
            out[key] = a if a.shape[1] == self.count else np.ascontiguousarray(a[:, : self.count])
        return out


def rollout(
    crossing: Crossing,
    start: Start,
    *,
    algorithm: str,
    hv_mode: str,
    params: Params,
    hv_log: Trajectory | None = None,
    av_log: Trajectory | None = None,
    traits: drv.DriverTraits | None = None,
    seeds: np.ndarray | None = None,
    record_decisions: bool = False,
    max_steps: int | None = None,
    record: bool = True,
    av_reference: Trajectory | None = None,
    compact: bool = True,
    timeline: bool = True,
) -> Rollout:
    """Run all episodes of the batch until each is done (or ``max_steps``).

    ``hv_log`` is required for ``hv_mode="log"``, ``av_log`` for ``algorithm="log"``
    (both indexed from this rollout's step 0). ``traits`` and ``seeds`` (one integer per
    episode) drive the reactive HV; defaults: mid-range traits with ``v_des`` the start
    speed, seeds ``0..B-1``.

    ``record=False``: outcomes only. No per-step arrays are kept; the reductions the
    metrics need are accumulated step by step (``Rollout.facts``), and
    :func:`scpipeline.core.metrics.compute` gives the same values as from the records.

    ``av_reference``: a trajectory to compare the AV with (a replay's log):
    ``Rollout.av_deviation_m`` is then the largest |AV arc length - reference| over the
    steps valid in both (0 if none).

    ``compact`` (outcomes only): drop the episodes that are done from the working arrays
    once they are :data:`COMPACT_SHARE` of them, so that a batch of episodes of different
    lengths costs the sum of their steps rather than its longest times its size. Each
    episode's arithmetic is unchanged, so are its results (tested).

    ``timeline`` (outcomes only, with ``compact``): run the episodes sorted by when their
    interaction should end (:func:`timeline_order`), so that the per-episode masks of a step
    (switched on, ended, done, ...) are long runs rather than scattered: numpy's masked
    selections are several times slower on scattered masks. The results are per episode
    and in the given order, as without it.
    """
    if hv_mode not in vocabulary.HV_MODES:
        raise ValueError(f"unknown hv mode {hv_mode!r} (expected one of {vocabulary.HV_MODES})")
    if record_decisions and not record:
        raise ValueError("record_decisions needs record=True")
    decider = _make_decider(algorithm, params, record_decisions)
    if hv_mode == "log" and hv_log is None:
        raise ValueError("hv_mode='log' needs hv_log")
    if algorithm == "log" and av_log is None:
        raise ValueError("algorithm='log' needs av_log")
    sc = params.scenario
    dt = sc.dt
    every = sc.decision_period_s / dt
    every_i = round(every)
    n = start.n
    if max_steps is None:
        max_steps = round(sc.max_duration_s / dt) + 1
    if hv_log is not None:
        max_steps = min(max_steps, hv_log.s.shape[1])
    if av_log is not None:
        max_steps = min(max_steps, av_log.s.shape[1])
    perception_every = max(1, round(params.driver.perception_period_s / dt))
    lag_steps = round(params.driver.perceived_lag_s / dt)
    post_steps = round(sc.post_end_s / dt)

    # Outcomes-only rollouts drop finished episodes (``compact``) and run in timeline order
    # (``timeline``): ``rows`` is the original index of each working episode (None: all, in
    # the given order), and the results go back to the given order at the end.
    compacting = compact and not record and not record_decisions
    rows: np.ndarray | None = None
    if compacting and timeline:
        rows = timeline_order(crossing, start)
        if rows is not None:
            crossing, start = crossing.take(rows), start.take(rows)
            traits = traits.take(rows) if traits is not None else None
            seeds = (np.arange(n) if seeds is None else np.asarray(seeds))[rows]

    av_vmax = kmh(start.speed_limit_kmh) * np.ones(n)
    hv_vmax = kmh(start.speed_limit_kmh + sc.hv_vmax_margin_kmh) * np.ones(n)

    if hv_mode == "reactive":
        if traits is None:
            traits = drv.default_traits(start.hv_v, params.driver)
        noise = drv.EpisodeNoise(np.arange(n) if seeds is None else seeds)
        dmem = drv.initial_memory(n)
    # Ring buffer of the AV's acceleration for the driver's lagged perception of it.
    # Step-major (lag + 1, B), so that one slot is a contiguous row.
    av_hist = np.repeat(start.av_a[None, :], lag_steps + 1, axis=0)

    av_s, av_v, av_a = start.av_s.astype(float), start.av_v.astype(float), start.av_a.astype(float)
    hv_s, hv_v, hv_a = start.hv_s.astype(float), start.hv_v.astype(float), start.hv_a.astype(float)
    switched = start.switched_on.astype(bool).copy()
    k_switch = np.where(switched, 0, -1)
    ended = np.zeros(n, dtype=bool)
    k_end = np.full(n, -1)
    done = np.zeros(n, dtype=bool)
    k_done = np.full(n, -1)
    exhausted = np.zeros(n, dtype=bool)
    aeb_on = np.zeros(n, dtype=bool)
    cmd = np.zeros(n)
    code = np.full(n, DEC_NONE, dtype=np.int8)
    memory = decider.init(n) if decider is not None else None
    settled = getattr(decider, "settled_command", None)

    rec = _Recorder(n, max_steps) if record else None
    av_dev = np.zeros(n) if av_reference is not None else None
    online = None if record else Online(crossing, dt)
    n_rec = 0
    rec_dec_step: list[np.ndarray] = []
    rec_u_av: list[np.ndarray] = []
    rec_u_hv: list[np.ndarray] = []
    rec_rule: list[np.ndarray] = []
    rec_f: list[np.ndarray] = []
    nan4 = np.full((n, 4), np.nan)
    nan_f = np.full(n, np.nan)
    av_clear_s = crossing.av_exit_s + crossing.av_length
    hv_clear_s = crossing.hv_exit_s + crossing.hv_length
    next_dist: tuple[np.ndarray, np.ndarray] | None = None
    # Per-episode constants, computed once (Crossing's properties recompute them per call).
    av_conflict = crossing.av_conflict_length
    hv_conflict = crossing.hv_conflict_length

    # Compaction state: the results of the episodes already dropped.
    n_total = n
    dropped: list[tuple[np.ndarray, dict[str, np.ndarray], Facts]] = []

    def results(idx: np.ndarray | None) -> dict[str, np.ndarray]:
        """The per-episode results of the working episodes ``idx`` (None: all)."""
        out = {
            "k_switch": k_switch,
            "k_end": k_end,
            "k_done": k_done,
            "ended": ended,
            "exhausted": exhausted,
            "t_aware": dmem.t_aware if hv_mode == "reactive" else np.full(n, np.nan),
        }
        if av_dev is not None:
            out["av_dev"] = av_dev
        return out if idx is None else {key: x[idx] for key, x in out.items()}

    for k in range(max_steps):
        if compacting and k > 0:
            # Done at an earlier step: their last state is accounted for.
            gone = done & (k_done < k)
            n_gone = int(np.count_nonzero(gone))
            if n_gone >= max(COMPACT_MIN, COMPACT_SHARE * n) and n_gone < n:
                fin, keep = np.flatnonzero(gone), np.flatnonzero(~gone)
                orig = np.arange(n) if rows is None else rows
                assert online is not None
                dropped.append((orig[fin], results(fin), online.result().take(fin)))
                rows, n = orig[keep], keep.size
                av_s, av_v, av_a = av_s[keep], av_v[keep], av_a[keep]
                hv_s, hv_v, hv_a = hv_s[keep], hv_v[keep], hv_a[keep]
                switched, k_switch, ended, k_end = (
                    switched[keep],
                    k_switch[keep],
                    ended[keep],
                    k_end[keep],
                )
                done, k_done, exhausted, aeb_on = (
                    done[keep],
                    k_done[keep],
                    exhausted[keep],
                    aeb_on[keep],
                )
                cmd, code = cmd[keep], code[keep]
                av_vmax, hv_vmax = av_vmax[keep], hv_vmax[keep]
                av_hist = av_hist[:, keep]
                memory = _take_memory(memory, keep)
                if hv_mode == "reactive":
                    assert traits is not None
                    dmem = _take_memory(dmem, keep)  # type: ignore[assignment]
                    noise, traits = noise.take(keep), traits.take(keep)
                crossing = crossing.take(keep)
                av_conflict, hv_conflict = av_conflict[keep], hv_conflict[keep]
                av_clear_s, hv_clear_s = av_clear_s[keep], hv_clear_s[keep]
                if av_dev is not None:
                    av_dev = av_dev[keep]
                online = online.take(keep)
                if next_dist is not None:
                    next_dist = (next_dist[0][keep], next_dist[1][keep])
                nan_f = np.full(n, np.nan)
        t = k * dt
        live = ~done
        all_live = not done.any()
        if next_dist is None:
            av_dist, hv_dist = crossing.av_distance(av_s), crossing.hv_distance(hv_s)
        else:  # computed at the end of the previous step from the same positions
            av_dist, hv_dist = next_dist
        newly_on = live & ~switched & (hv_dist <= sc.switch_on_distance_m)
        switched = switched | newly_on
        k_switch = np.where(newly_on, k, k_switch)
        active = live & switched & ~ended
        trigger, arrival_gap = dynamics.aeb_trigger_gap(av_dist, av_v, hv_dist, hv_v, params.aeb)
        aeb_on = aeb_on | (active & trigger)
        aeb_on &= ~ended  # AEB overrides the decider until the interaction ends

        dec_now = live & switched & ((k - k_switch) % every_i == 0)
        perceive = hv_mode == "reactive" and k % perception_every == 0
        vis_now = visibility_now(crossing, av_s, hv_s, params) if perceive else None
        f_now = vis_now[0] if vis_now is not None else None
        av_cleared = av_s >= av_clear_s  # crossing.av_cleared, threshold computed once
        hv_cleared = hv_s >= hv_clear_s
        u_av_k = u_hv_k = None
        rule_k = None
        idx = np.flatnonzero(dec_now) if decider is not None else np.empty(0, dtype=np.intp)
        if idx.size and settled is not None and not record_decisions:
            # A stateless game with no conflict left: its command is known without solving.
            clear = av_cleared[idx] | hv_cleared[idx]
            if clear.any():
                done_idx = idx[clear]
                cmd[done_idx] = settled(av_v[done_idx], av_vmax[done_idx])
                code[done_idx] = DEC_GO
                idx = idx[~clear]
        if idx.size:
            # Episodes switch on at different steps: decide for this step's sub-batch only.
            whole = idx.size == n

            def pick(a: np.ndarray, whole: bool = whole, idx: np.ndarray = idx) -> np.ndarray:
                return a if whole else a[idx]

            # The sub-batch's crossing, taken once and only if the visibility is evaluated
            # (Crossing.take slices the precomputed path arrays; then no per-call gathers).
            subs: list[Crossing] = []

            def sub_crossing(
                subs: list[Crossing] = subs,
                whole: bool = whole,
                idx: np.ndarray = idx,
                crossing: Crossing = crossing,
            ) -> Crossing:
                if not subs:
                    subs.append(crossing if whole else crossing.take(idx))
                return subs[0]

            def vis_fn(av_dist: np.ndarray, hv_dist: np.ndarray) -> np.ndarray:
                """F at these distances, (b,) or (K, b) for the b deciding episodes."""
                sub = sub_crossing()
                av_s, hv_s = sub.av_entry_s - av_dist, sub.hv_entry_s - hv_dist
                fast = visibility.observe_paper(sub, av_s, hv_s, params.cab, params.visibility)
                if fast is not None:  # element-wise: any shape, the batch as the last axis
                    return fast[0]
                if av_dist.ndim == 2:  # visibility_now takes (b, K)
                    return visibility_now(sub, av_s.T, hv_s.T, params)[0].T
                return visibility_now(sub, av_s, hv_s, params)[0]

            # F at the present positions, computed only if it is used: by the decider
            # (``uses_f_now``) or for the decision record.
            if f_now is not None:
                f_sub = pick(f_now)
            elif record_decisions or getattr(decider, "uses_f_now", True):
                f_sub = visibility_now(sub_crossing(), pick(av_s), pick(hv_s), params)[0]
            else:
                f_sub = nan_f if whole else nan_f[: idx.size]  # never read
            obs = _Obs(
                av_dist=pick(av_dist),
                av_speed=pick(av_v),
                hv_dist=pick(hv_dist),
                hv_speed=pick(hv_v),
                av_vmax=pick(av_vmax),
                hv_vmax=pick(hv_vmax),
                f_now=f_sub,
                av_length=pick(crossing.av_length),
                hv_length=pick(crossing.hv_length),
                av_conflict=pick(av_conflict),
                hv_conflict=pick(hv_conflict),
                av_cleared=pick(av_cleared),
                hv_cleared=pick(hv_cleared),
                visibility_fn=vis_fn,
            )
            assert decider is not None
            sub_mem = memory if whole else _take_memory(memory, idx)
            sub_mem, new_cmd, new_code, u_sub_av, u_sub_hv, rule_sub = decider.select(sub_mem, obs)
            memory = sub_mem if whole else _put_memory(memory, idx, sub_mem)
            # In place: cmd and code are this loop's own arrays (never recorded as such).
            cmd[idx] = new_cmd
            code[idx] = new_code
            if record_decisions:
                u_av_k = nan4.copy()
                u_hv_k = nan4.copy()
                rule_k = np.full(n, -1)
                if u_sub_av is not None and u_sub_hv is not None:
                    u_av_k[idx] = u_sub_av
                    u_hv_k[idx] = u_sub_hv
                rule_k[idx] = rule_sub
                f_rec = np.full(n, np.nan)
                f_rec[idx] = f_sub
        if algorithm == "log":
            code = np.where(switched, code, DEC_NONE).astype(np.int8)
        applied = np.where(switched, cmd, 0.0)
        if params.av.commit_inside:
            # Inside the conflict area the AV clears it: stopping in the other's path is
            # never the safer choice (AEB, below, still overrides).
            applied = np.where((av_dist <= 0) & ~av_cleared, np.maximum(applied, 0.0), applied)
        applied = np.where(aeb_on, dynamics.aeb_command(av_v, params.aeb), applied)
        shown = np.where(aeb_on, DEC_AEB, np.where(switched, code, DEC_NONE)).astype(np.int8)

        step_rec = {
            "av_s": av_s,
            "av_v": av_v,
            "av_a": av_a,
            "av_cmd": applied,
            "hv_s": hv_s,
            "hv_v": hv_v,
            "hv_a": hv_a,
            "dec": shown,
            "aeb": aeb_on,
        }
        if rec is not None:
            rec.add(step_rec)
        if online is not None or av_dev is not None:
            valid_k = live | (k_done == k)
            if online is not None:
                online.update(
                    step_rec,
                    av_dist,
                    hv_dist,
                    valid_k,
                    k_switch,
                    k_end,
                    _vis_fn(crossing, av_s, hv_s, params, vis_now),
                    arrival_gap,
                )
            if av_dev is not None:
                av_dev = _deviation(av_dev, av_reference, k, av_s, valid_k, rows)
        n_rec += 1
        if record_decisions:
            rec_dec_step.append(dec_now)
            rec_u_av.append(u_av_k if u_av_k is not None else nan4)
            rec_u_hv.append(u_hv_k if u_hv_k is not None else nan4)
            rec_rule.append(rule_k if rule_k is not None else np.full(n, -1))
            rec_f.append(f_rec if idx.size else np.full(n, np.nan))

        if k == max_steps - 1:
            break

        # --- HV update -------------------------------------------------------------
        if hv_mode == "log":
            assert hv_log is not None
            # Contiguous copies (not column views of the log), as np.where used to give.
            n_hv_s, n_hv_v, n_hv_a = (
                _step(x, k + 1, rows).astype(float, copy=False)
                for x in (hv_log.s, hv_log.v, hv_log.a)
            )
            exhausted |= live & ~_step(hv_log.valid, k + 1, rows)
        elif hv_mode == "reactive":
            assert traits is not None
            perceive = k % perception_every == 0
            # The awareness draws are read on perception steps only.
            normal, uniform = noise.normal(k), noise.uniform(k) if perceive else None
            dmem, a_new = drv.step(
                dmem,
                t,
                k,
                dt,
                hv_dist,
                hv_v,
                av_dist,
                av_v,
                av_hist[(k + 1) % (lag_steps + 1)],
                av_cleared,
                f_now if f_now is not None else np.zeros(n),  # used on perception steps
                traits,
                params.driver,
                normal,
                uniform,
                perceive,
                np.ones(n, dtype=bool),
            )
            n_hv_s, n_hv_v = dynamics.integrate(hv_s, hv_v, a_new, dt)
            n_hv_a = np.where(n_hv_v <= 0, np.maximum(a_new, 0.0), a_new)
        else:  # constant speed
            n_hv_s, n_hv_v, n_hv_a = hv_s + hv_v * dt, hv_v, np.zeros(n)

        # --- AV update -------------------------------------------------------------
        if algorithm == "log":
            assert av_log is not None
            n_av_s, n_av_v, n_av_a = (
                _step(x, k + 1, rows).astype(float, copy=False)
                for x in (av_log.s, av_log.v, av_log.a)
            )
            exhausted |= live & ~_step(av_log.valid, k + 1, rows)
        else:
            n_av_a, n_av_v = dynamics.av_step(av_v, av_a, applied, dt, params.av)
            n_av_s = av_s + n_av_v * dt
        if all_live:
            # Nothing to freeze: np.where(True, new, old) would just copy ``new``.
            av_hist[(k + 1) % (lag_steps + 1)] = n_av_a
            av_s, av_v, av_a = n_av_s, n_av_v, n_av_a
            hv_s, hv_v, hv_a = n_hv_s, n_hv_v, n_hv_a
        else:
            # Done episodes are frozen: their old values go back into the new arrays (each
            # made afresh this step, or the old array itself for the constant-speed truck's
            # speed), as np.where(live, new, old) would give, at the few done episodes.
            frozen = np.flatnonzero(~live)
            for new, old in (
                (n_av_s, av_s),
                (n_av_v, av_v),
                (n_av_a, av_a),
                (n_hv_s, hv_s),
                (n_hv_v, hv_v),
                (n_hv_a, hv_a),
            ):
                new[frozen] = old[frozen]
            av_hist[(k + 1) % (lag_steps + 1)] = n_av_a
            av_s, av_v, av_a = n_av_s, n_av_v, n_av_a
            hv_s, hv_v, hv_a = n_hv_s, n_hv_v, n_hv_a

        next_dist = crossing.av_distance(av_s), crossing.hv_distance(hv_s)
        reached = (next_dist[0] <= 0) | (next_dist[1] <= 0)
        newly_end = live & ~ended & reached & ~exhausted
        ended |= newly_end
        k_end = np.where(newly_end, k + 1, k_end)
        finish = live & ((ended & (k + 1 - k_end >= post_steps)) | exhausted)
        done |= finish
        k_done = np.where(finish, np.where(exhausted, k, k + 1), k_done)
        if done.all():
            # Record the final state of the episodes that just finished.
            step_rec.update(av_s=av_s, av_v=av_v, av_a=av_a, hv_s=hv_s, hv_v=hv_v, hv_a=hv_a)
            if rec is not None:
                rec.add(step_rec)
            if online is not None:
                online.update(
                    step_rec,
                    next_dist[0],
                    next_dist[1],
                    k_done == k + 1,
                    k_switch,
                    k_end,
                    _vis_fn(crossing, av_s, hv_s, params, None),
                )
            if av_dev is not None:
                av_dev = _deviation(av_dev, av_reference, k + 1, av_s, k_done == k + 1, rows)
            n_rec += 1
            if record_decisions:
                rec_dec_step.append(np.zeros(n, dtype=bool))
                rec_u_av.append(nan4)
                rec_u_hv.append(nan4)
                rec_rule.append(np.full(n, -1))
                rec_f.append(np.full(n, np.nan))
            break

    k_done = np.where(k_done < 0, n_rec - 1, k_done)
    facts = online.result() if online is not None else None
    res = results(None)
    if rows is not None:
        # Back to the original order: the dropped episodes, then the working ones.
        assert facts is not None
        order = np.empty(n_total, dtype=np.int64)
        order[np.concatenate([d[0] for d in dropped] + [rows])] = np.arange(n_total)
        res = {
            key: np.concatenate([d[1][key] for d in dropped] + [x])[order] for key, x in res.items()
        }
        facts = Facts.concat([d[2] for d in dropped] + [facts]).take(order)
        n = n_total
    k_switch, k_end, k_done, ended, exhausted = (
        res[key] for key in ("k_switch", "k_end", "k_done", "ended", "exhausted")
    )

    def stack(xs: list[np.ndarray]) -> np.ndarray:
        return np.stack(xs, axis=1)

    if rec is not None:
        recorded = rec.result()
        valid = np.arange(n_rec)[None, :] <= k_done[:, None]
    else:  # outcomes only: no step columns
        recorded = {key: np.empty((n, 0), dtype=d) for key, d in _Recorder.DTYPES.items()}
        valid = np.zeros((n, 0), dtype=bool)
    # The driver model runs on for episodes already done (their state is frozen): an
    # awareness after the episode's last step does not count (compacted rollouts drop the
    # episode before it could happen).
    t_aware = np.where(np.rint(res["t_aware"] / dt) <= k_done, res["t_aware"], np.nan)
    return Rollout(
        dt=dt,
        av_s=recorded["av_s"],
        av_v=recorded["av_v"],
        av_a=recorded["av_a"],
        av_cmd=recorded["av_cmd"],
        hv_s=recorded["hv_s"],
        hv_v=recorded["hv_v"],
        hv_a=recorded["hv_a"],
        decision=recorded["dec"],
        aeb=recorded["aeb"],
        valid=valid,
        k_switch=k_switch,
        k_end=k_end,
        k_done=k_done,
        ended=ended,
        log_exhausted=exhausted,
        hv_t_aware=t_aware,
        dec_step=stack(rec_dec_step) if record_decisions else np.zeros((n, 0), dtype=bool),
        dec_u_av=stack(rec_u_av) if record_decisions else None,
        dec_u_hv=stack(rec_u_hv) if record_decisions else None,
        dec_rule=stack(rec_rule) if record_decisions else None,
        dec_f=stack(rec_f) if record_decisions else None,
        facts=facts,
        av_deviation_m=res.get("av_dev"),
    )
