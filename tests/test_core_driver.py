"""The reactive truck driver (scpipeline.core.driver), docs/model.md section 8.

Each situation is built so that the branch under test is the one that decides: the
neighbouring branches would give another answer (checked alongside where it matters).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scpipeline.core import batch
from scpipeline.core import driver as drv
from scpipeline.core.params import DriverParams

D = DriverParams()
GO, YIELD = drv.GO, drv.YIELD


def _traits(
    n: int = 1,
    *,
    v_des: float = 14.0,
    tau_detect: float = 0.5,
    rho: float = 1.0,
    g_crit: float = 2.0,
    g_0: float = 0.0,
    a_run: float = 1.2,
    b_yield: float = 0.0,
) -> drv.DriverTraits:
    def full(x: float) -> np.ndarray:
        return np.full(n, x)

    return drv.DriverTraits(
        full(v_des),
        full(tau_detect),
        full(rho),
        full(g_crit),
        full(g_0),
        full(a_run),
        full(b_yield),
    )


def _a(*x: float) -> np.ndarray:
    return np.array(x, dtype=float)


def _step(
    mem: drv.DriverMemory,
    t: float,
    *,
    hv_dist: float | np.ndarray = 80.0,
    hv_speed: float | np.ndarray = 10.0,
    av_dist: float | np.ndarray = 80.0,
    av_speed: float | np.ndarray = 10.0,
    av_accel: float | np.ndarray = 0.0,
    av_cleared: bool = False,
    f: float | np.ndarray = 1.0,
    uniform: float | np.ndarray | None = None,
    perceive: bool = False,
    traits: drv.DriverTraits | None = None,
    driver: DriverParams = D,
    normal: float | np.ndarray = 0.0,
) -> tuple[drv.DriverMemory, np.ndarray]:
    """One driver step of ``n`` drivers (the memory's size) in a given situation."""
    n = mem.noise.shape[0]

    def arr(x: float | np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.asarray(x, dtype=float), (n,)).copy()

    return drv.step(
        mem,
        t,
        round(t / 0.02),
        0.02,
        arr(hv_dist),
        arr(hv_speed),
        arr(av_dist),
        arr(av_speed),
        arr(av_accel),
        np.full(n, av_cleared),
        arr(f),
        traits if traits is not None else _traits(n),
        driver,
        arr(normal),
        None if uniform is None else arr(uniform),
        perceive,
        np.ones(n, dtype=bool),
    )


# --- perception -------------------------------------------------------------------------------


def test_awareness_probability_on_a_perception_step() -> None:
    """p = 1 - exp(-F * perception_period_s / tau_detect): a draw just below p notices the
    AV, one just above does not; the first evaluation is due rho after noticing."""
    f, tau = np.array([1.0, 0.4, 0.4]), 0.5
    p = 1.0 - np.exp(-f * D.perception_period_s / tau)
    assert p[0] == pytest.approx(1 - math.exp(-0.2)) and p[1] == pytest.approx(1 - math.exp(-0.08))
    below, above = p * (1 - 1e-9), p * (1 + 1e-9)
    traits = _traits(3, tau_detect=tau, rho=1.3)
    mem = drv.initial_memory(3)
    new, _ = _step(mem, 2.4, f=f, uniform=below, perceive=True, traits=traits)
    assert new.aware.all()
    np.testing.assert_array_equal(new.t_aware, 2.4)
    np.testing.assert_allclose(new.next_eval, 2.4 + 1.3)
    new, _ = _step(mem, 2.4, f=f, uniform=above, perceive=True, traits=traits)
    assert not new.aware.any() and np.isnan(new.t_aware).all() and np.isinf(new.next_eval).all()


def test_no_perception_between_perception_steps() -> None:
    """Off a perception step the draws are not read: a certain notice (F = 1, draw 0) does
    not happen; on a perception step the draws are required."""
    mem = drv.initial_memory(1)
    new, _ = _step(mem, 0.02, f=1.0, uniform=0.0, perceive=False)
    assert not new.aware[0]
    new, _ = _step(mem, 0.02, f=1.0, uniform=None, perceive=False)
    assert not new.aware[0]
    with pytest.raises(ValueError, match="uniform"):
        _step(mem, 0.1, f=1.0, uniform=None, perceive=True)


def test_a_hidden_av_is_never_noticed() -> None:
    """F = 0 (the AV in the blind zone): p = 0, and even the smallest draw (0) is not below
    it, on every perception step."""
    mem = drv.initial_memory(4)
    for k in range(0, 500, 5):
        mem, _ = _step(mem, k * 0.02, f=0.0, uniform=0.0, perceive=True)
        assert not mem.aware.any()
    assert np.isnan(mem.t_aware).all()
    # The same draws with the AV in view: noticed at once.
    seen, _ = _step(drv.initial_memory(4), 0.0, f=0.3, uniform=0.0, perceive=True)
    assert seen.aware.all()


def test_awareness_once_gained_is_kept() -> None:
    mem, _ = _step(drv.initial_memory(2), 1.0, f=1.0, uniform=0.0, perceive=True)
    assert mem.aware.all()
    for k in range(55, 300, 5):  # the AV hidden from then on, draws that would never notice
        mem, _ = _step(mem, k * 0.02, f=0.0, uniform=0.999, perceive=True)
        assert mem.aware.all()
        np.testing.assert_array_equal(mem.t_aware, 1.0)


# --- the decision ---------------------------------------------------------------------------


def _gap(
    *,
    hv_dist: float,
    hv_speed: float,
    av_dist: float,
    av_speed: float,
    av_accel: float = 0.0,
    g_crit: float = 2.0,
    g_0: float = 0.0,
) -> int:
    r = drv.gap_decision(
        _a(hv_dist), _a(hv_speed), _a(av_dist), _a(av_speed), _a(av_accel), _a(g_crit), _a(g_0), D
    )
    return int(r[0])


def test_cannot_stop_comfortably_goes() -> None:
    """v^2 / (2 comfortable_decel) > L_HV: go, though the AV arrives 3 s first (which
    alone would be a yield)."""
    # 15 m/s needs 45 m at 2.5 m/s^2; the area is 44 m away: t_HV = 2.93 s, t_AV = 0.
    assert 15.0**2 / (2 * D.comfortable_decel) > 44.0
    assert _gap(hv_dist=44.0, hv_speed=15.0, av_dist=0.5, av_speed=10.0) == GO
    # 46 m: it can stop, and the same gap yields.
    assert _gap(hv_dist=46.0, hv_speed=15.0, av_dist=0.5, av_speed=10.0) == YIELD


def test_seeing_the_av_yield_goes() -> None:
    """A perceived AV acceleration at or below seen_yield_accel (-1) reads as yielding: go,
    though the AV would arrive 3 s first."""
    kw = {"hv_dist": 50.0, "hv_speed": 10.0, "av_dist": 20.0, "av_speed": 10.0}  # gap -3 s
    assert _gap(**kw, av_accel=D.seen_yield_accel) == GO
    assert _gap(**kw, av_accel=D.seen_yield_accel - 1.0) == GO
    assert _gap(**kw, av_accel=D.seen_yield_accel + 0.01) == YIELD


def test_gap_of_at_least_g_crit_goes_and_at_most_minus_g_crit_yields() -> None:
    """g = t_AV - t_HV (positive: the truck first). Values exact in binary: 10 m/s."""
    # t_HV = 5 s; t_AV = 7 s: g = +2 = g_crit -> go; t_AV = 3 s: g = -2 -> yield.
    assert _gap(hv_dist=50.0, hv_speed=10.0, av_dist=70.0, av_speed=10.0, g_0=3.0) == GO
    assert _gap(hv_dist=50.0, hv_speed=10.0, av_dist=30.0, av_speed=10.0, g_0=-3.0) == YIELD
    # Just inside the band, g_0 beyond it decides the other way: go needs g > g_0.
    assert _gap(hv_dist=50.0, hv_speed=10.0, av_dist=69.0, av_speed=10.0, g_0=3.0) == YIELD
    assert _gap(hv_dist=50.0, hv_speed=10.0, av_dist=31.0, av_speed=10.0, g_0=-3.0) == GO
    # A stopped AV never arrives (g = +inf): go; a stopped truck never does (g = -inf).
    assert _gap(hv_dist=50.0, hv_speed=10.0, av_dist=30.0, av_speed=0.0, g_0=3.0) == GO
    assert _gap(hv_dist=50.0, hv_speed=0.0, av_dist=30.0, av_speed=10.0, g_0=-3.0) == YIELD


@settings(max_examples=200, deadline=None)
@given(
    g=st.floats(-1.9, 1.9),
    g_0=st.floats(-1.5, 1.5),
)
def test_the_contested_band_is_decided_by_g_0(g: float, g_0: float) -> None:
    """Inside -g_crit < g < g_crit (g_crit = 2), with nothing else deciding: go iff g > g_0."""
    t_hv = 5.0
    av_dist = (t_hv + g) * 10.0
    gap = av_dist / 10.0 - t_hv  # the gap as the model computes it (rounding included)
    assert -2.0 < gap < 2.0
    got = _gap(hv_dist=50.0, hv_speed=10.0, av_dist=av_dist, av_speed=10.0, g_0=g_0)
    assert got == (GO if gap > g_0 else YIELD)


def _aware(n: int = 1, t: float = 0.0, rho: float = 1.0) -> drv.DriverMemory:
    """Drivers who noticed the AV at ``t`` (first evaluation due at ``t + rho``)."""
    mem, _ = _step(
        drv.initial_memory(n), t, f=1.0, uniform=0.0, perceive=True, traits=_traits(n, rho=rho)
    )
    assert mem.aware.all()
    return mem


#: Situations whose evaluation is certain: go (the truck 3 s first) and yield (the AV 3 s
#: first); the truck can stop comfortably in both.
GO_SITUATION = {"hv_dist": 50.0, "hv_speed": 10.0, "av_dist": 80.0, "av_speed": 10.0}
YIELD_SITUATION = {"hv_dist": 50.0, "hv_speed": 10.0, "av_dist": 20.0, "av_speed": 10.0}


def test_first_decision_is_acted_on_and_a_change_needs_confirmations_in_a_row() -> None:
    driver = dataclasses.replace(D, confirmations=3)
    mem = _aware()
    t, sequence = 1.0, []
    plan = [YIELD, GO, GO, YIELD, GO, GO, GO, GO]
    for result in plan:
        situation = GO_SITUATION if result == GO else YIELD_SITUATION
        mem, _ = _step(mem, t, **situation, driver=driver)  # type: ignore[arg-type]
        assert mem.pending[0] == result
        sequence.append(int(mem.decision[0]))
        t += driver.reevaluate_s
    # The first result at once; GO twice is not enough, the interrupted run starts again;
    # the third GO in a row changes the decision.
    assert sequence == [YIELD, YIELD, YIELD, YIELD, YIELD, YIELD, GO, GO]
    # With the default (2 confirmations) the second GO in a row changes it.
    mem = _aware()
    got = []
    for j, situation in enumerate((YIELD_SITUATION, GO_SITUATION, GO_SITUATION)):
        mem, _ = _step(mem, 1.0 + j * D.reevaluate_s, **situation)  # type: ignore[arg-type]
        got.append(int(mem.decision[0]))
    assert got == [YIELD, YIELD, GO]


def test_evaluations_start_rho_after_noticing_then_every_reevaluate_s() -> None:
    rho, t0, dt = 1.3, 0.4, 0.02
    mem = _aware(rho=rho, t=t0)
    evaluated = []
    for k in range(21, 300):
        t = k * dt
        before = mem.next_eval[0]
        # Alternate go and yield situations: every evaluation changes the pending result.
        situation = GO_SITUATION if len(evaluated) % 2 else YIELD_SITUATION
        mem, _ = _step(mem, t, **situation, traits=_traits(rho=rho))  # type: ignore[arg-type]
        if mem.next_eval[0] != before:
            evaluated.append(t)
    expected = [t0 + rho + j * D.reevaluate_s for j in range(len(evaluated))]
    assert len(evaluated) >= 8
    np.testing.assert_allclose(evaluated, expected, atol=dt / 2)
    assert evaluated[0] >= t0 + rho - 1e-9 and evaluated[0] < t0 + rho + dt


def test_an_unaware_driver_drives_on() -> None:
    """No evaluation before noticing: the yield situation leaves the driver going."""
    mem = drv.initial_memory(1)
    for k in range(100):
        mem, a = _step(mem, k * 0.02, **YIELD_SITUATION, f=0.0, uniform=0.0, perceive=k % 5 == 0)  # type: ignore[arg-type]
    assert mem.decision[0] == GO and not mem.decided[0] and mem.pending[0] == -1
    assert a[0] > -D.comfortable_decel


def test_inside_the_area_or_once_the_av_has_cleared_the_driver_goes() -> None:
    mem = _aware()
    mem, a = _step(mem, 1.0, **YIELD_SITUATION)  # type: ignore[arg-type]
    assert mem.decision[0] == YIELD and a[0] < 0
    cleared, a_cleared = _step(mem, 1.02, **YIELD_SITUATION, av_cleared=True)  # type: ignore[arg-type]
    assert cleared.decision[0] == GO
    inside, _ = _step(mem, 1.02, hv_dist=-0.5, hv_speed=10.0, av_dist=20.0, av_speed=10.0)
    assert inside.decision[0] == GO
    keep = drv.speed_keeping(_a(10.0), _a(14.0), cleared.noise, D)
    assert a_cleared[0] == keep[0]


# --- yielding and speed keeping ---------------------------------------------------------------


def test_yielding_brakes_towards_a_stop_short_of_the_area() -> None:
    """a = -min(yield_decel_max, v^2 / (2 max(L - stop_margin_m, min_stop_distance_m)))."""
    v, L = np.array([10.0, 10.0, 12.0]), np.array([40.0, 12.0, 2.1])
    a = drv.acceleration(np.full(3, YIELD), L, v, np.zeros(3), _traits(3), D)
    stop = np.maximum(L - D.stop_margin_m, D.min_stop_distance_m)
    want = -np.minimum(D.yield_decel_max, v**2 / (2 * stop))
    np.testing.assert_array_equal(a, want)
    assert a[0] == pytest.approx(-100 / 76)  # planned: stops 2 m short
    assert a[1] == -D.yield_decel_max  # 100 / 20 = 5 > 4.43: capped
    # Going instead: speed keeping, not braking.
    go = drv.acceleration(np.full(3, GO), L, v, np.zeros(3), _traits(3), D)
    assert (go > 0).all()


def test_the_planned_stop_is_stop_margin_before_the_area() -> None:
    """The yielding deceleration is the constant one that stops the truck
    ``stop_margin_m`` before the area (v^2 = 2 |a| d), wherever it starts braking; when
    ``yield_decel_max`` caps it, the planned stop lies beyond."""
    v = np.array([5.0, 8.0, 11.0, 9.0])
    L = np.array([30.0, 15.0, 60.0, 10.0])
    a = drv.acceleration(np.full(4, YIELD), L, v, np.zeros(4), _traits(4), D)
    stop_at = L - v**2 / (2 * -a)  # distance to the area once stopped
    np.testing.assert_allclose(stop_at[:3], D.stop_margin_m, rtol=1e-12)
    assert a[3] == -D.yield_decel_max and stop_at[3] < D.stop_margin_m


def test_every_acceleration_is_bounded_by_hard_decel() -> None:
    harsh = dataclasses.replace(D, yield_decel_max=12.0)
    a = drv.acceleration(np.full(1, YIELD), _a(1.0), _a(20.0), np.zeros(1), _traits(), harsh)
    assert a[0] == -harsh.hard_decel
    a = drv.acceleration(np.full(1, YIELD), _a(1.0), _a(20.0), np.zeros(1), _traits(), D)
    assert a[0] == -D.yield_decel_max  # 4.43 < 8: the hard limit is not reached


def test_speed_keeping_and_its_bounds() -> None:
    """a = k_v (v_des - v) + e, bounded to [accel_min, accel_max]."""
    v_des = np.full(4, 14.0)
    v = np.array([13.0, 0.0, 30.0, 14.0])
    e = np.array([0.1, 0.0, 0.0, -5.0])
    a = drv.speed_keeping(v, v_des, e, D)
    assert a[0] == pytest.approx(D.k_v * 1.0 + 0.1)
    assert a[1] == D.accel_max  # 0.3 * 14 = 4.2 > 1.2
    assert a[2] == D.accel_min  # 0.3 * -16 = -4.8 < -2
    assert a[3] == D.accel_min  # the noise alone beyond the bound
    assert D.accel_min < 0 < D.accel_max


def test_throttle_noise_is_an_exact_ou_step() -> None:
    decay = math.exp(-0.02 / D.noise_tau_s)
    e = drv.ou_update(_a(0.2), _a(1.5), 0.02, D)
    assert e[0] == pytest.approx(0.2 * decay + D.noise_sigma * math.sqrt(1 - decay**2) * 1.5)


# --- random streams ---------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(
    seeds=st.lists(st.integers(-(2**40), 2**40), min_size=2, max_size=12, unique=True),
    k=st.integers(0, 10_000),
    data=st.data(),
)
def test_episode_noise_depends_on_the_seed_and_step_only(
    seeds: list[int], k: int, data: st.DataObject
) -> None:
    """The numbers of a seed are the same whatever else is in the batch, in any order."""
    whole = drv.EpisodeNoise.of(np.array(seeds))
    pick = data.draw(st.permutations(range(len(seeds))).map(lambda p: list(p)[: len(p) // 2 + 1]))
    part = drv.EpisodeNoise.of(np.array([seeds[i] for i in pick]))
    n_whole, u_whole = whole.at(k)
    n_part, u_part = part.at(k)
    np.testing.assert_array_equal(n_part, n_whole[pick])
    np.testing.assert_array_equal(u_part, u_whole[pick])
    np.testing.assert_array_equal(batch.take(whole, np.array(pick)).at(k)[0], n_part)
    # Distinct seeds, distinct streams (the case the equality is about).
    assert len(np.unique(u_whole)) == len(seeds)


def test_a_driver_in_a_batch_drives_as_alone() -> None:
    """The whole driver model per episode: a batch of drivers with different situations and
    seeds gives each the numbers and decisions it has alone."""
    n, steps = 5, 400
    seeds = np.array([3, 17, 4, 99, 5])
    noise = drv.EpisodeNoise.of(seeds)
    traits = _traits(n, rho=0.8)
    hv_dist = np.linspace(30.0, 90.0, n)

    def run(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mem = drv.initial_memory(idx.size)
        nz, tr = batch.take(noise, idx), batch.take(traits, idx)
        accel = []
        for k in range(steps):
            perceive = k % 5 == 0
            mem, a = _step(
                mem,
                k * 0.02,
                hv_dist=hv_dist[idx] - 0.2 * k,
                av_dist=60.0 - 0.2 * k,
                f=0.05,
                uniform=nz.uniform(k) if perceive else None,
                perceive=perceive,
                traits=tr,
                normal=nz.normal(k),
            )
            accel.append(a)
        return np.stack(accel, axis=1), mem.t_aware

    a_all, t_all = run(np.arange(n))
    assert len(np.unique(t_all)) == n  # the draws decide: each driver notices at its time
    for i in range(n):
        a_one, t_one = run(np.array([i]))
        np.testing.assert_array_equal(a_one[0], a_all[i])
        np.testing.assert_array_equal(t_one, t_all[i : i + 1])


def test_yielding_brakes_at_least_at_b_yield_while_moving_and_waits_when_stopped() -> None:
    """a = -min(4.43, max(b_yield, v^2 / (2 max(L - 2, 0.5)))) while moving, 0 at rest."""
    v = np.array([10.0, 10.0, 12.0, 0.0, 3.0])
    L = np.array([200.0, 25.0, 2.1, 30.0, 1.0])
    b_yield = 1.5
    a = drv.acceleration(np.full(5, YIELD), L, v, np.zeros(5), _traits(5, b_yield=b_yield), D)
    stop = np.maximum(L - D.stop_margin_m, D.min_stop_distance_m)
    planned = v**2 / (2 * stop)
    assert planned[0] < b_yield and a[0] == -b_yield  # comfortable braking early on
    assert planned[1] > b_yield and a[1] == -planned[1]  # as hard as needed later
    assert a[2] == -D.yield_decel_max
    assert a[3] == 0.0  # stopped short of the area: it waits
    assert a[4] == -D.yield_decel_max
    # b_yield = 0 is the earlier form: the stop timed for the line itself
    a0 = drv.acceleration(np.full(5, YIELD), L, v, np.zeros(5), _traits(5), D)
    np.testing.assert_array_equal(a0, -np.minimum(D.yield_decel_max, planned))


def test_speed_keeping_is_bounded_by_a_run_with_run_up_bound() -> None:
    v, L = np.array([0.0, 5.0]), np.array([80.0, 80.0])
    traits = _traits(2, v_des=14.0, a_run=0.4)
    go = drv.acceleration(np.full(2, GO), L, v, np.zeros(2), traits, D)
    assert D.run_up_bound and (go == 0.4).all()
    free = dataclasses.replace(D, run_up_bound=False)
    go = drv.acceleration(np.full(2, GO), L, v, np.zeros(2), traits, free)
    np.testing.assert_array_equal(go, drv.speed_keeping(v, traits.v_des, np.zeros(2), D))
    # a_run above accel_max: accel_max bounds
    go = drv.acceleration(np.full(1, GO), L[:1], v[:1], np.zeros(1), _traits(a_run=3.0), D)
    assert go[0] == D.accel_max
