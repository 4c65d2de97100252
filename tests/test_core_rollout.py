"""The rollout loop and AV dynamics (scpipeline.core.rollout / dynamics), docs/model.md
sections 5, 7 and 8."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
from _shared import arrays
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from scpipeline.contract import vocabulary
from scpipeline.core import deciders, dynamics, metrics, protocol, scenario, types
from scpipeline.core import rollout as ro
from scpipeline.core.params import AVParams, Params, from_dict

#: Rollouts are slow to shrink: report the failing example as generated.
NO_SHRINK = (Phase.explicit, Phase.reuse, Phase.generate)

P_FAST = from_dict({"scenario": {"post_end_s": 1.0}})
P_DEFAULT = Params()

ARRAYS = ("av_s", "av_v", "av_a", "av_cmd", "hv_s", "hv_v", "hv_a", "decision", "aeb")
MARKERS = ("k_switch", "k_end", "k_done", "ended", "log_exhausted")


def _truck(hv_mode: str, seeds: list[int] | None = None) -> types.TruckSource:
    if hv_mode == "reactive":
        return types.ReactiveTruck(seeds=None if seeds is None else np.array(seeds))
    assert hv_mode == "constant"
    return types.ConstantTruck()


def _run(
    speeds: list[float],
    limit: float,
    algorithm: str,
    hv_mode: str,
    params: Params = P_FAST,
    seeds: list[int] | None = None,
    record_decisions: bool = False,
) -> tuple[types.Rollout, object, types.Start]:
    crossing, start = scenario.paper_start(np.array(speeds), limit, params)
    r = ro.rollout(
        crossing,
        start,
        av=types.Decide(algorithm),
        hv=_truck(hv_mode, seeds),
        params=params,
        options=types.Options(record_decisions=record_decisions),
    )
    return r, crossing, start


def _episode(r: types.Rollout, i: int, name: str) -> np.ndarray:
    return getattr(r, name)[i, : r.k_done[i] + 1]


speeds_st = st.lists(st.floats(10.0, 75.0), min_size=1, max_size=3)
limit_st = st.sampled_from([30.0, 40.0, 50.0, 60.0, 70.0])
alg_st = st.sampled_from(["sc", "nosc", "rss"])
mode_st = st.sampled_from(["constant", "reactive"])


# --- dynamics unit tests ----------------------------------------------------------------------


def test_av_step_first_order_lag_and_bounds() -> None:
    av = AVParams()
    gain = 1 - math.exp(-0.02 / 0.2)
    a, v = dynamics.av_step(np.array([10.0]), np.array([0.0]), np.array([1.0]), 0.02, av)
    assert a[0] == pytest.approx(gain) and v[0] == pytest.approx(10.0 + gain * 0.02)
    # a command beyond the bounds is reached only up to the bound
    a = np.zeros(1)
    v = np.array([30.0])
    for _ in range(200):
        a, v = dynamics.av_step(v, a, np.array([-20.0]), 0.02, av)
        assert a[0] >= -5.0 and v[0] >= 0
    a = np.zeros(1)
    v = np.array([1.0])
    for _ in range(200):
        a, v = dynamics.av_step(v, a, np.array([20.0]), 0.02, av)
        assert a[0] <= 3.5
    assert a[0] == pytest.approx(3.5)
    # no reversing: braking at standstill leaves v = 0 and a >= 0
    a, v = dynamics.av_step(np.array([0.01]), np.array([-5.0]), np.array([-5.0]), 0.02, av)
    assert v[0] == 0.0 and a[0] >= 0.0


def test_aeb_trigger_rule() -> None:
    aeb = P_DEFAULT.aeb
    # t_av = 1.9, t_hv = 2.5: min <= 2 and |diff| = 0.6 < 0.83 -> engage
    assert dynamics.aeb_trigger(
        np.array([19.0]), np.array([10.0]), np.array([25.0]), np.array([10.0]), aeb
    )[0]
    # |diff| = 0.9 -> no
    assert not dynamics.aeb_trigger(
        np.array([19.0]), np.array([10.0]), np.array([28.0]), np.array([10.0]), aeb
    )[0]
    # min > 2 -> no
    assert not dynamics.aeb_trigger(
        np.array([21.0]), np.array([10.0]), np.array([22.0]), np.array([10.0]), aeb
    )[0]
    # a stopped vehicle has t = inf: no engagement
    assert not dynamics.aeb_trigger(
        np.array([10.0]), np.array([0.0]), np.array([15.0]), np.array([10.0]), aeb
    )[0]
    np.testing.assert_array_equal(dynamics.aeb_command(np.array([3.0, 0.0]), aeb), [-5.0, 0.0])


# --- rollout properties -----------------------------------------------------------------------


def _aeb_oracle(av_d: float, av_v: float, hv_d: float, hv_v: float) -> bool:
    def t(d: float, v: float) -> float:
        if d <= 0:
            return 0.0
        return d / v if v > 0 else math.inf

    ta, th = t(av_d, av_v), t(hv_d, hv_v)
    if math.isinf(ta) and math.isinf(th):
        return False
    return min(ta, th) <= 2.0 and abs(ta - th) < 0.83


def _check_protocol(r: types.Rollout, crossing: object, start: types.Start, limit: float) -> None:
    post = round(P_FAST.scenario.post_end_s / 0.02)
    for i in range(start.n):
        kd = r.k_done[i]
        av_s, av_v, av_a = (_episode(r, i, x) for x in ("av_s", "av_v", "av_a"))
        hv_s, hv_v = _episode(r, i, "hv_s"), _episode(r, i, "hv_v")
        cmd, dec, aeb = (_episode(r, i, x) for x in ("av_cmd", "decision", "aeb"))
        assert r.valid[i].sum() == kd + 1
        # speeds never negative, actual accelerations and commands within [-5, 3.5]
        assert (av_v >= 0).all() and (hv_v >= 0).all()
        assert (av_a >= -5.0 - 1e-12).all() and (av_a <= 3.5 + 1e-12).all()
        assert (cmd >= -5.0 - 1e-12).all() and (cmd <= 3.5 + 1e-12).all()
        # kinematics: s += v dt with the new speed
        np.testing.assert_allclose(np.diff(av_s), av_v[1:] * 0.02, rtol=0, atol=1e-9)
        # switch-on at the first step with L_HV <= 100
        l_hv = crossing.hv_entry_s[i] - hv_s  # type: ignore[attr-defined]
        l_av = crossing.av_entry_s[i] - av_s  # type: ignore[attr-defined]
        ks = int(np.argmax(l_hv <= 100.0))
        assert l_hv[ks] <= 100.0 and (l_hv[:ks] > 100.0).all()
        assert r.k_switch[i] == ks
        # before switch-on the AV holds its speed and no decision is shown
        assert (av_v[: ks + 1] == start.av_v[i]).all()
        assert (cmd[:ks] == 0.0).all() and (dec[:ks] == vocabulary.DEC_NONE).all()
        # decisions only every 5 steps after switch-on
        steps = np.arange(kd + 1)
        dec_steps = r.dec_step[i, : kd + 1]
        # (the last recorded step is the final state: nothing is decided there)
        expected = (steps >= ks) & ((steps - ks) % 5 == 0)
        np.testing.assert_array_equal(dec_steps[:kd], expected[:kd])
        assert not dec_steps[kd] or expected[kd]
        # inside the conflict area the AV does not brake, AEB excepted (av.commit_inside)
        av_clear_at = crossing.av_exit_s[i] + crossing.av_length[i]  # type: ignore[attr-defined]
        inside = (l_av <= 0) & (av_s < av_clear_at)
        assert (cmd[inside & ~aeb] >= 0.0).all()
        # elsewhere the command is held between decision steps
        for k in range(ks + 1, kd + 1):
            outside = not inside[k] and not inside[k - 1]
            if not dec_steps[k] and not aeb[k] and not aeb[k - 1] and outside:
                assert cmd[k] == cmd[k - 1] and dec[k] == dec[k - 1]
        # the end: first step a vehicle reaches the conflict area, then 6 s (here 1 s) more
        reached = (l_av <= 0) | (l_hv <= 0)
        assert reached.any()
        ke = int(np.argmax(reached))
        assert r.ended[i] and r.k_end[i] == ke
        assert kd == ke + post
        _check_aeb(r, crossing, i)


def _check_aeb(r: types.Rollout, crossing: object, i: int) -> int | None:
    """AEB engages at the first step of the interaction at which its rule holds, then
    commands -5 (0 once stopped) and shows DEC_AEB until the end, and is off otherwise.
    Returns that step (None: the rule never held)."""
    # (an interaction that never ends keeps AEB on to the last step)
    ks = int(r.k_switch[i])
    ke = int(r.k_end[i]) if r.ended[i] else int(r.k_done[i]) + 1
    av_s, av_v, hv_s, hv_v = (_episode(r, i, x) for x in ("av_s", "av_v", "hv_s", "hv_v"))
    cmd, dec, aeb = (_episode(r, i, x) for x in ("av_cmd", "decision", "aeb"))
    l_av = crossing.av_entry_s[i] - av_s  # type: ignore[attr-defined]
    l_hv = crossing.hv_entry_s[i] - hv_s  # type: ignore[attr-defined]
    trig = [_aeb_oracle(l_av[k], av_v[k], l_hv[k], hv_v[k]) for k in range(ks, ke)]
    assert not aeb[ke:].any()
    if not any(trig):
        assert not aeb.any()
        return None
    k0 = ks + trig.index(True)
    assert not aeb[:k0].any()
    assert aeb[k0:ke].all()
    expected = np.where(av_v[k0:ke] > 0, -5.0, 0.0)
    np.testing.assert_array_equal(cmd[k0:ke], expected)
    assert (dec[k0:ke] == vocabulary.DEC_AEB).all()
    return k0


@settings(max_examples=10, deadline=None, phases=NO_SHRINK)
@given(speeds=speeds_st, limit=limit_st, algorithm=alg_st, hv_mode=mode_st)
def test_protocol_properties(
    speeds: list[float], limit: float, algorithm: str, hv_mode: str
) -> None:
    r, crossing, start = _run(speeds, limit, algorithm, hv_mode, record_decisions=True)
    _check_protocol(r, crossing, start, limit)


@settings(max_examples=10, deadline=None, phases=NO_SHRINK)
@given(
    v=st.floats(3.0, 20.0),
    t_hv=st.floats(0.8, 1.9),
    gap=st.floats(-0.75, 0.75),
    algorithm=alg_st,
    hv_mode=mode_st,
)
def test_aeb_engages_when_its_rule_holds_and_holds_until_the_end(
    v: float, t_hv: float, gap: float, algorithm: str, hv_mode: str
) -> None:
    """Both vehicles switched on and close to the area with arrival times ``gap`` apart
    (|gap| < 0.83 s, the first within 2 s): the AEB rule holds at step 0, whatever the
    decider and the truck do next."""
    crossing, start = scenario.paper_start(np.array([v * 3.6]), 50.0, P_FAST)
    t_av = t_hv + gap
    start = types.Start(
        **{
            **start.__dict__,
            "av_s": crossing.av_entry_s - v * t_av,
            "hv_s": crossing.hv_entry_s - v * t_hv,
            "switched_on": np.ones(1, dtype=bool),
        }
    )
    r = ro.rollout(crossing, start, av=types.Decide(algorithm), hv=_truck(hv_mode), params=P_FAST)
    assert r.k_switch[0] == 0
    assert _check_aeb(r, crossing, 0) == 0


@settings(max_examples=5, deadline=None, phases=NO_SHRINK)
@given(
    speeds=st.lists(st.floats(10.0, 75.0), min_size=2, max_size=3),
    limit=limit_st,
    algorithm=alg_st,
    hv_mode=mode_st,
    seed0=st.integers(0, 2**31),
)
def test_batch_of_n_equals_n_batches_of_one(
    speeds: list[float], limit: float, algorithm: str, hv_mode: str, seed0: int
) -> None:
    seeds = [seed0 + 7 * i for i in range(len(speeds))]
    rb, cb, sb = _run(speeds, limit, algorithm, hv_mode, seeds=seeds)
    ob = metrics.compute(rb, cb, P_FAST, sb.speed_limit_kmh)
    for i, v in enumerate(speeds):
        r1, c1, s1 = _run([v], limit, algorithm, hv_mode, seeds=[seeds[i]])
        o1 = metrics.compute(r1, c1, P_FAST, s1.speed_limit_kmh)
        for name in MARKERS:
            assert getattr(rb, name)[i] == getattr(r1, name)[0], name
        for name in ARRAYS:
            np.testing.assert_array_equal(_episode(rb, i, name), _episode(r1, 0, name), name)
        for name in ob.values:
            a, b = ob.values[name][i], o1.values[name][0]
            assert ob.valid[name][i] == o1.valid[name][0], name
            assert a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b)), name
        assert ob.speed_bin[i] == o1.speed_bin[0]


def test_f_mean_is_bit_identical_in_any_batch() -> None:
    rb, cb, sb = _run([20.0, 60.0], 40.0, "sc", "constant")
    ob = metrics.compute(rb, cb, P_FAST, sb.speed_limit_kmh)
    r1, c1, s1 = _run([60.0], 40.0, "sc", "constant")
    o1 = metrics.compute(r1, c1, P_FAST, s1.speed_limit_kmh)
    for name in ARRAYS:  # the episode itself is bit-identical ...
        np.testing.assert_array_equal(_episode(rb, 1, name), _episode(r1, 0, name))
    assert ob.values["f_mean"][1] == o1.values["f_mean"][0]  # ... and so is its f_mean


def test_same_seed_same_result_different_seed_different_trajectory() -> None:
    r1, _, _ = _run([40.0, 55.0], 50.0, "sc", "reactive", seeds=[11, 12])
    r2, _, _ = _run([40.0, 55.0], 50.0, "sc", "reactive", seeds=[11, 12])
    r3, _, _ = _run([40.0, 55.0], 50.0, "sc", "reactive", seeds=[13, 14])
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(r1, name), getattr(r2, name))
    np.testing.assert_array_equal(r1.hv_t_aware, r2.hv_t_aware, strict=False)
    n = min(r1.k_done[0], r3.k_done[0])
    assert not np.array_equal(r1.hv_a[0, :n], r3.hv_a[0, :n])


def test_episode_runs_six_seconds_after_the_end() -> None:
    r, crossing, _ = _run([45.0], 50.0, "sc", "constant", params=P_DEFAULT)
    assert r.ended[0]
    assert r.k_done[0] - r.k_end[0] == 300
    assert r.n_steps == r.k_done[0] + 1
    ke = r.k_end[0]
    l_av = crossing.av_entry_s[0] - r.av_s[0]
    l_hv = crossing.hv_entry_s[0] - r.hv_s[0]
    assert min(l_av[ke], l_hv[ke]) <= 0 < min(l_av[ke - 1], l_hv[ke - 1])


def test_constant_hv_holds_its_speed() -> None:
    r, _, start = _run([33.0], 50.0, "rss", "constant")
    np.testing.assert_array_equal(r.hv_v[0], start.hv_v[0])
    np.testing.assert_allclose(np.diff(r.hv_s[0]), start.hv_v[0] * 0.02, atol=1e-9)


def _trajectory(r: types.Rollout, who: str) -> types.Trajectory:
    return types.Trajectory(
        s=getattr(r, f"{who}_s").copy(),
        v=getattr(r, f"{who}_v").copy(),
        a=getattr(r, f"{who}_a").copy(),
        valid=r.valid.copy(),
    )


def test_log_algorithm_reproduces_the_given_av_trajectory() -> None:
    crossing, start = scenario.paper_start(np.array([30.0, 50.0]), 50.0, P_FAST)
    n_t = 800
    t = np.arange(n_t) * 0.02
    # an arbitrary (not self-consistent) trajectory: the log is followed as given
    v = start.av_v[:, None] * (1 + 0.2 * np.sin(t)[None, :])
    s = start.av_s[:, None] + np.cumsum(v, axis=1) * 0.02 - v[:, :1] * 0.02
    a = np.gradient(v, 0.02, axis=1)
    log = types.Trajectory(s=s, v=v, a=a, valid=np.ones((2, n_t), dtype=bool))
    start = types.Start(**{**start.__dict__, "av_s": s[:, 0], "av_v": v[:, 0], "av_a": a[:, 0]})
    r = ro.rollout(
        crossing, start, av=types.FollowLog(log), hv=types.ConstantTruck(), params=P_FAST
    )
    for i in range(2):
        kd = r.k_done[i]
        np.testing.assert_array_equal(r.av_s[i, : kd + 1], s[i, : kd + 1])
        np.testing.assert_array_equal(r.av_v[i, : kd + 1], v[i, : kd + 1])
        np.testing.assert_array_equal(r.av_a[i, : kd + 1], a[i, : kd + 1])


def test_log_algorithm_replays_a_game_rollout_exactly() -> None:
    r, crossing, start = _run([25.0, 48.0, 66.0], 50.0, "sc", "constant")
    r2 = ro.rollout(
        crossing,
        start,
        av=types.FollowLog(_trajectory(r, "av")),
        hv=types.ConstantTruck(),
        params=P_FAST,
    )
    for name in ("av_s", "av_v", "av_a", "hv_s", "hv_v"):
        for i in range(3):
            np.testing.assert_array_equal(_episode(r2, i, name), _episode(r, i, name))
    np.testing.assert_array_equal(r2.k_end, r.k_end)


def test_hv_log_mode_follows_the_given_trajectory() -> None:
    crossing, start = scenario.paper_start(np.array([40.0, 60.0]), 50.0, P_FAST)
    n_t = 1500
    t = np.arange(n_t) * 0.02
    # the truck brakes gently then accelerates: v = v0 (1 - 0.3 sin(t/4)), never negative
    v = start.hv_v[:, None] * (1 - 0.3 * np.sin(t / 4)[None, :])
    s = start.hv_s[:, None] + np.concatenate(
        [np.zeros((2, 1)), np.cumsum(v[:, 1:], axis=1) * 0.02], axis=1
    )
    a = np.gradient(v, 0.02, axis=1)
    log = types.Trajectory(s=s, v=v, a=a, valid=np.ones((2, n_t), dtype=bool))
    start = types.Start(**{**start.__dict__, "hv_a": a[:, 0]})
    for alg in ("sc", "rss"):
        r = ro.rollout(crossing, start, av=types.Decide(alg), hv=types.LogTruck(log), params=P_FAST)
        for i in range(2):
            kd = r.k_done[i]
            assert r.ended[i] and not r.log_exhausted[i]
            np.testing.assert_array_equal(r.hv_s[i, : kd + 1], s[i, : kd + 1])
            np.testing.assert_array_equal(r.hv_v[i, : kd + 1], v[i, : kd + 1])
            np.testing.assert_array_equal(r.hv_a[i, : kd + 1], a[i, : kd + 1])


def test_hv_log_shorter_than_the_episode_is_exhausted() -> None:
    crossing, start = scenario.paper_start(np.array([40.0]), 50.0, P_FAST)
    n_t = 200  # 4 s: nobody reaches the area
    t = np.arange(n_t) * 0.02
    v = np.full((1, n_t), start.hv_v[0])
    s = start.hv_s[:, None] + v * t[None, :]
    valid = np.ones((1, n_t), dtype=bool)
    valid[:, 150:] = False
    log = types.Trajectory(s=s, v=v, a=np.zeros((1, n_t)), valid=valid)
    r = ro.rollout(crossing, start, av=types.Decide("sc"), hv=types.LogTruck(log), params=P_FAST)
    assert r.log_exhausted[0] and not r.ended[0]
    assert r.k_done[0] < 150


@settings(max_examples=5, deadline=None, phases=NO_SHRINK)
@given(speeds=speeds_st, limit=limit_st, algorithm=alg_st, seed0=st.integers(0, 2**31))
def test_replaying_the_reactive_hv_reproduces_the_av(
    speeds: list[float], limit: float, algorithm: str, seed0: int
) -> None:
    seeds = [seed0 + i for i in range(len(speeds))]
    r, crossing, start = _run(speeds, limit, algorithm, "reactive", seeds=seeds)
    r2 = ro.rollout(
        crossing,
        start,
        av=types.Decide(algorithm),
        hv=types.LogTruck(_trajectory(r, "hv")),
        params=P_FAST,
    )
    for i in range(len(speeds)):
        for name in MARKERS[:4]:
            assert getattr(r2, name)[i] == getattr(r, name)[i], name
        for name in ARRAYS:
            np.testing.assert_array_equal(_episode(r2, i, name), _episode(r, i, name), name)


def test_unknown_algorithms_and_sources_are_refused() -> None:
    crossing, start = scenario.paper_start(np.array([40.0]), 50.0, P_FAST)
    for name in ("x", "log"):  # a log is followed (FollowLog), not decided
        with pytest.raises(ValueError, match="unknown algorithm"):
            types.Decide(name)
    with pytest.raises(TypeError, match="truck source"):
        ro.rollout(crossing, start, av=types.Decide("sc"), hv="reactive", params=P_FAST)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="AV policy"):
        ro.rollout(crossing, start, av="sc", hv=types.ConstantTruck(), params=P_FAST)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="record_decisions needs record"):
        types.Options(record=False, record_decisions=True)
    # Every algorithm of the vocabulary has its decider.
    assert set(deciders.DECIDERS) == set(vocabulary.ALGORITHMS)


def test_reactive_driver_never_notices_a_hidden_av() -> None:
    # A far AV that is always in view is noticed; with xi tiny F ~ 0 and it is (almost) never.
    r, _, _ = _run([40.0], 50.0, "sc", "reactive", seeds=[3])
    assert np.isfinite(r.hv_t_aware[0])
    p = from_dict({"scenario": {"post_end_s": 1.0}, "visibility": {"xi": 1e-12}})
    r2, _, _ = _run([40.0], 50.0, "sc", "reactive", params=p, seeds=[3])
    assert np.isnan(r2.hv_t_aware[0])


def test_every_declared_column_is_recorded_with_its_dtype_and_shape() -> None:
    """The recorded columns are StepColumns' fields and the Rollout's ``dec_*`` fields: a
    rollout returns each with its declared dtype and shape, (B, 0) when outcomes only."""
    names = {f.name for f in dataclasses.fields(types.StepColumns)}
    assert set(types.STEP_COLUMNS) == names and set(ARRAYS) == names
    assert set(types.DECISION_COLUMNS) == {"dec_step", "dec_u_av", "dec_u_hv", "dec_rule", "dec_f"}
    crossing, start = scenario.paper_start(np.array([30.0, 60.0]), 50.0, P_FAST)
    av, hv = types.Decide("sc"), types.ReactiveTruck()
    opts = types.Options(record_decisions=True)
    r = ro.rollout(crossing, start, av=av, hv=hv, params=P_FAST, options=opts)
    for name, col in {**types.STEP_COLUMNS, **types.DECISION_COLUMNS}.items():
        a = getattr(r, name)
        assert a.dtype == col.dtype and a.shape == (2, r.n_steps, *col.shape), name
    # Nothing decided at a step: the decision records hold their absent values there.
    assert r.dec_rule is not None and (r.dec_rule[~r.dec_step] == -1).all()
    opts = types.Options(record=False)
    r = ro.rollout(crossing, start, av=av, hv=hv, params=P_FAST, options=opts)
    for name, col in types.STEP_COLUMNS.items():
        assert getattr(r, name).dtype == col.dtype and getattr(r, name).shape == (2, 0), name
    assert r.dec_u_av is None and r.dec_step.shape == (2, 0)


def test_trajectory_take_keeps_each_episodes_rows() -> None:
    n_t = 4
    s = np.arange(3 * n_t, dtype=float).reshape(3, n_t)
    log = types.Trajectory(s=s, v=s + 100.0, a=-s, valid=s % 2 == 0)
    idx = np.array([2, 0])
    got = log.take(idx)
    for name in ("s", "v", "a", "valid"):
        np.testing.assert_array_equal(getattr(got, name), getattr(log, name)[idx])
    assert log.take(slice(1, 2)).s.tolist() == [s[1].tolist()]


@pytest.mark.parametrize("algorithm,hv_mode", [("sc", "reactive"), ("rss", "constant")])
def test_a_protocol_step_leaves_its_state_as_it_was(algorithm: str, hv_mode: str) -> None:
    """protocol.step returns a new state and changes nothing of the one it is given (done
    episodes included), so that stepping the same state twice gives the same state."""
    crossing, start = scenario.paper_start(np.array([20.0, 45.0, 70.0]), 50.0, P_FAST)
    config = protocol.Config.of(P_FAST, types.Decide(algorithm), _truck(hv_mode))
    state = ro.initial_state(crossing, start, config)
    k = 0
    while not state.done.all():
        before = copy.deepcopy(arrays(state))
        new = protocol.step(state, k, config)
        for name, a in arrays(state).items():
            np.testing.assert_array_equal(a, before[name], err_msg=name)
        again = arrays(protocol.step(state, k, config))
        for name, a in arrays(new).items():
            np.testing.assert_array_equal(a, again[name], err_msg=name)
        state, k = new, k + 1
    assert 0 < state.k_done.min() < state.k_done.max()  # some steps with done episodes
