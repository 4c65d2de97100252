"""Speeding per interaction in the slow block (docs/model.md section 8): which interactions
of a study's plan are driven over the limit, and that they leave every other draw alone."""

from __future__ import annotations

import dataclasses

import numpy as np

from scpipeline.core import params as core_params
from scpipeline.core.params import Params
from scpipeline.explore import fit_study
from scpipeline.synth import plan as study_plan

P = Params()


def _plan(values: dict[str, object], seed: int = 7) -> study_plan.Plan:
    return study_plan.draw(24, seed, "compact", core_params.replace(P, values))


def test_no_speeding_by_default_and_its_range_alone_changes_nothing() -> None:
    base = study_plan.draw(24, 7, "compact", P)
    assert not base.speeding.any()
    other = _plan({"driver.speeding_kmh": [0.0, 40.0], "driver.speeding_limit_max_kmh": 80.0})
    for f in dataclasses.fields(base):
        a, b = getattr(base, f.name), getattr(other, f.name)
        if isinstance(a, np.ndarray):
            assert np.array_equal(a, b), f.name


def test_speeding_interactions_are_in_the_slow_block_over_the_limit() -> None:
    base = study_plan.draw(24, 7, "compact", P)
    fast = _plan({"driver.speeding_p": 0.3, "driver.speeding_kmh": [10.0, 25.0]})
    slow = fast.limit_kmh <= 30.0
    assert fast.speeding.any()
    assert not fast.speeding[~slow].any()
    # About speeding_p of the slow block's interactions (72 of them).
    assert 0.1 < fast.speeding[slow].mean() < 0.5
    kmh = fast.v_des[fast.speeding] * 3.6 - fast.limit_kmh[fast.speeding]
    assert np.all((kmh >= 10.0 - 1e-9) & (kmh <= 25.0 + 1e-9))
    # Every other interaction and every other draw keeps its value.
    assert np.array_equal(fast.v_des[~fast.speeding], base.v_des[~fast.speeding])
    for name in ("seeds", "run_up_seeds", "a_run", "b_yield", "algorithm", "free_s"):
        assert np.array_equal(getattr(fast, name), getattr(base, name)), name


def test_a_larger_probability_only_adds_speeding_interactions() -> None:
    low = _plan({"driver.speeding_p": 0.1})
    high = _plan({"driver.speeding_p": 0.35})
    assert high.speeding.sum() > low.speeding.sum()
    assert np.all(high.speeding[low.speeding])
    assert np.array_equal(high.v_des[low.speeding], low.v_des[low.speeding])


def test_the_limit_bounds_the_blocks_that_speed() -> None:
    plan = _plan({"driver.speeding_p": 0.4, "driver.speeding_limit_max_kmh": 50.0})
    assert plan.speeding[plan.limit_kmh == 45.0].any()
    assert not plan.speeding[plan.limit_kmh == 70.0].any()


def test_speeding_interactions_fail_in_the_studys_outcomes() -> None:
    def failed(values: dict[str, object]) -> int:
        params = core_params.replace(P, values)
        out = fit_study.study_outcomes(params, 7, n_subjects=24, algorithms=("sc",))
        ((_, o),) = out
        return int(np.sum(o.values["failed"].astype(bool) & o.valid["failed"]))

    # An excess of 20-25 km/h is beyond the 15 km/h of a failed interaction.
    assert failed({"driver.speeding_p": 0.0}) == 0
    assert failed({"driver.speeding_p": 0.4, "driver.speeding_kmh": [20.0, 25.0]}) > 0
