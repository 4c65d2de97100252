"""The decision game (scpipeline.core.game) against docs/model.md section 4 and scalar oracles."""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from scpipeline.core import game
from scpipeline.core.params import GameParams, from_dict

G = GameParams()
Y, N = game.YIELD, game.NOT_YIELD


# --- scalar oracles -------------------------------------------------------------------------


def arrival_fine(L: float, v: float, a: float, horizon: float, v_max: float) -> tuple[float, float]:
    """Step-by-step integration (h = 1e-3 s, exact within a sub-step) of the predicted motion
    of docs/model.md section 4.2: constant ``a`` for ``horizon`` s within
    ``0 <= v <= v_max``, then constant speed."""
    if L <= 0:
        return 0.0, v
    h = 1e-3
    t, s = 0.0, 0.0
    while t < horizon - 1e-12:
        step = min(h, horizon - t)
        v_new = v + a * step
        if a > 0:
            v_new = min(v_new, max(v_max, v))
        v_new = max(v_new, 0.0)
        ds = 0.5 * (v + v_new) * step
        if s + ds >= L:
            # arrival inside this sub-step: solve exactly on the sub-step's linear speed
            acc = (v_new - v) / step
            rem = L - s
            tau = 2 * rem / (v + math.sqrt(max(v * v + 2 * acc * rem, 0.0)))
            return t + tau, v + acc * tau
        s += ds
        t += step
        v = v_new
        if v <= 0.0:
            return math.inf, 0.0
    if v <= 1e-9:
        return math.inf, 0.0
    return t + (L - s) / v, v


def arrival_closed(
    L: float, v: float, a: float, horizon: float, v_max: float
) -> tuple[float, float]:
    """A scalar closed form of the same motion (written from docs/model.md section 4.2)."""
    if L <= 0:
        return 0.0, v
    if a > 0:
        t1 = min(horizon, max((v_max - v) / a, 0.0))
    elif a < 0:
        t1 = min(horizon, v / -a)
    else:
        t1 = horizon
    d1 = v * t1 + 0.5 * a * t1 * t1
    if d1 >= L:
        t = 2 * L / (v + math.sqrt(max(v * v + 2 * a * L, 0.0)))
        return t, v + a * t
    v1 = v + a * t1
    if v1 <= 1e-9:
        return math.inf, 0.0
    return t1 + (L - d1) / v1, v1


def u_s_oracle(dt: float, dt_rsk: float, dt_saf: float) -> float:
    if dt <= dt_rsk:
        return dt / dt_rsk - 1
    if dt < dt_saf:
        return (dt - dt_rsk) / (dt_saf - dt_rsk)
    return 1.0


def u_t_oracle(t: float, t_eff: float) -> float:
    if t <= t_eff:
        return 1.0
    if math.isinf(t):
        return -1.0
    return max(-1.0, 1 - (t - t_eff) / t_eff)


def bimatrix_oracle(
    s: dict[str, float], g: GameParams, f: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """U_AV, U_HV, u_s [m, n] of Eqs. 5-13 (both vehicles outside the area, F given)."""
    acc_av = {Y: g.av_yield_accel, N: g.av_go_accel}
    acc_hv = {Y: g.hv_yield_accel, N: g.hv_go_accel}
    ua, uh, us = np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2))
    for m in (Y, N):
        ta, va = arrival_closed(s["av_d"], s["av_v"], acc_av[m], g.horizon_s, s["av_vmax"])
        for n in (Y, N):
            th, vh = arrival_closed(s["hv_d"], s["hv_v"], acc_hv[n], g.horizon_s, s["hv_vmax"])
            if math.isinf(ta) and math.isinf(th):
                u_s = 1.0
            else:
                av_lead = ta <= th
                dt = abs(ta - th) if not (math.isinf(ta) or math.isinf(th)) else math.inf
                v_lead = max(va if av_lead else vh, g.v_lead_floor)
                l_lead = s["av_l"] if av_lead else s["hv_l"]
                dt_rsk = (s["c"] + l_lead) / v_lead
                dt_saf = (s["c"] + l_lead + g.d_safe) / v_lead
                u_s = u_s_oracle(dt, dt_rsk, dt_saf)
            u_t_av = u_t_oracle(ta, s["av_d"] / s["av_vmax"])
            u_t_hv = u_t_oracle(th, s["hv_d"] / s["hv_vmax"])
            tacit = 1.0 if (m == Y) != (n == Y) else 0.0
            u_sf = f * tacit
            u_s_hv = f * u_s + (1 - f)
            u_altr = f * u_t_av
            lam_hv = g.lambda_ if n == Y else 0.0
            U_hv = g.alpha * u_s_hv + g.beta * u_t_hv + lam_hv * u_altr
            U_av = (1 - g.lambda_) * (
                g.alpha * u_s + g.beta * u_t_av + g.gamma * u_sf
            ) + g.lambda_ * U_hv
            ua[m, n], uh[m, n], us[m, n] = U_av, U_hv, u_s
    return ua, uh, us


