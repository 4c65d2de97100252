"""Section "Replication": the study beside the paper (docs/model.md section 12).

What the study was simulated with (the population and the RSS response mode in force, read
from its logs' metadata, and the fit's statistics when the population was fitted), the
paper's Table 3 beside the study's, and the paper's claims as a checklist. The numbers come
from :mod:`scpipeline.report.replication`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import pandas as pd

from scpipeline.report import explain, html, replication
from scpipeline.report.context import Context, StudyParameters
from scpipeline.report.sections import case_study, questionnaires

#: The population section's fit fields, in the order the report lists them.
FIT_FIELDS: Final = (
    "fit_target",
    "fit_command",
    "fit_seed",
    "fit_replicates",
    "fit_evaluations",
    "fit_deviance",
    "fit_p_value",
    "fit_heldout_seeds",
    "fit_code_version",
)
COMPARISON_METHOD = (
    "Per algorithm and Table 3 cell: the paper's count and the study's, each over its "
    "denominator (of: all interactions of the algorithm for the bin totals and failed; the "
    "effective ones for full stops; the effective ones in Low+LowMid or Mid+High for the "
    "danger cells). Rates with exact 95 % Clopper-Pearson intervals; expected = the paper's "
    "rate times the study's denominator, beside the exact 95 % Poisson interval of the "
    "study's count; residual = (study - expected) / sqrt(expected), expected floored at 0.5."
)
CLAIMS_METHOD = (
    "Each claim is decided on the study's point estimates, as the paper states it (ties do "
    "not hold); the interval column gives the figures that decide it with exact 95 % "
    "intervals for rates (Clopper-Pearson) and t intervals for means. Undecided: the study "
    "has no data for it."
)
#: The comparison columns summary.md shows.
SUMMARY_COLUMNS: Final = ("algorithm", "cell", "paper", "study", "study_n", "expected", "residual")


def render(ctx: Context, requested: Sequence[str] | None = None) -> str:
    """The section's HTML; ``requested``: the Fig. 11 cases given on the command line."""
    study = ctx.study
    out = _parameters(ctx, study)
    miss = ctx.need("episodes", "algorithm", "speed_bin", "danger", "full_stop")
    if miss:
        return out + miss
    ep = ctx.df("episodes")
    comp = replication.table3_comparison(ep)
    dev = replication.comparison_deviance(comp)
    results = replication.check_claims(
        ep, _rated(ctx), _cases(ctx, ep, requested), synthetic=study.synthetic
    )
    reading = explain.read(results, comp, dev, _fit_fields(study))
    out += "<h3>What the study reproduces, and what it does not</h3>" + _reading(reading)
    out += "<h3>Table 3: the paper beside the study</h3>" + html.p(COMPARISON_METHOD, "method")
    out += html.table(_comparison_view(comp), wrap=True) + ctx.table("replication_table3", comp)
    out += html.p(f"Poisson deviance of the study from the paper's rates: {dev:.2f}.", "note")
    checklist = pd.DataFrame(
        {
            "verdict": [replication.verdict(r.holds) for r in results],
            "claim": [f"{r.id}: {r.claim}" for r in results],
            "paper": [r.paper for r in results],
            "study": [r.study for r in results],
        }
    )
    intervals = pd.DataFrame(
        {
            "claim": [r.id for r in results],
            "deciding interval": [r.interval for r in results],
            "note": [r.note for r in results],
        }
    )
    out += "<h3>The paper's claims</h3>" + html.p(CLAIMS_METHOD, "method")
    out += html.table(checklist, wrap=True)
    out += html.details(
        "The intervals that decide each claim, and notes", html.table(intervals, wrap=True)
    )
    out += ctx.table("replication", replication.claims_frame(results))
    _summary(ctx, study, comp, dev, checklist, reading)
    return out


def _reading(reading: explain.Reading) -> str:
    """The replication in words: Table 3, the fit, the claims, one line per failing claim."""
    out = html.p(reading.cells, "note")
    if reading.fit:
        out += html.p(reading.fit, "note")
    out += html.p(
        reading.claims + (" Why each that does not hold fails:" if reading.failing else ""), "note"
    )
    if reading.failing:
        out += html.ul(f"{cid} does not hold: {text}" for cid, text in reading.failing)
    return out


#: The columns of the comparison the page shows (the CSV has every one).
VIEW_COLUMNS: Final = (
    "algorithm",
    "cell",
    "paper",
    "study",
    "study rate [95 % CI]",
    "expected",
    "study count 95 % CI",
    "expected inside",
    "residual",
)


def _comparison_view(comp: pd.DataFrame) -> pd.DataFrame:
    """The comparison as the page shows it: counts over their bases, the rate with its
    interval and the Poisson interval as one cell each (the CSV keeps them apart)."""

    def frac(k: pd.Series, n: pd.Series) -> list[str]:
        return [f"{int(a)}/{int(b)}" for a, b in zip(k, n, strict=True)]

    def interval(lo: pd.Series, hi: pd.Series, digits: int) -> list[str]:
        return [f"[{a:.{digits}f}, {b:.{digits}f}]" for a, b in zip(lo, hi, strict=True)]

    rate = [
        f"{html.fmt(r)} {i}"
        for r, i in zip(
            comp["study_rate"], interval(comp["rate_ci_low"], comp["rate_ci_high"], 3), strict=True
        )
    ]
    view = pd.DataFrame(
        {
            "algorithm": comp["algorithm"],
            "cell": comp["cell"],
            "paper": frac(comp["paper"], comp["paper_n"]),
            "study": frac(comp["study"], comp["study_n"]),
            "study rate [95 % CI]": rate,
            "expected": comp["expected"],
            "study count 95 % CI": interval(comp["count_ci_low"], comp["count_ci_high"], 1),
            "expected inside": comp["expected_inside"],
            "residual": comp["residual"],
        }
    )
    return view[list(VIEW_COLUMNS)]


