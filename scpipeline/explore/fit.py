"""Fitting the simulated population to a study's Table 3 (``scpipe fit``; docs/model.md
section 11).

The algorithms are the paper's; the people are not known. The population's free parameters
(those with fit bounds in the parameter tree: the run-up, the drivers' run-up acceleration
and yielding deceleration, assertiveness, detection time, critical gap, overspeed) and the
one unstated implementation choice, ``rss.response``, are estimated so that the expected
Table 3 of a study of the target's design is as close as possible to the target's, in
Poisson deviance. No algorithm parameter (Table 2, the SC weights) is ever fitted.

Objective: at a point, ``R`` replicate studies (seeds derived from the base seed, the same
at every point: common random numbers), expected cells = their mean counts, deviance of the
target from them (:func:`scpipeline.common.table3.poisson_deviance`). ``rss.response`` is
categorical: every point is evaluated in each mode (only the RSS rows are simulated again)
and each mode is a candidate of its own.

Search: the base population's own point (so the fit never ends worse than where it
started), a scrambled Sobol design over the box (``scipy.stats.qmc``), then bounded
Nelder-Mead (``scipy.optimize.minimize``) from the best few (point, mode) pairs. Validation:
the chosen parameters, rounded as the population file writes them, simulated again on
held-out seeds (their means), the deviance of the target from those means, its
parametric-bootstrap p-value (the share of further held-out studies whose deviance from the
means is at least the target's) and every cell's Pearson residual. Every seed derives from
one base seed; the result is the same for any number of worker processes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np
from scipy import optimize
from scipy.stats import qmc

from scpipeline.common import table3
from scpipeline.common.parallel import process_pool
from scpipeline.core import params as core_params
from scpipeline.core.params import Params

__all__ = [
    "RESPONSE_ALGORITHMS",
    "RESPONSE_MODES",
    "Budget",
    "Design",
    "Dimension",
    "FitResult",
    "apply",
    "fit",
    "fit_bounds",
    "overlay_toml",
    "search_space",
    "validate",
]

#: The RSS response modes the fit chooses between (docs/model.md section 6).
RESPONSE_MODES: Final = ("blame_time", "per_step")
#: The algorithms whose episodes depend on ``rss.response``.
RESPONSE_ALGORITHMS: Final = ("rss",)

#: Decimals the fitted values are rounded to (the population file's values).
DECIMALS: Final = 4
#: Held-out studies per validation task.
_CHUNK: Final = 16

Progress = Callable[[str, int, int], None]


class Design(Protocol):
    """A study design that simulates Table 3s (:class:`scpipeline.explore.fit_study.Design`)."""

    @property
    def algorithms(self) -> tuple[str, ...]: ...

    def simulate(
        self, params: Params, seeds: Sequence[int], only: Sequence[str] | None = None
    ) -> list[table3.Cells]:
        """One study's cells per seed (of the ``only`` algorithms, default all)."""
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


def search_space(free: Sequence[str] | None = None) -> tuple[Dimension, ...]:
    """The search box from the fit bounds: a scalar parameter is one dimension over its
    bounds; a range ``[low, high]`` two, its centre over the bounds and its half-width up
    to half their span. ``free``: the dotted names to fit (default: all with bounds)."""
    bounds = fit_bounds()
    names = list(bounds) if free is None else list(dict.fromkeys(free))
    unknown = [n for n in names if n not in bounds]
    if unknown:
        raise ValueError(
            f"cannot fit {', '.join(unknown)}: the free parameters are {', '.join(bounds)}"
        )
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


def apply(base: Params, space: Sequence[Dimension], x: Sequence[float], response: str) -> Params:
    """``base`` with the search point ``x`` and ``rss.response``."""
    changes = {**values_of(space, x), "rss.response": response}
    return core_params.replace(base, changes)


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
    """One evaluated candidate: the point, the mode, its deviance and expected cells."""

    stage: str
    x: tuple[float, ...]
    response: str
    deviance: float
    expected: table3.Cells


@dataclass(frozen=True)
class FitResult:
    """The fitted population and how well it reproduces the target."""

    params: Params
    space: tuple[Dimension, ...]
    x: tuple[float, ...]
    response: str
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
    def evaluations(self) -> int:
        """Candidates evaluated in the search (a point in one RSS mode is one)."""
        return len(self.trace)

    @property
    def search_deviance(self) -> float:
        return min(e.deviance for e in self.trace)

    def values(self) -> dict[str, Any]:
        """The fitted values ``{dotted name: value}``, ``rss.response`` last."""
        return {**values_of(self.space, self.x), "rss.response": self.response}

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
    """What every evaluation needs (sent to the workers once per task)."""

    design: Design
    base: Params
    space: tuple[Dimension, ...]
    responses: tuple[str, ...]
    seeds: tuple[int, ...]
    target: table3.Cells