def solve_oracle(ua: np.ndarray, uh: np.ndarray, thr: float = 0.5) -> tuple[bool, set[bool] | None]:
    """Brute force over the 4 cells; returns (AV yields, admissible HV-yields values)."""
    ne = [
        (m, n)
        for m in (Y, N)
        for n in (Y, N)
        if ua[m, n] >= ua[1 - m, n] and uh[m, n] >= uh[m, 1 - n]
    ]
    if ne:
        best = max(ne, key=lambda c: (ua[c], uh[c], c[0] == Y))
        key = (ua[best], uh[best], best[0] == Y)
        hv = {c[1] == Y for c in ne if (ua[c], uh[c], c[0] == Y) == key}
        return best[0] == Y, hv
    # mixed: the AV's Yield probability p makes the HV indifferent
    f = [[Fraction(float(uh[m, n])) for n in (0, 1)] for m in (0, 1)]
    p = (f[0][0] - f[0][1]) / (f[0][0] - f[0][1] + f[1][1] - f[1][0])
    assert 0 < p < 1
    return p >= Fraction(thr), None


# --- arrival time -----------------------------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(
    L=st.floats(0.05, 150.0),
    frac=st.floats(0.0, 1.0),
    a=st.sampled_from([-2.5, -2.0, 0.0, 1.0]) | st.floats(-5.0, 3.0),
    v_max=st.floats(3.0, 30.0),
    horizon=st.sampled_from([2.0, 1.0, 3.5]),
)
def test_arrival_time_matches_fine_integration(
    L: float, frac: float, a: float, v_max: float, horizon: float
) -> None:
    v = frac * v_max
    if a < 0 and v / -a <= horizon:  # stops within the horizon: avoid stopping right at L
        assume(abs(v * v / (2 * -a) - L) > 1e-3)
    assume(v > 1e-3 or a > 1e-3)  # (not creeping at micrometres per second)
    t_ref, v_ref = arrival_fine(L, v, a, horizon, v_max)
    t, v_arr = game.arrival_time(np.array([L]), np.array([v]), a, horizon, np.array([v_max]))
    if math.isinf(t_ref):
        assert np.isinf(t[0])
    else:
        assert t[0] == pytest.approx(t_ref, abs=1e-3)
        assert v_arr[0] == pytest.approx(v_ref, abs=1e-3)
        assert 0.0 <= v_arr[0] <= v_max + 1e-9
    # the closed-form oracle used below agrees with the fine integration as well
    t_c, _ = arrival_closed(L, v, a, horizon, v_max)
    assert (math.isinf(t_c) and math.isinf(t_ref)) or t_c == pytest.approx(t_ref, abs=1e-3)


def test_arrival_time_hand_values() -> None:
    # 10 m/s, +1 m/s^2 for 2 s (22 m), then 12 m/s: 46 m takes 2 + 24/12 = 4 s.
    t, v = game.arrival_time(np.array([46.0]), np.array([10.0]), 1.0, 2.0, np.array([20.0]))
    assert t[0] == pytest.approx(4.0) and v[0] == pytest.approx(12.0)
    # capped by v_max = 11 after 1 s (10.5 m), then 11 m/s: 32.5 m takes 1 + 22/11 = 3 s.
    t, v = game.arrival_time(np.array([32.5]), np.array([10.0]), 1.0, 2.0, np.array([11.0]))
    assert t[0] == pytest.approx(3.0) and v[0] == pytest.approx(11.0)
    # brake -2 from 10 m/s for 2 s (16 m), then 6 m/s: 28 m takes 2 + 12/6 = 4 s.
    t, v = game.arrival_time(np.array([28.0]), np.array([10.0]), -2.0, 2.0, np.array([20.0]))
    assert t[0] == pytest.approx(4.0) and v[0] == pytest.approx(6.0)
    # arrival inside the first phase: 9 m at 10 m/s braking -2: t = 1 s, v = 8.
    t, v = game.arrival_time(np.array([9.0]), np.array([10.0]), -2.0, 2.0, np.array([20.0]))
    assert t[0] == pytest.approx(1.0) and v[0] == pytest.approx(8.0)


