"""Section "Table 3": danger and full stops per algorithm and speed bin, SC against the others."""

from __future__ import annotations

import pandas as pd

from scpipeline.contract import paper, vocabulary
from scpipeline.core.params import MetricsParams
from scpipeline.report import html, tables3
from scpipeline.report.context import Context
from scpipeline.report.stats import clustered

#: The paper's layout of Table 3: its columns (``paper.TABLE3_COLUMNS``), then the study's
#: collisions, failed and effective interactions.
PAPER_COLUMNS = ("algorithm", *paper.TABLE3_COLUMNS, "collision", "failed", "n_effective")
#: The rates with their intervals and the danger counts per bin.
RATE_COLUMNS = (
    "algorithm",
    "n_effective",
    "danger",
    "danger_rate",
    "danger_ci_low",
    "danger_ci_high",
    "full_stop",
    "full_stop_rate",
    "full_stop_ci_low",
    "full_stop_ci_high",
    "danger_low",
    "danger_lowmid",
    "danger_mid",
    "danger_high",
    "total_unbinned",
    "n_outcome_invalid",
)
#: The rates summary.md shows.
SUMMARY_RATE_COLUMNS = ("algorithm", "n_effective", *tables3.RATE_COLUMNS)
#: The test columns summary.md shows: the comparison and its counts (outcome, a, b, k_a,
#: n_a, k_b, n_b), the p-values and the odds ratio.
SUMMARY_TEST_COLUMNS = (*tables3.TESTS_COLUMNS[:7], "p_value", "p_holm", "odds_ratio")
TESTS_METHOD = (
    "Fisher's exact test, two-sided, on the effective interactions; odds ratio = "
    "conditional MLE with exact 95 % CI; Holm over the comparisons of one outcome. It "
    "treats every interaction as independent; the clustered tests below do not."
)
CLUSTERED_METHOD = (
    "The same comparisons accounting for the subject, who drives several interactions with "
    "each algorithm: " + clustered.GEE_METHOD + "; odds ratio of SC against the other with "
    "its 95 % Wald interval, rho = the estimated within-subject correlation; Holm over the "
    "comparisons of one outcome. An algorithm with no event (or only events) has no finite "
    "estimate: not estimable, read Fisher's test."
)
#: The clustered-test columns summary.md shows.
SUMMARY_CLUSTERED_COLUMNS = (
    "outcome", "a", "b", "k_a", "n_a", "k_b", "n_b", "subjects", "odds_ratio", "p_value",
    "p_holm", "note",
)  # fmt: skip


def paper_headings(metrics: MetricsParams) -> dict[str, str]:
    """The headings of Table 3 in the paper's words, with each bin's range in km/h."""
    ranges = tables3.bin_ranges(metrics)
    out = {"algorithm": "algorithm"}
    for b in vocabulary.SPEED_BINS:
        out[f"total_{vocabulary.SPEED_BIN_KEYS[b]}"] = f"{b} ({ranges[b]})"
    out.update(
        danger_low_lowmid="danger, Low + LowMid",
        danger_mid_high="danger, Mid + High",
        full_stop="full stops",
        collision="collisions",
        failed="failed (left out)",
        n_effective="effective",
    )
    return out


def render(ctx: Context) -> str:
    """Table 3 in the paper's layout, its rates, and the exact tests of SC against the others."""
    miss = ctx.need("episodes", "algorithm", "danger", "full_stop")
    if miss:
        return miss
    t3 = tables3.table3(ctx.df("episodes"))
    tests = tables3.table3_tests(t3)
    show = t3[list(PAPER_COLUMNS)].rename(columns=paper_headings(ctx.params.metrics))
    out = html.p(tables3.table3_method(ctx.params.metrics), "method")
    out += "<h3>Table 3 (paper layout)</h3>" + html.p(
        "Interactions per speed bin of the initial speed, then the counts of each outcome "
        "(effective interactions).",
        "note",
    )
    out += html.table(show, digits=0)
    out += "<h3>Rates (Wilson 95 % CI) and danger per bin</h3>"
    out += html.table(t3[list(RATE_COLUMNS)]) + ctx.table("table3", t3)
    out += "<h3>SC against each other algorithm (exact tests)</h3>"
    if tests.empty:
        out += html.p("No test: SC or a comparison algorithm is absent.", "missing")
    else:
        out += html.p(TESTS_METHOD, "method")
        out += html.table(tests.drop(columns=["method"]), digits=4)
        out += ctx.table("table3_tests", tests)
    gee = tables3.table3_clustered_tests(ctx.df("episodes"))
    out += "<h3>SC against each other algorithm, clustered by subject (GEE)</h3>"
    if gee.empty:
        out += html.p(
            "No clustered test: SC, a comparison algorithm or the episodes' subject_id is absent.",
            "missing",
        )
    else:
        out += html.p(CLUSTERED_METHOD, "method")
        out += html.table(gee, digits=4) + ctx.table("table3_clustered_tests", gee)
    _summary(ctx, t3, show, tests, gee)
    return out


def _summary(
    ctx: Context, t3: pd.DataFrame, show: pd.DataFrame, tests: pd.DataFrame, gee: pd.DataFrame
) -> None:
    """summary.md: the paper's layout, the rates and (when there are any) the tests, exact
    and clustered."""
    ctx.md.append("## Table 3\n\n" + html.md_table(show) + "\n")
    rates = html.md_table(t3[list(SUMMARY_RATE_COLUMNS)])
    ctx.md.append("Rates (Wilson 95 % CI):\n\n" + rates + "\n")
    if not tests.empty:
        shown = html.md_table(tests[list(SUMMARY_TEST_COLUMNS)], digits=4)
        ctx.md.append("SC vs others (Fisher exact, Holm per outcome):\n\n" + shown + "\n")
    if not gee.empty:
        shown = html.md_table(gee[list(SUMMARY_CLUSTERED_COLUMNS)], digits=4)
        ctx.md.append(
            "SC vs others, clustered by subject (GEE, Holm per outcome):\n\n" + shown + "\n"
        )
