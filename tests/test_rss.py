"""The RSS baseline (scpipeline.core.rss) against docs/model.md section 6 and hand-built cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scpipeline.contract.vocabulary import DEC_YIELD
from scpipeline.core import rollout, rss, scenario, types
from scpipeline.core.params import RSSParams, from_dict

P = RSSParams()


def _one(**kw: float | str) -> rss.RSSCheck:
    return rss.check(
        np.array([kw["av_dist"]]),
        np.array([kw["av_speed"]]),
        np.array([kw["hv_dist"]]),
        np.array([kw["hv_speed"]]),
        str(kw.get("priority", "av")),
    )


# --- docs/model.md check values ----------------------------------------------------------------


def test_stated_braking_distances_at_25_mps() -> None:
    s_hv = rss.stated_braking_distance(25.0, P.rho_hv, P.a_hv, P.b_hv)
    s_av = rss.stated_braking_distance(25.0, P.rho_av, P.a_av, P.b_av)
    assert float(s_hv) == pytest.approx(164.5, abs=0.05)
    assert float(s_av) == pytest.approx(132.2, abs=0.05)
    # The same numbers come out of check().
    res = rss.check([100.0], [25.0], [100.0], [25.0])
    assert res.braking_distance_hv[0] == pytest.approx(164.5, abs=0.05)
    assert res.braking_distance_av[0] == pytest.approx(132.2, abs=0.05)


def test_truck_at_rest_within_10_06_m_keeps_the_av_stopped() -> None:
    av_dist, av_speed = 5.0, 0.0

    def safe(hv_dist: float) -> bool:
        return bool(rss.check([av_dist], [av_speed], [hv_dist], [0.0]).is_safe[0])

    lo, hi = 0.5, 30.0
    assert not safe(lo) and safe(hi)
    while hi - lo > 1e-4:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if safe(mid) else (mid, hi)
    assert hi == pytest.approx(10.06, abs=0.01)

    # Just inside the threshold: dangerous, and with no safe history the AV brakes ...
    mem, res, must_brake = rss.step(rss.initial_memory(1), [av_dist], [av_speed], [9.9], [0.0], P)
    assert res.rule[0] == "Dangerous"
    assert must_brake[0]
    # ... which, standing still, means holding 0 (stay stopped).
    assert rss.decide(must_brake, [av_speed], [13.9], P)[0] == 0.0
    # Just outside: the truck can stop, the AV may go.
    _, res, must_brake = rss.step(mem, [av_dist], [av_speed], [10.2], [0.0], P)
    assert res.rule[0] == "NonPrioAbleToBreak"
    assert not must_brake[0]
    assert rss.decide(must_brake, [av_speed], [13.9], P)[0] == P.go_accel


# --- each rule fires where expected ----------------------------------------------------------


@pytest.mark.parametrize(
    ("av_dist", "av_speed", "hv_dist", "hv_speed", "priority", "expected"),
    [
        (50.0, 10.0, 11.0, 0.0, "av", "NonPrioAbleToBreak"),  # truck can stop (10.06 m)
        (50.0, 10.0, 9.0, 0.0, "av", "SafeLongitudinalDistance"),  # truck ahead, far enough
        (2.0, 20.0, 30.0, 20.0, "av", "NoTimeOverlap"),  # AV clears before the truck arrives
        (30.0, 15.0, 30.0, 15.0, "av", "Dangerous"),
        (-9.0, 10.0, 5.0, 10.0, "av", "NotChecked"),  # AV cleared: -9 + 3.5 + 4.6 < 0
        (10.0, 5.0, -28.0, 10.0, "av", "NotChecked"),  # truck cleared
        (40.0, 10.0, 20.0, 20.0, "hv", "NonPrioAbleToBreak"),  # AV (no prio) can stop: 23 m
        (20.0, 10.0, 20.0, 20.0, "hv", "Dangerous"),
        (20.0, 10.0, 60.0, 10.0, "same", "NonPrioAbleToBreak"),  # the truck can stop
        (40.0, 10.0, 20.0, 20.0, "same", "NonPrioAbleToBreak"),  # the AV can stop
        (20.0, 10.0, 20.0, 20.0, "same", "Dangerous"),  # neither can stop
    ],
)
def test_rules_on_hand_built_situations(
    av_dist: float, av_speed: float, hv_dist: float, hv_speed: float, priority: str, expected: str
) -> None:
    res = _one(
        av_dist=av_dist, av_speed=av_speed, hv_dist=hv_dist, hv_speed=hv_speed, priority=priority
    )
    assert res.rule[0] == expected
    assert res.rule_code[0] == rss.RULE_NAMES.index(expected)
    assert bool(res.is_safe[0]) == (expected != "Dangerous")


def test_rule_codes_and_names() -> None:
    assert rss.NON_PRIO_ABLE_TO_BREAK == 0 and rss.RULE_NAMES[0] == "NonPrioAbleToBreak"
    assert rss.SAFE_LONGITUDINAL_DISTANCE == 1
    assert rss.RULE_NAMES[1] == "SafeLongitudinalDistance"
    assert rss.NO_TIME_OVERLAP == 2 and rss.RULE_NAMES[2] == "NoTimeOverlap"
    assert rss.DANGEROUS == 3 and rss.RULE_NAMES[3] == "Dangerous"
    assert rss.NOT_CHECKED == 4 and rss.RULE_NAMES[4] == "NotChecked"


def test_derived_quantities() -> None:
    res = rss.check([-2.0, 40.0], [5.0, 10.0], [20.0, 0.0], [10.0, 3.0])
    np.testing.assert_allclose(res.d_enter_av, [0.0, 40.0])
    np.testing.assert_allclose(res.d_leave_av, [-2.0 + 3.5 + 4.6, 40.0 + 8.1])
    np.testing.assert_allclose(res.d_enter_hv, [20.0, 0.0])
    np.testing.assert_allclose(res.d_leave_hv, [35.5, 15.5])
    assert res.t_reach_av[0] == 0.0 and res.t_reach_hv[1] == 0.0
    # AV inside, 2 m past the entry: its back (2.6) is nearer the entry than the truck's front.
    assert res.av_in_front[0] and not res.hv_in_front[0]
    assert res.hv_in_front[1] and not res.av_in_front[1]
    assert res.gap[0] == pytest.approx(20.0 - 2.6)


def test_tolerance_at_the_bound() -> None:
    s = float(rss.stated_braking_distance(10.0, P.rho_hv, P.a_hv, P.b_hv))
    near = _one(av_dist=30.0, av_speed=15.0, hv_dist=s + 0.0005, hv_speed=10.0)
    far = _one(av_dist=30.0, av_speed=15.0, hv_dist=s + 0.0015, hv_speed=10.0)
    assert near.rule[0] != "NonPrioAbleToBreak"
    assert far.rule[0] == "NonPrioAbleToBreak"
    # A zero tolerance moves the bound to s itself.
    exact = rss.check([30.0], [15.0], [s + 0.0005], [10.0], "av", RSSParams(tolerance_m=0.0))
    assert exact.rule[0] == "NonPrioAbleToBreak"


def test_per_vehicle_conflict_length_and_lengths() -> None:
    # With a longer conflict extent the AV needs longer to clear: NoTimeOverlap is lost.
    base = rss.check([2.0], [20.0], [30.0], [20.0])
    longer = rss.check([2.0], [20.0], [30.0], [20.0], av_conflict_length=np.array([30.0]))
    assert base.rule[0] == "NoTimeOverlap"
    assert longer.rule[0] == "Dangerous"
    assert longer.d_leave_av[0] == pytest.approx(2.0 + 30.0 + 4.6)
    short_truck = rss.check([-1.0], [5.0], [-5.0], [5.0], hv_length=1.0)
    assert short_truck.rule[0] == "NotChecked"  # -5 + 3.5 + 1 < 0


def test_priority_must_be_known() -> None:
    with pytest.raises(ValueError, match="priority"):
        rss.check([1.0], [1.0], [1.0], [1.0], "left")


# --- time functions --------------------------------------------------------------------------


def test_time_to_reach() -> None:
    # Within rho: d = v t + a t^2 / 2.
    t = rss.time_to_reach(np.array([5.0]), np.array([10.0]), 0.5, 0.0, 3.0)
    assert t[0] == pytest.approx(0.5)
    t = rss.time_to_reach(np.array([2.0]), np.array([0.0]), 2.0, 1.0, 3.0)
    assert t[0] == pytest.approx(2.0)
    # After rho: brake with b from v + a rho.
    t = rss.time_to_reach(np.array([20.0]), np.array([10.0]), 1.0, 0.0, 2.0)
    assert t[0] == pytest.approx(1.0 + (10.0 - np.sqrt(100.0 - 40.0)) / 2.0)
    # Stops first (stopping distance 10 + 25 = 35 < 40), at rest without acceleration, inside.
    t = rss.time_to_reach(np.array([40.0, 1.0, 0.0]), np.array([10.0, 0.0, 3.0]), 1.0, 0.0, 2.0)
    assert np.isinf(t[0]) and np.isinf(t[1]) and t[2] == 0.0
    # Stopping within 1 mm of the bound (either side) counts as stopping first (ad-physics'
    # strict >); 2 mm short of the stopping distance it arrives.
    t = rss.time_to_reach(
        np.array([35.0005, 35.0, 34.9995, 34.998]), np.array([10.0]), 1.0, 0.0, 2.0
    )
    assert np.isinf(t[:3]).all()
    assert t[3] == pytest.approx(1.0 + 5.0, abs=0.05)


def test_time_to_leave() -> None:
    d = np.array([0.0, 9.998, 10.0, 10.0, 11.0, 7.5])
    t = rss.time_to_leave(d, np.array([5.0, 10.0, 10.0, 0.0, 10.0, 10.0]), 5.0)
    assert t[0] == 0.0
    assert t[1] == pytest.approx(2.0, abs=0.05)  # 2 mm short of the stopping distance
    assert np.isinf(t[2:5]).all()  # exactly the stopping distance: stops (tolerance)
    assert t[5] == pytest.approx(1.0)  # 10 t - 2.5 t^2 = 7.5


# --- proper response with history ------------------------------------------------------------

# A dangerous situation in which the AV (prio) is projected in front and one in which it is not.
AV_AHEAD = {"av_dist": 10.0, "av_speed": 5.0, "hv_dist": 25.0, "hv_speed": 15.0}
SIDE_BY_SIDE = {"av_dist": 30.0, "av_speed": 15.0, "hv_dist": 30.0, "hv_speed": 15.0}


def _memory(rule: int, av_front: bool = False) -> rss.RSSMemory:
    return rss.RSSMemory(np.array([rule], dtype=np.int64), np.array([av_front]))


def _step(mem: rss.RSSMemory, sit: dict[str, float], priority: str) -> tuple[rss.RSSMemory, bool]:
    new, res, brake = rss.step(
        mem,
        [sit["av_dist"]],
        [sit["av_speed"]],
        [sit["hv_dist"]],
        [sit["hv_speed"]],
        P,
        priority=priority,
    )
    assert res.rule[0] == "Dangerous"
    return new, bool(brake[0])


def test_truck_could_stop_then_keeps_going_prio_av_keeps_going() -> None:
    mem = rss.initial_memory(1)
    # Safe: the truck (10 m/s, 60 m) can still stop (54.9 m).
    mem, res, brake = rss.step(mem, [40.0], [10.0], [60.0], [10.0], P)
    assert res.rule[0] == "NonPrioAbleToBreak" and not brake[0]
    assert mem.last_safe_rule[0] == rss.NON_PRIO_ABLE_TO_BREAK
    # It keeps going: dangerous, and it stays dangerous; the AV has priority and goes on.
    for hv_dist in (50.0, 45.0, 40.0):
        mem, res, brake = rss.step(mem, [39.0], [10.0], [hv_dist], [10.0], P)
        assert res.rule[0] == "Dangerous"
        assert not brake[0]
        assert mem.last_safe_rule[0] == rss.NON_PRIO_ABLE_TO_BREAK  # memory kept
    assert rss.decide(brake, [10.0], [13.9], P)[0] == P.go_accel
    # The same dangerous step without a safe history: the AV brakes.
    _, _, brake = rss.step(rss.initial_memory(1), [39.0], [10.0], [50.0], [10.0], P)
    assert brake[0]
    assert rss.decide(brake, [10.0], [13.9], P)[0] == P.brake_accel


@pytest.mark.parametrize(("priority", "brakes"), [("av", False), ("hv", True), ("same", True)])
def test_response_after_non_prio_able_to_break(priority: str, brakes: bool) -> None:
    assert _step(_memory(rss.NON_PRIO_ABLE_TO_BREAK), SIDE_BY_SIDE, priority)[1] is brakes


@pytest.mark.parametrize("priority", ["av", "hv", "same"])
def test_response_after_safe_longitudinal_distance(priority: str) -> None:
    res = _one(**AV_AHEAD)
    assert res.av_in_front[0]
    # The vehicle in front NOW continues (whatever was in front at the last safe step).
    for was_in_front in (True, False):
        mem = _memory(rss.SAFE_LONGITUDINAL_DISTANCE, was_in_front)
        assert _step(mem, AV_AHEAD, priority)[1] is False
        assert _step(mem, SIDE_BY_SIDE, priority)[1] is True


@pytest.mark.parametrize("priority", ["av", "hv", "same"])
@pytest.mark.parametrize("rule", [rss.NO_TIME_OVERLAP, rss.NO_SAFE_HISTORY])
def test_response_after_no_time_overlap_or_no_history(priority: str, rule: int) -> None:
    assert _step(_memory(rule), AV_AHEAD, priority)[1] is True
    assert _step(_memory(rule), SIDE_BY_SIDE, priority)[1] is True


def test_memory_updates_only_at_checked_safe_steps() -> None:
    mem = _memory(rss.SAFE_LONGITUDINAL_DISTANCE, True)
    new, _ = _step(mem, SIDE_BY_SIDE, "av")
    assert new.last_safe_rule[0] == rss.SAFE_LONGITUDINAL_DISTANCE
    assert new.av_in_front_at_last_safe[0]
    # NotChecked: safe, free, memory unchanged.
    new, res, brake = rss.step(mem, [-9.0], [10.0], [5.0], [10.0], P)
    assert res.rule[0] == "NotChecked" and res.is_safe[0] and not brake[0]
    assert new.last_safe_rule[0] == rss.SAFE_LONGITUDINAL_DISTANCE
    # A safe step overwrites it.
    new, res, _ = rss.step(mem, [50.0], [10.0], [11.0], [0.0], P)
    assert new.last_safe_rule[0] == rss.NON_PRIO_ABLE_TO_BREAK
    assert not new.av_in_front_at_last_safe[0]


def test_step_priority_defaults_to_params() -> None:
    mem = _memory(rss.NON_PRIO_ABLE_TO_BREAK)
    x, v = [30.0], [15.0]
    assert not rss.step(mem, x, v, x, v, RSSParams(priority="av"))[2][0]
    assert rss.step(mem, x, v, x, v, RSSParams(priority="hv"))[2][0]
    assert not rss.step(mem, x, v, x, v, RSSParams(priority="hv"), priority="av")[2][0]


def test_initial_memory() -> None:
    mem = rss.initial_memory(3)
    assert mem.last_safe_rule.shape == (3,) and (mem.last_safe_rule == -1).all()
    assert not mem.av_in_front_at_last_safe.any()
    with pytest.raises(dataclasses.FrozenInstanceError):
        mem.last_safe_rule = np.zeros(3, dtype=np.int64)  # type: ignore[misc]


# --- decide ----------------------------------------------------------------------------------


def test_decide() -> None:
    acc = rss.decide(
        np.array([True, True, False, False, False]),
        np.array([5.0, 0.0, 5.0, 13.9, 20.0]),
        np.array([13.9, 13.9, 13.9, 13.9, 13.9]),
        P,
    )
    np.testing.assert_array_equal(acc, [-3.0, 0.0, 1.5, 0.0, 0.0])


# --- batching --------------------------------------------------------------------------------

dist = st.floats(-20.0, 150.0, allow_nan=False)
speed = st.floats(0.0, 25.0, allow_nan=False)
situation = st.tuples(dist, speed, dist, speed, st.integers(-1, 2), st.booleans())


@settings(max_examples=60, deadline=None)
@given(rows=st.lists(situation, min_size=1, max_size=12), priority=st.sampled_from(rss.PRIORITIES))
def test_batch_of_n_equals_n_batches_of_one(
    rows: list[tuple[float, float, float, float, int, bool]], priority: str
) -> None:
    cols = [np.array(c) for c in zip(*rows, strict=True)]
    mem = rss.RSSMemory(cols[4].astype(np.int64), cols[5].astype(bool))
    new, res, brake = rss.step(mem, cols[0], cols[1], cols[2], cols[3], P, priority=priority)
    for i, row in enumerate(rows):
        m1 = rss.RSSMemory(np.array([row[4]], dtype=np.int64), np.array([row[5]]))
        a_d, a_v, h_d, h_v = ([x] for x in row[:4])
        n1, r1, b1 = rss.step(m1, a_d, a_v, h_d, h_v, P, priority=priority)
        assert b1[0] == brake[i]
        assert n1.last_safe_rule[0] == new.last_safe_rule[i]
        assert n1.av_in_front_at_last_safe[0] == new.av_in_front_at_last_safe[i]
        for f in dataclasses.fields(rss.RSSCheck):
            np.testing.assert_array_equal(getattr(r1, f.name)[0], getattr(res, f.name)[i])


# --- response mode -----------------------------------------------------------------------------

PER_STEP = dataclasses.replace(P, response="per_step")


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(st.tuples(dist, speed, dist, speed), min_size=1, max_size=20),
    priority=st.sampled_from(rss.PRIORITIES),
)
def test_per_step_brakes_on_every_dangerous_step(
    steps: list[tuple[float, float, float, float]], priority: str
) -> None:
    mem_ps, mem_bt = rss.initial_memory(1), rss.initial_memory(1)
    for av_d, av_v, hv_d, hv_v in steps:
        mem_ps, res, brake = rss.step(
            mem_ps, [av_d], [av_v], [hv_d], [hv_v], PER_STEP, priority=priority
        )
        assert bool(brake[0]) is (not bool(res.is_safe[0]))
        mem_bt, res_bt, _ = rss.step(mem_bt, [av_d], [av_v], [hv_d], [hv_v], P, priority=priority)
        # the check and the memory do not depend on the response mode
        assert res_bt.rule_code[0] == res.rule_code[0]
        assert mem_bt.last_safe_rule[0] == mem_ps.last_safe_rule[0]


def test_per_step_brakes_where_blame_time_lets_the_priority_av_go() -> None:
    mem = _memory(rss.NON_PRIO_ABLE_TO_BREAK)
    assert _step(mem, SIDE_BY_SIDE, "av")[1] is False
    _, res, brake = rss.step(
        mem,
        [SIDE_BY_SIDE["av_dist"]],
        [SIDE_BY_SIDE["av_speed"]],
        [SIDE_BY_SIDE["hv_dist"]],
        [SIDE_BY_SIDE["hv_speed"]],
        PER_STEP,
        priority="av",
    )
    assert res.rule[0] == "Dangerous" and brake[0]


@pytest.mark.parametrize("response", ["blame_time", "per_step"])
def test_rss_rollout_yields_on_exactly_the_dangerous_decision_steps_per_step(
    response: str,
) -> None:
    params = from_dict({"rss": {"response": response}, "scenario": {"post_end_s": 1.0}})
    crossing, start = scenario.paper_start(np.array([25.0, 40.0, 55.0, 65.0]), 70.0, params)
    r = rollout.rollout(
        crossing,
        start,
        av=types.Decide("rss"),
        hv=types.ReactiveTruck(seeds=np.arange(4)),
        params=params,
        options=types.Options(record_decisions=True),
    )
    assert r.dec_rule is not None
    decided = r.dec_step & (r.dec_rule >= 0)
    dangerous = decided & (r.dec_rule == rss.DANGEROUS)
    yields = r.decision[:, : r.dec_step.shape[1]] == DEC_YIELD
    assert decided.any()
    if response == "per_step":
        assert np.array_equal(yields[decided], dangerous[decided])
    else:  # blame time: yielding only ever on dangerous steps
        assert not (yields & decided & ~dangerous).any()


# --- the readings of docs/model.md section 6.5 ------------------------------------------------


def test_first_arrival_gives_the_right_of_way_to_the_first_to_arrive() -> None:
    prio = rss.first_arrival_priority
    # AV 2 s away, truck 4 s away: the AV first; the other way round: the truck first.
    assert [bool(x[0]) for x in prio([20.0], [10.0], [40.0], [10.0], "hv")] == [True, False]
    assert [bool(x[0]) for x in prio([40.0], [10.0], [20.0], [10.0], "av")] == [False, True]
    # Inside the area counts as arrived; a stopped vehicle never arrives.
    assert [bool(x[0]) for x in prio([-1.0], [3.0], [5.0], [10.0], "hv")] == [True, False]
    assert [bool(x[0]) for x in prio([5.0], [0.0], [50.0], [10.0], "av")] == [False, True]
    # A tie (both stopped) keeps the fixed rule.
    for fixed, want in (("av", [True, False]), ("hv", [False, True]), ("same", [False, False])):
        assert [bool(x[0]) for x in prio([5.0], [0.0], [9.0], [0.0], fixed)] == want


#: Dangerous whoever has the right of way, the truck arriving first (0.53 s against 1 s).
TRUCK_FIRST = {"av_dist": 10.0, "av_speed": 10.0, "hv_dist": 8.0, "hv_speed": 15.0}


def test_first_arrival_makes_the_av_brake_for_a_truck_arriving_first() -> None:
    mem = _memory(rss.NON_PRIO_ABLE_TO_BREAK)
    sit = [np.array([TRUCK_FIRST[k]]) for k in ("av_dist", "av_speed", "hv_dist", "hv_speed")]
    _, res, fixed = rss.step(mem, *sit, P)
    assert res.rule[0] == "Dangerous" and not fixed[0]  # the AV keeps its right of way
    first = dataclasses.replace(P, priority_rule="first_arrival")
    _, res, brake = rss.step(mem, *sit, first)
    assert res.rule[0] == "Dangerous" and brake[0]  # the truck has it now: the AV brakes
    # The same through the per-situation flag, and a situation where the AV is first
    # keeps the AV going.
    av_first = {"av_dist": 6.0, "av_speed": 15.0, "hv_dist": 12.0, "hv_speed": 10.0}
    both = [
        np.array([TRUCK_FIRST[k], av_first[k]])
        for k in ("av_dist", "av_speed", "hv_dist", "hv_speed")
    ]
    two = rss.RSSMemory(np.full(2, rss.NON_PRIO_ABLE_TO_BREAK), np.zeros(2, dtype=bool))
    _, res, brake = rss.step(two, *both, P, first_arrival=np.array([True, True]))
    assert list(res.rule) == ["Dangerous", "Dangerous"] and list(brake) == [True, False]


@pytest.mark.parametrize("name", ["per_step", "first_arrival", "stop_and_wait"])
def test_per_situation_readings_equal_the_parameters_readings(name: str) -> None:
    rng = np.random.default_rng(7)
    n = 400
    sit = (
        rng.uniform(-5, 60, n),
        rng.uniform(0, 20, n) * (rng.random(n) > 0.2),
        rng.uniform(-5, 80, n),
        rng.uniform(0, 20, n),
    )
    mem = rss.RSSMemory(
        rng.integers(-1, 3, n).astype(np.int64), rng.random(n) < 0.5, rng.random(n) < 0.3
    )
    on = {
        "per_step": {"response": "per_step"},
        "first_arrival": {"priority_rule": "first_arrival"},
        "stop_and_wait": {"not_to_go": "stop_and_wait"},
    }[name]
    flags = rng.random(n) < 0.5
    mixed = rss.step(mem, *sit, P, **{name: flags})
    for value, params in ((True, dataclasses.replace(P, **on)), (False, P)):
        alone = rss.step(mem, *sit, params)
        rows = flags == value
        assert np.array_equal(mixed[2][rows], alone[2][rows])
        assert np.array_equal(mixed[1].rule_code[rows], alone[1].rule_code[rows])
        for field in ("last_safe_rule", "av_in_front_at_last_safe"):
            assert np.array_equal(getattr(mixed[0], field)[rows], getattr(alone[0], field)[rows])


def test_stop_and_wait_keeps_a_stopped_av_until_the_truck_has_entered() -> None:
    wait = dataclasses.replace(P, not_to_go="stop_and_wait")
    # At rest 5 m before the entry, a truck at rest 9.9 m away: Dangerous, brake (stay).
    mem, _, brake = rss.step(rss.initial_memory(1), [5.0], [0.0], [9.9], [0.0], wait)
    assert brake[0] and mem.waiting is not None and mem.waiting[0]
    # The truck backs off to 10.2 m: safe, so the plain reading lets the AV go ...
    _, res, free = rss.step(mem, [5.0], [0.0], [10.2], [0.0], P)
    assert res.is_safe[0] and not free[0]
    # ... but the waiting AV stays at rest while the truck has not entered.
    mem, res, brake = rss.step(mem, [5.0], [0.0], [10.2], [0.0], wait)
    assert res.is_safe[0] and brake[0] and mem.waiting[0]
    # The truck enters the conflict area: the wait is over, the plain response applies.
    mem, res, brake = rss.step(mem, [5.0], [0.0], [-0.5], [3.0], wait)
    _, _, plain = rss.step(mem, [5.0], [0.0], [-0.5], [3.0], P)
    assert not mem.waiting[0] and brake[0] == plain[0]
    # An AV still moving when it must brake does not start waiting.
    mem, _, brake = rss.step(rss.initial_memory(1), [15.0], [5.0], [9.9], [0.0], wait)
    assert brake[0] and not mem.waiting[0]