def test_a_stopped_vehicle_never_arrives() -> None:
    d = np.array([10.0, 10.0, 30.0, 0.0, -1.0])
    v = np.array([0.0, 0.0, 4.0, 0.0, 0.0])
    a = np.array([0.0, -2.0, -2.0, -2.0, 0.0])
    t, v_arr = game.arrival_time(d, v, a, 2.0, np.full(5, 15.0))
    # at rest and not accelerating; or braking to a stop (4 m) short of 30 m
    assert np.isinf(t[:3]).all()
    assert (v_arr[:3] == 0).all()
    # already inside: t = 0
    assert t[3] == 0.0 and t[4] == 0.0
    # a vehicle that stops never arrives, even with a long horizon
    t, _ = game.arrival_time(np.array([50.0]), np.array([10.0]), -2.0, 100.0, np.array([20.0]))
    assert np.isinf(t[0])


# --- safety and efficiency utilities ----------------------------------------------------------


def test_safety_utility_piecewise_values() -> None:
    dt = np.array([0.0, 1.0, 2.0, 2.5, 3.0, 10.0, np.inf])
    got = game.safety_utility(dt, np.full(7, 2.0), np.full(7, 3.0))
    np.testing.assert_allclose(got, [-1.0, -0.5, 0.0, 0.5, 1.0, 1.0, 1.0])


@settings(max_examples=100, deadline=None)
@given(rsk=st.floats(0.1, 20.0), extra=st.floats(0.05, 20.0), x=st.floats(0.0, 60.0))
def test_safety_utility_oracle_and_continuity(rsk: float, extra: float, x: float) -> None:
    saf = rsk + extra
    got = float(game.safety_utility(np.array([x]), np.array([rsk]), np.array([saf]))[0])
    assert got == pytest.approx(u_s_oracle(x, rsk, saf), abs=1e-12)
    assert -1.0 <= got <= 1.0
    eps = 1e-9
    for edge in (rsk, saf):
        lo, hi = game.safety_utility(np.array([edge - eps, edge + eps]), rsk, saf)
        assert lo == pytest.approx(hi, abs=1e-6)
    assert float(game.safety_utility(rsk, rsk, saf)) == pytest.approx(0.0, abs=1e-12)
    assert float(game.safety_utility(saf, rsk, saf)) == 1.0


def test_efficiency_utility_intended_form() -> None:
    t = np.array([0.5, 1.0, 1.5, 2.0, 3.0, np.inf])
    got = game.efficiency_utility(t, np.full(6, 1.0), "intended")
    np.testing.assert_allclose(got, [1.0, 1.0, 0.5, 0.0, -1.0, -1.0])
    # default form is the intended one
    np.testing.assert_array_equal(game.efficiency_utility(t, np.full(6, 1.0)), got)


@settings(max_examples=60, deadline=None)
@given(t_eff=st.floats(0.1, 20.0), t=st.floats(0.0, 100.0))
def test_efficiency_utility_forms(t_eff: float, t: float) -> None:
    intended = float(game.efficiency_utility(np.array([t]), np.array([t_eff]), "intended")[0])
    assert intended == pytest.approx(u_t_oracle(t, t_eff), abs=1e-12)
    paper = float(game.efficiency_utility(np.array([t]), np.array([t_eff]), "paper")[0])
    if t > t_eff:
        assert paper == 1.0  # as printed: constant 1 beyond t_eff
    else:
        assert paper == pytest.approx(1 - (t - t_eff) / t_eff)


def test_efficiency_paper_form_is_constant_in_practice() -> None:
    # a vehicle never beats t_eff = L / v_max, so the printed form is always 1
    t = np.array([2.0, 5.0, 50.0, np.inf])
    np.testing.assert_array_equal(game.efficiency_utility(t, np.full(4, 2.0), "paper"), 1.0)