def _rss_mode(study: StudyParameters) -> str:
    rss = study.tree.get("rss") if study.tree is not None else None
    if not isinstance(rss, dict):
        return "not known"
    return str(rss.get("response", "not recorded in the study's parameters"))


def _fit_fields(study: StudyParameters) -> dict[str, str] | None:
    """The population's fit fields as text, by name; None when it was not fitted."""
    pop = study.tree.get("population") if study.tree is not None else None
    if not isinstance(pop, dict) or not str(pop.get("fit_target", "")):
        return None
    return {f: str(pop.get(f, "")) for f in FIT_FIELDS}


def _fit(study: StudyParameters) -> pd.DataFrame | None:
    """The population's fit fields (field, value) as ``tables/replication_fit.csv`` has
    them; None when it was not fitted."""
    fields = _fit_fields(study)
    if fields is None:
        return None
    return pd.DataFrame({"field": list(fields), "value": list(fields.values())})


#: Fit fields that are lists, shown counted: the CSV has them in full.
LISTED_FIELDS: Final = ("fit_heldout_seeds",)


def _fit_shown(fit: pd.DataFrame) -> pd.DataFrame:
    """The fit's table as the page and summary.md show it: a list (the held-out seeds)
    counted, with where it is in full."""

    def shown(field: str, value: str) -> str:
        if field not in LISTED_FIELDS or not value:
            return value
        n = len([v for v in value.split(",") if v.strip()])
        return f"{n} seeds (in full in tables/replication_fit.csv)"

    values = [shown(f, v) for f, v in zip(fit["field"], fit["value"], strict=True)]
    return fit.assign(value=values)


def _in_force(study: StudyParameters) -> str:
    return (
        f"Population in force: {study.population or 'not known'}. "
        f"RSS response mode in force: {_rss_mode(study)}."
    )


def _parameters(ctx: Context, study: StudyParameters) -> str:
    """What the study was simulated with, as its logs record it."""
    out = "<h3>The study's parameters</h3>" + html.p(_in_force(study), "note")
    if study.problem:
        out += html.p(f"The report cannot name one parameter set: {study.problem}.", "missing")
    elif study.sources:
        out += html.p(
            f"From the metadata of {len(study.sources)} source(s), all in agreement: "
            + ", ".join(study.sources)
            + ".",
            "method",
        )
    fit = _fit(study)
    if fit is None:
        if study.tree is not None:
            out += html.p("The population was not fitted (its parameters name no fit).", "note")
    else:
        out += "<h4>The population's fit</h4>" + html.table(_fit_shown(fit), wrap=True)
        out += ctx.table("replication_fit", fit)
    return out


def _rated(ctx: Context) -> pd.DataFrame | None:
    """The rated effective interactions (:func:`questionnaires.ratings_frame`), or None."""
    if not ctx.has("ratings", "episode_id", "subject_id"):
        return None
    frame, _items, _notes = questionnaires.ratings_frame(ctx)
    return frame


def _cases(ctx: Context, ep: pd.DataFrame, requested: Sequence[str] | None) -> list[str]:
    """The Fig. 11 episodes: as requested, else as the case study section chooses them."""
    if requested:
        known = set(ep["episode_id"].astype(str))
        return [c for c in requested if c in known]
    if not ctx.stepwise.get("samples"):
        return []
    chosen, _how = case_study.select_cases(ep, ctx.step_episodes("samples"), ctx.df("replays"))
    return chosen


def _summary(
    ctx: Context,
    study: StudyParameters,
    comp: pd.DataFrame,
    dev: float,
    checklist: pd.DataFrame,
    reading: explain.Reading,
) -> None:
    """summary.md: what is in force, the replication in words, the Table 3 comparison and
    the checklist (verdict first)."""
    md = ["## Replication\n\n", html.md_cell(_in_force(study)) + "\n\n"]
    if study.problem:
        md.append(html.md_cell(f"The report cannot name one parameter set: {study.problem}."))
        md.append("\n\n")
    fit = _fit(study)
    if fit is not None:
        md.append("Population fit:\n\n" + html.md_table(_fit_shown(fit)) + "\n")
    for text in (reading.cells, reading.fit, reading.claims):
        if text:
            md.append(html.md_cell(text) + "\n\n")
    if reading.failing:
        md.append(
            "".join(f"- {cid} does not hold: {html.md_cell(t)}\n" for cid, t in reading.failing)
        )
        md.append("\n")
    md.append("Table 3, the paper beside the study:\n\n")
    md.append(html.md_table(comp[list(SUMMARY_COLUMNS)]) + "\n")
    md.append(f"Poisson deviance from the paper's rates: {html.md_cell(dev, 2)}.\n\n")
    md.append("Claims:\n\n" + html.md_table(checklist[["verdict", "claim", "study"]]) + "\n")
    ctx.md.append("".join(md))
