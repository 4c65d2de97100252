"""``scpipe fit``: fit the driver population to a Table 3 (docs/model.md section 11).

The command parses its options, takes the target (the paper's Table 3, or a store's
episodes: :mod:`scpipeline.explore.target`), calls :func:`scpipeline.explore.fit.fit` and
prints and writes what it returns: the population file (a TOML overlay of the parameter
tree with its provenance), the deviance, the bootstrap p-value on held-out seeds, the
per-cell Pearson residuals and deviance, and the Table 3 of three held-out studies beside
the target's.
"""

from __future__ import annotations

import csv
import shlex
import subprocess
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

import scpipeline
from scpipeline.app import options, progress
from scpipeline.contract import paper

if TYPE_CHECKING:
    from scpipeline.explore.fit import Budget, FitResult

__all__ = ["HEADER", "fit"]

#: The first lines of a population file the command writes.
HEADER = (
    "# A driver population fitted by `scpipe fit` (docs/model.md section 11): an overlay of\n"
    "# the parameter tree; [population] records how (fit_command reproduces it).\n\n"
)


def _code_version() -> str:
    """The package version and, in a git checkout, the commit (``-dirty`` if modified)."""
    here = Path(scpipeline.__file__).parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "describe", "--always", "--dirty", "--abbrev=12"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return scpipeline.__version__
    return f"{scpipeline.__version__}+g{out.stdout.strip()}"


def fit(
    target: Annotated[str, typer.Option(help="The Table 3 to fit: paper (the paper's).")] = "paper",
    target_store: Annotated[
        Path | None,
        typer.Option("--target-store", help="Fit a store's own episodes instead (its folder)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Base seed of the design and every study.")] = 0,
    budget: Annotated[
        str,
        typer.Option(
            help="KEY=N,... of design (Sobol points), refine (Nelder-Mead evaluations per "
            "start), replicates (R), starts, validation, bootstrap."
        ),
    ] = "",
    workers: Annotated[
        int, typer.Option(help="Worker processes (the result does not depend on it).")
    ] = 2,
    out: Annotated[Path, typer.Option(help="Population file to write (TOML).")] = Path(
        "population-fit.toml"
    ),
    free: Annotated[
        list[str] | None,
        typer.Option(
            help="A parameter or reading to fit (dotted name); repeat; default: every free "
            "one. rss.response, unless named, is tried in both modes at every point."
        ),
    ] = None,
    subjects: Annotated[
        int | None, typer.Option(help="Subjects per simulated study (default: the target's).")
    ] = None,
    name: Annotated[
        str | None, typer.Option(help="population.name (default: paper, or store).")
    ] = None,
    trace: Annotated[
        Path | None, typer.Option(help="Write every evaluation of the search as CSV.")
    ] = None,
    params: Annotated[
        Path | None, typer.Option("--params", help="Base parameters (TOML) to fit over.")
    ] = None,
) -> None:
    """Fit the driver population and the paper's unstated readings to a Table 3 (never the
    algorithms)."""
    from scpipeline.explore import fit as fitting
    from scpipeline.explore import fit_study
    from scpipeline.explore import target as targets

    base = options.load_params(params)
    if target_store is not None:
        options.need_store(str(target_store))
    try:
        plan = fitting.Budget.parse(budget)
        if target_store is not None:
            goal = targets.of_store(target_store)
        elif target == "paper":
            goal = targets.paper()
        else:
            raise ValueError(f"--target must be paper (or use --target-store DIR), not {target!r}")
        n_subjects = subjects or goal.subjects
        if n_subjects < 1 or workers < 1:
            raise ValueError("--subjects and --workers must be at least 1")
        fitting.search_space(free)  # unknown names fail before any simulation
        fitting.reading_space(free)
    except ValueError as err:
        options.fail(str(err))
    target_name = goal.name
    command = _command(target_name, target_store, seed, plan, free, subjects, params)
    version = _code_version()  # the code that runs, before any later change of the tree
    result = fitting.fit(
        goal.cells,
        fit_study.Design(n_subjects=n_subjects, algorithms=goal.algorithms),
        base=base,
        free=free,
        budget=plan,
        seed=seed,
        workers=workers,
        progress=progress.Bar("fit"),
    )
    tree = result.overlay(name or target_name.split(":")[0], target_name, command, version)
    text = HEADER + fitting.overlay_toml(tree)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    if trace is not None:
        _write_trace(result, trace)
    typer.echo(text)
    typer.echo(_summary(result))
    typer.echo(f"population file: {out}")