def test_hv_safety_utility_both_forms() -> None:
    u = np.array([-1.0, -0.5, 0.0, 0.3, 1.0])
    for form in ("blend", "paper"):
        np.testing.assert_allclose(game.hv_safety_utility(u, np.zeros(5), form), 1.0)
        ok = u >= 0
        np.testing.assert_allclose(game.hv_safety_utility(u, np.ones(5), form)[ok], u[ok])
    # blend: F u_s + 1 - F, sign-consistent for dangerous profiles
    f = np.array([0.5])
    assert game.hv_safety_utility(np.array([-0.5]), f, "blend")[0] == pytest.approx(0.25)
    # paper as printed: (-u_s)^F for u_s < 0 (positive for a dangerous profile)
    assert game.hv_safety_utility(np.array([-0.25]), f, "paper")[0] == pytest.approx(0.5)
    assert game.hv_safety_utility(np.array([0.25]), f, "paper")[0] == pytest.approx(0.5)
    assert game.hv_safety_utility(np.array([-0.5]), np.ones(1), "paper")[0] == pytest.approx(0.5)


# --- solving the 2x2 game ---------------------------------------------------------------------

payoff = st.integers(-3, 3).map(float)
matrix = st.lists(payoff, min_size=4, max_size=4).map(lambda x: np.array(x).reshape(2, 2))


@settings(max_examples=300, deadline=None)
@given(ua=matrix, uh=matrix)
def test_solve_matches_brute_force_with_ties(ua: np.ndarray, uh: np.ndarray) -> None:
    av_y, hv_y, n_pure = game.solve(ua[None], uh[None])
    exp_av, exp_hv = solve_oracle(ua, uh)
    ne_count = sum(
        ua[m, n] >= ua[1 - m, n] and uh[m, n] >= uh[m, 1 - n] for m in (0, 1) for n in (0, 1)
    )
    assert int(n_pure[0]) == ne_count
    assert bool(av_y[0]) is exp_av
    if exp_hv is not None:
        assert bool(hv_y[0]) in exp_hv


@settings(max_examples=100, deadline=None)
@given(ua=st.lists(matrix, min_size=3, max_size=3), uh=st.lists(matrix, min_size=3, max_size=3))
def test_solve_is_per_row_in_a_batch(ua: list[np.ndarray], uh: list[np.ndarray]) -> None:
    a, h = np.stack(ua), np.stack(uh)
    av_y, hv_y, n_pure = game.solve(a, h)
    for i in range(3):
        one = game.solve(a[i : i + 1], h[i : i + 1])
        assert (av_y[i], hv_y[i], n_pure[i]) == (one[0][0], one[1][0], one[2][0])


def test_solve_selection_rule_by_hand() -> None:
    # Two pure NE (Y,N) and (N,Y) (a chicken game): the larger U_AV wins.
    ua = np.array([[0.0, 2.0], [1.0, 1.0]])  # [m, n]: m = 0 Not Yield, 1 Yield
    uh = np.array([[0.0, 1.0], [2.0, 1.0]])
    # NE: (N,Y): ua[0,1]=2 >= ua[1,1]=1, uh[0,1]=1 >= uh[0,0]=0 ; (Y,N): ua[1,0]=1 >= 0,
    # uh[1,0]=2 >= uh[1,1]=1.
    av_y, hv_y, n = game.solve(ua[None], uh[None])
    assert n[0] == 2 and not av_y[0] and hv_y[0]
    # equal U_AV: the larger U_HV decides -> (Y,N)
    ua2 = np.array([[0.0, 2.0], [2.0, 1.0]])
    av_y, hv_y, n = game.solve(ua2[None], uh[None])
    assert n[0] == 2 and av_y[0] and not hv_y[0]
    # equal U_AV and U_HV: AV Yield
    uh3 = np.array([[0.0, 2.0], [2.0, 1.0]])
    av_y, hv_y, n = game.solve(ua2[None], uh3[None])
    assert n[0] == 2 and av_y[0] and not hv_y[0]


