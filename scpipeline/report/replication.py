"""The study beside the paper (docs/model.md section 12): Table 3 cell by cell, and the
paper's claims as a checklist with the study's figures.

Pure functions of the ``episodes`` frame (and the rated interactions for the questionnaire
claim). Intervals are exact and 95 %: Clopper-Pearson for a rate (``scipy.stats.binomtest``),
the chi-square form of the Poisson interval for a count, t for a mean. A claim's verdict is
read off the study's point estimates, as the paper states its claims; the interval beside it
shows how firmly the study decides it. A claim that does not hold is shown with its numbers,
never hidden; one the study has no data for is "undecided".
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
import pandas as pd

from scpipeline.common import outcome_frames, table3
from scpipeline.contract import paper, questionnaire, vocabulary
from scpipeline.report import tables3
from scpipeline.report.stats import descriptive, proportions

__all__ = [
    "CONFIDENCE",
    "F_HIGH",
    "F_ZERO",
    "ClaimResult",
    "check_claims",
    "claims_frame",
    "comparison_deviance",
    "table3_comparison",
    "verdict",
]

#: Confidence level of every interval shown.
CONFIDENCE: Final = 0.95
#: The case-study claim (C7): F at the end counts as "high" at or above this ...
F_HIGH: Final = 0.5
#: ... and as having "dropped to 0" at or below this.
F_ZERO: Final = 0.05
#: Each Table 3 cell's denominator: all interactions of the algorithm, the effective ones,
#: or the effective ones in Low+LowMid / Mid+High.
CELL_OF: Final = {
    "total_low": "all",
    "total_lowmid": "all",
    "total_mid": "all",
    "total_high": "all",
    "danger_low_lowmid": "low",
    "danger_mid_high": "high",
    "full_stop": "effective",
    "failed": "all",
}


def _rate_ci(k: int, n: int) -> tuple[float, float]:
    return proportions.binomial_interval(k, n, CONFIDENCE)


def _study_design(counts: table3.Counts) -> dict[str, dict[str, int]]:
    """Each algorithm's denominators of :data:`CELL_OF` in the study."""
    return {
        a: {
            "all": c["n_effective"] + c["failed"],
            "effective": c["n_effective"],  # unbinned ones included
            "low": c["total_low"] + c["total_lowmid"],
            "high": c["total_mid"] + c["total_high"],
        }
        for a, c in counts.items()
    }


def _paper_design(row: paper.Table3Row) -> dict[str, int]:
    return {
        "all": paper.INTERACTIONS_PER_ALGORITHM,
        "effective": row.effective,
        "low": row.total_low + row.total_lowmid,
        "high": row.total_mid + row.total_high,
    }