def _command(
    target_name: str,
    store: Path | None,
    seed: int,
    plan: Budget,
    free: list[str] | None,
    subjects: int | None,
    params: Path | None,
) -> str:
    """The command that reproduces the fit (the options that change its result only)."""
    words = ["scpipe", "fit"]
    words += ["--target-store", str(store)] if store is not None else ["--target", target_name]
    words += ["--seed", str(seed), "--budget", plan.text()]
    for f in free or []:
        words += ["--free", f]
    if subjects is not None:
        words += ["--subjects", str(subjects)]
    if params is not None:
        words += ["--params", str(params)]
    return shlex.join(words)


def _row(label: str, values: list[str], width: int = 9) -> str:
    return label.ljust(22) + "".join(v.rjust(width) for v in values)


def _summary(r: FitResult) -> str:
    """Deviance, p-value, per-cell table and three held-out studies beside the target."""
    chosen = ", ".join(f"{k} = {v}" for k, v in r.readings)
    lines = [
        f"deviance (held-out means): {r.deviance:.2f}; bootstrap p-value: {r.p_value:.3f} "
        f"({len(r.bootstrap_deviance)} held-out studies); {chosen}; "
        f"{r.evaluations} evaluations, best in the search {r.search_deviance:.2f}",
        "",
    ]
    combos = r.combinations()
    if len(combos) > 1:
        lines.append("readings visited (evaluations, best deviance in the search)")
        for readings, n, best in combos:
            text = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in readings)
            lines.append(f"  {text}: {n}, {best:.2f}")
        lines.append("")
    per_cell = r.cell_deviance()
    heads = ["target", "expected", "Pearson", "dev", "dev min"]
    algorithms = list(dict.fromkeys(a for a, _ in r.target))
    for alg in algorithms:
        lines.append(_row(alg, heads))
        for cell in paper.TABLE3_CELLS:
            key = (alg, cell)
            at_fit, least = per_cell[key]
            lines.append(
                _row(
                    f"  {cell}",
                    [
                        f"{r.target[key]:g}",
                        f"{r.expected[key]:.2f}",
                        f"{r.residuals[key]:+.2f}",
                        f"{at_fit:.2f}",
                        f"{least:.2f}",
                    ],
                )
            )
    lines.append("")
    seeds = r.validation_seeds[: len(r.heldout_studies)]
    lines.append("Table 3, target | held-out studies (seeds " + ", ".join(map(str, seeds)) + ")")
    for alg in algorithms:
        for cell in paper.TABLE3_CELLS:
            key = (alg, cell)
            vals = [f"{r.target[key]:g}"] + [f"{s[key]:g}" for s in r.heldout_studies]
            lines.append(_row(f"{alg} {cell}", vals))
    return "\n".join(lines)


def _write_trace(r: FitResult, path: Path) -> None:
    """One row per evaluation: stage, readings, point, deviance, expected cells."""
    dims = [d.name for d in r.space]
    names = [k for k, _ in r.readings]
    keys = list(r.target)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["stage", *names, *dims, "deviance", *(f"{a}.{c}" for a, c in keys)])
        for e in r.trace:
            readings = dict(e.readings)
            w.writerow(
                [e.stage, *(readings[n] for n in names), *(f"{v:.6g}" for v in e.x)]
                + [f"{e.deviance:.4f}"]
                + [f"{e.expected[k]:.4f}" for k in keys]
            )
