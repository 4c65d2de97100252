"""The decision game (Table 1, Eqs. 5-13, Appendix A; docs/model.md section 4).

Players AV and HV, strategies Yield (index 1) and Not Yield (index 0), as in the paper's
``U_mn`` notation: ``U[..., m, n]`` is the utility when the AV plays ``m`` and the HV ``n``.
The static 2x2 game is solved afresh at every decision step. SC and noSC are two presets of
one decider (:func:`preset`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from scpipeline.contract.vocabulary import STOPPED_SPEED_MPS
from scpipeline.core.params import GameParams

__all__ = [
    "GameInputs",
    "GameResult",
    "arrival_time",
    "decide",
    "efficiency_utility",
    "hv_safety_utility",
    "predicted_travel",
    "preset",
    "safety_utility",
    "settled_command",
    "solve",
]

YIELD = 1
NOT_YIELD = 0


def preset(game: GameParams, algorithm: str) -> tuple[GameParams, bool]:
    """Parameters and whether the visibility model is used, for ``sc`` or ``nosc``.

    noSC is the same game with ``gamma = lambda = lambda_HV = 0`` and ``F = 1`` in every
    term (Sec. 4.2: it "cannot consider the influence of HV visual limitations").
    """
    if algorithm == "sc":
        return game, True
    if algorithm == "nosc":
        return dataclasses.replace(game, gamma=0.0, lambda_=0.0), False
    raise ValueError(f"unknown game algorithm {algorithm!r} (expected sc or nosc)")


def arrival_time(
    dist: np.ndarray, v: np.ndarray, a: float | np.ndarray, horizon: float, v_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Time until ``dist`` reaches 0 and the speed then (docs/model.md section 4.2).

    Constant acceleration ``a`` for ``horizon`` s (or until ``v_max`` or a stop), then
    constant speed. A vehicle that stops never arrives (``t = inf``); one already inside
    (``dist <= 0``) has ``t = 0``. Speeds above ``v_max`` are held, not reduced.
    """
    dist = np.asarray(dist, dtype=float)
    v = np.asarray(v, dtype=float)
    acc = _accel_terms(np.asarray(a, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t, v_arr, _, _ = _motions(dist, v, acc, horizon, v_max)
    return t, v_arr


def predicted_travel(
    v: np.ndarray, a: float | np.ndarray, horizon: float, v_max: np.ndarray, tau: np.ndarray
) -> np.ndarray:
    """Distance covered in ``tau`` s under the motion of :func:`arrival_time`."""
    v = np.asarray(v, dtype=float)
    acc = _accel_terms(np.asarray(a, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t1, v1 = _phase1(v, acc, horizon, v_max)
    return _travel(v, acc.half, t1, v1, tau)


#: The floating-point warnings the game's arithmetic meets by design, silenced (a
#: decorator): divisions whose results np.where discards (a zero speed, a zero
#: acceleration), inf - inf between two vehicles that never arrive, and a tiny |a| whose
#: infinite time bound the horizon caps. Set once per game rather than around each
#: expression (each setting costs about as much as a small array operation).
_quiet = np.errstate(divide="ignore", invalid="ignore", over="ignore")


class _Accel(NamedTuple):
    """Accelerations ``a`` (m/s^2, any shape; the game's are (2, 2, 1) per vehicle and
    strategy) with the terms of them the motion uses: where ``a > 0`` and ``a < 0``, the
    divisors of the time bounds (``a`` or ``-a`` there, 1 elsewhere), ``a / 2``, ``2 a``
    and where ``a <= 0``. The game's are computed once per parameter set
    (:func:`_game_accel`), each term with the arithmetic it had inline."""

    a: np.ndarray
    pos: np.ndarray
    neg: np.ndarray
    pos_div: np.ndarray
    neg_div: np.ndarray
    half: np.ndarray
    twice: np.ndarray
    not_up: np.ndarray


#: Up to this many episodes the game's per-vehicle arrays are (2, 2, B) in full (inputs
#: repeated per strategy, accelerations per episode) rather than broadcast from (2, 1, B)
#: and (2, 2, 1): on small batches a broadcasting operation costs about three times one
#: on arrays of the same shape; beyond, the repeated arrays cost more memory traffic than
#: they save. Element by element the arithmetic is the same.
FULL_UP_TO = 256


def _accel_terms(a: np.ndarray) -> _Accel:
    pos, neg = a > 0, a < 0
    return _Accel(
        a=a,
        pos=pos,
        neg=neg,
        pos_div=np.where(pos, a, 1.0),
        neg_div=np.where(neg, -a, 1.0),
        half=0.5 * a,
        twice=2 * a,
        not_up=a <= 0,
    )


@functools.lru_cache(maxsize=64)
def _accel_table(av_yield: float, av_go: float, hv_yield: float, hv_go: float, b: int) -> _Accel:
    """The game's accelerations ``[vehicle, strategy]`` and their terms, (2, 2, 1), or
    (2, 2, b) repeated for ``b`` episodes (``b > 0``), read-only (:func:`_game_accel`)."""
    acc = np.empty((2, 2, 1))
    acc[0, YIELD], acc[0, NOT_YIELD] = av_yield, av_go
    acc[1, YIELD], acc[1, NOT_YIELD] = hv_yield, hv_go
    terms = _accel_terms(acc)
    if b > 0:
        terms = _Accel(*(np.ascontiguousarray(np.broadcast_to(x, (2, 2, b))) for x in terms))
    for x in terms:
        x.flags.writeable = False
    return terms


def _game_accel(game: GameParams, b: int) -> _Accel:
    """The accelerations of the game's strategies and their terms (computed once per
    parameter set and batch size), for a game of ``b`` episodes (:data:`FULL_UP_TO`)."""
    return _accel_table(
        game.av_yield_accel,
        game.av_go_accel,
        game.hv_yield_accel,
        game.hv_go_accel,
        b if 0 < b <= FULL_UP_TO else 0,
    )


@functools.lru_cache(maxsize=32)
def _lambda_hv(lambda_: float) -> np.ndarray:
    """``lambda_HV`` where the HV yields, 0 where it does not, (1, 2, 1) ``[., n, .]``."""
    out = np.array([0.0, lambda_])[None, :, None]
    out.flags.writeable = False
    return out


def _phase1(
    v: np.ndarray, acc: _Accel, horizon: float, v_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """End time ``t1`` and speed ``v1`` of the constant-acceleration phase: the horizon, or
    reaching ``v_max`` (a > 0) or a stop (a < 0), whichever comes first (under
    :data:`_quiet`: a tiny |a| gives an infinite time bound, which the horizon caps)."""
    t_bound = np.where(
        acc.pos, (v_max - v) / acc.pos_div, np.where(acc.neg, v / acc.neg_div, np.inf)
    )
    # np.maximum(x, 0.0) is what np.clip(x, 0.0, None) computes.
    t1 = np.maximum(np.minimum(horizon, t_bound), 0.0)
    return t1, np.maximum(v + acc.a * t1, 0.0)


def _motions(
    dist: np.ndarray, v: np.ndarray, acc: _Accel, horizon: float, v_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`arrival_time` with the phase-1 end ``t1`` and speed ``v1`` (for
    :func:`_travel`), for any broadcastable shapes, under :data:`_quiet`. The game calls it
    once for both vehicles under both of their accelerations: ``dist``, ``v``, ``v_max``
    (2, 1, B) per vehicle (AV, HV), ``acc`` (2, 2, 1) per vehicle and strategy (or all
    (2, 2, B), :data:`FULL_UP_TO`), giving (2, 2, B) with the batch as the contiguous last
    axis (one call instead of four: per-call overhead dominates the game on sub-batches
    of a few thousand)."""
    t1, v1 = _phase1(v, acc, horizon, v_max)
    d1 = v * t1 + acc.half * t1 * t1
    # Arrival inside phase 1: the smallest root of v t + a t^2/2 = dist, in the form
    # 2 dist / (v + sqrt(v^2 + 2 a dist)) that has no cancellation for small a.
    disc = np.maximum(v * v + acc.twice * dist, 0.0)
    den = v + np.sqrt(disc)
    t_in = 2 * dist / np.where(den > 0, den, 1.0)
    moving = v1 > STOPPED_SPEED_MPS
    t_cruise = t1 + (dist - d1) / np.where(moving, v1, 1.0)
    t = np.where(d1 >= dist, t_in, np.where(moving, t_cruise, np.inf))
    # In place on the fresh arrays, the values np.where would select (skipped where they
    # select nothing: a vehicle inside the area, or stopped, is the exception).
    inside = dist <= 0
    any_inside = bool(np.count_nonzero(inside))
    if any_inside:
        np.copyto(t, 0.0, where=inside)
    stopped = v <= STOPPED_SPEED_MPS
    if np.count_nonzero(stopped):
        np.copyto(t, np.inf, where=(dist > 0) & stopped & acc.not_up)
    v_arr = np.maximum(v + acc.a * np.minimum(t, t1), 0.0)
    np.copyto(v_arr, 0.0, where=~np.isfinite(t))
    if any_inside:
        np.copyto(v_arr, v, where=inside)
    return t, v_arr, t1, v1


def _travel(
    v: np.ndarray, half_a: np.ndarray, t1: np.ndarray, v1: np.ndarray, tau: np.ndarray
) -> np.ndarray:
    """:func:`predicted_travel` from ``a / 2`` and the phase-1 end ``t1`` and speed ``v1``."""
    ta = np.minimum(tau, t1)
    d = v * ta + half_a * ta * ta
    return d + v1 * np.maximum(tau - t1, 0.0)


def safety_utility(dt: np.ndarray, dt_rsk: np.ndarray, dt_saf: np.ndarray) -> np.ndarray:
    """Eq. 7: ``dt/dt_rsk - 1`` up to ``dt_rsk``, linear to 1 at ``dt_saf``, then 1."""
    dt = np.asarray(dt, dtype=float)
    dt_rsk = np.asarray(dt_rsk, dtype=float)
    dt_saf = np.asarray(dt_saf, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _safety(dt, dt_rsk, dt_saf)


def _safety(dt: np.ndarray, dt_rsk: np.ndarray, dt_saf: np.ndarray) -> np.ndarray:
    """:func:`safety_utility` of float arrays, with the caller's error state (a zero
    ``dt_rsk`` divides by zero in a discarded branch)."""
    low = dt / dt_rsk - 1.0
    mid = (dt - dt_rsk) / (dt_saf - dt_rsk)
    u = np.where(dt < dt_saf, mid, 1.0)  # a fresh array of the full shape
    np.copyto(u, low, where=dt <= dt_rsk)
    return u


def efficiency_utility(t: np.ndarray, t_eff: np.ndarray, form: str = "intended") -> np.ndarray:
    """Eqs. 9 / 12: the efficiency utility of arrival time ``t`` against ``t_eff = L/v_max``.

    ``intended`` (the erratum decision): 1 up to ``t_eff``, then
    ``max(-1, 1 - (t - t_eff)/t_eff)`` (``t = inf`` gives -1). ``paper``: as printed
    (``1 - (t - t_eff)/t_eff`` up to ``t_eff``, 1 beyond), which is constant in practice.
    """
    t = np.asarray(t, dtype=float)
    t_eff = np.asarray(t_eff, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _efficiency(t, t_eff, form)


def _efficiency(t: np.ndarray, t_eff: np.ndarray, form: str) -> np.ndarray:
    """:func:`efficiency_utility` of float arrays, with the caller's error state (a zero
    ``t_eff`` divides by zero in a discarded branch)."""
    rel = (t - t_eff) / t_eff
    if form == "paper":
        return np.where(t <= t_eff, np.where(t_eff > 0, 1.0 - rel, 1.0), 1.0)
    if form != "intended":
        raise ValueError(f"unknown efficiency form {form!r}")
    u = np.where(np.isinf(t), -1.0, np.maximum(-1.0, 1.0 - rel))  # fresh, the full shape
    np.copyto(u, 1.0, where=(t <= t_eff) | ~(t_eff > 0))
    return u


def hv_safety_utility(u_s: np.ndarray, f: np.ndarray, form: str = "blend") -> np.ndarray:
    """Eq. 11: the HV's perceived safety given visibility ``F``.

    ``paper``: ``u_s ** F`` for ``u_s >= 0``, ``(-u_s) ** F`` otherwise (as printed).
    ``blend`` (default; sign-consistent): ``F u_s + (1 - F)``; both give 1 at ``F = 0``
    and ``u_s`` at ``F = 1`` (for ``u_s >= 0``).
    """
    if form == "blend":
        return f * u_s + (1.0 - f)
    if form == "paper":
        # Both branches are evaluated by np.where; the unused one may be a NaN power.
        with np.errstate(invalid="ignore"):
            return np.where(u_s >= 0, np.abs(u_s) ** f, (-u_s) ** f)
    raise ValueError(f"unknown hv_safety_form {form!r}")


@dataclass(frozen=True)
class GameInputs:
    """The situation at one decision step, all arrays (B,).

    ``*_dist``: distance to the conflict-area entry (m); ``*_speed`` m/s; ``*_vmax`` m/s;
    ``*_conflict``: conflict-area extent along each path (m); ``*_length`` m;
    ``*_cleared``: the vehicle has cleared the conflict area.
    """

    av_dist: np.ndarray
    av_speed: np.ndarray
    hv_dist: np.ndarray
    hv_speed: np.ndarray
    av_vmax: np.ndarray
    hv_vmax: np.ndarray
    av_conflict: np.ndarray
    hv_conflict: np.ndarray
    av_length: np.ndarray
    hv_length: np.ndarray
    av_cleared: np.ndarray
    hv_cleared: np.ndarray


#: visibility(av_dist, hv_dist) -> F: F at the positions with those distances, for arrays
#: of shape (B,) or (K, B) (K situations per episode); F has the same shape.
VisibilityFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class GameResult:
    """Outcome of one decision step (B,) and the bimatrix (B, 2, 2) (None when
    :func:`decide` was asked for the decision only)."""

    av_yields: np.ndarray
    hv_yields: np.ndarray
    accel_cmd: np.ndarray
    u_go: np.ndarray
    u_av: np.ndarray | None
    u_hv: np.ndarray | None
    pure_equilibria: np.ndarray  # number of pure NE (B,)


def _remaining(dist: np.ndarray, conflict: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Distance the leader still has to cover to clear the area (c + l before entry)."""
    return np.maximum(conflict + length + np.minimum(dist, 0.0), 0.0)


def utilities(
    inp: GameInputs,
    game: GameParams,
    use_visibility: bool,
    visibility: VisibilityFn | None,
    f_now: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bimatrix ``(U_AV, U_HV)`` (B, 2, 2) (Eqs. 5-13) and ``u_s`` (B, 2, 2)."""
    u_av, u_hv, u_s_all, _ = _utility_cells(inp, game, use_visibility, visibility, f_now)
    assert u_av is not None and u_hv is not None and u_s_all is not None
    return u_av, u_hv, u_s_all


#: (m, n) -> 1 where the strategies differ (the tacit-cooperation term of U_AV), else 0.
_TACIT = np.array([[0.0, 1.0], [1.0, 0.0]])[:, :, None]


class _Motion(NamedTuple):
    """The predicted motion of both vehicles under both of their strategies
    (docs/model.md section 4.2): ``acc`` (2, 2, 1) per vehicle (AV, HV) and strategy
    (NOT_YIELD = 0, YIELD = 1); ``dist``, ``speed``, ``vmax`` (2, 1, B) per vehicle (the
    four (2, 2, B), repeated, up to :data:`FULL_UP_TO` episodes); the arrival time and
    speed, the end and speed of the constant-acceleration phase (2, 2, B)."""

    acc: _Accel
    dist: np.ndarray
    speed: np.ndarray
    vmax: np.ndarray
    t_arr: np.ndarray
    v_arr: np.ndarray
    t1: np.ndarray
    v1: np.ndarray


def _motion(inp: GameInputs, game: GameParams) -> _Motion:
    b = len(inp.av_dist)
    full = 0 < b <= FULL_UP_TO
    acc = _game_accel(game, b)
    dist = _pair(inp.av_dist, inp.hv_dist, full)
    speed = _pair(inp.av_speed, inp.hv_speed, full)
    vmax = _pair(inp.av_vmax, inp.hv_vmax, full)
    t_arr, v_arr, t1, v1 = _motions(dist, speed, acc, game.horizon_s, vmax)
    return _Motion(acc, dist, speed, vmax, t_arr, v_arr, t1, v1)


def _pair(av: np.ndarray, hv: np.ndarray, full: bool) -> np.ndarray:
    """The AV's and the HV's values (B,) as (2, 1, B), or (2, 2, B) repeated per strategy
    (``full``, :data:`FULL_UP_TO`); ``np.stack`` costs several times more on small batches."""
    av, hv = np.asarray(av), np.asarray(hv)
    out = np.empty((2, 2 if full else 1, av.shape[0]), dtype=np.result_type(av, hv))
    out[0], out[1] = av, hv
    return out


class _Side(NamedTuple):
    """One vehicle's quantities per profile ``[m, n]`` (:func:`_sides`): its arrival time
    and speed, efficiency utility, and for the predicted visibility its speed, distance,
    ``a / 2`` and the end and speed of its constant-acceleration phase."""

    t_arr: np.ndarray
    v_arr: np.ndarray
    u_t: np.ndarray
    speed: np.ndarray | None = None
    dist: np.ndarray | None = None
    half: np.ndarray | None = None
    t1: np.ndarray | None = None
    v1: np.ndarray | None = None


def _sides(per_vehicle: tuple[np.ndarray, ...], repeat: bool) -> tuple[_Side, _Side]:
    """Per-vehicle quantities (2, 2, B) ``[vehicle, strategy]`` (in the order of
    :class:`_Side`) per profile ``[m, n]``: the AV's along m (its strategy), the HV's along
    n. With ``repeat``, repeated into (2, 2, B) arrays up to :data:`FULL_UP_TO` episodes
    (the profile arithmetic then has no broadcasting operations: worth the copies with the
    predicted visibility's many operations), else broadcasting views."""
    b = per_vehicle[0].shape[2]
    if not repeat or b > FULL_UP_TO:
        av = [x[0][:, None] for x in per_vehicle]
        hv = [x[1][None] for x in per_vehicle]
        return _Side(*av), _Side(*hv)
    stack = np.empty((len(per_vehicle), 2, 2, b), dtype=np.result_type(*per_vehicle))
    for i, x in enumerate(per_vehicle):
        stack[i] = x
    av_rep, hv_rep = np.empty_like(stack), np.empty_like(stack)
    av_rep[...] = stack[:, 0, :, None, :]
    hv_rep[...] = stack[:, 1, None, :, :]
    return _Side(*av_rep), _Side(*hv_rep)


def _profile_visibility(
    av: _Side,
    hv: _Side,
    game: GameParams,
    use_visibility: bool,
    visibility: VisibilityFn | None,
    f_now: np.ndarray | None,
) -> np.ndarray:
    """The F the game uses (docs/model.md section 4.5): 1 without the visibility model,
    F now (``visibility_at="current"``), or F at each profile's predicted positions
    (2, 2, B), ``t_vis_s`` ahead at most (``av``, ``hv``: the vehicles per profile, with
    their motion's terms)."""
    b = av.t_arr.shape[-1]
    if not _predicted(game, use_visibility, visibility):
        return f_now if use_visibility and f_now is not None else np.ones(b)
    # F at the predicted positions of the four profiles, in one (4, B) call.
    assert visibility is not None
    first = np.minimum(av.t_arr, hv.t_arr)
    # min(first, t_vis) where first is finite, else t_vis (= min(t_vis, t_vis)).
    tau = np.minimum(first, game.t_vis_s)
    np.copyto(tau, game.t_vis_s, where=~np.isfinite(first))
    pred = []
    for v in (av, hv):
        assert v.dist is not None and v.speed is not None and v.half is not None
        assert v.t1 is not None and v.v1 is not None
        pred.append((v.dist - _travel(v.speed, v.half, v.t1, v.v1, tau)).reshape(4, b))
    return visibility(pred[0], pred[1]).reshape(2, 2, b)


def _predicted(game: GameParams, use_visibility: bool, visibility: VisibilityFn | None) -> bool:
    """Whether the game evaluates F at the profiles' predicted positions."""
    return use_visibility and game.visibility_at != "current" and visibility is not None


def _profile_safety(inp: GameInputs, av: _Side, hv: _Side, game: GameParams) -> np.ndarray:
    """``u_s`` per profile (2, 2, B) (docs/model.md section 4.3, Eqs. 7-8): from the gap of
    the arrival times and the leader's time to clear the area; 1 when neither arrives or
    no conflict is left (a vehicle has cleared the area)."""
    ta, th = av.t_arr, hv.t_arr
    no_conflict = inp.av_cleared | inp.hv_cleared
    av_rem = _remaining(inp.av_dist, inp.av_conflict, inp.av_length)
    hv_rem = _remaining(inp.hv_dist, inp.hv_conflict, inp.hv_length)
    av_leads = ta <= th
    dt = np.abs(ta - th)  # nan (inf - inf) where neither arrives: inf
    both_never = np.isinf(ta) & np.isinf(th)
    np.copyto(dt, np.inf, where=np.isnan(dt))
    v_lead = np.maximum(np.where(av_leads, av.v_arr, hv.v_arr), game.v_lead_floor)
    rem = np.where(av_leads, av_rem, hv_rem)
    dt_rsk = rem / v_lead
    dt_saf = (rem + game.d_safe) / v_lead
    u_s = _safety(dt, dt_rsk, dt_saf)
    np.copyto(u_s, 1.0, where=both_never | no_conflict)
    return u_s


@_quiet
def _utility_cells(
    inp: GameInputs,
    game: GameParams,
    use_visibility: bool,
    visibility: VisibilityFn | None,
    f_now: np.ndarray | None = None,
    full: bool = True,
) -> tuple[
    np.ndarray | None,
    np.ndarray | None,
    np.ndarray | None,
    tuple[np.ndarray, np.ndarray, np.ndarray],
]:
    """:func:`utilities`, plus ``(U_AV, U_HV, u_s)`` as (2, 2, B) arrays ``[m, n]`` (for
    :func:`_solve_cells`). ``full=False``: those only (the (B, 2, 2) matrices are None).

    All four profiles are computed at once on (2, 2, B) arrays indexed ``[m, n]``
    (the AV's per-``m`` and the HV's per-``n`` quantities broadcast or repeated,
    :func:`_sides`; the batch as the contiguous last axis), with element by element the
    arithmetic of one profile at a time: efficiency (docs/model.md section 4.4), the F used
    (4.5), safety (4.3), then the social terms and the utilities (4.6, 4.7). Under
    :data:`_quiet` throughout."""
    m = _motion(inp, game)
    teff = np.maximum(m.dist, 0.0) / m.vmax  # t_eff = L / v_max per vehicle
    u_t = _efficiency(m.t_arr, teff, game.efficiency_form)  # (2, 2, B) [vehicle, s]
    # Per profile (m, n): the AV's quantities of strategy m, the HV's of strategy n.
    per_vehicle: tuple[np.ndarray, ...] = (m.t_arr, m.v_arr, u_t)
    predicted = _predicted(game, use_visibility, visibility)
    if predicted:
        per_vehicle += (m.speed, m.dist, m.acc.half, m.t1, m.v1)
    av, hv = _sides(per_vehicle, repeat=predicted)
    f = _profile_visibility(av, hv, game, use_visibility, visibility, f_now)
    u_s = _profile_safety(inp, av, hv, game)
    u_sf_av = f * _TACIT
    u_s_hv = hv_safety_utility(u_s, f, game.hv_safety_form)
    u_t_av = av.u_t
    u_altr = f * u_t_av
    lam_hv = _lambda_hv(game.lambda_)  # lambda_HV where the HV yields
    uh = game.alpha * u_s_hv + game.beta * hv.u_t + lam_hv * u_altr
    ua = (1 - game.lambda_) * (
        game.alpha * u_s + game.beta * u_t_av + game.gamma * u_sf_av
    ) + game.lambda_ * uh
    if game.table1_form == "paper":
        # Table 1 as printed repeats (U_11) in the cell (AV Yield, HV Not Yield).
        ua[YIELD, NOT_YIELD] = ua[YIELD, YIELD]
        uh[YIELD, NOT_YIELD] = uh[YIELD, YIELD]
    if not full:
        return None, None, None, (ua, uh, u_s)

    def matrix(x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(x.transpose(2, 0, 1))  # (B, 2, 2) [:, m, n]

    return matrix(ua), matrix(uh), matrix(u_s), (ua, uh, u_s)


def solve(
    u_av: np.ndarray, u_hv: np.ndarray, mixed_threshold: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Equilibrium selection (docs/model.md section 4.8, "Solving the game").

    Pure Nash equilibria of the bimatrix; with several, the larger ``U_AV``, then the
    larger ``U_HV``, then AV Yield. With none, the mixed equilibrium: the AV yields when
    its Yield probability is at least ``mixed_threshold``, and the HV strategy taken for
    the command is the one it plays with probability >= 0.5.
    Returns ``(av_yields, hv_yields, n_pure)``, each (B,).
    """
    return _solve_cells(u_av.transpose(1, 2, 0), u_hv.transpose(1, 2, 0), mixed_threshold)


def _solve_cells(
    u_av: np.ndarray, u_hv: np.ndarray, mixed_threshold: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`solve` on each player's utilities as (2, 2, B) arrays ``[m, n]``.

    Among the pure equilibria: the largest ``U_AV``, then the largest ``U_HV``, then the
    first in the order (Yield, Yield), (Yield, Not Yield), (Not Yield, Yield), (Not Yield,
    Not Yield), i.e. AV Yield first (NOT_YIELD = 0, YIELD = 1: descending flat index)."""
    # (m, n) is an equilibrium when neither player gains by deviating alone.
    is_ne = (u_av >= u_av[::-1]) & (u_hv >= u_hv[:, ::-1])
    n_pure = is_ne.sum(axis=(0, 1), dtype=np.intp)
    best_found = n_pure > 0
    # Lexicographic (U_AV, U_HV) maximum over the equilibria (no NaN: an equilibrium's
    # utilities compared >= with others), the first in the order above on exact ties.
    best_ua = np.where(is_ne, u_av, -np.inf).max(axis=(0, 1))
    top = is_ne & (u_av == best_ua)
    best_uh = np.where(top, u_hv, -np.inf).max(axis=(0, 1))
    top &= u_hv == best_uh
    # The first true cell in that order (where there is an equilibrium, some cell of top
    # is true: an equilibrium's utilities are not NaN).
    m_yield = top[YIELD, YIELD] | top[YIELD, NOT_YIELD]
    n_yield = np.where(m_yield, top[YIELD, YIELD], top[NOT_YIELD, YIELD])
    if np.count_nonzero(best_found) == best_found.size:  # usual: no mixed equilibrium used
        return m_yield, n_yield, n_pure
    # Mixed equilibrium where no pure one exists.
    with np.errstate(divide="ignore", invalid="ignore"):
        den_p = u_hv[1, 1] - u_hv[0, 1] - u_hv[1, 0] + u_hv[0, 0]
        p_yield = (u_hv[0, 0] - u_hv[0, 1]) / den_p
        den_q = u_av[1, 1] - u_av[1, 0] - u_av[0, 1] + u_av[0, 0]
        q_yield = (u_av[0, 0] - u_av[1, 0]) / den_q
    p_yield = np.where(np.isfinite(p_yield), p_yield, 0.5)
    q_yield = np.where(np.isfinite(q_yield), q_yield, 0.5)
    av_y = np.where(best_found, m_yield, p_yield >= mixed_threshold)
    hv_y = np.where(best_found, n_yield, q_yield >= 0.5)
    return av_y, hv_y, n_pure


def settled_command(av_speed: np.ndarray, av_vmax: np.ndarray, game: GameParams) -> np.ndarray:
    """The command :func:`decide` gives once either vehicle has cleared the conflict area,
    without solving the game: no conflict is left, so ``u_s = 1`` in every profile, the AV
    does not yield, ``u_go = 1`` and the command is ``go_cmd_gain`` (0 at ``v_max``).
    The same arithmetic as :func:`decide` (a test checks it on random situations)."""
    return np.where(av_speed >= av_vmax, 0.0, game.go_cmd_gain * (1 + 1.0) / 2)


def decide(
    inp: GameInputs,
    game: GameParams,
    use_visibility: bool,
    visibility: VisibilityFn | None = None,
    f_now: np.ndarray | None = None,
    full: bool = True,
) -> GameResult:
    """One decision step: utilities, equilibrium, and the acceleration command (Fig. 7).

    ``full=False``: the decision only (``u_av``/``u_hv`` None), as the rollout uses it
    when it does not record the utilities.

    With ``n*`` the HV's equilibrium strategy and ``u_go = u_s(AV Not Yield, HV n*)``:
    Yield -> ``min(yield_cmd_min, -gain (1 - u_go)/2)``; Not Yield ->
    ``go_gain (1 + u_go)/2``, and 0 once the AV is at ``v_max``. Once either vehicle has
    cleared the conflict area the AV does not yield.
    """
    u_av, u_hv, _, (cells_av, cells_hv, cells_s) = _utility_cells(  # cells: (2, 2, B)
        inp, game, use_visibility, visibility, f_now, full
    )
    av_y, hv_y, n_pure = _solve_cells(cells_av, cells_hv, game.mixed_yield_threshold)
    # With no conflict left (a vehicle has cleared the area) there is nothing to yield to.
    # The game cannot see that: u_s = 1 in every profile, and a stopped AV near the area has
    # u_t = -1 under both strategies, so the exact tie would keep it yielding forever.
    av_y = av_y & ~(inp.av_cleared | inp.hv_cleared)
    u_go = np.where(hv_y, cells_s[NOT_YIELD, YIELD], cells_s[NOT_YIELD, NOT_YIELD])
    yield_cmd = np.minimum(game.yield_cmd_min, -game.yield_cmd_gain * (1 - u_go) / 2)
    go_cmd = np.where(inp.av_speed >= inp.av_vmax, 0.0, game.go_cmd_gain * (1 + u_go) / 2)
    return GameResult(
        av_yields=av_y,
        hv_yields=hv_y,
        accel_cmd=np.where(av_y, yield_cmd, go_cmd),
        u_go=u_go,
        u_av=u_av,
        u_hv=u_hv,
        pure_equilibria=n_pure,
    )