@settings(max_examples=100, deadline=None)
@given(
    x=st.lists(st.floats(0.1, 5.0), min_size=4, max_size=4),
    flip=st.booleans(),
)
def test_mixed_equilibrium(x: list[float], flip: bool) -> None:
    # Matching pennies structure: the AV wants to match the HV, the HV to mismatch.
    a1, a2, h1, h2 = x
    ua = np.array([[a1, 0.0], [0.0, a2]])  # best response: same strategy as the HV
    uh = np.array([[0.0, h1], [h2, 0.0]])  # best response: the other strategy
    if flip:
        ua, uh = -ua, -uh  # reverses both preferences, still no pure NE
    av_y, hv_y, n = game.solve(ua[None], uh[None])
    assert n[0] == 0
    # the AV's Yield probability p makes the HV indifferent; the HV's q makes the AV so
    p = (uh[0, 0] - uh[0, 1]) / (uh[0, 0] - uh[0, 1] + uh[1, 1] - uh[1, 0])
    q = (ua[0, 0] - ua[1, 0]) / (ua[0, 0] - ua[1, 0] + ua[1, 1] - ua[0, 1])
    assert 0 < p < 1 and 0 < q < 1
    hv_indiff = p * uh[1, 1] + (1 - p) * uh[0, 1] - (p * uh[1, 0] + (1 - p) * uh[0, 0])
    assert hv_indiff == pytest.approx(0.0, abs=1e-9)
    # Away from the thresholds (p or q = 0.5 exactly is decided by the last bit):
    assume(abs(p - 0.5) > 1e-9 and abs(q - 0.5) > 1e-9)
    assert bool(av_y[0]) is bool(p >= 0.5)
    assert bool(hv_y[0]) is bool(q >= 0.5)
    # the threshold is honoured
    assert bool(game.solve(ua[None], uh[None], mixed_threshold=0.0)[0][0]) is True
    assert bool(game.solve(ua[None], uh[None], mixed_threshold=1.0)[0][0]) is False


# --- presets, utilities, Table 1 erratum, decide ----------------------------------------------


def test_preset_nosc() -> None:
    g, use_vis = game.preset(G, "nosc")
    assert g.gamma == 0.0 and g.lambda_ == 0.0 and use_vis is False
    assert dataclasses.replace(g, gamma=G.gamma, lambda_=G.lambda_) == G
    g, use_vis = game.preset(G, "sc")
    assert g == G and use_vis is True
    with pytest.raises(ValueError):
        game.preset(G, "rss")


situation = st.fixed_dictionaries(
    {
        "av_d": st.floats(2.0, 120.0),
        "hv_d": st.floats(2.0, 120.0),
        "av_v": st.floats(0.5, 19.0),
        "hv_v": st.floats(0.5, 19.0),
        "limit_kmh": st.floats(30.0, 70.0),
        "f": st.floats(0.0, 1.0),
    }
)


def _inputs(s: dict[str, float]) -> tuple[game.GameInputs, dict[str, float]]:
    vmax = s["limit_kmh"] / 3.6
    sd = dict(s)
    sd.update(av_vmax=vmax, hv_vmax=vmax + 15 / 3.6, c=3.5, av_l=4.6, hv_l=12.0)
    sd["av_v"] = min(sd["av_v"], vmax)

    def a(x: float) -> np.ndarray:
        return np.array([x])

    inp = game.GameInputs(
        av_dist=a(sd["av_d"]),
        av_speed=a(sd["av_v"]),
        hv_dist=a(sd["hv_d"]),
        hv_speed=a(sd["hv_v"]),
        av_vmax=a(vmax),
        hv_vmax=a(sd["hv_vmax"]),
        av_conflict=a(3.5),
        hv_conflict=a(3.5),
        av_length=a(4.6),
        hv_length=a(12.0),
        av_cleared=np.zeros(1, dtype=bool),
        hv_cleared=np.zeros(1, dtype=bool),
    )
    return inp, sd


