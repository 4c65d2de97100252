"""The population fit's batched evaluation (docs/model.md section 11, docs/performance.md):
the Nelder-Mead that asks for its points in batches is scipy's step for step, studies of
different parameters in one batch give each its own cells whatever the batching, and the
readings are categorical dimensions of the design."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import pytest
from scipy import optimize

from scpipeline.common import table3
from scpipeline.contract import paper
from scpipeline.core import params as core_params
from scpipeline.core.params import Params
from scpipeline.explore import fit, fit_study, simplex

COARSE = core_params.replace(Params(), {"scenario.dt": 0.1})


def _rosen(x: np.ndarray) -> float:
    return float(np.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2))


def _bowl(x: np.ndarray) -> float:
    return float(np.sum((x - np.array([0.9, 0.05, 0.4])[: x.size]) ** 2))


def _drive(f: Callable[[np.ndarray], float], search: simplex.Search) -> list[np.ndarray]:
    seen: list[np.ndarray] = []

    def evaluate(points: list[np.ndarray], owners: list[int]) -> list[float]:
        seen.extend(np.array(p) for p in points)
        return [f(p) for p in points]

    simplex.lockstep([search], evaluate)
    return seen


@pytest.mark.parametrize(
    ("f", "x0", "maxfev"),
    [(_rosen, [0.2, 0.7], 60), (_bowl, [0.3, 0.6, 0.95], 40), (_bowl, [0.5, 0.5, 0.5], 7)],
)
def test_the_batched_simplex_is_scipys_nelder_mead(
    f: Callable[[np.ndarray], float], x0: list[float], maxfev: int
) -> None:
    u0 = np.array(x0)
    init = np.repeat(u0[None, :], u0.size + 1, axis=0)
    for i in range(u0.size):
        init[i + 1, i] = u0[i] + 0.15 if u0[i] + 0.15 <= 1.0 else u0[i] - 0.15
    theirs: list[np.ndarray] = []

    def recorded(x: np.ndarray) -> float:
        theirs.append(np.array(x))
        return f(x)

    optimize.minimize(
        recorded,
        u0,
        method="Nelder-Mead",
        bounds=[(0.0, 1.0)] * u0.size,
        options={"maxfev": maxfev, "xatol": 1e-3, "fatol": 0.1, "initial_simplex": init},
    )
    zeros, ones = np.zeros(u0.size), np.ones(u0.size)
    ours = _drive(f, simplex.search(init, zeros, ones, maxfev, 1e-3, 0.1))
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs, strict=True):
        assert np.array_equal(a, b)


def test_searches_in_lockstep_are_each_the_search_alone() -> None:
    zeros, ones = np.zeros(2), np.ones(2)
    starts = [np.array([[0.2, 0.7], [0.35, 0.7], [0.2, 0.85]]), np.array([[0.9, 0.1]] * 3)]
    starts[1][1, 0], starts[1][2, 1] = 0.75, 0.25
    alone = [_drive(_rosen, simplex.search(s, zeros, ones, 30)) for s in starts]
    together: list[list[np.ndarray]] = [[], []]

    def evaluate(points: list[np.ndarray], owners: list[int]) -> list[float]:
        for p, k in zip(points, owners, strict=True):
            together[k].append(np.array(p))
        return [_rosen(p) for p in points]

    simplex.lockstep([simplex.search(s, zeros, ones, 30) for s in starts], evaluate)
    for a, b in zip(alone, together, strict=True):
        assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def _mixed_studies() -> list[fit_study.Study]:
    """Studies differing in plan keys, per-episode keys and readings (one batch)."""
    variants: list[dict[str, object]] = [
        {},
        {"study.run_up_m": 110.0, "driver.speeding_p": 0.3},
        {"cab.h_fm": 2.24, "aeb.trigger": "at_end"},
        {"rss.priority_rule": "first_arrival", "rss.not_to_go": "stop_and_wait"},
        {"rss.response": "per_step", "driver.delta_mean": 0.1},
    ]
    out = []
    for k, v in enumerate(variants):
        p = core_params.replace(COARSE, v)
        out.append(fit_study.Study(p, 40 + k % 2))
    out.append(fit_study.Study(out[2].params, 41, ("rss",)))
    return out


def test_studies_in_one_batch_have_the_cells_each_has_alone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    design = fit_study.Design(n_subjects=2)
    studies = _mixed_studies()
    together = design.simulate_studies(studies)
    alone = [design.simulate_studies([s])[0] for s in studies]
    earlier = fit_study.Design(n_subjects=2, batched=False).simulate_studies(studies)
    assert together == alone == earlier
    # Batches cut to at most two studies' episodes: the same cells.
    monkeypatch.setattr(fit_study, "MAX_EPISODES", 2 * 2 * 3 * 3)
    assert design.simulate_studies(studies) == together
    # The readings do change the cells somewhere (else the test would prove nothing).
    assert len({tuple(sorted(c.items())) for c in together[:5]}) > 1


def test_the_design_draws_every_combination_of_the_readings() -> None:
    readings = fit.reading_space()
    assert {r.key for r in readings} == {
        "aeb.trigger",
        "rss.response",
        "rss.priority_rule",
        "rss.not_to_go",
    }
    space = fit.search_space(["study.run_up_m", *(r.key for r in readings)])
    assert [d.key for d in space] == ["study.run_up_m"]
    cands = fit._design_candidates(
        Params(), space, readings, fit.RESPONSE_MODES, fit.Budget(design=32), seed=3
    )
    assert len(cands) == 1 + 32  # rss.response drawn, not tried in both modes
    combos = [dict(r) for _, r in cands[1:]]
    every = set(itertools.product(*(r.choices for r in readings)))
    drawn = {tuple(c[r.key] for r in readings) for c in combos}
    assert drawn == every  # 32 Sobol points cover the 16 combinations, each twice
    assert dict(cands[0][1]) == {r.key: r.choices[0] for r in readings}  # the base's own


class _ReadingDesign:
    """A stand-in model whose cells depend on the readings and one continuous value."""

    algorithms = ("sc", "nosc", "rss")

    def simulate_studies(self, studies: list[fit_study.Study]) -> list[table3.Cells]:
        out = []
        for s in studies:
            p = s.params
            lam = 3.0 + 10 * abs(p.study.run_up_m - 140.0) / 100
            lam += 4.0 * (p.aeb.trigger == "at_end") + 2.0 * (p.rss.not_to_go == "brake")
            rng = np.random.default_rng(s.seed)
            out.append(
                {
                    (a, c): float(rng.poisson(lam))
                    for a in (s.algorithms or self.algorithms)
                    for c in paper.TABLE3_CELLS
                }
            )
        return out


def test_the_fit_lists_each_combination_and_keeps_the_starts_readings() -> None:
    target = {(a, c): 7.0 for a in _ReadingDesign.algorithms for c in paper.TABLE3_CELLS}
    free = ["study.run_up_m", "aeb.trigger", "rss.not_to_go"]
    budget = fit.Budget(design=8, refine=6, replicates=3, starts=2, validation=2, bootstrap=4)
    r = fit.fit(target, _ReadingDesign(), free=free, budget=budget, seed=1)  # type: ignore[arg-type]
    combos = r.combinations()
    keys = {tuple(v for k, v in c if k in ("aeb.trigger", "rss.not_to_go")) for c, _, _ in combos}
    assert keys == set(itertools.product(("predictive", "at_end"), ("brake", "stop_and_wait")))
    assert sum(n for _, n, _ in combos) == r.evaluations
    design = [e for e in r.trace if e.stage == "design"]
    assert len(design) == (1 + 8) * 2  # rss.response not free: both modes at every point
    ranked = sorted(range(len(design)), key=lambda i: (design[i].deviance, i))
    starts = {design[i].readings for i in ranked[:2]}
    refined = {e.readings for e in r.trace if e.stage == "refine"}
    assert refined and refined <= starts
    assert r.deviance == pytest.approx(table3.poisson_deviance(target, r.expected))


def test_the_real_fit_is_the_same_for_one_and_two_workers() -> None:
    design = fit_study.Design(n_subjects=2)
    target = table3.target_of(paper.TABLE3)
    free = ["driver.speeding_p", "aeb.trigger", "rss.priority_rule"]
    budget = fit.Budget(design=2, refine=3, replicates=2, starts=1, validation=2, bootstrap=2)
    runs = [
        fit.fit(target, design, base=COARSE, free=free, budget=budget, seed=2, workers=w)
        for w in (1, 2)
    ]
    a, b = runs
    assert [(e.x, e.readings, e.deviance, e.expected) for e in a.trace] == [
        (e.x, e.readings, e.deviance, e.expected) for e in b.trace
    ]
    assert (a.deviance, a.p_value, a.expected) == (b.deviance, b.p_value, b.expected)
