"""Fitting the simulated population to a study's Table 3 (``scpipe fit``; docs/model.md
section 11).

The algorithms are the paper's; the people are not known. The population's free parameters
(those with fit bounds in the parameter tree: the run-up, the drivers' run-up acceleration
and yielding deceleration, assertiveness, detection time, critical gap, overspeed, the
speeding in slow blocks, the truck's windshield height) and the readings of the paper that
the paper does not state (``rss.response``, ``rss.priority_rule``, ``rss.not_to_go``,
``aeb.trigger``: categorical) are estimated so that the expected Table 3 of a study of the
target's design is as close as possible to the target's, in Poisson deviance. No algorithm
parameter (Table 2, the SC weights) is ever fitted.

Objective: at a candidate (a point of the box and its readings), ``R`` replicate studies
(seeds derived from the base seed, the same at every candidate: common random numbers),
expected cells = their mean counts, deviance of the target from them
(:func:`scpipeline.common.table3.poisson_deviance`).

Search: the base population's own candidate (so the fit never ends worse than where it
started), a scrambled Sobol design (``scipy.stats.qmc``) whose first coordinates choose
the free readings (so that their combinations are covered evenly) and the others the
continuous values, then bounded Nelder-Mead (:mod:`scpipeline.explore.simplex`, scipy's
method step for step) from the best few candidates, their readings held. ``rss.response``,
when it is not a free reading, is tried in each mode at every design point, as the first
fits did. Validation: the chosen parameters, rounded as the population file writes them,
simulated again on held-out seeds (their means), the deviance of the target from those
means, its parametric-bootstrap p-value (the share of further held-out studies whose
deviance from the means is at least the target's) and every cell's Pearson residual.

Cost: every evaluation is one batch of studies (all replicates; in the design stage every
design point; in the refinement every search's next points), simulated by
:meth:`scpipeline.explore.fit_study.Design.simulate_studies` in ``workers`` processes, each
a contiguous part of the batch; candidates that differ only in the RSS readings share their
other algorithms' episodes. Every seed derives from one base seed and every study's cells
are its own, so the result is the same for any number of workers and any batching.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Executor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np
from scipy.stats import qmc

from scpipeline.common import table3
from scpipeline.common.parallel import process_pool
from scpipeline.core import params as core_params
from scpipeline.core.params import Params, RSSParams
from scpipeline.explore import simplex
from scpipeline.explore.fit_study import Study

__all__ = [
    "RESPONSE_ALGORITHMS",
    "RESPONSE_MODES",
    "Budget",
    "Design",
    "Dimension",
    "Evaluation",
    "FitResult",
    "Reading",
    "apply",
    "design_stage",
    "fit",
    "fit_bounds",
    "overlay_toml",
    "reading_space",
    "search_space",
    "validate",
]

#: The RSS response modes the fit tries at every point when ``rss.response`` is not a
#: free reading (docs/model.md section 6.4).
RESPONSE_MODES: Final = ("blame_time", "per_step")
#: The algorithms whose episodes depend on the RSS readings.
RESPONSE_ALGORITHMS: Final = ("rss",)

#: Decimals the fitted values are rounded to (the population file's values).
DECIMALS: Final = 4

Progress = Callable[[str, int, int], None]
#: A candidate's readings: ``((dotted name, value), ...)``, in :func:`fit_choices` order.
Readings = tuple[tuple[str, str], ...]


class Design(Protocol):
    """A study design that simulates Table 3s (:class:`scpipeline.explore.fit_study.Design`)."""

    @property
    def algorithms(self) -> tuple[str, ...]: ...

    def simulate_studies(self, studies: Sequence[Study]) -> list[table3.Cells]:
        """Each study's cells (of its algorithms, default the design's), in order."""
        ...


def fit_bounds() -> dict[str, tuple[float, float]]:
    """``{dotted name: (lo, hi)}`` of the free parameters, from the parameter tree."""
    return {k: (float(lo), float(hi)) for k, (lo, hi) in core_params.fit_bounds().items()}


@dataclass(frozen=True)
class Dimension:
    """One search dimension: a scalar parameter, or the centre / half-width of a range."""

    key: str  # dotted parameter name
    part: str  # "value", "centre" or "half"
    lo: float
    hi: float

    @property
    def name(self) -> str:
        return self.key if self.part == "value" else f"{self.key}.{self.part}"


@dataclass(frozen=True)
class Reading:
    """One categorical dimension: a reading of the paper and its allowed values."""

    key: str
    choices: tuple[str, ...]

    def of(self, u: float) -> str:
        """The value a design coordinate ``u`` in [0, 1) draws (equal shares)."""
        return self.choices[min(int(u * len(self.choices)), len(self.choices) - 1)]


def _check_free(free: Sequence[str] | None) -> list[str]:
    names = [] if free is None else list(dict.fromkeys(free))
    known = {**fit_bounds(), **core_params.fit_choices()}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(
            f"cannot fit {', '.join(unknown)}: the free parameters are {', '.join(known)}"
        )
    return names


def search_space(free: Sequence[str] | None = None) -> tuple[Dimension, ...]:
    """The continuous search box from the fit bounds: a scalar parameter is one dimension
    over its bounds; a range ``[low, high]`` two, its centre over the bounds and its
    half-width up to half their span. ``free``: the dotted names to fit (default: all with
    bounds; the readings among them are :func:`reading_space`'s)."""
    bounds = fit_bounds()
    names = list(bounds) if free is None else [n for n in _check_free(free) if n in bounds]
    defaults = core_params.to_dict(Params())
    dims: list[Dimension] = []
    for name in names:
        lo, hi = bounds[name]
        sec, key = name.split(".", 1)
        if isinstance(defaults[sec][key], list):
            dims.append(Dimension(name, "centre", lo, hi))
            dims.append(Dimension(name, "half", 0.0, (hi - lo) / 2))
        else:
            dims.append(Dimension(name, "value", lo, hi))
    return tuple(dims)


def reading_space(free: Sequence[str] | None = None) -> tuple[Reading, ...]:
    """The readings the design draws (``free``: default every reading), in
    :func:`core_params.fit_choices` order."""
    choices = core_params.fit_choices()
    names = set(choices) if free is None else set(_check_free(free))
    return tuple(Reading(k, v) for k, v in choices.items() if k in names)


def values_of(space: Sequence[Dimension], x: Sequence[float]) -> dict[str, Any]:
    """The parameter values ``{dotted name: value}`` of the search point ``x``, rounded to
    :data:`DECIMALS` (a range ``[centre - half, centre + half]`` clipped to its bounds)."""
    bounds = fit_bounds()
    out: dict[str, Any] = {}
    centres: dict[str, float] = {}
    for dim, v in zip(space, x, strict=True):
        if dim.part == "value":
            out[dim.key] = round(float(v), DECIMALS)
        elif dim.part == "centre":
            centres[dim.key] = float(v)
        else:
            lo, hi = bounds[dim.key]
            c = centres[dim.key]
            pair = (max(lo, c - float(v)), min(hi, c + float(v)))
            out[dim.key] = [round(pair[0], DECIMALS), round(pair[1], DECIMALS)]
    return out


def point_of(base: Params, space: Sequence[Dimension]) -> tuple[float, ...]:
    """The search point of ``base``'s own values (the inverse of :func:`values_of`), each
    clipped to its dimension's bounds."""
    tree = core_params.to_dict(base)
    out: list[float] = []
    for dim in space:
        sec, key = dim.key.split(".", 1)
        value = tree[sec][key]
        if dim.part == "value":
            v = float(value)
        elif dim.part == "centre":
            v = (float(value[0]) + float(value[1])) / 2
        else:
            v = (float(value[1]) - float(value[0])) / 2
        out.append(min(max(v, dim.lo), dim.hi))
    return tuple(out)


def readings_of(base: Params, readings: Sequence[Reading]) -> Readings:
    """``base``'s own values of ``readings``."""
    tree = core_params.to_dict(base)
    out = []
    for r in readings:
        sec, key = r.key.split(".", 1)
        out.append((r.key, str(tree[sec][key])))
    return tuple(out)


def apply(
    base: Params, space: Sequence[Dimension], x: Sequence[float], readings: Mapping[str, str]
) -> Params:
    """``base`` with the search point ``x`` and the ``readings`` (dotted name -> value)."""
    return core_params.replace(base, {**values_of(space, x), **readings})


@dataclass(frozen=True)
class Budget:
    """How much the fit simulates: the base point and ``design`` Sobol points (rounded up
    to a power of 2), every evaluation on ``replicates`` studies; ``refine`` Nelder-Mead
    evaluations from each of the best ``starts`` candidates; validation on ``validation``
    held-out studies (the means) and ``bootstrap`` more (the p-value)."""

    design: int = 64
    refine: int = 40
    replicates: int = 8
    starts: int = 2
    validation: int = 48
    bootstrap: int = 96

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            least = 0 if f.name in ("refine", "starts") else 1
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ValueError(f"budget {f.name} must be an integer >= {least}, got {v!r}")

    @classmethod
    def parse(cls, text: str) -> Budget:
        """``"design=64,refine=40,replicates=8"`` (any subset of the fields)."""
        known = {f.name for f in dataclasses.fields(cls)}
        values: dict[str, int] = {}
        for item in filter(None, (s.strip() for s in text.split(","))):
            key, sep, val = item.partition("=")
            key = key.strip()
            if not sep or key not in known:
                raise ValueError(
                    f"budget item {item!r}: expected KEY=N with KEY one of {', '.join(known)}"
                )
            try:
                values[key] = int(val)
            except ValueError:
                raise ValueError(
                    f"budget item {item!r}: {val.strip()!r} is not an integer"
                ) from None
        return cls(**values)

    def text(self) -> str:
        return ",".join(f"{f.name}={getattr(self, f.name)}" for f in dataclasses.fields(self))


@dataclass(frozen=True)
class Evaluation:
    """One evaluated candidate: the point, its readings, its deviance and expected cells."""

    stage: str
    x: tuple[float, ...]
    readings: Readings
    deviance: float
    expected: table3.Cells

    @property
    def response(self) -> str:
        """Its ``rss.response``."""
        return dict(self.readings)["rss.response"]


@dataclass(frozen=True)
class FitResult:
    """The fitted population and how well it reproduces the target."""

    params: Params
    space: tuple[Dimension, ...]
    x: tuple[float, ...]
    readings: Readings
    deviance: float  # target vs the held-out means
    p_value: float  # parametric bootstrap on held-out studies
    expected: table3.Cells  # held-out means
    residuals: table3.Cells  # Pearson, target vs held-out means
    target: table3.Cells
    seed: int
    budget: Budget
    fit_seeds: tuple[int, ...]
    validation_seeds: tuple[int, ...]
    bootstrap_seeds: tuple[int, ...]
    heldout_studies: tuple[table3.Cells, ...]  # the first validation studies' own cells
    bootstrap_deviance: tuple[float, ...]
    trace: tuple[Evaluation, ...] = field(default=())

    @property
    def response(self) -> str:
        return dict(self.readings)["rss.response"]

    @property
    def evaluations(self) -> int:
        """Candidates evaluated in the search (a point in one RSS mode is one)."""
        return len(self.trace)

    @property
    def search_deviance(self) -> float:
        return min(e.deviance for e in self.trace)

    def values(self) -> dict[str, Any]:
        """The fitted values ``{dotted name: value}``, the readings last."""
        return {**values_of(self.space, self.x), **dict(self.readings)}

    def combinations(self) -> list[tuple[Readings, int, float]]:
        """Every combination of readings the search evaluated: how often, and its best
        deviance, best first."""
        seen: dict[Readings, list[float]] = {}
        for e in self.trace:
            seen.setdefault(e.readings, []).append(e.deviance)
        rows = [(r, len(d), min(d)) for r, d in seen.items()]
        return sorted(rows, key=lambda row: (row[2], row[0]))

    def cell_deviance(self) -> dict[tuple[str, str], tuple[float, float]]:
        """Per cell, its deviance term at the fit (held-out means) and the least it had
        anywhere in the search: a cell whose least is large is one the model cannot reach
        within the box, whatever the other cells."""
        out = {}
        for key, o in self.target.items():
            at_fit = table3.poisson_deviance({key: o}, self.expected)
            best = min(table3.poisson_deviance({key: o}, e.expected) for e in self.trace)
            out[key] = (at_fit, best)
        return out

    def population(self, name: str, target: str, command: str, code_version: str) -> dict[str, Any]:
        """The ``[population]`` section: the name and the fit's provenance."""
        return {
            "name": name,
            "fit_target": target,
            "fit_command": command,
            "fit_seed": self.seed,
            "fit_replicates": self.budget.replicates,
            "fit_evaluations": self.evaluations,
            "fit_deviance": round(self.deviance, 3),
            "fit_p_value": round(self.p_value, 4),
            "fit_heldout_seeds": ",".join(
                str(s) for s in (*self.validation_seeds, *self.bootstrap_seeds)
            ),
            "fit_code_version": code_version,
        }

    def overlay(
        self, name: str, target: str, command: str, code_version: str
    ) -> dict[str, dict[str, Any]]:
        """The population file's tree: the fitted keys by section, then ``[population]``."""
        out: dict[str, dict[str, Any]] = {}
        for dotted, v in self.values().items():
            sec, key = dotted.split(".", 1)
            out.setdefault(sec, {})[key] = v
        out["population"] = self.population(name, target, command, code_version)
        return out


def overlay_toml(tree: dict[str, dict[str, Any]]) -> str:
    """A partial parameter tree as TOML (sections in order, one ``key = value`` a line)."""
    lines: list[str] = []
    for section, values in tree.items():
        lines.append(f"[{section}]")
        lines.extend(f"{key} = {_toml_value(v)}" for key, v in values.items())
        lines.append("")
    return "\n".join(lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else f"{v:+}")
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(int(v))


def _seeds(seq: np.random.SeedSequence, n: int) -> tuple[int, ...]:
    """``n`` study seeds (32-bit, as ``scpipe simulate --seed`` takes them)."""
    return tuple(int(s.generate_state(1)[0]) for s in seq.spawn(n))


def _mean_cells(studies: Sequence[table3.Cells]) -> table3.Cells:
    return {k: float(np.mean([s[k] for s in studies])) for k in studies[0]}


@dataclass(frozen=True)
class _Problem:
    """What every evaluation needs."""

    design: Design
    base: Params
    space: tuple[Dimension, ...]
    seeds: tuple[int, ...]
    target: table3.Cells


class _Runner:
    """Simulates batches of studies: in this process, or split into ``workers`` contiguous
    parts run in the pool (each study's cells are its own, so the split changes nothing)."""

    def __init__(self, design: Design, pool: Executor | None, workers: int) -> None:
        self.design, self.pool, self.workers = design, pool, workers

    def studies(
        self, studies: Sequence[Study], progress: Progress | None = None, label: str = ""
    ) -> list[table3.Cells]:
        if getattr(self.design, "batched", True):
            parts = _parts(studies, self.workers if self.pool is not None else 1, self.design)
        else:  # the earlier path: one task per candidate
            parts = [list(g) for _, g in itertools.groupby(studies, key=lambda s: s.params)]
        tasks = [(self.design, part) for part in parts]
        return [c for part in _run(_studies_task, tasks, self.pool, progress, label) for c in part]


def _parts(studies: Sequence[Study], n: int, design: Design) -> list[list[Study]]:
    """``studies`` in at most ``n`` contiguous parts of about the same number of episodes
    (a study of fewer algorithms is that much smaller)."""
    full = len(design.algorithms)
    weight = np.cumsum([len(s.algorithms or design.algorithms) / full for s in studies])
    if not studies:
        return []
    total = float(weight[-1])
    cuts = [int(np.searchsorted(weight, total * k / n, side="left")) + 1 for k in range(1, n)]
    bounds = sorted({0, *[min(c, len(studies)) for c in cuts], len(studies)})
    return [list(studies[a:b]) for a, b in itertools.pairwise(bounds) if b > a]


def _studies_task(args: tuple[Design, Sequence[Study]]) -> list[table3.Cells]:
    design, studies = args
    return design.simulate_studies(studies)


def _rss_free(params: Params) -> Params:
    """``params`` without its RSS section: candidates equal in it share their episodes of
    the algorithms the RSS readings do not change."""
    return dataclasses.replace(params, rss=RSSParams())


def _evaluate(
    problem: _Problem,
    candidates: Sequence[tuple[tuple[float, ...], Readings]],
    stage: str,
    runner: _Runner,
    progress: Progress | None = None,
) -> list[Evaluation]:
    """Every candidate ``(x, readings)`` on the problem's replicate studies, as one batch
    of studies. A candidate equal to an earlier one but for the RSS readings simulates
    only the RSS rows (the others are the same episodes)."""
    design = problem.design
    only = tuple(a for a in design.algorithms if a in RESPONSE_ALGORITHMS)
    same: dict[Params, int] = {}
    owner: dict[Params, int] = {}
    # Per candidate: whose studies it takes (itself, an equal one, or one equal but for
    # the RSS readings, whose other algorithms it shares) and the algorithms it simulates.
    plan: list[tuple[int, tuple[str, ...] | None]] = []
    studies: list[Study] = []
    for i, (x, readings) in enumerate(candidates):
        p = apply(problem.base, problem.space, x, dict(readings))
        if p in same:
            plan.append((same[p], ()))
            continue
        same[p] = i
        j = owner.setdefault(_rss_free(p), i)
        own = None if j == i else only
        plan.append((j, own))
        if own != ():
            studies += [Study(p, s, own) for s in problem.seeds]
    cells = runner.studies(studies, progress, stage)
    r = len(problem.seeds)
    per: list[list[table3.Cells]] = []
    lo = 0
    for i, (j, own) in enumerate(plan):
        if j == i:
            mine, lo = cells[lo : lo + r], lo + r
        elif own:
            again, lo = cells[lo : lo + r], lo + r
            mine = [{**a, **b} for a, b in zip(per[j], again, strict=True)]
        else:
            mine = per[j]
        per.append(mine)
    out = []
    for (x, readings), studies_of in zip(candidates, per, strict=True):
        expected = _mean_cells(studies_of)
        d = table3.poisson_deviance(problem.target, expected)
        out.append(Evaluation(stage, x, readings, d, expected))
    return out


def _simplex(u0: np.ndarray, step: float = 0.15) -> np.ndarray:
    """The initial simplex: ``u0`` and one vertex per axis, ``step`` of the box inwards."""
    out = np.repeat(u0[None, :], u0.size + 1, axis=0)
    for i in range(u0.size):
        out[i + 1, i] = u0[i] + step if u0[i] + step <= 1.0 else u0[i] - step
    return out


def _refine(
    problem: _Problem,
    starts: Sequence[Evaluation],
    evals: int,
    runner: _Runner,
    progress: Progress | None,
) -> list[Evaluation]:
    """Bounded Nelder-Mead from each start, in the box scaled to [0, 1]^d, its readings
    held (:mod:`scpipeline.explore.simplex`, at most ``evals`` evaluations each); the
    searches advance in lockstep, every round's points one batch. Returns each search's
    evaluations, search by search."""
    space = problem.space
    if evals < 1 or not space or not starts:
        return []
    lo = np.array([d.lo for d in space])
    span = np.array([d.hi - d.lo for d in space])
    span = np.where(span > 0, span, 1.0)
    seen: list[list[Evaluation]] = [[] for _ in starts]
    searches = []
    for start in starts:
        u0 = (np.asarray(start.x) - lo) / span
        zeros, ones = np.zeros(u0.size), np.ones(u0.size)
        searches.append(simplex.search(_simplex(u0), zeros, ones, evals, 1e-3, 0.1))

    def evaluate(points: list[np.ndarray], owners: list[int]) -> list[float]:
        batch = [
            (tuple(float(v) for v in lo + np.clip(u, 0.0, 1.0) * span), starts[k].readings)
            for u, k in zip(points, owners, strict=True)
        ]
        out = _evaluate(problem, batch, "refine", runner)
        for e, k in zip(out, owners, strict=True):
            seen[k].append(e)
        if progress:
            progress("refine", sum(len(s) for s in seen), evals * len(starts))
        return [e.deviance for e in out]

    simplex.lockstep(searches, evaluate)
    return [e for part in seen for e in part]


@contextmanager
def _pool(workers: int) -> Iterator[Executor | None]:
    if workers <= 1:
        yield None
        return
    with process_pool(workers) as pool:
        yield pool


def _run(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    pool: Executor | None,
    progress: Progress | None,
    label: str,
) -> list[Any]:
    """The tasks' results in order (in the pool's processes, if any)."""
    results = pool.map(fn, tasks) if pool is not None and len(tasks) > 1 else map(fn, tasks)
    out = []
    for k, r in enumerate(results, start=1):
        out.append(r)
        if progress:
            progress(label, k, len(tasks))
    return out


def _design_candidates(
    base: Params,
    space: tuple[Dimension, ...],
    readings: tuple[Reading, ...],
    modes: Sequence[str],
    budget: Budget,
    seed: int,
) -> list[tuple[tuple[float, ...], Readings]]:
    """The design stage's candidates: the base's own, then the Sobol points (their first
    coordinates draw the free readings), each in every RSS mode unless ``rss.response``
    is a free reading."""
    n_dims = len(readings) + len(space)
    m = math.ceil(math.log2(budget.design))
    sobol = qmc.Sobol(n_dims, scramble=True, rng=np.random.default_rng(seed)) if n_dims else None
    unit = sobol.random_base2(m) if sobol is not None else np.zeros((1, 0))
    lo, hi = np.array([d.lo for d in space]), np.array([d.hi for d in space])
    k = len(readings)
    points = [(point_of(base, space), readings_of(base, readings))]
    for u in unit:
        x = tuple(float(v) for v in (lo + u[k:] * (hi - lo)))
        points.append(
            (x, tuple((r.key, r.of(float(v))) for r, v in zip(readings, u[:k], strict=True)))
        )
    drawn = any(r.key == "rss.response" for r in readings)
    out = []
    for x, chosen in points:
        for mode in [None] if drawn else list(modes):
            full = chosen if mode is None else (*chosen, ("rss.response", mode))
            out.append((x, _ordered(full)))
    return out


def _ordered(readings: Readings) -> Readings:
    """Readings in :func:`core_params.fit_choices` order."""
    rank = {k: i for i, k in enumerate(core_params.fit_choices())}
    return tuple(sorted(readings, key=lambda kv: rank[kv[0]]))


def _design_stage(
    problem: _Problem,
    readings: tuple[Reading, ...],
    modes: Sequence[str],
    budget: Budget,
    seed: int,
    runner: _Runner,
    progress: Progress | None,
) -> list[Evaluation]:
    candidates = _design_candidates(problem.base, problem.space, readings, modes, budget, seed)
    return _evaluate(problem, candidates, "design", runner, progress)


def design_stage(
    target: table3.Cells,
    design: Design,
    *,
    base: Params | None = None,
    free: Sequence[str] | None = None,
    modes: Sequence[str] = RESPONSE_MODES,
    budget: Budget | None = None,
    seed: int = 0,
    workers: int = 1,
) -> list[Evaluation]:
    """The design stage of :func:`fit` alone (the same arguments): every design candidate
    evaluated, in order (``benchmarks/bench_fit.py`` measures it)."""
    base, budget = base or Params(), budget or Budget()
    space = search_space(free)
    fit_seq = np.random.SeedSequence(seed).spawn(3)[0]
    problem = _Problem(design, base, space, _seeds(fit_seq, budget.replicates), dict(target))
    with _pool(workers) as pool:
        runner = _Runner(design, pool, workers)
        return _design_stage(problem, reading_space(free), modes, budget, seed, runner, None)


def fit(
    target: table3.Cells,
    design: Design,
    *,
    base: Params | None = None,
    free: Sequence[str] | None = None,
    modes: Sequence[str] = RESPONSE_MODES,
    budget: Budget | None = None,
    seed: int = 0,
    workers: int = 1,
    progress: Progress | None = None,
) -> FitResult:
    """Fit the population to ``target`` (Table 3 cells) with ``design`` (module docstring).
    ``free``: the continuous parameters and readings to fit (default all); ``modes``: the
    ``rss.response`` modes tried at every point when it is not among them."""
    base = base or Params()
    budget = budget or Budget()
    space = search_space(free)
    fit_seq, val_seq, boot_seq = np.random.SeedSequence(seed).spawn(3)
    problem = _Problem(design, base, space, _seeds(fit_seq, budget.replicates), dict(target))
    with _pool(workers) as pool:
        runner = _Runner(design, pool, workers)
        trace = _design_stage(problem, reading_space(free), modes, budget, seed, runner, progress)
        order = sorted(range(len(trace)), key=lambda i: (trace[i].deviance, i))
        starts = [trace[i] for i in order[: budget.starts]]
        trace += _refine(problem, starts, budget.refine, runner, progress)
        best = min(range(len(trace)), key=lambda i: (trace[i].deviance, i))
        chosen = trace[best]
        params = apply(base, space, chosen.x, dict(chosen.readings))
        check = validate(
            params,
            target,
            design,
            _seeds(val_seq, budget.validation),
            _seeds(boot_seq, budget.bootstrap),
            pool,
            progress,
            workers=workers,
        )
    return FitResult(
        params=params,
        space=space,
        x=chosen.x,
        readings=chosen.readings,
        target=dict(target),
        seed=seed,
        budget=budget,
        fit_seeds=problem.seeds,
        trace=tuple(trace),
        **check,
    )


def validate(
    params: Params,
    target: table3.Cells,
    design: Design,
    validation_seeds: Sequence[int],
    bootstrap_seeds: Sequence[int],
    pool: Executor | None = None,
    progress: Progress | None = None,
    shown: int = 3,
    workers: int = 1,
) -> dict[str, Any]:
    """The held-out check of ``params``: the means of the validation studies, the target's
    deviance from them, its parametric-bootstrap p-value over the bootstrap studies, the
    Pearson residuals, and the first ``shown`` validation studies' own cells (all the
    studies one batch, in ``workers`` parts in ``pool``)."""
    val, boot = tuple(validation_seeds), tuple(bootstrap_seeds)
    runner = _Runner(design, pool, workers)
    studies = runner.studies([Study(params, s) for s in (*val, *boot)], progress, "validation")
    means = _mean_cells(studies[: len(val)])
    boot_d = tuple(table3.poisson_deviance(s, means) for s in studies[len(val) :])
    d = table3.poisson_deviance(target, means)
    p = float(np.mean([b >= d for b in boot_d])) if boot_d else math.nan
    return {
        "deviance": d,
        "p_value": p,
        "expected": means,
        "residuals": table3.pearson_residuals(target, means),
        "validation_seeds": val,
        "bootstrap_seeds": boot,
        "heldout_studies": tuple(studies[: min(shown, len(val))]),
        "bootstrap_deviance": boot_d,
    }