@settings(max_examples=120, deadline=None)
@given(s=situation, algorithm=st.sampled_from(["sc", "nosc"]))
def test_utilities_match_the_scalar_oracle(s: dict[str, float], algorithm: str) -> None:
    g0 = from_dict({"game": {"visibility_at": "current"}}).game
    g, use_vis = game.preset(g0, algorithm)
    inp, sd = _inputs(s)
    u_av, u_hv, u_s = game.utilities(inp, g, use_vis, None, np.array([s["f"]]))
    ua, uh, us = bimatrix_oracle(sd, g, s["f"] if use_vis else 1.0)
    np.testing.assert_allclose(u_s[0], us, atol=1e-9)
    np.testing.assert_allclose(u_av[0], ua, atol=1e-9)
    np.testing.assert_allclose(u_hv[0], uh, atol=1e-9)
    # decide(): equilibrium and command (Fig. 7), away from near ties of the utilities
    # (where the last bits of the two computations may pick different equilibria)
    near_tie = np.min(np.abs(ua[0] - ua[1])) < 1e-7 or np.min(np.abs(uh[:, 0] - uh[:, 1])) < 1e-7
    assume(not near_tie)
    res = game.decide(inp, g, use_vis, None, np.array([s["f"]]))
    exp_av, exp_hv = solve_oracle(ua, uh, g.mixed_yield_threshold)
    assert bool(res.av_yields[0]) is exp_av
    if exp_hv is not None and len(exp_hv) == 1:  # the HV's strategy, where it is unique
        assert bool(res.hv_yields[0]) in exp_hv
    n_star = Y if res.hv_yields[0] else N
    u_go = us[N, n_star]
    assert res.u_go[0] == pytest.approx(u_go, abs=1e-9)
    if res.av_yields[0]:
        expected = min(-0.5, -3.0 * (1 - u_go) / 2)
    else:
        expected = 0.0 if sd["av_v"] >= sd["av_vmax"] else 1.5 * (1 + u_go) / 2
    assert res.accel_cmd[0] == pytest.approx(expected, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(s=situation, f2=st.floats(0.0, 1.0))
def test_nosc_ignores_visibility(s: dict[str, float], f2: float) -> None:
    g, use_vis = game.preset(G, "nosc")
    inp, _ = _inputs(s)
    calls: list[int] = []

    def vis_fn(a: np.ndarray, h: np.ndarray) -> np.ndarray:
        calls.append(1)
        return np.full(a.shape, f2)

    ua1, uh1, _ = game.utilities(inp, g, use_vis, vis_fn, np.array([s["f"]]))
    ua2, uh2, _ = game.utilities(inp, g, use_vis, None, np.array([f2]))
    ua3, uh3, _ = game.utilities(inp, g, True, None, np.array([1.0]))
    np.testing.assert_array_equal(ua1, ua2)
    np.testing.assert_array_equal(uh1, uh2)
    np.testing.assert_allclose(ua1, ua3, atol=1e-12)  # F = 1 in every term
    np.testing.assert_allclose(uh1, uh3, atol=1e-12)
    assert not calls


@settings(max_examples=30, deadline=None)
@given(s=situation)
def test_predicted_visibility_uses_positions_at_the_first_arrival(s: dict[str, float]) -> None:
    inp, sd = _inputs(s)
    seen: list[tuple[float, float]] = []

    def vis_fn(a: np.ndarray, h: np.ndarray) -> np.ndarray:
        # One episode: (1,) per call, or (K, 1) for K situations at once.
        seen.extend(zip(a.ravel().tolist(), h.ravel().tolist(), strict=True))
        return np.full(a.shape, 0.5)

    game.utilities(inp, G, True, vis_fn, np.array([0.9]))
    assert len(seen) == 4
    acc_av = {Y: G.av_yield_accel, N: G.av_go_accel}
    acc_hv = {Y: G.hv_yield_accel, N: G.hv_go_accel}
    expected = []
    for m in (Y, N):
        for n in (Y, N):
            ta, _ = arrival_closed(sd["av_d"], sd["av_v"], acc_av[m], 2.0, sd["av_vmax"])
            th, _ = arrival_closed(sd["hv_d"], sd["hv_v"], acc_hv[n], 2.0, sd["hv_vmax"])
            tau = min(ta, th, G.t_vis_s)
            expected.append(
                (
                    sd["av_d"] - _travel(sd["av_v"], acc_av[m], sd["av_vmax"], tau),
                    sd["hv_d"] - _travel(sd["hv_v"], acc_hv[n], sd["hv_vmax"], tau),
                )
            )
    for exp in expected:  # every profile's predicted positions were asked for
        assert any(abs(g[0] - exp[0]) < 1e-6 and abs(g[1] - exp[1]) < 1e-6 for g in seen), (
            exp,
            seen,
        )


def _travel(v: float, a: float, v_max: float, tau: float, h: float = 2.0) -> float:
    """Distance in tau s: constant a for h s within [0, v_max], then constant speed."""
    dist, t, dt = 0.0, 0.0, 1e-3
    while t < tau - 1e-12:
        step = min(dt, tau - t)
        acc = a if t < h - 1e-12 else 0.0
        if t < h < t + step:  # split at the horizon
            step = h - t
        v_new = v + acc * step
        if acc > 0:
            v_new = min(v_new, max(v, v_max))
        v_new = max(v_new, 0.0)
        dist += 0.5 * (v + v_new) * step
        v, t = v_new, t + step
    return dist


def test_table1_paper_form_repeats_u11_in_the_yield_notyield_cell() -> None:
    inp, _ = _inputs(
        {"av_d": 40.0, "hv_d": 35.0, "av_v": 10.0, "hv_v": 11.0, "limit_kmh": 50.0, "f": 0.6}
    )
    gp = dataclasses.replace(G, table1_form="paper", visibility_at="current")
    gc = dataclasses.replace(G, visibility_at="current")
    ua_p, uh_p, _ = game.utilities(inp, gp, True, None, np.array([0.6]))
    ua_c, uh_c, _ = game.utilities(inp, gc, True, None, np.array([0.6]))
    assert ua_p[0, Y, N] == ua_p[0, Y, Y] and uh_p[0, Y, N] == uh_p[0, Y, Y]
    # corrected: the cell is U_10 (different here), the other cells are untouched
    assert ua_c[0, Y, N] != ua_c[0, Y, Y]
    for m, n in ((Y, Y), (N, Y), (N, N)):
        assert ua_p[0, m, n] == ua_c[0, m, n] and uh_p[0, m, n] == uh_c[0, m, n]


def test_cleared_vehicle_gives_full_safety() -> None:
    inp, _ = _inputs(
        {"av_d": 5.0, "hv_d": 5.0, "av_v": 10.0, "hv_v": 10.0, "limit_kmh": 50.0, "f": 1.0}
    )
    inp = dataclasses.replace(inp, hv_cleared=np.ones(1, dtype=bool))
    _, _, u_s = game.utilities(inp, G, True, None, np.ones(1))
    np.testing.assert_array_equal(u_s, 1.0)


def test_stopped_av_goes_once_the_other_vehicle_has_cleared() -> None:
    # A stopped AV 7 m from the area: u_t = -1 under both strategies; once the HV has
    # cleared, u_s = 1 everywhere and the game must not keep the AV waiting (a deadlock).
    one = np.ones(1)
    inp = game.GameInputs(
        av_dist=7.0 * one,
        av_speed=0.0 * one,
        hv_dist=-20.0 * one,
        hv_speed=5.0 * one,
        av_vmax=13.9 * one,
        hv_vmax=18.0 * one,
        av_conflict=3.5 * one,
        hv_conflict=3.5 * one,
        av_length=4.6 * one,
        hv_length=12.0 * one,
        av_cleared=np.zeros(1, dtype=bool),
        hv_cleared=np.ones(1, dtype=bool),
    )
    res = game.decide(inp, GameParams(), use_visibility=False)
    assert not res.av_yields[0] and res.accel_cmd[0] > 0
    # The same situation with the HV still inside the area: the AV waits.
    inside = dataclasses.replace(inp, hv_dist=-2.0 * one, hv_cleared=np.zeros(1, dtype=bool))
    assert game.decide(inside, GameParams(), use_visibility=False).av_yields[0]


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 30),
    seed=st.integers(0, 2**31 - 1),
    form=st.sampled_from(["corrected", "paper"]),
)
def test_settled_command_is_the_game_decision_once_a_vehicle_cleared(
    n: int, seed: int, form: str
) -> None:
    """The rollout skips the game for episodes where a vehicle has cleared the area; the
    command it uses instead must be exactly what the game decides there."""
    rng = np.random.default_rng(seed)
    vmax = rng.uniform(5.0, 20.0, n)
    av_cleared = rng.random(n) < 0.5
    inp = game.GameInputs(
        av_dist=rng.uniform(-20.0, 80.0, n),
        av_speed=np.where(rng.random(n) < 0.2, vmax, rng.uniform(0.0, 1.1, n) * vmax),
        hv_dist=rng.uniform(-20.0, 80.0, n),
        hv_speed=rng.uniform(0.0, 22.0, n),
        av_vmax=vmax,
        hv_vmax=vmax + 15 / 3.6,
        av_conflict=np.full(n, 3.5),
        hv_conflict=np.full(n, 3.5),
        av_length=np.full(n, 4.6),
        hv_length=np.full(n, 12.0),
        av_cleared=av_cleared,
        hv_cleared=~av_cleared,
    )
    g = dataclasses.replace(GameParams(), table1_form=form)
    for use_vis in (False, True):
        res = game.decide(inp, g, use_vis, lambda a, h: np.full(a.shape, 0.4), None)
        assert not res.av_yields.any()
        np.testing.assert_array_equal(
            res.accel_cmd, game.settled_command(inp.av_speed, inp.av_vmax, g)
        )