def table3_comparison(episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per algorithm and cell of the paper's Table 3 beside the study's.

    Columns: ``algorithm``, ``cell``, ``of`` (the cell's denominator, :data:`CELL_OF`),
    the paper's ``paper`` count of ``paper_n`` and ``paper_rate``; the study's ``study``
    count of ``study_n``, ``study_rate`` with its exact binomial interval
    (``rate_ci_low``, ``rate_ci_high``) and ``paper_rate_inside``; ``expected`` = the
    paper's rate times ``study_n``, the exact Poisson interval of the study's count
    (``count_ci_low``, ``count_ci_high``), ``expected_inside`` and the Pearson
    ``residual`` ``(o - e) / sqrt(e)`` (``e`` floored at ``table3.EXPECTED_FLOOR``).
    """
    counts = table3.of_episodes(episodes, vocabulary.ALGORITHMS)
    obs, design = table3.cells_of(counts), _study_design(counts)
    rows = []
    for alg in vocabulary.DISPLAY_ORDER:
        p_design = _paper_design(paper.TABLE3[alg])
        for cell in paper.TABLE3_CELLS:
            of = CELL_OF[cell]
            k, n = int(obs[(alg, cell)]), design[alg][of]
            p_count, p_n = int(getattr(paper.TABLE3[alg], cell)), p_design[of]
            p_rate = p_count / p_n if p_n else math.nan
            lo, hi = _rate_ci(k, n)
            e = p_rate * n if p_n else math.nan
            c_lo, c_hi = proportions.poisson_interval(k, CONFIDENCE)
            rows.append(
                {
                    "algorithm": alg,
                    "cell": cell,
                    "of": of,
                    "paper": p_count,
                    "paper_n": p_n,
                    "paper_rate": p_rate,
                    "study": k,
                    "study_n": n,
                    "study_rate": k / n if n else math.nan,
                    "rate_ci_low": lo,
                    "rate_ci_high": hi,
                    "paper_rate_inside": bool(lo <= p_rate <= hi) if n else False,
                    "expected": e,
                    "count_ci_low": c_lo,
                    "count_ci_high": c_hi,
                    "expected_inside": bool(c_lo <= e <= c_hi) if n else False,
                    "residual": table3.pearson_residuals({(alg, cell): k}, {(alg, cell): e})[
                        (alg, cell)
                    ]
                    if n
                    else math.nan,
                }
            )
    return pd.DataFrame(rows)


def comparison_deviance(comparison: pd.DataFrame) -> float:
    """The Poisson deviance of the study's cells from the counts the paper's rates predict
    (``table3.poisson_deviance``, the fit's objective); NaN without any interaction."""
    ok = comparison[comparison["study_n"] > 0]
    if ok.empty:
        return math.nan
    keys = list(zip(ok["algorithm"], ok["cell"], strict=True))
    observed = dict(zip(keys, ok["study"].astype(float), strict=True))
    expected = dict(zip(keys, ok["expected"].astype(float), strict=True))
    return table3.poisson_deviance(observed, expected)


@dataclass(frozen=True)
class ClaimResult:
    """A claim's verdict: the study's figures, whether it holds, the deciding interval, and
    ``why``: what the study's figures miss of it, from those figures (empty when it holds or
    is undecided)."""

    id: str
    claim: str
    paper: str
    study: str
    holds: bool | None  # None: the study has no data to decide it
    interval: str
    note: str = ""
    why: str = ""


def _claim(
    index: int,
    paper_figures: str,
    study: str,
    misses: Sequence[str] | None,
    interval: str,
    note: str = "",
) -> ClaimResult:
    """The verdict on claim ``paper.CLAIMS[index]``: the paper's and the study's figures,
    what of the claim the study's figures miss (None: undecided; empty: it holds), the
    deciding interval and a note."""
    claim = paper.CLAIMS[index]
    holds = None if misses is None else not misses
    why = "" if not misses else "; ".join(misses)
    return ClaimResult(claim.id, claim.text, paper_figures, study, holds, interval, note, why)


def _rate_text(k: int, n: int) -> str:
    if n <= 0:
        return f"{k}/0"
    lo, hi = _rate_ci(k, n)
    return f"{k}/{n} = {100 * k / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"


def _mean_text(x: pd.Series, unit: str = "") -> str:
    m, lo, hi, n = descriptive.mean_ci(x.to_numpy(dtype=float))
    if n == 0:
        return "no data"
    if n == 1:
        return f"{m:.2f}{unit} (n=1, no interval)"
    return f"{m:.2f}{unit} [{lo:.2f}, {hi:.2f}] (n={n})"


def _by_alg(df: pd.DataFrame) -> dict[str, pd.DataFrame]:
    a = df["algorithm"].astype(str) if "algorithm" in df.columns else pd.Series([], dtype=str)
    return {alg: df[a == alg] for alg in vocabulary.ALGORITHMS}


def _label(alg: str) -> str:
    return vocabulary.ALGORITHM_LABELS[alg]


def _each(text: Callable[[str], str], sep: str = "; ") -> str:
    """``text(algorithm)`` for every algorithm, in report order, each led by its label."""
    return sep.join(f"{_label(a)} {text(a)}" for a in vocabulary.DISPLAY_ORDER)


def _per_alg(values: Mapping[str, float], digits: int = 2) -> str:
    return _each(lambda a: f"{values[a]:.{digits}f}", ", ")


def _stat(frames: Mapping[str, pd.DataFrame], col: str, how: str) -> dict[str, float]:
    """``how`` (mean / median / min / max) of column ``col`` per algorithm; NaN without
    data."""
    out = {}
    for a, d in frames.items():
        x = d[col].dropna()
        out[a] = float(getattr(x, how)()) if len(x) else math.nan
    return out


def _lowest(values: Mapping[str, float]) -> str | None:
    finite = {a: v for a, v in values.items() if np.isfinite(v)}
    return min(finite, key=finite.__getitem__) if finite else None


def _highest(values: Mapping[str, float]) -> str | None:
    finite = {a: v for a, v in values.items() if np.isfinite(v)}
    return max(finite, key=finite.__getitem__) if finite else None


def _strictly(values: Mapping[str, float], best: str, pick: Callable[..., str | None]) -> bool:
    """``best`` is the extreme of ``values`` and no other algorithm ties it."""
    if pick(values) != best:
        return False
    return bool(sum(np.isclose(v, values[best]) for v in values.values() if np.isfinite(v)) == 1)


def _not_extreme(
    values: Mapping[str, float],
    best: str,
    pick: Callable[..., str | None],
    what: str,
    show: Callable[[float], str],
) -> list[str]:
    """``[]`` when ``best``'s ``what`` is the strict extreme of ``values`` (``pick``); else
    the sentence saying which algorithms reach or pass it, with the values (``show``)."""
    if _strictly(values, best, pick):
        return []
    low = pick is _lowest
    mine = values[best]
    rivals = [
        a
        for a in vocabulary.DISPLAY_ORDER
        if a != best
        and np.isfinite(values[a])
        and (values[a] <= mine or np.isclose(values[a], mine) if low else values[a] >= mine)
    ]
    return [
        f"{_label(best)}'s {what} ({show(mine)}) is not the {'lowest' if low else 'highest'}: "
        + ", ".join(f"{_label(a)} {show(values[a])}" for a in rivals)
    ]


def _stopper(ep: pd.DataFrame) -> pd.Series:
    """Which vehicle made the full stop (av / hv / none); '' where not recorded."""
    if "full_stop_by" not in ep.columns:
        return pd.Series("", index=ep.index, dtype=object)
    by = ep["full_stop_by"].astype(object).where(ep["full_stop_by"].notna(), "")
    return by.astype(str).where(outcome_frames.flag(ep, "full_stop"), "none")


def _rates(
    counts: table3.Counts, name: str
) -> tuple[dict[str, int], dict[str, int], dict[str, float]]:
    """Per algorithm: the count ``name`` of its effective interactions, their number and
    the rate (NaN without any)."""
    k = {a: counts[a][name] for a in vocabulary.ALGORITHMS}
    n = {a: counts[a]["n_effective"] for a in vocabulary.ALGORITHMS}
    return k, n, {a: k[a] / n[a] if n[a] else math.nan for a in k}


def _low_high(counts: table3.Counts, a: str) -> tuple[int, int, int, int]:
    """Algorithm ``a``'s danger cases and effective interactions in Low+LowMid, then in
    Mid+High."""
    c = counts[a]
    return (
        c["danger_low_lowmid"],
        c["total_low"] + c["total_lowmid"],
        c["danger_mid_high"],
        c["total_mid"] + c["total_high"],
    )


def _percent(rate: float) -> str:
    return f"{100 * rate:.0f} %"


def _c1(counts: table3.Counts) -> ClaimResult:
    k, n, rate = _rates(counts, "danger")
    low, n_low, _, _ = _low_high(counts, "sc")
    misses = _not_extreme(rate, "sc", _lowest, "danger rate", _percent)
    if low:
        misses.append(f"SC has {low} danger cases below 40 km/h (of {n_low}) where the paper has 0")
    return _claim(
        0,
        "danger SC 6, RSS 11, noSC 15; SC below 40 km/h 0",
        f"danger SC {k['sc']}, RSS {k['rss']}, noSC {k['nosc']}; SC below 40 km/h {low}",
        misses if all(n.values()) else None,
        "danger rate "
        + _each(lambda a: f"{_rate_text(k[a], n[a])}")
        + f"; SC below 40 km/h {_rate_text(low, n_low)}",
    )


def _c2(counts: table3.Counts) -> ClaimResult:
    nosc_low, n_nosc_low, _, _ = _low_high(counts, "nosc")
    rss_low, n_rss_low, rss_high, n_rss_high = _low_high(counts, "rss")
    misses = []
    if nosc_low == 0:
        misses.append(f"noSC has no danger case below 40 km/h (of {n_nosc_low}), the paper 6")
    if rss_low > 0:
        misses.append(
            f"RSS has {rss_low} danger cases below 40 km/h (of {n_rss_low}) where the paper has 0"
        )
    if rss_high == 0:
        misses.append(f"RSS has no danger case at 40-70 km/h (of {n_rss_high}), the paper 11")
    return _claim(
        1,
        "noSC below 40 km/h 6; RSS below 40 km/h 0, 40-70 km/h 11",
        f"noSC below 40 km/h {nosc_low}; RSS below 40 km/h {rss_low}, 40-70 km/h {rss_high}",
        misses if n_rss_high and n_nosc_low and n_rss_low else None,
        f"noSC below 40 {_rate_text(nosc_low, n_nosc_low)}; RSS below 40 "
        f"{_rate_text(rss_low, n_rss_low)}; RSS 40-70 {_rate_text(rss_high, n_rss_high)}",
    )


def _c3(ep: pd.DataFrame, counts: table3.Counts) -> ClaimResult:
    k, n, rate = _rates(counts, "full_stop")
    misses = _not_extreme(rate, "rss", _highest, "full-stop rate", _percent)
    if k["sc"] == 0:
        misses.append("SC has no full stop, the paper 3")
    if k["nosc"] > 0:
        misses.append(f"noSC has {k['nosc']} full stops where the paper has none")
    by = {a: _stopper(d) for a, d in _by_alg(outcome_frames.effective(ep)).items()}
    recorded = all((s != "").all() for s in by.values())
    who = (
        "; stopped by AV / truck: "
        + ", ".join(
            f"{_label(a)} {int((by[a] == 'av').sum())} / {int((by[a] == 'hv').sum())}"
            for a in vocabulary.DISPLAY_ORDER
        )
        if recorded
        else ""
    )
    return _claim(
        2,
        "full stops RSS 16, SC 3, noSC 0",
        f"full stops RSS {k['rss']}, SC {k['sc']}, noSC {k['nosc']}{who}",
        misses if all(n.values()) else None,
        "full-stop rate " + _each(lambda a: f"{_rate_text(k[a], n[a])}"),
        "" if recorded else "the episodes table does not record which vehicle stopped",
    )


#: A mean TTA this many times its median or more is said to be pulled up by a few values.
PULLED_MEAN: Final = 2.0


def _pulled(values: pd.Series, unit: str = " s") -> str:
    """`` (median M s; its largest value, X s, pulls the mean up)`` when the mean of
    ``values`` is at least :data:`PULLED_MEAN` times its median; else ``""``."""
    x = values.dropna()
    if len(x) < 3 or not x.median() > 0 or x.mean() < PULLED_MEAN * x.median():
        return ""
    return (
        f" (median {x.median():.2f}{unit}; its largest value, {x.max():.0f}{unit}, pulls the "
        "mean up)"
    )


def _c4(ep: pd.DataFrame) -> ClaimResult:
    lag = tables3.lagging_frame(ep)
    first = _by_alg(lag[lag["leader"] == "av"])
    speed, tta = _stat(first, "v", "mean"), _stat(first, "tta", "mean")
    median, low = _stat(first, "tta", "median"), _stat(first, "tta", "min")
    # the truck's courtesy stops for an AV keeping its right of way (no TTA: not averaged)
    eff = _by_alg(outcome_frames.effective(ep))
    stops = {
        a: int(((_stopper(d) == "hv") & (d.get("leader", pd.Series("", d.index)) == "av")).sum())
        for a, d in eff.items()
    }
    decided = all(np.isfinite(v) for v in (*speed.values(), *tta.values()))
    misses = _not_extreme(speed, "rss", _lowest, "truck end speed", lambda v: f"{v:.2f} m/s")
    if tta["rss"] <= 10.0:
        misses.append(f"with RSS the truck's mean TTA is {tta['rss']:.2f} s, not above 10 s")
    missed_mean = _not_extreme(tta, "sc", _lowest, "mean TTA", lambda v: f"{v:.2f} s")
    misses += [m + _pulled(first["sc"]["tta"]) for m in missed_mean]
    misses += _not_extreme(low, "sc", _highest, "minimum TTA", lambda v: f"{v:.2f} s")
    return _claim(
        3,
        "truck's end speed lowest with RSS; RSS mean TTA > 10 s; SC mean TTA lowest, its "
        "minimum highest",
        f"truck's end speed (m/s) {_per_alg(speed)}; mean TTA (s) {_per_alg(tta)}; "
        f"median TTA (s) {_per_alg(median)}; min TTA (s) {_per_alg(low)}; truck full stops "
        "(full_stop_by hv) " + _each(lambda a: str(stops[a]), ", "),
        misses if decided else None,
        "AV first, truck's end speed: "
        + _each(lambda a: _mean_text(first[a]["v"], " m/s"))
        + "; mean TTA: "
        + _each(lambda a: _mean_text(first[a]["tta"], " s")),
    )


def _rss_extreme(
    index: int,
    values: Mapping[str, float],
    pick: Callable[..., str | None],
    paper_figures: str,
    label: str,
    unit: str,
    interval: str,
) -> ClaimResult:
    """Claim ``paper.CLAIMS[index]``: RSS's value is the strict extreme (``pick``) of
    ``values``, undecided unless every algorithm has one."""
    decided = all(np.isfinite(v) for v in values.values())
    misses = _not_extreme(values, "rss", pick, label, lambda v: f"{v:.2f}{unit}")
    return _claim(
        index,
        paper_figures,
        f"{label}{' (' + unit.strip() + ')' if unit else ''} {_per_alg(values)}",
        misses if decided else None,
        interval,
    )


def _c5(ep: pd.DataFrame) -> ClaimResult:
    lag = tables3.lagging_frame(ep)
    first = _by_alg(lag[lag["leader"] == "hv"])
    speed = {a: float(d["v"].mean()) if len(d) else math.nan for a, d in first.items()}
    interval = "truck first, AV's end speed: " + _each(
        lambda a: f"{_mean_text(first[a]['v'], ' m/s')}"
    )
    return _rss_extreme(
        4, speed, _lowest, "AV's end speed lowest with RSS", "AV's end speed", " m/s", interval
    )


def _c6(ep: pd.DataFrame) -> ClaimResult:
    eff = _by_alg(outcome_frames.effective(ep))
    sw = {a: outcome_frames.value(d, "decision_switches") for a, d in eff.items()}
    mean = {a: float(s.mean()) if s.notna().any() else math.nan for a, s in sw.items()}
    interval = _each(lambda a: f"{_mean_text(sw[a])}")
    return _rss_extreme(
        5, mean, _highest, "RSS switches most", "switches per interaction", "", interval
    )


#: The case-study claim's shares (C7) are decided by "most": a share above this.
MOST: Final = 0.5
#: SC's close safe interactions of the C7 share: 0.83 s (the danger threshold) <= TTA < this.
CLOSE_TTA_S: Final = 1.5
#: When F is taken for C7 (docs/model.md section 9, ``f_end``).
F_END_INSTANT: Final = "F at the end (f_end: F when the first vehicle reaches the conflict area)"


def _c7_cases(ep: pd.DataFrame, cases: Sequence[str]) -> tuple[str, list[str] | None]:
    """The Fig. 11 cases' part of C7: their F at the end, and what of the claim it misses
    (None: not every algorithm has a case)."""
    chosen = ep[ep["episode_id"].astype(str).isin(list(cases))]
    f_end = {a: math.nan for a in vocabulary.ALGORITHMS}
    for alg, v in zip(
        chosen["algorithm"].astype(str), outcome_frames.value(chosen, "f_end"), strict=True
    ):
        f_end[alg] = float(v)
    text = f"the Fig. 11 cases ({', '.join(cases) or 'none'}): {_per_alg(f_end)}"
    if not all(np.isfinite(v) for v in f_end.values()):
        return text, None
    misses = []
    if f_end["sc"] < F_HIGH:
        misses.append(f"SC's case ends with F {f_end['sc']:.2f}, below {F_HIGH}")
    for a in ("nosc", "rss"):
        if f_end[a] > F_ZERO:
            misses.append(f"{_label(a)}'s case ends with F {f_end[a]:.2f}, not 0")
    return text, misses


def _c7_shares(ep: pd.DataFrame) -> tuple[str, str, list[str] | None]:
    """The shares' part of C7: the share of each algorithm's danger cases ending with F = 0
    and of SC's close safe cases ending with F >= ``F_HIGH``; the study's text, the
    intervals and what it misses (None: a share without cases)."""
    eff = outcome_frames.effective(ep)
    f = outcome_frames.value(eff, "f_end")
    cls = outcome_frames.outcome_class(eff)
    tta = outcome_frames.value(eff, "tta_s")
    alg = eff["algorithm"].astype(str)
    zero = {}
    for a in vocabulary.ALGORITHMS:
        d = (alg == a) & (cls == "danger") & f.notna()
        zero[a] = (int((d & (f <= F_ZERO)).sum()), int(d.sum()))
    close = (alg == "sc") & (cls == "safe") & (tta >= 0.83) & (tta < CLOSE_TTA_S) & f.notna()
    high = (int((close & (f >= F_HIGH)).sum()), int(close.sum()))
    text = (
        "danger cases ending with F = 0: "
        + _each(lambda a: f"{zero[a][0]}/{zero[a][1]}", ", ")
        + f"; SC's safe close cases ({0.83:g} <= TTA < {CLOSE_TTA_S:g} s) ending with "
        f"F >= {F_HIGH}: {high[0]}/{high[1]}"
    )
    interval = (
        "danger cases ending with F = 0: "
        + _each(lambda a: _rate_text(*zero[a]))
        + f"; SC's safe close cases ending with F >= {F_HIGH}: {_rate_text(*high)}"
    )
    shares = [("nosc", zero["nosc"], "danger cases end with F = 0"),
              ("rss", zero["rss"], "danger cases end with F = 0"),
              ("sc", high, f"safe close cases end with F >= {F_HIGH}")]  # fmt: skip
    misses = [
        f"only {k} of {_label(a)}'s {n} {what} ({_percent(k / n)})"
        for a, (k, n), what in shares
        if n and k / n <= MOST
    ]
    decided = all(n for _a, (_k, n), _w in shares)
    return text, interval, misses if (decided or misses) else None


def _c7(ep: pd.DataFrame, cases: Sequence[str]) -> ClaimResult:
    """C7 on the Fig. 11 cases and on shares that do not depend on one pick: the claim
    holds when every part that can be decided holds."""
    shown = [(a, paper.FIG11_CASES[a]) for a in vocabulary.DISPLAY_ORDER if a in paper.FIG11_CASES]
    want = (
        "F at the end: "
        + ", ".join(f"{_label(a)} {c.f_end:g}" for a, c in shown if c.f_end is not None)
        + "; the cases: "
        + ", ".join(f"{_label(a)} {c.outcome} TTA {c.tta_s:g} s" for a, c in shown)
    )
    if "f_end" not in ep.columns:
        note = "the episodes table has no f_end column"
        return _claim(6, want, "no data", None, "", note)
    case_text, case_misses = _c7_cases(ep, cases)
    share_text, interval, share_misses = _c7_shares(ep)
    parts = [m for m in (case_misses, share_misses) if m is not None]
    misses = None if not parts else [m for part in parts for m in part]
    return _claim(
        6,
        want,
        f"{F_END_INSTANT} of {case_text}; {share_text} (high: >= {F_HIGH}, "
        f"dropped: <= {F_ZERO}; most: above {MOST:.0%})",
        misses,
        interval,
    )


def _better(sc: float, other: float, item: str) -> bool:
    return sc < other if item in questionnaire.NEGATIVE_ITEMS else sc > other


#: The items claim 8 exempts from "SC better than noSC overall".
C8_EXEMPT: Final = ("comfortable", "calm")


def _c8(rated: pd.DataFrame | None, synthetic: bool) -> ClaimResult:
    want = "SC > noSC on the 6 items other than comfort and calm; at High SC > both on all 8"
    note = (
        "synthetic study: the ratings come from the tool's ratings model, so this claim "
        "checks that model, not people"
        if synthetic
        else ""
    )
    if rated is None or rated.empty:
        return _claim(7, want, "no ratings", None, "", note)
    items = [it for it in questionnaire.ITEMS if it in rated.columns]
    means = rated.groupby("algorithm")[items].mean()
    high = rated[rated["speed_bin"] == "High"].groupby("algorithm")[items].mean()
    algs = set(vocabulary.ALGORITHMS)
    if not algs <= set(means.index) or not algs <= set(high.index):
        return _claim(7, want, "ratings lack an algorithm", None, "", note)
    overall = [it for it in items if it not in C8_EXEMPT]
    over_ok = [it for it in overall if _better(means.at["sc", it], means.at["nosc", it], it)]
    high_ok = [
        it
        for it in items
        if _better(high.at["sc", it], high.at["nosc", it], it)
        and _better(high.at["sc", it], high.at["rss", it], it)
    ]
    over_fails = [it for it in overall if it not in over_ok]
    high_fails = [it for it in items if it not in high_ok]
    misses = []
    if over_fails:
        misses.append(f"SC does not score better than noSC on {', '.join(over_fails)}")
    if high_fails:
        misses.append(f"at High SC does not score better than both on {', '.join(high_fails)}")
    fails = over_fails + [f"{it} (High)" for it in high_fails]
    return _claim(
        7,
        want,
        f"SC > noSC on {len(over_ok)} of the {len(overall)} items other than comfort and "
        f"calm; at High SC > both on {len(high_ok)} of {len(items)}",
        misses,
        "items where it fails: " + (", ".join(fails) or "none"),
        note,
    )


def check_claims(
    episodes: pd.DataFrame,
    rated: pd.DataFrame | None,
    cases: Sequence[str],
    *,
    synthetic: bool = False,
) -> list[ClaimResult]:
    """Every claim of :data:`scpipeline.contract.paper.CLAIMS` on the study.

    ``episodes``: the ``episodes`` table (failed interactions included: counted apart);
    ``rated``: rated effective interactions with ``algorithm``, ``speed_bin`` and the item
    columns (None: no ratings); ``cases``: the report's Fig. 11 episode ids; ``synthetic``:
    the study was simulated (claim 8 then follows the ratings model, and says so).
    """
    counts = table3.of_episodes(episodes, vocabulary.ALGORITHMS)
    results = [
        _c1(counts),
        _c2(counts),
        _c3(episodes, counts),
        _c4(episodes),
        _c5(episodes),
        _c6(episodes),
        _c7(episodes, cases),
        _c8(rated, synthetic),
    ]
    # numpy comparisons give numpy booleans: the verdicts are plain ones
    return [
        dataclasses.replace(r, holds=None if r.holds is None else bool(r.holds)) for r in results
    ]


def verdict(holds: bool | None) -> str:
    """How the checklist shows a verdict."""
    return "undecided" if holds is None else ("holds" if holds else "does not hold")


def claims_frame(results: Sequence[ClaimResult]) -> pd.DataFrame:
    """The checklist as a table (``tables/replication.csv``): id, paper, study, holds
    (yes / no / undecided), then the deciding interval, a note, the claim's text and what
    of it the study misses (``why``)."""
    return pd.DataFrame(
        {
            "id": [r.id for r in results],
            "paper": [r.paper for r in results],
            "study": [r.study for r in results],
            "holds": [
                "undecided" if r.holds is None else ("yes" if r.holds else "no") for r in results
            ],
            "interval": [r.interval for r in results],
            "note": [r.note for r in results],
            "claim": [r.claim for r in results],
            "why": [r.why for r in results],
        }
    )
