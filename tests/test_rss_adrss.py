"""Cross-check of scpipeline.core.rss against Intel's ad-rss 5.0.0 (test-only oracle).

Single steps on seeded samples and sequences with history. Pairs in which a vehicle has
cleared the conflict area are excluded: ad-rss keeps checking them and its time to cover a
zero distance is 2v/B, not 0 (ad-rss-notes, "Quirk"); ours marks them NotChecked.
"""

from __future__ import annotations

import warnings
from collections import Counter

import numpy as np
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore", RuntimeWarning)
    pytest.importorskip(
        "ad_rss",
        reason="ad-rss wheel not importable (pip install ad-rss; CPython 3.10-3.13, x86-64 Linux)",
    )

from adrss_oracle import AdRssChecker, time_to_cover

from scpipeline.core import rss
from scpipeline.core.params import RSSParams

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def test_single_steps_agree_with_adrss() -> None:
    rng = np.random.default_rng(20240601)
    n = 600
    av_dist, hv_dist = rng.uniform(-20.0, 150.0, (2, n))
    av_speed, hv_speed = rng.uniform(0.0, 25.0, (2, n))
    priority = rng.choice(np.array(rss.PRIORITIES), n)
    compared = 0
    rules: Counter[tuple[str, str]] = Counter()
    mismatches = []
    for prio in rss.PRIORITIES:
        idx = np.flatnonzero(priority == prio)
        ours = rss.check(av_dist[idx], av_speed[idx], hv_dist[idx], hv_speed[idx], prio)
        for j, i in enumerate(idx):
            if not ours.checked[j]:
                continue
            theirs = AdRssChecker().check(av_dist[i], av_speed[i], hv_dist[i], hv_speed[i], prio)
            assert theirs.ok
            compared += 1
            rules[(prio, str(ours.rule[j]))] += 1
            np.testing.assert_allclose(
                [ours.d_enter_av[j], ours.d_leave_av[j], ours.d_enter_hv[j], ours.d_leave_hv[j]],
                [theirs.d_enter_av, theirs.d_leave_av, theirs.d_enter_hv, theirs.d_leave_hv],
                atol=1e-6,
            )
            if theirs.is_safe != bool(ours.is_safe[j]) or theirs.rule != ours.rule[j]:
                mismatches.append((prio, av_dist[i], av_speed[i], hv_dist[i], hv_speed[i]))
    assert compared >= 200
    assert mismatches == []
    # Every rule and every priority was exercised.
    for prio in rss.PRIORITIES:
        for name in ("NonPrioAbleToBreak", "SafeLongitudinalDistance", "Dangerous"):
            assert rules[(prio, name)] > 0, (prio, name)
    assert sum(c for (_, name), c in rules.items() if name == "NoTimeOverlap") > 0


@pytest.mark.parametrize("priority", rss.PRIORITIES)
def test_bounds_agree_with_adrss(priority: str) -> None:
    """Right at the 10.06 m / stated-distance bounds, including the 1 mm tolerance."""
    cases = []
    s0 = float(rss.stated_braking_distance(0.0, 2.0, 3.0, 4.43))
    s10 = float(rss.stated_braking_distance(10.0, 2.0, 3.0, 4.43))
    s_av = float(rss.stated_braking_distance(12.0, 0.5, 3.5, 3.0))
    for eps in (-0.01, 0.0005, 0.0015, 0.01):
        cases.append((5.0, 0.0, s0 + eps, 0.0))
        cases.append((30.0, 15.0, s10 + eps, 10.0))
        cases.append((s_av + eps, 12.0, 30.0, 15.0))
    for av_d, av_v, hv_d, hv_v in cases:
        ours = rss.check([av_d], [av_v], [hv_d], [hv_v], priority)
        theirs = AdRssChecker().check(av_d, av_v, hv_d, hv_v, priority)
        assert (theirs.is_safe, theirs.rule) == (bool(ours.is_safe[0]), ours.rule[0])


def test_time_functions_agree_with_adrss() -> None:
    p = RSSParams()
    rng = np.random.default_rng(3)
    v = rng.uniform(0.0, 25.0, 100)
    stop_hv = rss.stated_braking_distance(v, p.rho_hv, p.a_hv, p.b_hv)
    stop_av = v**2 / (2.0 * p.B_av)
    # Random distances plus the bounds at -2, -0.9, 0, +0.5 mm of the stopping distance.
    offsets = np.array([-2e-3, -9e-4, 0.0, 5e-4])
    d_reach = np.concatenate([rng.uniform(0.0, 200.0, 100), np.repeat(stop_hv[:10], 4)])
    d_reach[100:] += np.tile(offsets, 10)
    v_reach = np.concatenate([v, np.repeat(v[:10], 4)])
    ours = rss.time_to_reach(d_reach, v_reach, p.rho_hv, p.a_hv, p.b_hv)
    theirs = [
        time_to_cover(vi, p.rho_hv, p.a_hv, -p.b_hv, di)
        for vi, di in zip(v_reach, d_reach, strict=True)
    ]
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-9)
    d_leave = np.concatenate([rng.uniform(1e-3, 80.0, 100), np.repeat(stop_av[:10], 4)])
    d_leave[100:] += np.tile(offsets, 10)
    d_leave = np.maximum(d_leave, 1e-3)
    ours = rss.time_to_leave(d_leave, v_reach, p.B_av)
    theirs = [
        time_to_cover(vi, 0.0, -p.B_av, -p.B_av, di)
        for vi, di in zip(v_reach, d_leave, strict=True)
    ]
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-9)


