"""RSS baseline at the unsignalized intersection, batched over episodes (docs/model.md section 6).

Responsibility-Sensitive Safety (Shalev-Shwartz, Shammah, Shashua, arXiv 1708.06374,
definitions 16-18) with the intersection semantics of Intel's reference library ad-rss-lib
5.0.0, which the test suite uses as an oracle (this module never imports it).

Geometry, per vehicle (docs/model.md section 1): ``dist`` is the distance from the front bumper to
the conflict-area entry along the vehicle's path (m; negative once inside), ``speed`` >= 0
(m/s), ``length`` (m), ``conflict_length`` the conflict area's extent along the path (m; the
lane width 3.5 for the right-angle crossing). Then

    d_enter = max(0, dist)
    d_leave = max(0, dist + conflict_length + length)      (0 once the vehicle has cleared)

All functions take numpy arrays of shape ``(n,)`` (or anything that broadcasts) and return
arrays of the broadcast shape; a single situation is a batch of one.

Comparisons at the rule bounds carry ad-physics' tolerance (``RSSParams.tolerance_m`` /
``tolerance_s``, 1 mm / 1 ms): ``x < y`` holds only if ``y - x >= tol``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from scpipeline.contract.vocabulary import STOPPED_SPEED_MPS
from scpipeline.core import dynamics
from scpipeline.core.params import RSSParams

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

# Rule codes: the first rule that holds makes the situation safe (docs/model.md section 6.2).
NON_PRIO_ABLE_TO_BREAK = 0
SAFE_LONGITUDINAL_DISTANCE = 1
NO_TIME_OVERLAP = 2
DANGEROUS = 3
NOT_CHECKED = 4
NO_SAFE_HISTORY = -1  # RSSMemory.last_safe_rule before the first safe step

RULE_NAMES: tuple[str, ...] = (
    "NonPrioAbleToBreak",
    "SafeLongitudinalDistance",
    "NoTimeOverlap",
    "Dangerous",
    "NotChecked",
)
_RULE_NAME_ARRAY = np.array(RULE_NAMES)

PRIORITIES = ("av", "hv", "same")


def _f(x: ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)


def _broadcast(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """``np.broadcast_arrays`` of numpy arrays: the arrays themselves when their shapes
    already agree (as np.broadcast_arrays returns them then, at a fraction of its cost)."""
    shape = arrays[0].shape
    if all(a.shape == shape for a in arrays):
        return arrays
    return tuple(np.broadcast_arrays(*arrays))


def stated_braking_distance(v: ArrayLike, rho: float, a: float, b: float) -> FloatArray:
    """RSS stated braking distance (arXiv 1708.06374, definition 1 as used in defs. 16-18).

    The vehicle accelerates with ``a`` during the response time ``rho``, then brakes with
    ``b`` to a stop: ``s(v) = v*rho + a*rho^2/2 + (v + a*rho)^2 / (2b)`` (m). (ad-rss caps the
    speed after ``rho`` at its ``max_speed_on_acceleration``, 100 m/s, far above this
    scenario's speeds, so no cap is applied.)
    """
    v = _f(v)
    v_rho = v + a * rho
    return np.asarray(v * rho + 0.5 * a * rho**2 + v_rho**2 / (2.0 * b), dtype=np.float64)


def _time_braking(d: FloatArray, v: FloatArray, decel: float, tol_m: float) -> FloatArray:
    """Time to cover ``d >= 0`` from speed ``v`` braking with ``decel > 0``.

    ``inf`` unless the stopping distance exceeds ``d`` by at least ``tol_m``: ad-physics'
    strict ``stop > d``, so a vehicle that stops within 1 mm of the bound counts as stopping
    first (checked against ad-rss' calculateTimeToCoverDistance).
    """
    v2 = v**2  # (once: the same value twice)
    stop = v2 / (2.0 * decel)
    stops_first = stop - d < tol_m
    disc = np.maximum(v2 - 2.0 * decel * d, 0.0)
    t = (v - np.sqrt(disc)) / decel
    t = np.where(d <= 0.0, 0.0, t)
    return np.where(stops_first & (d > 0.0), np.inf, t)


def time_to_reach(
    d: ArrayLike, v: ArrayLike, rho: float, a: float, b: float, tol_m: float = 1e-3
) -> FloatArray:
    """Earliest time to cover ``d`` (m) for the RSS worst case of definition 16-18.

    Accelerate with ``a`` for ``rho`` s, then brake with ``b``; ``inf`` if the vehicle stops
    before covering ``d``, i.e. unless the distance it needs to stop exceeds ``d`` by at least
    ``tol_m`` (a vehicle that stops at the entry never reaches it). ``d <= 0`` gives 0.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        return _reach(_f(d), _f(v), rho, a, b, tol_m)


def _reach(
    d: FloatArray, v: FloatArray, rho: float, a: float, b: float, tol_m: float
) -> FloatArray:
    """:func:`time_to_reach` of float arrays, with the caller's error state (a zero speed
    divides by zero in a discarded branch)."""
    d_arr, v_arr = _broadcast(d, v)
    dd = np.maximum(d_arr, 0.0)
    s_rho = v_arr * rho + 0.5 * a * rho**2
    # Phase 1: v t + a t^2 / 2 = d within the response time.
    if a > 0.0:
        t1 = (np.sqrt(v_arr**2 + 2.0 * a * dd) - v_arr) / a
    else:
        t1 = np.where(v_arr > 0.0, dd / v_arr, np.inf)
    t2 = rho + _time_braking(dd - s_rho, v_arr + a * rho, b, tol_m)
    t = np.where(dd <= s_rho, t1, t2)
    return np.asarray(np.where(dd <= 0.0, 0.0, t), dtype=np.float64)


def time_to_leave(d: ArrayLike, v: ArrayLike, big_b: float, tol_m: float = 1e-3) -> FloatArray:
    """Latest time to cover ``d`` (m): braking with the maximum braking ``B`` from now.

    ``inf`` if the vehicle stops before covering ``d`` (it may stay in the conflict area
    forever), i.e. unless ``v^2 / (2B)`` exceeds ``d`` by at least ``tol_m``. ``d <= 0``
    (cleared) gives 0 (ad-rss returns ``2v/B`` there, a quirk; cleared pairs are NotChecked).
    """
    with np.errstate(invalid="ignore"):
        return _leave(_f(d), _f(v), big_b, tol_m)


def _leave(d: FloatArray, v: FloatArray, big_b: float, tol_m: float) -> FloatArray:
    """:func:`time_to_leave` of float arrays, with the caller's error state."""
    d_arr, v_arr = _broadcast(d, v)
    return _time_braking(np.maximum(d_arr, 0.0), v_arr, big_b, tol_m)


@dataclass(frozen=True)
class RSSCheck:
    """One RSS step for a batch of situations (AV = ego, HV = the truck). Shapes ``(n,)``.

    ``rule`` / ``rule_code``: the first rule that held (safe), ``Dangerous``, or
    ``NotChecked`` (a vehicle has cleared the conflict area: safe). ``av_in_front`` /
    ``hv_in_front``: the projected relative position of the safe-longitudinal-distance rule
    (both False when the projections overlap; the HV then counts as leader).
    """

    is_safe: BoolArray
    rule: NDArray[np.str_]
    rule_code: IntArray
    checked: BoolArray
    d_enter_av: FloatArray
    d_leave_av: FloatArray
    d_enter_hv: FloatArray
    d_leave_hv: FloatArray
    braking_distance_av: FloatArray
    braking_distance_hv: FloatArray
    t_reach_av: FloatArray
    t_reach_hv: FloatArray
    t_leave_av: FloatArray
    t_leave_hv: FloatArray
    av_in_front: BoolArray
    hv_in_front: BoolArray
    gap: FloatArray
    safe_gap: FloatArray


def _priorities(priority: str) -> tuple[bool, bool]:
    """(av_has_priority, hv_has_priority)."""
    if priority not in PRIORITIES:
        raise ValueError(f"priority must be one of {', '.join(PRIORITIES)}, got {priority!r}")
    return priority == "av", priority == "hv"


def check(
    av_dist: ArrayLike,
    av_speed: ArrayLike,
    hv_dist: ArrayLike,
    hv_speed: ArrayLike,
    priority: str = "av",
    params: RSSParams | None = None,
    *,
    av_length: ArrayLike = 4.6,
    hv_length: ArrayLike = 12.0,
    av_conflict_length: ArrayLike = 3.5,
    hv_conflict_length: ArrayLike = 3.5,
) -> RSSCheck:
    """RSS intersection check for a batch of situations (docs/model.md section 6.2, RSS
    defs. 16-18).

    Rules, in order; the first that holds makes the situation safe:
    1. NonPrioAbleToBreak: the vehicle without priority can stop before the entry,
       ``s(v) < d_enter`` (``priority="same"``: both are tested, and the rule holds when
       either of them can stop, as ad-rss has it).
    2. SafeLongitudinalDistance: both projected on "distance to entry" as intervals
       ``[dist, dist + length]`` (signed ``dist``, as ad-rss projects; docs/model.md writes
       ``d_enter``, which differs only once a vehicle is inside); leader l (overlap: the
       HV), follower f:
       ``gap > max(0, s_f(v_f) - v_l^2 / (2 B_l))``.
    3. NoTimeOverlap: ``t_reach_AV > t_leave_HV`` or ``t_reach_HV > t_leave_AV`` or both
       ``t_reach`` infinite.
    Otherwise Dangerous. A pair in which a vehicle has cleared (``d_leave == 0``) is
    NotChecked and safe. ``priority`` ("av", "hv", "same") is the right of way and takes
    precedence over ``params.priority``. Distances in m, speeds in m/s.
    """
    av_prio, hv_prio = _priorities(priority)
    return _check(
        av_dist,
        av_speed,
        hv_dist,
        hv_speed,
        av_prio,
        hv_prio,
        params or RSSParams(),
        (av_length, hv_length, av_conflict_length, hv_conflict_length),
    )


#: Who has the right of way: one value for the batch, or one per situation.
Priority = bool | BoolArray


def _check(
    av_dist: ArrayLike,
    av_speed: ArrayLike,
    hv_dist: ArrayLike,
    hv_speed: ArrayLike,
    av_prio: Priority,
    hv_prio: Priority,
    p: RSSParams,
    dims: tuple[ArrayLike, ArrayLike, ArrayLike, ArrayLike],
) -> RSSCheck:
    """:func:`check` with the right of way as ``(av_prio, hv_prio)`` (neither: the same
    priority), each for the batch or per situation; ``dims``: the vehicles' lengths and
    the conflict area's extents along their paths (AV, HV, AV, HV), m."""
    av_length, hv_length, av_conflict_length, hv_conflict_length = dims
    av = [_f(x) for x in (av_dist, av_speed, av_length, av_conflict_length)]
    hv = [_f(x) for x in (hv_dist, hv_speed, hv_length, hv_conflict_length)]
    x_av, v_av, l_av, c_av, x_hv, v_hv, l_hv, c_hv = _broadcast(*av, *hv)
    d_enter_av, d_leave_av = _extent(x_av, c_av, l_av)
    d_enter_hv, d_leave_hv = _extent(x_hv, c_hv, l_hv)
    checked = (d_leave_av > 0.0) & (d_leave_hv > 0.0)

    s_av = stated_braking_distance(v_av, p.rho_av, p.a_av, p.b_av)
    s_hv = stated_braking_distance(v_hv, p.rho_hv, p.a_hv, p.b_hv)
    rule1 = _able_to_brake(d_enter_av, d_enter_hv, s_av, s_hv, av_prio, hv_prio, p)
    av_in_front, hv_in_front, gap, safe_gap = _longitudinal(
        x_av, x_hv, l_av, l_hv, s_av, s_hv, v_av, v_hv, p
    )
    rule2 = gap - safe_gap >= p.tolerance_m
    times = _times(d_enter_av, d_enter_hv, d_leave_av, d_leave_hv, v_av, v_hv, p)
    t_reach_av, t_reach_hv, t_leave_av, t_leave_hv = times
    rule3 = _no_time_overlap(*times, p)

    # np.select's first rule that holds: written last to first (np.select costs several
    # times more on small batches).
    code = np.full(checked.shape, DANGEROUS, dtype=np.int64)
    for holds, rule in (
        (rule3, NO_TIME_OVERLAP),
        (rule2, SAFE_LONGITUDINAL_DISTANCE),
        (rule1, NON_PRIO_ABLE_TO_BREAK),
        (~checked, NOT_CHECKED),
    ):
        np.copyto(code, rule, where=holds)
    return RSSCheck(
        is_safe=code != DANGEROUS,
        rule=_RULE_NAME_ARRAY[code],
        rule_code=code,
        checked=checked,
        d_enter_av=d_enter_av,
        d_leave_av=d_leave_av,
        d_enter_hv=d_enter_hv,
        d_leave_hv=d_leave_hv,
        braking_distance_av=s_av,
        braking_distance_hv=s_hv,
        t_reach_av=t_reach_av,
        t_reach_hv=t_reach_hv,
        t_leave_av=t_leave_av,
        t_leave_hv=t_leave_hv,
        av_in_front=av_in_front,
        hv_in_front=hv_in_front,
        gap=gap,
        safe_gap=safe_gap,
    )


def _extent(x: FloatArray, c: FloatArray, length: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(d_enter, d_leave)`` of a vehicle (docs/model.md section 6.1), m: to the entry
    and until its rear has cleared the conflict area (0 once reached, once cleared)."""
    return np.maximum(0.0, x), np.maximum(0.0, x + c + length)


def _able_to_brake(
    d_enter_av: FloatArray,
    d_enter_hv: FloatArray,
    s_av: FloatArray,
    s_hv: FloatArray,
    av_prio: Priority,
    hv_prio: Priority,
    p: RSSParams,
) -> BoolArray:
    """Rule 1 (NonPrioAbleToBreak): the non-priority vehicle(s) can stop in front of the
    conflict area, their stated braking distance ``s`` short of ``d_enter``."""
    av_can_stop = d_enter_av - s_av >= p.tolerance_m
    hv_can_stop = d_enter_hv - s_hv >= p.tolerance_m
    if isinstance(av_prio, np.ndarray) or isinstance(hv_prio, np.ndarray):
        either = av_can_stop | hv_can_stop
        return np.where(av_prio, hv_can_stop, np.where(hv_prio, av_can_stop, either))
    if av_prio:
        return hv_can_stop
    if hv_prio:
        return av_can_stop
    return av_can_stop | hv_can_stop


def _longitudinal(
    x_av: FloatArray,
    x_hv: FloatArray,
    l_av: FloatArray,
    l_hv: FloatArray,
    s_av: FloatArray,
    s_hv: FloatArray,
    v_av: FloatArray,
    v_hv: FloatArray,
    p: RSSParams,
) -> tuple[BoolArray, BoolArray, FloatArray, FloatArray]:
    """Rule 2 (SafeLongitudinalDistance) as if both drove in one lane: ``(av_in_front,
    hv_in_front, gap, safe_gap)``.

    The projection uses the signed distance of the front bumper (negative inside), as
    ad-rss does: a vehicle inside the area is that much further "ahead" than one clamped
    at the entry. The safe gap is the follower's stated braking distance minus the
    leader's braking distance at B."""
    av_in_front = x_av + l_av < x_hv
    hv_in_front = ~av_in_front & (x_hv + l_hv < x_av)
    gap = np.where(
        av_in_front,
        x_hv - (x_av + l_av),
        np.where(hv_in_front, x_av - (x_hv + l_hv), 0.0),
    )
    safe_gap = np.where(
        av_in_front,
        np.maximum(0.0, s_hv - v_av**2 / (2.0 * p.B_av)),
        np.maximum(0.0, s_av - v_hv**2 / (2.0 * p.B_hv)),
    )
    return av_in_front, hv_in_front, gap, safe_gap


def _times(
    d_enter_av: FloatArray,
    d_enter_hv: FloatArray,
    d_leave_av: FloatArray,
    d_leave_hv: FloatArray,
    v_av: FloatArray,
    v_hv: FloatArray,
    p: RSSParams,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """For rule 3 (NoTimeOverlap), the time intervals in the conflict area:
    ``(t_reach_av, t_reach_hv, t_leave_av, t_leave_hv)``."""
    tol_m = p.tolerance_m
    with np.errstate(divide="ignore", invalid="ignore"):  # once for the four
        return (
            _reach(d_enter_av, v_av, p.rho_av, p.a_av, p.b_av, tol_m),
            _reach(d_enter_hv, v_hv, p.rho_hv, p.a_hv, p.b_hv, tol_m),
            _leave(d_leave_av, v_av, p.B_av, tol_m),
            _leave(d_leave_hv, v_hv, p.B_hv, tol_m),
        )


def _no_time_overlap(
    t_reach_av: FloatArray,
    t_reach_hv: FloatArray,
    t_leave_av: FloatArray,
    t_leave_hv: FloatArray,
    p: RSSParams,
) -> BoolArray:
    """Rule 3 (NoTimeOverlap): one vehicle reaches the area after the other has left it,
    or neither ever reaches it."""
    with np.errstate(invalid="ignore"):  # inf - inf: the interval never ends, no rule
        return (
            (t_reach_av - t_leave_hv >= p.tolerance_s)
            | (t_reach_hv - t_leave_av >= p.tolerance_s)
            | (np.isinf(t_reach_av) & np.isinf(t_reach_hv))
        )


@dataclass(frozen=True)
class RSSMemory:
    """Per-episode RSS history (the blame time of docs/model.md section 6.3). Shapes ``(n,)``.

    ``last_safe_rule``: the rule code that held at the last *checked* safe step
    (``NO_SAFE_HISTORY`` = -1 before the first one). ``av_in_front_at_last_safe``: whether
    the AV was the projected leader then (kept for reports; the response uses the relative
    position *now*, as ad-rss does). ``waiting``: the AV came to rest while it had to brake
    and waits for the truck to enter the conflict area (``rss.not_to_go = "stop_and_wait"``,
    docs/model.md section 6.5; None: no episode waits).
    """

    last_safe_rule: IntArray
    av_in_front_at_last_safe: BoolArray
    waiting: BoolArray | None = None


def initial_memory(n: int) -> RSSMemory:
    """Fresh memory for ``n`` episodes: no safe step yet (a dangerous first step: brake)."""
    return RSSMemory(
        last_safe_rule=np.full(n, NO_SAFE_HISTORY, dtype=np.int64),
        av_in_front_at_last_safe=np.zeros(n, dtype=np.bool_),
        waiting=np.zeros(n, dtype=np.bool_),
    )


#: A reading of docs/model.md section 6.5 for the whole batch, or per situation (bool arrays).
Flag = bool | BoolArray


def _some(flag: Flag) -> bool:
    """Whether a reading holds for any situation (``np.any`` costs several times more on a
    Python bool or a small array)."""
    return flag if isinstance(flag, bool) else bool(np.count_nonzero(flag))


def first_arrival_priority(
    av_dist: ArrayLike, av_speed: ArrayLike, hv_dist: ArrayLike, hv_speed: ArrayLike, fixed: str
) -> tuple[BoolArray, BoolArray]:
    """``(av_prio, hv_prio)`` under ``rss.priority_rule = "first_arrival"`` (docs/model.md
    section 6.5): the vehicle with the smaller constant-speed arrival time ``L / v`` (0 once
    inside, ``inf`` when stopped) has the right of way; on a tie the ``fixed`` one keeps it."""
    fixed_av, fixed_hv = _priorities(fixed)
    t_av = dynamics.constant_speed_arrival(_f(av_dist), _f(av_speed))
    t_hv = dynamics.constant_speed_arrival(_f(hv_dist), _f(hv_speed))
    av_first, hv_first = t_av < t_hv, t_hv < t_av
    av_prio = av_first | (fixed_av & ~hv_first)
    hv_prio = hv_first | (fixed_hv & ~av_first)
    return np.asarray(av_prio, dtype=np.bool_), np.asarray(hv_prio, dtype=np.bool_)


def _step_priorities(
    prio: str,
    first: Flag,
    av_dist: ArrayLike,
    av_speed: ArrayLike,
    hv_dist: ArrayLike,
    hv_speed: ArrayLike,
) -> tuple[Priority, Priority]:
    """Who has the right of way at this check: the fixed ``prio``, or where ``first`` (the
    ``first_arrival`` reading) the first to arrive (:func:`first_arrival_priority`)."""
    fixed_av, fixed_hv = _priorities(prio)
    if not _some(first):
        return fixed_av, fixed_hv
    arrival_av, arrival_hv = first_arrival_priority(av_dist, av_speed, hv_dist, hv_speed, prio)
    if first is True:
        return arrival_av, arrival_hv
    return np.where(first, arrival_av, fixed_av), np.where(first, arrival_hv, fixed_hv)


def _waiting(
    wait: Flag, before: BoolArray | None, must_brake: BoolArray, av_speed: ArrayLike, res: RSSCheck
) -> BoolArray:
    """Where the ``stop_and_wait`` reading holds the AV at rest: it came to rest (or was
    already waiting) while it had to brake, and the truck has not entered the conflict area."""
    held = np.zeros(must_brake.shape, dtype=np.bool_) if before is None else before
    at_rest = _f(av_speed) <= STOPPED_SPEED_MPS
    entered = res.d_enter_hv <= 0.0
    return np.asarray(wait & ~entered & (held | (must_brake & at_rest)), dtype=np.bool_)


def step(
    memory: RSSMemory,
    av_dist: ArrayLike,
    av_speed: ArrayLike,
    hv_dist: ArrayLike,
    hv_speed: ArrayLike,
    params: RSSParams | None = None,
    *,
    priority: str | None = None,
    av_length: ArrayLike = 4.6,
    hv_length: ArrayLike = 12.0,
    av_conflict_length: ArrayLike = 3.5,
    hv_conflict_length: ArrayLike = 3.5,
    per_step: Flag | None = None,
    first_arrival: Flag | None = None,
    stop_and_wait: Flag | None = None,
) -> tuple[RSSMemory, RSSCheck, BoolArray]:
    """One RSS step with the proper response for the AV (docs/model.md section 6.3, RSS def. 18).

    Returns ``(new_memory, check, av_must_brake)``. Safe: the AV is free. Dangerous, with
    ``params.response`` "per_step" (docs/model.md section 6.4): the AV brakes, whatever
    held before. Dangerous, with
    "blame_time" (ad-rss), the rule that held at the last safe step decides:
    - NonPrioAbleToBreak: the priority vehicle may continue, a vehicle without priority brakes
      (AV brakes iff priority is "hv" or "same");
    - SafeLongitudinalDistance: the vehicle in front *now* continues, the other brakes (with
      overlapping projections neither is in front: the AV brakes);
    - NoTimeOverlap, or no safe step yet: both brake.
    The memory is updated at checked safe steps only. NotChecked steps (a vehicle has
    cleared; irreversible without reversing) leave it unchanged, as ad-rss stops tracking a
    constellation once it is gone; they are safe, so the AV is free.
    ``priority`` None means ``params.priority``.

    The readings of docs/model.md section 6.5, each for the batch (None: the parameters')
    or per situation: ``per_step`` (``rss.response``), ``first_arrival``
    (``rss.priority_rule``: the right of way goes to the first to arrive at each check,
    :func:`first_arrival_priority`) and ``stop_and_wait`` (``rss.not_to_go``: an AV that
    came to rest while it had to brake keeps braking, so stays at rest, until the truck has
    entered the conflict area).
    """
    p = params or RSSParams()
    prio = p.priority if priority is None else priority
    per_step = p.response == "per_step" if per_step is None else per_step
    first = p.priority_rule == "first_arrival" if first_arrival is None else first_arrival
    wait = p.not_to_go == "stop_and_wait" if stop_and_wait is None else stop_and_wait
    av_prio, hv_prio = _step_priorities(prio, first, av_dist, av_speed, hv_dist, hv_speed)
    dims = (av_length, hv_length, av_conflict_length, hv_conflict_length)
    res = _check(av_dist, av_speed, hv_dist, hv_speed, av_prio, hv_prio, p, dims)
    last, last_front = _broadcast(
        np.asarray(memory.last_safe_rule),
        np.asarray(memory.av_in_front_at_last_safe),
        res.rule_code,
    )[:2]
    if per_step is True:
        brake_when_dangerous = np.ones(last.shape, dtype=np.bool_)
    else:
        brake_when_dangerous = _blame(last, av_prio, res)
        if per_step is not False:
            brake_when_dangerous = brake_when_dangerous | per_step
    must_brake = ~res.is_safe & brake_when_dangerous
    waiting = memory.waiting
    if _some(wait):
        waiting = _waiting(wait, waiting, must_brake, av_speed, res)
        must_brake = must_brake | waiting

    update = res.is_safe & res.checked
    new_memory = RSSMemory(
        last_safe_rule=np.where(update, res.rule_code, last).astype(np.int64),
        av_in_front_at_last_safe=np.where(update, res.av_in_front, last_front).astype(np.bool_),
        waiting=waiting,
    )
    return new_memory, res, np.asarray(must_brake, dtype=np.bool_)


def _blame(last: IntArray, av_prio: Priority, res: RSSCheck) -> BoolArray:
    """Whether the AV brakes in a dangerous situation under the blame-time response, from
    the rule ``last`` that held at the last safe step (:func:`step`)."""
    if isinstance(av_prio, np.ndarray):
        others_go = ~np.broadcast_to(av_prio, last.shape)
    else:
        others_go = np.full(last.shape, not av_prio)
    # np.select of the two rules (default True) as nested np.where (the same values).
    return np.where(
        last == NON_PRIO_ABLE_TO_BREAK,
        others_go,
        np.where(last == SAFE_LONGITUDINAL_DISTANCE, ~res.av_in_front, True),
    )


def decide(
    must_brake: ArrayLike, av_speed: ArrayLike, v_max: ArrayLike, params: RSSParams | None = None
) -> FloatArray:
    """The RSS decider's acceleration command, m/s^2 (docs/model.md section 6.3).

    Must brake: ``params.brake_accel`` (-3, inside ``[-B, -b]``), or 0 once stopped (speed
    <= 1e-9 m/s: "stay stopped"). Otherwise drive on towards ``v_max`` at ``params.go_accel``
    (+1.5), 0 once ``speed >= v_max``. RSS has no evasive action against a truck that fails to
    yield, so a free AV never brakes here.
    """
    p = params or RSSParams()
    brake, v, vmax = _broadcast(np.asarray(must_brake, dtype=np.bool_), _f(av_speed), _f(v_max))
    braking = np.where(v <= STOPPED_SPEED_MPS, 0.0, p.brake_accel)
    going = np.where(v >= vmax, 0.0, p.go_accel)
    return np.asarray(np.where(brake, braking, going), dtype=np.float64)


def rule_name(code: ArrayLike) -> NDArray[Any]:
    """Rule names for rule codes (``NotChecked`` etc.)."""
    return np.asarray(_RULE_NAME_ARRAY[np.asarray(code, dtype=np.int64)])