def _evaluate(
    problem: _Problem, x: tuple[float, ...], modes: Sequence[str], stage: str
) -> list[Evaluation]:
    """The point ``x`` in each of ``modes``: the first simulated whole, the others only in
    the algorithms that the mode changes (the rest are the same episodes)."""
    out: list[Evaluation] = []
    first: list[table3.Cells] | None = None
    for response in modes:
        p = apply(problem.base, problem.space, x, response)
        if first is None:
            studies = first = problem.design.simulate(p, problem.seeds)
        else:
            only = [a for a in problem.design.algorithms if a in RESPONSE_ALGORITHMS]
            again = problem.design.simulate(p, problem.seeds, only) if only else first
            studies = [{**a, **b} for a, b in zip(first, again, strict=True)]
        expected = _mean_cells(studies)
        d = table3.poisson_deviance(problem.target, expected)
        out.append(Evaluation(stage, x, response, d, expected))
    return out


def _design_task(args: tuple[_Problem, tuple[float, ...]]) -> list[Evaluation]:
    problem, x = args
    return _evaluate(problem, x, problem.responses, "design")


def _refine_task(args: tuple[_Problem, Evaluation, int]) -> list[Evaluation]:
    """Bounded Nelder-Mead from a candidate, in the box scaled to [0, 1]^d, one mode."""
    problem, start, evals = args
    lo = np.array([d.lo for d in problem.space])
    span = np.array([d.hi - d.lo for d in problem.space])
    span = np.where(span > 0, span, 1.0)
    seen: list[Evaluation] = []

    def objective(u: np.ndarray) -> float:
        x = tuple(float(v) for v in lo + np.clip(u, 0.0, 1.0) * span)
        (e,) = _evaluate(problem, x, (start.response,), "refine")
        seen.append(e)
        return e.deviance

    if evals < 1 or not problem.space:
        return seen
    u0 = (np.asarray(start.x) - lo) / span
    optimize.minimize(
        objective,
        u0,
        method="Nelder-Mead",
        bounds=[(0.0, 1.0)] * len(problem.space),
        options={"maxfev": evals, "xatol": 1e-3, "fatol": 0.1, "initial_simplex": _simplex(u0)},
    )
    return seen


def _simplex(u0: np.ndarray, step: float = 0.15) -> np.ndarray:
    """The initial simplex: ``u0`` and one vertex per axis, ``step`` of the box inwards."""
    out = np.repeat(u0[None, :], u0.size + 1, axis=0)
    for i in range(u0.size):
        out[i + 1, i] = u0[i] + step if u0[i] + step <= 1.0 else u0[i] - step
    return out


def _studies_task(args: tuple[Design, Params, tuple[int, ...]]) -> list[table3.Cells]:
    design, params, seeds = args
    return design.simulate(params, seeds)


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
    ``modes``: the ``rss.response`` modes to try (each a candidate of its own)."""
    base = base or Params()
    budget = budget or Budget()
    space = search_space(free)
    fit_seq, val_seq, boot_seq = np.random.SeedSequence(seed).spawn(3)
    problem = _Problem(
        design,
        base,
        space,
        tuple(modes),
        _seeds(fit_seq, budget.replicates),
        dict(target),
    )
    m = math.ceil(math.log2(budget.design))
    sobol = qmc.Sobol(len(space), scramble=True, rng=np.random.default_rng(seed)) if space else None
    unit = sobol.random_base2(m) if sobol is not None else np.zeros((1, 0))
    lo, hi = np.array([d.lo for d in space]), np.array([d.hi for d in space])
    points = [point_of(base, space)]
    points += [tuple(float(v) for v in (lo + u * (hi - lo))) for u in unit]
    with _pool(workers) as pool:
        trace = [
            e
            for part in _run(_design_task, [(problem, x) for x in points], pool, progress, "design")
            for e in part
        ]
        order = sorted(range(len(trace)), key=lambda i: (trace[i].deviance, i))
        starts = [trace[i] for i in order[: budget.starts]]
        jobs = [(problem, s, budget.refine) for s in starts] if budget.refine else []
        for part in _run(_refine_task, jobs, pool, progress, "refine"):
            trace.extend(part)
        best = min(range(len(trace)), key=lambda i: (trace[i].deviance, i))
        chosen = trace[best]
        params = apply(base, space, chosen.x, chosen.response)
        check = validate(
            params,
            target,
            design,
            _seeds(val_seq, budget.validation),
            _seeds(boot_seq, budget.bootstrap),
            pool,
            progress,
        )
    return FitResult(
        params=params,
        space=space,
        x=chosen.x,
        response=chosen.response,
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
) -> dict[str, Any]:
    """The held-out check of ``params``: the means of the validation studies, the target's
    deviance from them, its parametric-bootstrap p-value over the bootstrap studies, the
    Pearson residuals, and the first ``shown`` validation studies' own cells."""
    val, boot = tuple(validation_seeds), tuple(bootstrap_seeds)
    seeds = (*val, *boot)
    tasks = [(design, params, seeds[i : i + _CHUNK]) for i in range(0, len(seeds), _CHUNK)]
    studies = [s for part in _run(_studies_task, tasks, pool, progress, "validation") for s in part]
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