def _sequence(
    rng: np.random.Generator, steps: int, dt: float
) -> tuple[str, np.ndarray, np.ndarray]:
    """Priority and (steps, 2) distance / speed traces, constant acceleration per vehicle."""
    prio = str(rng.choice(np.array(rss.PRIORITIES)))
    x = rng.uniform(10.0, 150.0, 2)
    v = rng.uniform(0.0, 25.0, 2)
    acc = rng.choice(np.array([1.0, 0.0, 0.0, -1.0, -2.5, -4.0]), 2)
    xs, vs = np.empty((steps, 2)), np.empty((steps, 2))
    for t in range(steps):
        xs[t], vs[t] = x, v
        v_new = np.maximum(v + acc * dt, 0.0)
        x = x - 0.5 * (v + v_new) * dt
        v = v_new
    return prio, xs, vs


def _compare_sequence(
    prio: str, xs: np.ndarray, vs: np.ndarray, stats: Counter[str]
) -> list[tuple[int, str]]:
    params = RSSParams(priority=prio)
    oracle = AdRssChecker(params)
    mem = rss.initial_memory(1)
    bad = []
    for t in range(len(xs)):
        had_history = int(mem.last_safe_rule[0])
        mem, ours, brake = rss.step(mem, xs[t, :1], vs[t, :1], xs[t, 1:], vs[t, 1:], params)
        if not ours.checked[0]:
            break  # cleared: excluded (ad-rss quirk), and the rest of the sequence with it
        theirs = oracle.check(xs[t, 0], vs[t, 0], xs[t, 1], vs[t, 1], prio)
        assert theirs.ok
        stats["steps"] += 1
        if not theirs.is_safe:
            key = rss.RULE_NAMES[had_history] if had_history >= 0 else "none"
            stats[f"dangerous after {key}, brake={theirs.av_must_brake}"] += 1
        if theirs.is_safe != bool(ours.is_safe[0]) or theirs.av_must_brake != bool(brake[0]):
            bad.append((t, f"{theirs.rule} brake={theirs.av_must_brake} vs {ours.rule[0]} {brake}"))
    return bad


def test_sequences_agree_with_adrss() -> None:
    rng = np.random.default_rng(7)
    stats: Counter[str] = Counter()
    mismatches = []
    n_sequences = 80
    for k in range(n_sequences):
        prio, xs, vs = _sequence(rng, steps=30, dt=0.25)
        bad = _compare_sequence(prio, xs, vs, stats)
        mismatches += [(k, prio, *b) for b in bad]
    assert mismatches == []
    assert stats["steps"] >= 1500
    # History mattered: dangerous steps after a NonPrioAbleToBreak state with and without
    # braking (priority av vs hv/same), and dangerous first steps.
    assert stats["dangerous after NonPrioAbleToBreak, brake=False"] > 0
    assert stats["dangerous after NonPrioAbleToBreak, brake=True"] > 0
    assert stats["dangerous after none, brake=True"] > 0


@pytest.mark.parametrize("priority", rss.PRIORITIES)
def test_hand_built_sequences_agree_with_adrss(priority: str) -> None:
    stats: Counter[str] = Counter()
    t = np.arange(20) * 0.2
    # The truck could stop, then keeps going at 10 m/s; the AV approaches at 10 m/s.
    xs = np.stack([60.0 - 10.0 * t, 62.0 - 10.0 * t], axis=1)
    vs = np.full((20, 2), 10.0)
    assert _compare_sequence(priority, xs, vs, stats) == []
    # The AV is ahead (SafeLongitudinalDistance) and the truck closes in, accelerating.
    xs = np.stack([12.0 - 5.0 * t, 60.0 - 12.0 * t - 1.5 * t**2], axis=1)
    vs = np.stack([np.full(20, 5.0), 12.0 + 3.0 * t], axis=1)
    assert _compare_sequence(priority, xs, vs, stats) == []
    # Side by side, then the truck brakes to a stop before the area.
    v_hv = np.maximum(15.0 - 4.0 * t, 0.0)
    xs = np.stack([40.0 - 15.0 * t, 40.0 - np.minimum(15.0 * t - 2.0 * t**2, 28.125)], axis=1)
    vs = np.stack([np.full(20, 15.0), v_hv], axis=1)
    assert _compare_sequence(priority, xs, vs, stats) == []
    assert stats["steps"] >= 30
