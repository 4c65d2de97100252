"""The readings of the paper that the core switches between (docs/model.md sections 2, 6.5
and 7.2), and what lets one rollout mix them: AEB at the end, the truck's blind zone ahead
of its cab, per-episode readings and blind zones, and several algorithms in one rollout
(``DecideEach``). Every mixed batch must give each episode the results it has alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from scpipeline.core import batch, dynamics, metrics, scenario, types, visibility
from scpipeline.core import params as core_params
from scpipeline.core import rollout as ro
from scpipeline.core.params import CabParams, Params

P = Params()
AT_END = core_params.replace(P, {"aeb.trigger": "at_end"})


def _start(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(15.0, 65.0, n), rng.choice(np.array([20.0, 45.0, 70.0]), n)


def _run(
    params: Params,
    speeds: np.ndarray,
    limits: np.ndarray,
    av: types.AVPolicy,
    *,
    record: bool = True,
    readings: types.Readings | None = None,
    l_front: np.ndarray | None = None,
) -> tuple[types.Rollout, metrics.Outcomes]:
    crossing, start = scenario.paper_start(speeds, limits, params)
    if l_front is not None:
        crossing = crossing.with_l_front(l_front)
    r = ro.rollout(
        crossing,
        start,
        av=av,
        hv=types.ReactiveTruck(seeds=np.arange(speeds.size) + 100),
        params=params,
        options=types.Options(record=record),
        readings=readings,
    )
    return r, metrics.compute(r, crossing, params, start.speed_limit_kmh)


def _same_outcomes(
    a: metrics.Outcomes, b: metrics.Outcomes, rows: np.ndarray, mine: np.ndarray | None = None
) -> None:
    """The outcomes ``a`` (of its episodes ``mine``, default all) are those of ``b``'s
    episodes ``rows``."""
    pick = slice(None) if mine is None else mine
    for name, values in a.values.items():
        assert np.array_equal(a.valid[name][pick], b.valid[name][rows]), name
        ok = a.valid[name][pick]
        x, y = values[pick][ok], b.values[name][rows][ok]
        if x.dtype == object:
            assert list(x) == list(y), name
        else:
            assert np.array_equal(x, y, equal_nan=True), name


# --- AEB at the end (docs/model.md section 7.2) ---------------------------------------------


def test_tta_at_end_is_the_lagging_vehicles_time_to_arrive() -> None:
    tta = dynamics.tta_at_end(
        np.array([-0.1, 6.0, -0.2, 5.0, -0.1]),
        np.array([10.0, 12.0, 8.0, 0.05, 9.0]),
        np.array([8.0, -0.3, -0.1, -0.2, 3.0]),
        np.array([10.0, 9.0, 7.0, 9.0, 0.0]),
        0.1,
    )
    # AV first: the truck's 0.8 s; truck first: the AV's 0.5 s; both in: 0; the lagging
    # vehicle stopped (AV at 0.05 m/s, truck at rest): -1.
    assert tta.tolist() == pytest.approx([0.8, 0.5, 0.0, -1.0, -1.0])


def test_aeb_at_end_acts_only_at_the_end_and_exactly_on_the_danger_cases() -> None:
    speeds, limits = _start(160, 3)
    for alg in ("sc", "nosc", "rss"):
        r, o = _run(AT_END, speeds, limits, types.Decide(alg))
        tta = o.values["tta_s"]
        for i in range(speeds.size):
            ke, kd = r.k_end[i], r.k_done[i]
            assert not r.aeb[i, :ke].any()  # never before the end
            close = bool(o.valid["tta_s"][i] and 0 <= tta[i] < P.aeb.tta_threshold_s)
            # engaged at the end step where the TTA there is short, and held to the last step
            assert bool(r.aeb[i, ke]) == close and bool(r.aeb[i, ke : kd + 1].all()) == close
            assert bool(o.values["danger"][i]) == close
            if close:  # the AV brakes through the post-end time
                moving = r.av_v[i, ke : kd + 1] > 0
                assert (r.av_cmd[i, ke : kd + 1][moving] == P.aeb.decel).all()
        assert not (o.values["danger"] & o.values["full_stop"]).any()


def test_the_predictive_aeb_brakes_before_the_end_where_at_end_does_not() -> None:
    speeds, limits = _start(160, 3)
    early = 0
    for alg in ("sc", "nosc", "rss"):
        r, _ = _run(P, speeds, limits, types.Decide(alg))
        early += sum(bool(r.aeb[i, : r.k_end[i]].any()) for i in range(speeds.size))
    assert early > 0


# --- the truck's front blind zone (docs/model.md section 2) ---------------------------------


def test_the_windshield_height_sets_the_front_extent_of_the_blind_zone() -> None:
    assert visibility.blind_zone(CabParams())[2] == pytest.approx(5.778, abs=1e-3)
    assert visibility.blind_zone(CabParams(h_fm=2.24))[2] == pytest.approx(13.87, abs=0.01)
    u = np.array([5.0, 10.0, 10.0, 15.0])
    v = np.zeros(4)
    # A point 10 m ahead is hidden with h_fm = 2.24, not with the default cab; the extent
    # per point gives the same answer as the cab's own.
    assert visibility.in_blind_zone(u, v, CabParams()).tolist() == [True, False, False, False]
    tall = CabParams(h_fm=2.24)
    assert visibility.in_blind_zone(u, v, tall).tolist() == [True, True, True, False]
    front = np.array([5.778, 5.778, 13.87, 13.87])
    assert visibility.in_blind_zone(u, v, CabParams(), front).tolist() == [True, False, True, False]


def test_per_episode_blind_zones_equal_each_cabs_own_rollout() -> None:
    speeds, limits = _start(60, 5)
    parts = {}
    for h_fm in (2.0, 2.24):
        p = core_params.replace(AT_END, {"cab.h_fm": h_fm})
        parts[h_fm] = _run(p, speeds, limits, types.Decide("sc"))
    # Every other episode with the tall cab, in one rollout of the default parameters.
    tall = np.arange(speeds.size) % 2 == 1
    fronts = [visibility.blind_zone(CabParams(h_fm=h))[2] for h in (2.0, 2.24)]
    l_front = np.where(tall, fronts[1], fronts[0])
    r, o = _run(AT_END, speeds, limits, types.Decide("sc"), l_front=l_front)
    for h_fm, rows in ((2.0, ~tall), (2.24, tall)):
        alone_r, alone_o = parts[h_fm]
        idx = np.flatnonzero(rows)
        _same_outcomes(alone_o, o, idx, idx)
        for name in ("av_s", "av_v", "hv_s", "decision", "aeb"):
            assert np.array_equal(getattr(alone_r, name)[idx], getattr(r, name)[idx]), name
    # The tall cab changes what happens (the game sees the blind zone it is in).
    assert not np.array_equal(parts[2.0][1].values["f_end"], parts[2.24][1].values["f_end"])


def test_a_uniform_crossing_keeps_each_rows_blind_zone_when_taken() -> None:
    crossing, _ = scenario.paper_start(np.full(5, 30.0), 45.0, P)
    wide = crossing.with_l_front(np.arange(5.0))
    assert wide.take(np.array([4, 1])).hv_l_front.tolist() == [4.0, 1.0]
    assert wide.take(np.array([False, True, True, False, False])).hv_l_front.tolist() == [1.0, 2.0]
    assert crossing.take(np.array([4, 1])).hv_l_front is None


# --- readings and algorithms mixed in one rollout -------------------------------------------

READINGS = (
    P,
    core_params.replace(P, {"aeb.trigger": "at_end", "rss.priority_rule": "first_arrival"}),
    core_params.replace(P, {"rss.response": "per_step", "rss.not_to_go": "stop_and_wait"}),
    core_params.replace(P, {"rss.not_to_go": "stop_and_wait", "aeb.trigger": "at_end"}),
)


@pytest.mark.parametrize("record", [True, False])
def test_per_episode_readings_equal_each_readings_own_rollout(record: bool) -> None:
    speeds, limits = _start(40, 9)
    n = speeds.size
    every = np.concatenate([speeds] * len(READINGS))
    lim = np.concatenate([limits] * len(READINGS))
    mixed = batch.concat([types.Readings.of(p, n) for p in READINGS])
    crossing, start = scenario.paper_start(every, lim, P)
    seeds = np.concatenate([np.arange(n) + 100] * len(READINGS))
    r = ro.rollout(
        crossing,
        start,
        av=types.Decide("rss"),
        hv=types.ReactiveTruck(seeds=seeds),
        params=P,
        options=types.Options(record=record),
        readings=mixed,
    )
    o = metrics.compute(r, crossing, P, start.speed_limit_kmh)
    stops = []
    for k, p in enumerate(READINGS):
        alone_r, alone_o = _run(p, speeds, limits, types.Decide("rss"), record=record)
        rows = np.arange(n) + k * n
        _same_outcomes(alone_o, o, rows)
        if record:
            assert np.array_equal(alone_r.av_v, r.av_v[rows, : alone_r.n_steps])
        stops.append(int(alone_o.values["full_stop"].sum()))
    assert len(set(stops)) > 1  # the readings differ in what they do


def test_decide_each_equals_each_algorithms_own_rollout() -> None:
    speeds, limits = _start(45, 11)
    algs = np.array(["sc", "nosc", "rss"])[np.arange(speeds.size) % 3]
    for record in (True, False):
        r, o = _run(AT_END, speeds, limits, types.DecideEach(algs), record=record)
        for alg in ("sc", "nosc", "rss"):
            rows = np.flatnonzero(algs == alg)
            # the episodes alone, with their own trucks' seeds
            alone_r, alone_o = _alone(speeds, limits, rows, alg, record)
            _same_outcomes(alone_o, o, rows)
            if record:
                steps = alone_r.n_steps
                for name in ("av_s", "av_v", "av_cmd", "hv_s", "decision", "aeb"):
                    assert np.array_equal(getattr(alone_r, name), getattr(r, name)[rows, :steps])


def _alone(
    speeds: np.ndarray,
    limits: np.ndarray,
    rows: np.ndarray,
    alg: str,
    record: bool,
) -> tuple[types.Rollout, metrics.Outcomes]:
    """The rollout of the episodes ``rows`` alone, with their own trucks' seeds."""
    crossing, start = scenario.paper_start(speeds[rows], limits[rows], AT_END)
    r = ro.rollout(
        crossing,
        start,
        av=types.Decide(alg),
        hv=types.ReactiveTruck(seeds=rows + 100),
        params=AT_END,
        options=types.Options(record=record),
    )
    return r, metrics.compute(r, crossing, AT_END, start.speed_limit_kmh)


def test_decide_each_refuses_unknown_algorithms_and_decision_records() -> None:
    with pytest.raises(ValueError, match="unknown algorithms"):
        types.DecideEach(np.array(["sc", "fast"]))
    crossing, start = scenario.paper_start(np.full(2, 30.0), 45.0, P)
    with pytest.raises(ValueError, match="decision records"):
        ro.rollout(
            crossing,
            start,
            av=types.DecideEach(np.array(["sc", "rss"])),
            hv=types.ConstantTruck(),
            params=P,
            options=types.Options(record_decisions=True),
        )
    with pytest.raises(ValueError, match="readings for"):
        ro.rollout(
            crossing,
            start,
            av=types.Decide("sc"),
            hv=types.ConstantTruck(),
            params=P,
            readings=types.Readings.of(P, 3),
        )


def test_readings_of_the_parameters() -> None:
    r = types.Readings.of(READINGS[2], 3)
    assert r.rss_per_step.tolist() == [True] * 3 and r.rss_stop_and_wait.all()
    assert not r.aeb_at_end.any() and not r.rss_first_arrival.any()
    assert dataclasses.fields(r)[0].name == "aeb_at_end"
