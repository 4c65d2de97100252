"""Table 3 of simulated studies, fast: what the population fit's objective simulates.

One study is the paper's design (docs/model.md section 7: subjects x 3 speed-limit blocks x
3 algorithms) drawn exactly as ``scpipe simulate`` draws it, but only the interactions'
outcomes are computed (``Options(record=False)``): no logs, EEG or questionnaires.
:meth:`Design.simulate_studies` returns the Table 3 cells
(:func:`scpipeline.common.table3.cells`) of each study it is given, a study being a
parameter set and a seed (:class:`Study`).

The plan (schedule, subjects, per-episode draws), the truck's approach to its spawn point
(the run-up of ``study.approach``) and the driver traits are the synthetic study's own
(:mod:`scpipeline.synth.plan`, :mod:`scpipeline.synth.approach`), so a fitted population
produces in ``scpipe simulate`` the studies the fit simulated.

Cost (docs/performance.md): a rollout step costs mostly per step, not per episode, so the
studies go through the core together. Studies whose parameters differ only where the core
can take them per episode (:data:`PLAN_KEYS`: what the plan and the run-up read;
:data:`EPISODE_KEYS`: the truck's blind zone and the readings of the paper) are one batch:
every algorithm in one rollout (``DecideEach``), each study's run-up simulated once, in one
batch with the others', and shared by the studies that differ only in the core's keys.
Each episode's arithmetic is its own, so every study's cells are those it has simulated
alone (tested).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from typing import Any, Final

import numpy as np

from scpipeline.common import table3
from scpipeline.contract import vocabulary
from scpipeline.core import batch, metrics, rollout, scenario, types, visibility
from scpipeline.core import driver as drv
from scpipeline.core import params as core_params
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.synth import approach
from scpipeline.synth import plan as study_plan

__all__ = ["EPISODE_KEYS", "MAX_EPISODES", "PLAN_KEYS", "Design", "Study", "study_outcomes"]

#: The parameters that only the study's plan and the truck's run-up read (docs/model.md
#: sections 7.1 and 8): studies that differ in them share a rollout.
PLAN_KEYS: Final = (
    "driver.delta_mean",
    "driver.delta_sd",
    "driver.tau_detect_s",
    "driver.rho_s",
    "driver.g_crit_s",
    "driver.g_0_s",
    "driver.a_run_mps2",
    "driver.b_yield_mps2",
    "driver.speeding_p",
    "driver.speeding_kmh",
    "driver.speeding_limit_max_kmh",
    "study.run_up_m",
)
#: The parameters the core takes per episode: the blind zone's front extent
#: (``Crossing.hv_l_front``) and the readings (``types.Readings``).
EPISODE_KEYS: Final = (
    "cab.h_fm",
    "aeb.trigger",
    "rss.response",
    "rss.priority_rule",
    "rss.not_to_go",
)
#: The most episodes of one rollout: larger batches are split (memory, not speed).
MAX_EPISODES: Final = 40_000

_DEFAULTS: Final = core_params.to_dict(Params())


@dataclasses.dataclass(frozen=True)
class Study:
    """One simulated study: its parameters, its seed, and the algorithms simulated (None:
    the design's)."""

    params: Params
    seed: int
    algorithms: tuple[str, ...] | None = None


@dataclasses.dataclass(frozen=True)
class _Inputs:
    """The rollout inputs of a set of studies' interactions (B = studies x subjects x 9)."""

    study: np.ndarray  # index of the study in the set (B,)
    algorithm: np.ndarray
    crossing: Crossing
    start: types.Start
    traits: drv.DriverTraits
    seeds: np.ndarray
    l_front: np.ndarray  # the truck's blind zone ahead of its front bumper, m (B,)
    readings: types.Readings


def _shared(params: Params) -> Params:
    """``params`` with :data:`PLAN_KEYS` and :data:`EPISODE_KEYS` at their defaults (and no
    population): what a rollout of its studies shares with other studies'."""
    keys = (*PLAN_KEYS, *EPISODE_KEYS)
    out = core_params.replace(params, {k: _default(k) for k in keys})
    return dataclasses.replace(out, population=Params().population)


def _default(dotted: str) -> Any:
    sec, key = dotted.split(".", 1)
    return _DEFAULTS[sec][key]


def _plan_key(params: Params, seed: int) -> tuple[object, ...]:
    """What a study's plan and run-up depend on."""
    return (params.driver, params.study, params.scenario, int(seed))


def _plans(
    studies: Sequence[Study], shared: Params, n_subjects: int
) -> dict[tuple[object, ...], tuple[study_plan.Plan, approach.Approach]]:
    """Each distinct plan of ``studies`` and its truck's approach to spawn, the run-ups of
    all of them simulated in one batch (the arithmetic of each episode its own)."""
    plans: dict[tuple[object, ...], study_plan.Plan] = {}
    d_run: dict[tuple[object, ...], float] = {}
    for s in studies:
        key = _plan_key(s.params, s.seed)
        if key not in plans:
            plans[key] = study_plan.draw(n_subjects, int(s.seed), "compact", s.params)
            d_run[key] = s.params.study.run_up_m
    keys = list(plans)
    every = [plans[k] for k in keys]
    v_des = np.concatenate([p.v_des for p in every])
    if shared.study.approach == "timed":
        free = np.concatenate([p.free_s for p in every])
        seeds = np.concatenate([p.seeds for p in every])
        way = approach.timed(v_des, free, seeds, shared)
    else:
        a_run = np.concatenate([p.a_run for p in every])
        seeds = np.concatenate([p.run_up_seeds for p in every])
        dist = np.concatenate([np.full(p.n, d_run[k]) for k, p in zip(keys, every, strict=True)])
        way = approach.run_up(v_des, a_run, seeds, shared, d_run=dist)
    out = {}
    lo = 0
    for key, p in zip(keys, every, strict=True):
        part = slice(lo, lo + p.n)
        out[key] = (p, approach.Approach(way.v[part], way.a[part]))
        lo += p.n
    return out


def _inputs(
    studies: Sequence[Study], shared: Params, n_subjects: int, algorithms: tuple[str, ...]
) -> _Inputs:
    """The interactions of ``studies`` (one batch: their parameters share ``shared``) at
    spawn, drawn as ``scpipe simulate`` draws them."""
    plans = _plans(studies, shared, n_subjects)
    parts = []
    for k, s in enumerate(studies):
        schedule, way = plans[_plan_key(s.params, s.seed)]
        keep = np.isin(schedule.algorithm, s.algorithms or algorithms)
        crossing, start = scenario.paper_start(way.v * 3.6, schedule.limit_kmh, shared)
        # The AV starts at the truck's speed; its v_max is the block's limit.
        start = dataclasses.replace(start, hv_a=way.a, speed_limit_kmh=schedule.limit_kmh)
        n = schedule.n
        one = _Inputs(
            study=np.full(n, k),
            algorithm=schedule.algorithm,
            crossing=crossing,
            start=start,
            traits=study_plan.driver_traits(schedule),
            seeds=schedule.seeds,
            l_front=np.full(n, visibility.blind_zone(s.params.cab)[2]),
            readings=types.Readings.of(s.params, n),
        )
        parts.append(batch.take(one, np.flatnonzero(keep)))
    return batch.concat(parts)


@dataclasses.dataclass(frozen=True)
class Design:
    """The design of the simulated studies: ``n_subjects`` x 3 blocks x ``algorithms``
    (the paper's: 24 subjects, every algorithm). Picklable: the fit sends it to workers."""

    n_subjects: int = 24
    algorithms: tuple[str, ...] = vocabulary.ALGORITHMS
    #: False: the earlier path, kept to measure against (``benchmarks/bench_fit.py
    #: --unbatched``): the studies of equal parameters in one rollout per algorithm, each
    #: with its own run-ups; same cells (tested).
    batched: bool = True

    def simulate(
        self, params: Params, seeds: Sequence[int], only: Sequence[str] | None = None
    ) -> list[table3.Cells]:
        """The Table 3 cells of one simulated study per seed (of the ``only`` algorithms,
        default the design's)."""
        algs = tuple(only) if only else None
        return self.simulate_studies([Study(params, int(s), algs) for s in seeds])

    def simulate_studies(self, studies: Sequence[Study]) -> list[table3.Cells]:
        """The Table 3 cells of each study, in order (module docstring: the studies that
        can share a rollout do, in batches of at most :data:`MAX_EPISODES` episodes)."""
        out: list[table3.Cells | None] = [None] * len(studies)
        if not self.batched:
            return self._unbatched(studies)
        groups: dict[Params, list[int]] = {}
        for i, s in enumerate(studies):
            groups.setdefault(_shared(s.params), []).append(i)
        per_study = self.n_subjects * len(vocabulary.SPEED_LIMITS_KMH) * len(self.algorithms)
        size = max(1, MAX_EPISODES // max(per_study, 1))
        for shared, members in groups.items():
            for lo in range(0, len(members), size):
                chunk = members[lo : lo + size]
                cells = self._batch([studies[i] for i in chunk], shared)
                for i, c in zip(chunk, cells, strict=True):
                    out[i] = c
        return [c for c in out if c is not None]

    def _unbatched(self, studies: Sequence[Study]) -> list[table3.Cells]:
        """The cells of each study, the studies of equal parameters and algorithms together,
        one rollout per algorithm with the parameters' own readings."""
        out: list[table3.Cells | None] = [None] * len(studies)
        groups: dict[tuple[Params, tuple[str, ...] | None], list[int]] = {}
        for i, s in enumerate(studies):
            groups.setdefault((s.params, s.algorithms), []).append(i)
        for (params, algs), members in groups.items():
            chunk = [studies[i] for i in members]
            cells = self._cells(chunk, _by_algorithm(chunk, params, self.n_subjects, algs))
            for i, c in zip(members, cells, strict=True):
                out[i] = c
        return [c for c in out if c is not None]

    def _batch(self, studies: Sequence[Study], shared: Params) -> list[table3.Cells]:
        """The cells of ``studies``, whose parameters share ``shared``: one rollout."""
        return self._cells(studies, _outcomes(studies, shared, self.n_subjects, self.algorithms))

    def _cells(
        self, studies: Sequence[Study], simulated: tuple[_Inputs, metrics.Outcomes]
    ) -> list[table3.Cells]:
        """Each study's cells from the outcomes of their interactions ``simulated``."""
        sub, o = simulated
        flags = {
            name: o.values[name].astype(bool) & o.valid[name]
            for name in ("danger", "full_stop", "failed")
        }
        order = np.argsort(sub.study, kind="stable")
        bounds = np.searchsorted(sub.study[order], np.arange(len(studies) + 1))
        out = []
        for k, s in enumerate(studies):
            rows = order[bounds[k] : bounds[k + 1]]
            out.append(
                table3.cells(
                    sub.algorithm[rows],
                    o.speed_bin[rows],
                    flags["danger"][rows],
                    flags["full_stop"][rows],
                    flags["failed"][rows],
                    algorithms=s.algorithms or self.algorithms,
                )
            )
        return out


def _outcomes(
    studies: Sequence[Study], shared: Params, n_subjects: int, algorithms: tuple[str, ...]
) -> tuple[_Inputs, metrics.Outcomes]:
    """The interactions of ``studies`` and their outcomes: one rollout of every algorithm,
    with each study's blind zone and readings per episode."""
    sub = _inputs(studies, shared, n_subjects, algorithms)
    base_front = visibility.blind_zone(shared.cab)[2]
    crossing = sub.crossing
    if not np.all(sub.l_front == base_front):
        crossing = crossing.with_l_front(sub.l_front)
    readings: types.Readings | None = sub.readings
    fields = dataclasses.fields(sub.readings)
    if not any(np.any(getattr(sub.readings, f.name)) for f in fields):
        readings = None  # every episode takes the defaults, which are ``shared``'s
    r = rollout.rollout(
        crossing,
        sub.start,
        av=types.DecideEach(sub.algorithm),
        hv=types.ReactiveTruck(sub.traits, sub.seeds),
        params=shared,
        options=types.Options(record=False),
        readings=readings,
    )
    return sub, metrics.compute(r, crossing, shared, sub.start.speed_limit_kmh)


def _by_algorithm(
    studies: Sequence[Study], params: Params, n_subjects: int, algorithms: tuple[str, ...] | None
) -> tuple[_Inputs, metrics.Outcomes]:
    """The interactions of ``studies`` (all with ``params``) and their outcomes: one
    rollout per algorithm, as :func:`study_outcomes`."""
    algs = algorithms or vocabulary.ALGORITHMS
    sub = _inputs(studies, params, n_subjects, algs)
    parts, outcomes = [], []
    for alg in algs:
        rows = np.flatnonzero(sub.algorithm == alg)
        one = batch.take(sub, rows)
        r = rollout.rollout(
            one.crossing,
            one.start,
            av=types.Decide(alg),
            hv=types.ReactiveTruck(one.traits, one.seeds),
            params=params,
            options=types.Options(record=False),
        )
        parts.append(one)
        outcomes.append(metrics.compute(r, one.crossing, params, one.start.speed_limit_kmh))
    joined = metrics.Outcomes(
        values={k: np.concatenate([o.values[k] for o in outcomes]) for k in outcomes[0].values},
        valid={k: np.concatenate([o.valid[k] for o in outcomes]) for k in outcomes[0].valid},
        speed_bin=np.concatenate([o.speed_bin for o in outcomes]),
    )
    return batch.concat(parts), joined


def study_outcomes(
    params: Params,
    seed: int,
    n_subjects: int = 24,
    algorithms: Sequence[str] = vocabulary.ALGORITHMS,
) -> list[tuple[str, metrics.Outcomes]]:
    """Per algorithm, the outcomes of one simulated study's interactions (the
    parameters' own rollouts, one per algorithm)."""
    return list(_per_algorithm(params, seed, n_subjects, algorithms))


def _per_algorithm(
    params: Params, seed: int, n_subjects: int, algorithms: Sequence[str]
) -> Iterator[tuple[str, metrics.Outcomes]]:
    one = _inputs([Study(params, seed)], params, n_subjects, tuple(algorithms))
    for alg in algorithms:
        sub = batch.take(one, np.flatnonzero(one.algorithm == alg))
        r = rollout.rollout(
            sub.crossing,
            sub.start,
            av=types.Decide(alg),
            hv=types.ReactiveTruck(sub.traits, sub.seeds),
            params=params,
            options=types.Options(record=False),
        )
        yield alg, metrics.compute(r, sub.crossing, params, sub.start.speed_limit_kmh)
